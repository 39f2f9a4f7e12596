//! Lagrange multiplier trajectories of the augmented-Lagrangian constraint methods.
//!
//! Each constraint row has a multiplier function of time, stored on the time grid of the
//! nominal it was last updated on and linearly interpolated between grid points (the left
//! limit at the end of a mode, like every trajectory here). When an iteration finds the
//! problem at the current multipliers solved (the solver's convergence test) but the
//! constraints violated, the multipliers move to the nominal's grid and take the
//! method-of-multipliers step:
//!
//! ```text
//! state-only equalities g₂(x) = 0:  ν ← ν + ρ g₂(x̄)
//! inequalities h(x, u) ≥ 0:         λ ← max(0, λ − ρ h(x̄, ū))
//! ```
//!
//! (Hestenes, Powell; Rockafellar's form for inequalities.) The cost terms they enter are
//! `νᵀg₂ + ½ρ‖g₂‖²` and `ψ(h, λ) = (max(0, λ − ρh)² − λ²) / (2ρ)` per row.

use crate::problem::{ModelError, SwitchedSystem};
use crate::trajectory::{locate, Trajectory};
use nalgebra::{DVector, SVector};

/// Multiplier trajectories of the state-only equalities and of the inequalities.
#[derive(Clone, Debug, Default)]
pub(crate) struct Multipliers {
    times: Vec<f64>,
    /// `ν` at each grid point, `state_rows` per point.
    state: Vec<f64>,
    /// `λ` at each grid point, `ineq_rows` per point.
    ineq: Vec<f64>,
    state_rows: usize,
    ineq_rows: usize,
    /// Scratch for an update.
    next_state: Vec<f64>,
    next_ineq: Vec<f64>,
    /// The junction multipliers of the state-only equalities ([`junction`](super::junction)):
    /// the time of each junction they were last updated at and, per junction,
    /// `JUNCTION_BLOCKS · state_rows` values (see [`JunctionBlock`]).
    junction_times: Vec<f64>,
    junction: Vec<f64>,
    next_junction_times: Vec<f64>,
    next_junction: Vec<f64>,
}

/// The blocks of one junction's multipliers, `state_rows` values each.
#[derive(Clone, Copy, Debug)]
pub(crate) enum JunctionBlock {
    /// `g₂` of the mode that ends there.
    EndValue = 0,
    /// `ġ₂` of the mode that ends there.
    EndRate = 1,
    /// `g₂` of the mode that starts there.
    StartValue = 2,
    /// `ġ₂` of the mode that starts there.
    StartRate = 3,
}

/// Number of [`JunctionBlock`]s.
pub(crate) const JUNCTION_BLOCKS: usize = 4;

/// Whether two junction times are the same switch (the schedule's times, shifted by an MPC's
/// re-planning only through floating-point arithmetic).
fn same_time(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(1.0)
}

/// `ψ(h, λ)` of one inequality row and its derivative in `h` (see module docs).
#[inline]
pub(crate) fn phr(h: f64, lambda: f64, rho: f64) -> (f64, f64) {
    let a = lambda - rho * h;
    if a > 0.0 {
        ((a * a - lambda * lambda) / (2.0 * rho), -a)
    } else {
        (-lambda * lambda / (2.0 * rho), 0.0)
    }
}

impl Multipliers {
    /// Zero multipliers on no grid (every evaluation gives 0) for the given row capacities.
    pub fn new(state_rows: usize, ineq_rows: usize) -> Self {
        Self {
            state_rows,
            ineq_rows,
            ..Self::default()
        }
    }

    /// Forgets all values (a cold solve).
    pub fn reset(&mut self) {
        self.times.clear();
        self.state.clear();
        self.ineq.clear();
        self.junction_times.clear();
        self.junction.clear();
    }

    /// The multipliers of the junction at `t` (`JUNCTION_BLOCKS · state_rows` values), if it
    /// has any yet.
    pub fn junction_at(&self, t: f64) -> Option<&[f64]> {
        let w = JUNCTION_BLOCKS * self.state_rows;
        self.junction_times
            .iter()
            .position(|&s| same_time(s, t))
            .map(|j| &self.junction[j * w..(j + 1) * w])
    }

    /// Starts a new junction list: `begin_junctions`, then `push_junction` per junction, then
    /// `finish_junctions` swaps it in.
    pub fn begin_junctions(&mut self) {
        self.next_junction_times.clear();
        self.next_junction.clear();
    }

    /// Appends the junction at `t` with the previous multipliers there (zero if none) and
    /// returns them for the method-of-multipliers step.
    pub fn push_junction(&mut self, t: f64) -> &mut [f64] {
        let w = JUNCTION_BLOCKS * self.state_rows;
        let start = self.next_junction.len();
        match self.junction_times.iter().position(|&s| same_time(s, t)) {
            Some(j) => self
                .next_junction
                .extend_from_slice(&self.junction[j * w..(j + 1) * w]),
            None => self.next_junction.resize(start + w, 0.0),
        }
        self.next_junction_times.push(t);
        &mut self.next_junction[start..start + w]
    }

    /// Makes the list built since [`begin_junctions`](Self::begin_junctions) the current one.
    pub fn finish_junctions(&mut self) {
        std::mem::swap(&mut self.junction_times, &mut self.next_junction_times);
        std::mem::swap(&mut self.junction, &mut self.next_junction);
    }

    /// Rows per multiplier block.
    pub fn state_rows(&self) -> usize {
        self.state_rows
    }

    fn interpolate(
        times: &[f64],
        values: &[f64],
        rows: usize,
        t: f64,
        left: bool,
        out: &mut [f64],
    ) {
        if times.is_empty() {
            out[..rows].fill(0.0);
            return;
        }
        if times.len() == 1 {
            out[..rows].copy_from_slice(&values[..rows]);
            return;
        }
        let (i, w) = locate(times, t, left);
        let (a, b) = (
            &values[i * rows..(i + 1) * rows],
            &values[(i + 1) * rows..(i + 2) * rows],
        );
        for r in 0..rows {
            out[r] = a[r] * (1.0 - w) + b[r] * w;
        }
    }

    fn row_at(times: &[f64], values: &[f64], rows: usize, t: f64, left: bool, r: usize) -> f64 {
        match times.len() {
            0 => 0.0,
            1 => values[r],
            _ => {
                let (i, w) = locate(times, t, left);
                values[i * rows + r] * (1.0 - w) + values[(i + 1) * rows + r] * w
            }
        }
    }

    /// `ν_r(t)` of one state-equality row.
    pub fn state_row_at(&self, t: f64, left: bool, r: usize) -> f64 {
        Self::row_at(&self.times, &self.state, self.state_rows, t, left, r)
    }

    /// `λ_r(t)` of one inequality row.
    pub fn ineq_row_at(&self, t: f64, left: bool, r: usize) -> f64 {
        Self::row_at(&self.times, &self.ineq, self.ineq_rows, t, left, r)
    }

    /// `ν(t)` into `out[..state_rows]` (the left limit with `left`).
    pub fn state_at(&self, t: f64, left: bool, out: &mut [f64]) {
        Self::interpolate(&self.times, &self.state, self.state_rows, t, left, out);
    }

    /// `λ(t)` into `out[..ineq_rows]` (the left limit with `left`).
    pub fn ineq_at(&self, t: f64, left: bool, out: &mut [f64]) {
        Self::interpolate(&self.times, &self.ineq, self.ineq_rows, t, left, out);
    }

    /// Moves the multipliers onto `traj`'s grid and takes the method-of-multipliers step with
    /// the constraint values along it (module docs). `state_rho`/`ineq_rho` are `None` for
    /// a kind of constraint that does not use multipliers.
    pub fn update<Sys, const NX: usize, const NU: usize>(
        &mut self,
        sys: &Sys,
        traj: &Trajectory<NX, NU>,
        state_rho: Option<f64>,
        ineq_rho: Option<f64>,
        g2: &mut SVector<f64, NX>,
        h: &mut DVector<f64>,
    ) -> Result<(), ModelError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        let n = traj.len();
        let (sr, ir) = (self.state_rows, self.ineq_rows);
        self.next_state.clear();
        self.next_state.resize(n * sr, 0.0);
        self.next_ineq.clear();
        self.next_ineq.resize(n * ir, 0.0);
        for k in 0..n {
            let (t, mode) = (traj.times[k], traj.modes[k]);
            let (x, u) = (&traj.states[k], &traj.inputs[k]);
            let left = traj.mode_ends[k];
            if let Some(rho) = state_rho {
                let out = &mut self.next_state[k * sr..(k + 1) * sr];
                Self::interpolate(&self.times, &self.state, sr, t, left, out);
                let count = sys.state_equality(mode, t, x, g2)?;
                for r in 0..sr {
                    out[r] = if r < count { out[r] + rho * g2[r] } else { 0.0 };
                }
            }
            if let Some(rho) = ineq_rho {
                let out = &mut self.next_ineq[k * ir..(k + 1) * ir];
                Self::interpolate(&self.times, &self.ineq, ir, t, left, out);
                let count = sys.inequality(mode, t, x, u, h)?;
                for r in 0..ir {
                    out[r] = if r < count {
                        (out[r] - rho * h[r]).max(0.0)
                    } else {
                        0.0
                    };
                }
            }
        }
        std::mem::swap(&mut self.state, &mut self.next_state);
        std::mem::swap(&mut self.ineq, &mut self.next_ineq);
        self.times.clone_from(&traj.times);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::phr;

    #[test]
    fn the_phr_term_is_c1_and_its_derivative_is_right() {
        let (rho, lambda) = (10.0, 2.0);
        // Kink at h = λ/ρ: value and slope continuous.
        let hk = lambda / rho;
        let (a, da) = phr(hk - 1e-12, lambda, rho);
        let (b, db) = phr(hk + 1e-12, lambda, rho);
        assert!((a - b).abs() < 1e-9 && (da - db).abs() < 1e-9);
        for h in [-0.5, 0.05, 0.15, 1.0] {
            let e = 1e-7;
            let fd = (phr(h + e, lambda, rho).0 - phr(h - e, lambda, rho).0) / (2.0 * e);
            assert!((phr(h, lambda, rho).1 - fd).abs() < 1e-5, "h = {h}");
        }
        // Satisfied with margin: the constant −λ²/(2ρ), no gradient.
        assert_eq!(phr(1.0, lambda, rho), (-0.2, 0.0));
    }
}
