//! Butcher tableaus of the explicit Runge-Kutta methods.

/// An explicit Runge-Kutta method with `S` stages:
/// `k_i = f(t + c_i h, y + h Σ_{j<i} a_ij k_j)`, `y₁ = y + h Σ b_i k_i`, and for embedded pairs
/// the error estimate `h Σ e_i k_i` (`e = b − b̂`, the difference to the lower-order weights).
#[derive(Clone, Debug, PartialEq)]
pub struct ButcherTableau<const S: usize> {
    /// Stage coefficients (strictly lower triangular).
    pub a: [[f64; S]; S],
    /// Weights of the propagated solution.
    pub b: [f64; S],
    /// Error weights `b − b̂`, all zero for a method without an embedded estimate.
    pub e: [f64; S],
    /// Nodes.
    pub c: [f64; S],
    /// Order of the propagated solution.
    pub order: u32,
    /// First-same-as-last: the last stage is `f(t + h, y₁)`, reusable as the next first stage.
    pub fsal: bool,
}

/// The Dormand-Prince 5(4) pair (Dormand & Prince 1980), propagating the 5th-order solution.
pub fn dormand_prince_54() -> ButcherTableau<7> {
    let mut a = [[0.0; 7]; 7];
    a[1][0] = 1.0 / 5.0;
    a[2][..2].copy_from_slice(&[3.0 / 40.0, 9.0 / 40.0]);
    a[3][..3].copy_from_slice(&[44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0]);
    a[4][..4].copy_from_slice(&[
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
    ]);
    a[5][..5].copy_from_slice(&[
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
    ]);
    let b = [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
        0.0,
    ];
    a[6] = b;
    let b_hat = [
        5179.0 / 57600.0,
        0.0,
        7571.0 / 16695.0,
        393.0 / 640.0,
        -92097.0 / 339200.0,
        187.0 / 2100.0,
        1.0 / 40.0,
    ];
    let mut e = [0.0; 7];
    for i in 0..7 {
        e[i] = b[i] - b_hat[i];
    }
    ButcherTableau {
        a,
        b,
        e,
        c: [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0],
        order: 5,
        fsal: true,
    }
}

/// The classical fourth-order Runge-Kutta method.
pub fn rk4() -> ButcherTableau<4> {
    let mut a = [[0.0; 4]; 4];
    a[1][0] = 0.5;
    a[2][1] = 0.5;
    a[3][2] = 1.0;
    ButcherTableau {
        a,
        b: [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
        e: [0.0; 4],
        c: [0.0, 0.5, 0.5, 1.0],
        order: 4,
        fsal: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn consistent<const S: usize>(t: &ButcherTableau<S>) {
        // Row sums equal the nodes, weights sum to one, error weights to zero.
        for i in 0..S {
            let row: f64 = t.a[i].iter().sum();
            assert!((row - t.c[i]).abs() < 1e-14, "row {i}");
        }
        assert!((t.b.iter().sum::<f64>() - 1.0).abs() < 1e-14);
        assert!(t.e.iter().sum::<f64>().abs() < 1e-14);
    }

    #[test]
    fn tableaus_are_consistent() {
        consistent(&dormand_prince_54());
        consistent(&rk4());
    }
}
