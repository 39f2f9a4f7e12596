//! Centroidal terms of a quadruped with their joint-angle derivatives, exploiting that each
//! leg's kinematics depends on its own three joint angles only.
//!
//! Everything the switched model needs from the kinematics is a sum of per-leg functions of
//! three variables plus a few couplings through the whole-body CoM. Per leg `i` (bodies
//! `b = 0, 1, 2` after joints HAA, HFE, KFE; joint `k` at `p_k` with unit axis `a_k`, body CoM
//! `c_b`, rotated body inertia `I_b`, all base frame, base at rest):
//!
//! ```text
//! G_{≥k} = Σ_{b≥k} [I_b + m_b P(c_b)],   P(d) = ‖d‖² 𝟙 − d dᵀ   (inertia about the base origin)
//! μ_{≥k} = Σ_{b≥k} m_b c_b,   m_{≥k} = Σ_{b≥k} m_b
//! J[:,k]  = a_k × (p_f − p_k)                         foot Jacobian
//! K[:,k]  = a_k × (μ_{≥k} − m_{≥k} p_k)              = ∂μ_{≥0}/∂q_k, linear momentum per q̇_k
//! H[:,k]  = G_{≥k} a_k − μ_{≥k} × (a_k × p_k)        angular momentum about the base origin per q̇_k
//! ∂L/∂q_k = [a_k]× G_{≥k} − G_{≥k} [a_k]× − DP(μ_{≥k})[a_k × p_k],   L = G_{≥0}
//! ```
//!
//! with `DP(m)[e] = 2(m·e) 𝟙 − m eᵀ − e mᵀ` the derivative of `P`. (`H` uses
//! `Σ m_b c_b × (a × c_b) = Σ m_b P(c_b) a`; `∂L` uses that a rotation about the axis through
//! `p_k` turns `I_b` and moves `c_b` by `a_k × (c_b − p_k)`.) The whole-body terms follow by
//! summation, with `M` the total mass and the base body constant:
//!
//! ```text
//! c = (m_0 c_0 + Σ_i μ_i)/M,        I_c = I_0 + m_0 P(c_0) + Σ_i L_i − M P(c)
//! ∂I_c/∂q_k = ∂L/∂q_k − DP(c)[K[:,k]],     A_lin = K,     A_ang = H − [c]× K,
//! J^ω_com = I_c⁻¹ A_ang,     İ_c = Σ_k q̇_k ∂I_c/∂q_k
//! ```
//!
//! (`Σ_b m_b P(c_b − c) = Σ_b m_b P(c_b) − M P(c)`: the parallel-axis theorem.)
//!
//! Second derivatives: the chain quantities (axes, joint positions, foot, body CoMs, rotated
//! body inertias) are computed in `f64`, then lifted to three-direction forward-mode jets over
//! the leg's own joint angles with their exact first derivatives (`∂x/∂q_j = a_j × (x − p_j)`
//! for a point of a body below joint `j`, `∂a_k/∂q_j = a_j × a_k`, `∂I_b/∂q_j = [a_j]× I_b −
//! I_b [a_j]×`). Evaluating the per-leg formulas above on these jets makes their derivative
//! parts the exact second derivatives of foot position, CoM and inertia; they are contracted
//! with `q̇` and `ω` on the spot. A full evaluation is four such passes over three-joint
//! chains instead of dual numbers over all twelve joints (or all 48 variables).

use super::kinematics::{Leg, LegJoint, QuadrupedKinematics};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use std::ops::{Add, AddAssign, Mul, Neg, Sub};

/// The arithmetic the per-leg formulas need: `f64`, or a [`Jet`].
trait Num:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Mul<f64, Output = Self>
    + Neg<Output = Self>
    + AddAssign
{
    fn cst(c: f64) -> Self;
}

impl Num for f64 {
    #[inline(always)]
    fn cst(c: f64) -> Self {
        c
    }
}

/// Value and three partial derivatives `[v, ∂₀v, ∂₁v, ∂₂v]` (one leg's joint angles).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Jet([f64; 4]);

impl Add for Jet {
    type Output = Jet;
    #[inline(always)]
    fn add(self, b: Jet) -> Jet {
        let a = self.0;
        let b = b.0;
        Jet([a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]])
    }
}

impl Sub for Jet {
    type Output = Jet;
    #[inline(always)]
    fn sub(self, b: Jet) -> Jet {
        let a = self.0;
        let b = b.0;
        Jet([a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3]])
    }
}

impl Mul for Jet {
    type Output = Jet;
    #[inline(always)]
    fn mul(self, b: Jet) -> Jet {
        let a = self.0;
        let b = b.0;
        Jet([
            a[0] * b[0],
            a[0] * b[1] + a[1] * b[0],
            a[0] * b[2] + a[2] * b[0],
            a[0] * b[3] + a[3] * b[0],
        ])
    }
}

impl Mul<f64> for Jet {
    type Output = Jet;
    #[inline(always)]
    fn mul(self, s: f64) -> Jet {
        let a = self.0;
        Jet([a[0] * s, a[1] * s, a[2] * s, a[3] * s])
    }
}

impl Neg for Jet {
    type Output = Jet;
    #[inline(always)]
    fn neg(self) -> Jet {
        let a = self.0;
        Jet([-a[0], -a[1], -a[2], -a[3]])
    }
}

impl AddAssign for Jet {
    #[inline(always)]
    fn add_assign(&mut self, b: Jet) {
        *self = *self + b;
    }
}

impl Num for Jet {
    #[inline(always)]
    fn cst(c: f64) -> Self {
        Jet([c, 0.0, 0.0, 0.0])
    }
}

impl Jet {
    #[inline(always)]
    fn value(self) -> f64 {
        self.0[0]
    }
    #[inline(always)]
    fn d(self, k: usize) -> f64 {
        self.0[1 + k]
    }
}

type V<T> = [T; 3];
/// Row-major 3×3.
type M<T> = [[T; 3]; 3];
/// Symmetric 3×3 as `(xx, yy, zz, xy, xz, yz)`.
type Sym<T> = [T; 6];

#[inline(always)]
fn vadd<T: Num>(a: &V<T>, b: &V<T>) -> V<T> {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
fn vsub<T: Num>(a: &V<T>, b: &V<T>) -> V<T> {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
fn vscale<T: Num>(a: &V<T>, s: f64) -> V<T> {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline(always)]
fn vcross<T: Num>(a: &V<T>, b: &V<T>) -> V<T> {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn vdot<T: Num>(a: &V<T>, b: &V<T>) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `A v` for a constant `v`.
#[inline(always)]
fn mat_vec_f<T: Num>(a: &M<T>, v: &[f64; 3]) -> V<T> {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

/// `A B` for a constant `B`.
#[inline(always)]
fn mat_mul_f<T: Num>(a: &M<T>, b: &[[f64; 3]; 3]) -> M<T> {
    let row =
        |i: usize| [0, 1, 2].map(|j| a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j]);
    [row(0), row(1), row(2)]
}

/// `A Rz(q)`: columns `(A₀ c + A₁ s, A₁ c − A₀ s, A₂)`.
#[inline(always)]
fn times_rot_z<T: Num>(a: &M<T>, s: T, c: T) -> M<T> {
    let row = |i: usize| {
        [
            a[i][0] * c + a[i][1] * s,
            a[i][1] * c - a[i][0] * s,
            a[i][2],
        ]
    };
    [row(0), row(1), row(2)]
}

/// `A Rz(q)` for a constant `A`.
#[inline(always)]
fn const_times_rot_z<T: Num>(a: &[[f64; 3]; 3], s: T, c: T) -> M<T> {
    let row = |i: usize| {
        [
            c * a[i][0] + s * a[i][1],
            c * a[i][1] - s * a[i][0],
            T::cst(a[i][2]),
        ]
    };
    [row(0), row(1), row(2)]
}

/// `R I Rᵀ` for a constant symmetric `I`.
#[inline(always)]
fn rotate_sym<T: Num>(r: &M<T>, i: &[[f64; 3]; 3]) -> Sym<T> {
    let t = mat_mul_f(r, i);
    let e = |a: usize, b: usize| t[a][0] * r[b][0] + t[a][1] * r[b][1] + t[a][2] * r[b][2];
    [e(0, 0), e(1, 1), e(2, 2), e(0, 1), e(0, 2), e(1, 2)]
}

/// `m P(c) = m (‖c‖² 𝟙 − c cᵀ)`.
#[inline(always)]
fn point_mass<T: Num>(m: f64, c: &V<T>) -> Sym<T> {
    let (x, y, z) = (c[0] * m, c[1] * m, c[2] * m);
    [
        y * c[1] + z * c[2],
        x * c[0] + z * c[2],
        x * c[0] + y * c[1],
        -(x * c[1]),
        -(x * c[2]),
        -(y * c[2]),
    ]
}

#[inline(always)]
fn sym_add<T: Num>(a: &Sym<T>, b: &Sym<T>) -> Sym<T> {
    [0, 1, 2, 3, 4, 5].map(|i| a[i] + b[i])
}

#[inline(always)]
fn sym_sub<T: Num>(a: &Sym<T>, b: &Sym<T>) -> Sym<T> {
    [0, 1, 2, 3, 4, 5].map(|i| a[i] - b[i])
}

/// `S v` for symmetric `S`.
#[inline(always)]
fn sym_vec<T: Num>(s: &Sym<T>, v: &V<T>) -> V<T> {
    [
        s[0] * v[0] + s[3] * v[1] + s[4] * v[2],
        s[3] * v[0] + s[1] * v[1] + s[5] * v[2],
        s[4] * v[0] + s[5] * v[1] + s[2] * v[2],
    ]
}

/// `[a]× X − X [a]× = Y + Yᵀ` with `Y = [a]× X` (columns `a × X_j`), for symmetric `X`.
#[inline(always)]
fn commutator<T: Num>(a: &V<T>, x: &Sym<T>) -> Sym<T> {
    let c0 = vcross(a, &[x[0], x[3], x[4]]);
    let c1 = vcross(a, &[x[3], x[1], x[5]]);
    let c2 = vcross(a, &[x[4], x[5], x[2]]);
    // Y[i][j] = c_j[i].
    [
        c0[0] + c0[0],
        c1[1] + c1[1],
        c2[2] + c2[2],
        c1[0] + c0[1],
        c2[0] + c0[2],
        c2[1] + c1[2],
    ]
}

/// `DP(m)[e] = 2(m·e) 𝟙 − m eᵀ − e mᵀ`.
#[inline(always)]
fn dp<T: Num>(m: &V<T>, e: &V<T>) -> Sym<T> {
    let d = vdot(m, e);
    let d2 = d + d;
    let o = |i: usize, j: usize| -(m[i] * e[j] + e[i] * m[j]);
    [
        d2 - (m[0] * e[0] + m[0] * e[0]),
        d2 - (m[1] * e[1] + m[1] * e[1]),
        d2 - (m[2] * e[2] + m[2] * e[2]),
        o(0, 1),
        o(0, 2),
        o(1, 2),
    ]
}

/// One leg as a chain of joint-aligned frames (each joint turns about its local z axis):
/// `R'_k = R'_{k−1} M_k Rz(q_k)`, `p_k = p_{k−1} + R'_{k−1} t_k`, axis `a_k = R'_k e_z`.
#[derive(Clone, Debug)]
struct Chain {
    m: [[[f64; 3]; 3]; 3],
    t: [[f64; 3]; 3],
    mass: [f64; 3],
    /// Body CoMs in the aligned frames.
    com: [[f64; 3]; 3],
    /// Body inertias about their CoMs, aligned frames.
    inertia: [[[f64; 3]; 3]; 3],
    /// Foot in the KFE aligned frame.
    foot: [f64; 3],
}

/// A rotation `Q` with `Q e_z = a` (unit `a`), an exact signed permutation for coordinate axes.
fn aligning_rotation(a: &Vector3<f64>) -> Matrix3<f64> {
    let i = a.iamin();
    let e = Vector3::ith(i, 1.0);
    let u = (e - a * a[i]).normalize();
    let v = a.cross(&u);
    Matrix3::from_columns(&[u, v, *a])
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)]))
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v[0], v[1], v[2]]
}

impl Chain {
    fn new(kin: &QuadrupedKinematics, leg: Leg) -> Self {
        let mut prev = Matrix3::identity();
        let mut m = [[[0.0; 3]; 3]; 3];
        let mut t = [[0.0; 3]; 3];
        let mut mass = [0.0; 3];
        let mut com = [[0.0; 3]; 3];
        let mut inertia = [[[0.0; 3]; 3]; 3];
        for (k, j) in LegJoint::ALL.into_iter().enumerate() {
            let (ro, po) = kin.joint_origin(leg, j);
            let q = aligning_rotation(&kin.joint_axis(leg, j));
            m[k] = rows(&(prev.transpose() * ro * q));
            t[k] = arr(&(prev.transpose() * po));
            let body = kin.leg_body(leg, j);
            mass[k] = body.mass;
            com[k] = arr(&(q.transpose() * body.com));
            inertia[k] = rows(&(q.transpose() * body.inertia * q));
            prev = q;
        }
        Self {
            m,
            t,
            mass,
            com,
            inertia,
            foot: arr(&(prev.transpose() * kin.foot_offset(leg))),
        }
    }

    /// The leg's pose at its joint angles `q`: joint axes and positions, foot, body CoMs and
    /// rotated body inertias, base frame.
    #[inline(always)]
    fn pose(&self, q: [f64; 3]) -> Pose<f64> {
        let sc = q.map(f64::sin_cos);
        let r0 = const_times_rot_z(&self.m[0], sc[0].0, sc[0].1);
        let p0 = self.t[0];
        let r1 = times_rot_z(&mat_mul_f(&r0, &self.m[1]), sc[1].0, sc[1].1);
        let p1 = vadd(&mat_vec_f(&r0, &self.t[1]), &p0);
        let r2 = times_rot_z(&mat_mul_f(&r1, &self.m[2]), sc[2].0, sc[2].1);
        let p2 = vadd(&mat_vec_f(&r1, &self.t[2]), &p1);
        let rot = [r0, r1, r2];
        let pos = [p0, p1, p2];
        Pose {
            axis: rot.map(|r| [r[0][2], r[1][2], r[2][2]]),
            foot: vadd(&mat_vec_f(&r2, &self.foot), &p2),
            com: [0, 1, 2].map(|k| vadd(&mat_vec_f(&rot[k], &self.com[k]), &pos[k])),
            inertia: [0, 1, 2].map(|k| rotate_sym(&rot[k], &self.inertia[k])),
            pos,
        }
    }

    /// The per-leg terms of the module docs from a pose (in `f64`, or seeded jets).
    #[inline(always)]
    fn terms<T: Num>(&self, pose: &Pose<T>) -> LegTerms<T> {
        let Pose {
            axis,
            pos,
            foot,
            com,
            inertia,
        } = pose;
        let jac = [0, 1, 2].map(|k| vcross(&axis[k], &vsub(foot, &pos[k])));
        let zero = T::cst(0.0);
        let mut g = [zero; 6];
        let mut mc = [zero; 3];
        let mut ms = 0.0;
        let mut k_cols = [[zero; 3]; 3];
        let mut h_cols = [[zero; 3]; 3];
        let mut dl = [[zero; 6]; 3];
        for k in (0..3).rev() {
            let c = &com[k];
            let m = self.mass[k];
            g = sym_add(&g, &sym_add(&inertia[k], &point_mass(m, c)));
            mc = vadd(&mc, &vscale(c, m));
            ms += m;
            let (a, p) = (&axis[k], &pos[k]);
            k_cols[k] = vcross(a, &vsub(&mc, &vscale(p, ms)));
            let axp = vcross(a, p);
            h_cols[k] = vsub(&sym_vec(&g, a), &vcross(&mc, &axp));
            dl[k] = sym_sub(&commutator(a, &g), &dp(&mc, &axp));
        }
        LegTerms {
            foot: *foot,
            jac,
            mc,
            k: k_cols,
            l: g,
            dl,
            h: h_cols,
        }
    }
}

/// One leg's pose (module docs), base frame.
#[derive(Clone, Copy, Debug)]
struct Pose<T> {
    /// Joint axes `a_k`.
    axis: [V<T>; 3],
    /// Joint positions `p_k`.
    pos: [V<T>; 3],
    /// Foot position.
    foot: V<T>,
    /// Body CoMs `c_b`.
    com: [V<T>; 3],
    /// Rotated body inertias `I_b` about their CoMs.
    inertia: [Sym<T>; 3],
}

/// A jet vector from a value and its three partial derivatives.
#[inline(always)]
fn jet_vec(v: &[f64; 3], d: &[[f64; 3]; 3]) -> V<Jet> {
    [0, 1, 2].map(|i| Jet([v[i], d[0][i], d[1][i], d[2][i]]))
}

/// A jet symmetric matrix from a value and its three partial derivatives.
#[inline(always)]
fn jet_sym(v: &Sym<f64>, d: &[Sym<f64>; 3]) -> Sym<Jet> {
    [0, 1, 2, 3, 4, 5].map(|i| Jet([v[i], d[0][i], d[1][i], d[2][i]]))
}

/// The pose with its exact joint-angle derivatives as jets: a point `x` of body `b` moves
/// with joint `j ≤ b` as `∂x/∂q_j = a_j × (x − p_j)`, an axis as `∂a_k/∂q_j = a_j × a_k`
/// (`j < k`), a joint position as `∂p_k/∂q_j = a_j × (p_k − p_j)` (`j < k`), a rotated inertia
/// as `∂I_b/∂q_j = [a_j]× I_b − I_b [a_j]×` (`j ≤ b`).
#[inline(always)]
fn seed_jets(p: &Pose<f64>) -> Pose<Jet> {
    let a = &p.axis;
    let zero = [0.0; 3];
    let moved = |x: &[f64; 3], j: usize| vcross(&a[j], &vsub(x, &p.pos[j]));
    Pose {
        axis: [0, 1, 2].map(|k| {
            jet_vec(
                &a[k],
                &[0, 1, 2].map(|j| if j < k { vcross(&a[j], &a[k]) } else { zero }),
            )
        }),
        pos: [0, 1, 2].map(|k| {
            jet_vec(
                &p.pos[k],
                &[0, 1, 2].map(|j| if j < k { moved(&p.pos[k], j) } else { zero }),
            )
        }),
        foot: jet_vec(&p.foot, &[0, 1, 2].map(|j| moved(&p.foot, j))),
        com: [0, 1, 2].map(|b| {
            jet_vec(
                &p.com[b],
                &[0, 1, 2].map(|j| if j <= b { moved(&p.com[b], j) } else { zero }),
            )
        }),
        inertia: [0, 1, 2].map(|b| {
            jet_sym(
                &p.inertia[b],
                &[0, 1, 2].map(|j| {
                    if j <= b {
                        commutator(&a[j], &p.inertia[b])
                    } else {
                        [0.0; 6]
                    }
                }),
            )
        }),
    }
}

/// Per-leg terms (module docs); Jacobians as columns.
#[derive(Clone, Copy, Debug)]
struct LegTerms<T> {
    foot: V<T>,
    jac: [V<T>; 3],
    mc: V<T>,
    k: [V<T>; 3],
    l: Sym<T>,
    dl: [Sym<T>; 3],
    h: [V<T>; 3],
}

fn v3(v: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2])
}

fn sym3(s: &[f64; 6]) -> Matrix3<f64> {
    Matrix3::new(s[0], s[3], s[4], s[3], s[1], s[5], s[4], s[5], s[2])
}

/// `DP(m)[e] ω = 2(m·e) ω − m (e·ω) − e (m·ω)`.
#[inline(always)]
fn dp_times(m: &Vector3<f64>, e: &Vector3<f64>, w: &Vector3<f64>) -> Vector3<f64> {
    w * (2.0 * m.dot(e)) - m * e.dot(w) - e * m.dot(w)
}

/// `DP(m)[e]` as a matrix.
#[inline(always)]
fn dp_matrix(m: &Vector3<f64>, e: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::from_diagonal_element(2.0 * m.dot(e)) - m * e.transpose() - e * m.transpose()
}

/// Inverse of a symmetric positive definite 3×3 matrix by cofactors.
#[inline(always)]
pub(crate) fn sym_inverse(m: &Matrix3<f64>) -> Matrix3<f64> {
    let (a, b, c) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (d, e, f) = (m[(1, 1)], m[(1, 2)], m[(2, 2)]);
    let c00 = d * f - e * e;
    let c01 = c * e - b * f;
    let c02 = b * e - c * d;
    let c11 = a * f - c * c;
    let c12 = b * c - a * e;
    let c22 = a * d - b * b;
    let inv_det = 1.0 / (a * c00 + b * c01 + c * c02);
    Matrix3::new(c00, c01, c02, c01, c11, c12, c02, c12, c22) * inv_det
}

/// The whole-body terms at `(q, q̇)`, base frame, base at rest (see the module docs).
#[derive(Clone, Debug, Default)]
pub(crate) struct CentroidalTerms {
    /// Foot positions `p_f`.
    pub feet: [Vector3<f64>; 4],
    /// `r_i = p_{f,i} − c`.
    pub r: [Vector3<f64>; 4],
    /// Foot Jacobians (each leg w.r.t. its own joints).
    pub jac: [Matrix3<f64>; 4],
    /// `J_i q̇_i`.
    pub jq: [Vector3<f64>; 4],
    /// Whole-body CoM `c`.
    pub com: Vector3<f64>,
    /// `I_c`.
    pub inertia: Matrix3<f64>,
    /// `I_c⁻¹`.
    pub inertia_inv: Matrix3<f64>,
    /// `∂I_c/∂q_k`.
    pub d_inertia: [Matrix3<f64>; 12],
    /// `İ_c = Σ_k q̇_k ∂I_c/∂q_k`.
    pub inertia_rate: Matrix3<f64>,
    /// `A_lin = M ∂c/∂q`.
    pub a_lin: SMatrix<f64, 3, 12>,
    /// `A_ang`.
    pub a_ang: SMatrix<f64, 3, 12>,
    /// `J^ω_com = I_c⁻¹ A_ang`.
    pub j_com_rot: SMatrix<f64, 3, 12>,
    /// Linear momentum of the joint motion `l = A_lin q̇ = M ċ`.
    pub lin_momentum: Vector3<f64>,
    /// `J^ω_com q̇`.
    pub omega_joints: Vector3<f64>,
}

/// Joint-angle derivatives of the `q̇`-contracted terms (exact second derivatives of the
/// kinematics), columns `k = 0..12`.
#[derive(Clone, Debug, Default)]
pub(crate) struct CentroidalSecond {
    /// `∂(J_i q̇_i)/∂q_{i,k}` per leg (columns: the leg's own joints).
    pub d_jq: [Matrix3<f64>; 4],
    /// `∂l/∂q_k`.
    pub d_lin_momentum: SMatrix<f64, 3, 12>,
    /// `∂(J^ω_com q̇)/∂q_k`.
    pub d_omega_joints: SMatrix<f64, 3, 12>,
    /// `∂(İ_c ω)/∂q_k` at the given `ω`.
    pub d_inertia_rate_omega: SMatrix<f64, 3, 12>,
}

/// The per-leg chains and constant base body of a quadruped, for fast centroidal terms.
#[derive(Clone, Debug)]
pub(crate) struct Centroidal {
    chains: [Chain; 4],
    /// `m_0 c_0` of the base body.
    base_mc: Vector3<f64>,
    /// `I_0 + m_0 P(c_0)`: the base body about the base origin.
    base_inertia: Matrix3<f64>,
    mass: f64,
}

impl Centroidal {
    pub fn new(kin: &QuadrupedKinematics) -> Self {
        let base = kin.base_body();
        let pm = point_mass(base.mass, &arr(&base.com));
        Self {
            chains: Leg::ALL.map(|l| Chain::new(kin, l)),
            base_mc: base.com * base.mass,
            base_inertia: base.inertia + sym3(&pm),
            mass: kin.total_mass(),
        }
    }

    /// Whole-body terms from the four legs' value parts; without `derivatives`, only those
    /// the model's values read (feet, `r`, `J q̇`, CoM, inertia, its inverse and rate, the
    /// momentum terms), the others left as they were. Either way the same arithmetic, so
    /// that values agree bit for bit.
    #[inline(always)]
    fn assemble(
        &self,
        legs: &[LegTerms<f64>; 4],
        qd: &SVector<f64, 12>,
        out: &mut CentroidalTerms,
        derivatives: bool,
    ) {
        let mut mc = self.base_mc;
        let mut l_sum = self.base_inertia;
        for leg in legs {
            mc += v3(&leg.mc);
            l_sum += sym3(&leg.l);
        }
        let m = self.mass;
        let c = mc / m;
        out.com = c;
        let pc = sym3(&point_mass(m, &arr(&c)));
        out.inertia = l_sum - pc;
        out.inertia_inv = sym_inverse(&out.inertia);
        let mut lin = Vector3::zeros();
        let mut h_o = Vector3::zeros();
        let mut idot = Matrix3::zeros();
        for (i, leg) in legs.iter().enumerate() {
            out.feet[i] = v3(&leg.foot);
            out.r[i] = out.feet[i] - c;
            let jac = Matrix3::from_columns(&leg.jac.map(|j| v3(&j)));
            let qi = Vector3::new(qd[3 * i], qd[3 * i + 1], qd[3 * i + 2]);
            out.jq[i] = jac * qi;
            if derivatives {
                out.jac[i] = jac;
            }
            for k in 0..3 {
                let col = 3 * i + k;
                let kk = v3(&leg.k[k]);
                let hh = v3(&leg.h[k]);
                let di = sym3(&leg.dl[k]) - dp_matrix(&c, &kk);
                if derivatives {
                    out.a_lin.set_column(col, &kk);
                    let a_ang = hh - c.cross(&kk);
                    out.a_ang.set_column(col, &a_ang);
                    out.j_com_rot.set_column(col, &(out.inertia_inv * a_ang));
                    out.d_inertia[col] = di;
                }
                lin += kk * qd[col];
                h_o += hh * qd[col];
                idot += di * qd[col];
            }
        }
        out.lin_momentum = lin;
        out.inertia_rate = idot;
        out.omega_joints = out.inertia_inv * (h_o - c.cross(&lin));
    }

    /// Whole-body terms at `(q, q̇)` (values and first derivatives, no second derivatives).
    #[cfg(test)]
    pub fn terms(&self, q: &SVector<f64, 12>, qd: &SVector<f64, 12>, out: &mut CentroidalTerms) {
        self.legs_and_assemble(q, qd, out, true);
    }

    /// The terms the model's values read at `(q, q̇)` (see [`assemble`](Self::assemble)):
    /// what a rollout evaluates at every stage, bit for bit the same values as the full terms.
    pub fn values(&self, q: &SVector<f64, 12>, qd: &SVector<f64, 12>, out: &mut CentroidalTerms) {
        self.legs_and_assemble(q, qd, out, false);
    }

    #[inline(always)]
    fn legs_and_assemble(
        &self,
        q: &SVector<f64, 12>,
        qd: &SVector<f64, 12>,
        out: &mut CentroidalTerms,
        derivatives: bool,
    ) {
        let legs: [LegTerms<f64>; 4] = std::array::from_fn(|i| {
            let chain = &self.chains[i];
            chain.terms(&chain.pose([q[3 * i], q[3 * i + 1], q[3 * i + 2]]))
        });
        self.assemble(&legs, qd, out, derivatives);
    }

    /// Whole-body terms and the joint-angle derivatives of the contracted terms at
    /// `(q, q̇, ω)`.
    pub fn terms_and_second(
        &self,
        q: &SVector<f64, 12>,
        qd: &SVector<f64, 12>,
        omega: &Vector3<f64>,
        out: &mut CentroidalTerms,
        second: &mut CentroidalSecond,
    ) {
        let jets: [LegTerms<Jet>; 4] = std::array::from_fn(|i| {
            let chain = &self.chains[i];
            chain.terms(&seed_jets(&chain.pose([
                q[3 * i],
                q[3 * i + 1],
                q[3 * i + 2],
            ])))
        });
        let vv = |v: &V<Jet>| v.map(Jet::value);
        let values: [LegTerms<f64>; 4] = std::array::from_fn(|i| {
            let j = &jets[i];
            LegTerms {
                foot: vv(&j.foot),
                jac: j.jac.map(|c| vv(&c)),
                mc: vv(&j.mc),
                k: j.k.map(|c| vv(&c)),
                l: j.l.map(Jet::value),
                dl: j.dl.map(|s| s.map(Jet::value)),
                h: j.h.map(|c| vv(&c)),
            }
        });
        self.assemble(&values, qd, out, true);

        let c = out.com;
        let lin = out.lin_momentum;
        let inv_m = 1.0 / self.mass;
        // ∂(İω)/∂q_k = ∂(Σ_i L̇_i ω)/∂q_k − DP(∂c/∂q_k)[l] ω − DP(c)[∂l/∂q_k] ω.
        // ∂h_q/∂q_k = ∂(H q̇)/∂q_k − ∂c/∂q_k × l − c × ∂l/∂q_k, h_q = A_ang q̇.
        // ∂(J^ω q̇)/∂q_k = I⁻¹ (∂h_q/∂q_k − ∂I/∂q_k J^ω q̇).
        for (i, leg) in jets.iter().enumerate() {
            let qi = [qd[3 * i], qd[3 * i + 1], qd[3 * i + 2]];
            for k in 0..3 {
                let col = 3 * i + k;
                // Σ_j q̇_j ∂X_j/∂q_k for the column families X = J, K, H, ∂L.
                let contract = |x: &[V<Jet>; 3]| {
                    Vector3::from_fn(|r, _| (0..3).map(|j| x[j][r].d(k) * qi[j]).sum())
                };
                second.d_jq[i].set_column(k, &contract(&leg.jac));
                let dl = contract(&leg.k);
                let dh = contract(&leg.h);
                let mut ldot = [0.0; 6];
                for (e, slot) in ldot.iter_mut().enumerate() {
                    *slot = (0..3).map(|j| leg.dl[j][e].d(k) * qi[j]).sum();
                }
                let dc = out.a_lin.column(col) * inv_m;
                let didot_w =
                    sym3(&ldot) * omega - dp_times(&dc, &lin, omega) - dp_times(&c, &dl, omega);
                let dhq = dh - dc.cross(&lin) - c.cross(&dl);
                let dwj = out.inertia_inv * (dhq - out.d_inertia[col] * out.omega_joints);
                second.d_lin_momentum.set_column(col, &dl);
                second.d_inertia_rate_omega.set_column(col, &didot_w);
                second.d_omega_joints.set_column(col, &dwj);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::legged::kinematics::HYQ_STANDING_Q;

    #[test]
    fn values_match_the_kinematics_terms() {
        let kin = QuadrupedKinematics::hyq();
        let cen = Centroidal::new(&kin);
        let mut q = SVector::<f64, 12>::from(HYQ_STANDING_Q);
        for (i, v) in q.iter_mut().enumerate() {
            *v += 0.1 * ((i as f64) * 1.3).sin();
        }
        let qd = SVector::<f64, 12>::from_fn(|i, _| ((i as f64) * 0.7).cos());
        let reference = kin.terms::<f64>(&q);
        let mut t = CentroidalTerms::default();
        cen.terms(&q, &qd, &mut t);
        // The value path's terms are the full ones bit for bit.
        let mut v = CentroidalTerms::default();
        cen.values(&q, &qd, &mut v);
        assert_eq!(
            (v.feet, v.r, v.jq, v.com, v.inertia, v.inertia_inv),
            (t.feet, t.r, t.jq, t.com, t.inertia, t.inertia_inv)
        );
        assert_eq!(
            (v.inertia_rate, v.lin_momentum, v.omega_joints),
            (t.inertia_rate, t.lin_momentum, t.omega_joints)
        );
        assert!((t.com - reference.com).abs().max() < 1e-14);
        assert!((t.inertia - reference.inertia).abs().max() < 1e-12);
        assert!((t.a_lin - reference.a_linear).abs().max() < 1e-12);
        assert!((t.a_ang - reference.a_angular).abs().max() < 1e-12);
        assert!((t.j_com_rot - reference.j_com_rot).abs().max() < 1e-12);
        for l in 0..4 {
            assert!((t.feet[l] - reference.feet_pos[l]).abs().max() < 1e-14);
            assert!((t.jac[l] - reference.feet_jac[l]).abs().max() < 1e-14);
        }
        // Second-order terms against central differences of the first-order ones.
        let w = Vector3::new(0.4, -0.3, 0.9);
        let mut second = CentroidalSecond::default();
        let mut t2 = CentroidalTerms::default();
        cen.terms_and_second(&q, &qd, &w, &mut t2, &mut second);
        assert!((t2.inertia - t.inertia).abs().max() < 1e-15);
        for k in 0..12 {
            let h = 1e-6;
            let (mut qp, mut qm) = (q, q);
            qp[k] += h;
            qm[k] -= h;
            let (mut tp, mut tm) = (CentroidalTerms::default(), CentroidalTerms::default());
            cen.terms(&qp, &qd, &mut tp);
            cen.terms(&qm, &qd, &mut tm);
            let d = |a: Vector3<f64>, b: Vector3<f64>| (a - b) / (2.0 * h);
            let leg = k / 3;
            let fd = d(tp.jq[leg], tm.jq[leg]);
            assert!(
                (fd - second.d_jq[leg].column(k % 3)).amax() < 1e-8,
                "jq {k}"
            );
            let fd = d(tp.lin_momentum, tm.lin_momentum);
            assert!(
                (fd - second.d_lin_momentum.column(k)).amax() < 1e-8,
                "l {k}"
            );
            let fd = d(tp.omega_joints, tm.omega_joints);
            assert!(
                (fd - second.d_omega_joints.column(k)).amax() < 1e-8,
                "wj {k}"
            );
            let fd = d(tp.inertia_rate * w, tm.inertia_rate * w);
            assert!(
                (fd - second.d_inertia_rate_omega.column(k)).amax() < 1e-8,
                "Idot {k}"
            );
        }
        // ∂I/∂q_k against central differences of I.
        let h = 1e-6;
        for k in 0..12 {
            let (mut qp, mut qm) = (q, q);
            qp[k] += h;
            qm[k] -= h;
            let fd = (kin.terms::<f64>(&qp).inertia - kin.terms::<f64>(&qm).inertia) / (2.0 * h);
            assert!((fd - t.d_inertia[k]).abs().max() < 1e-8, "joint {k}");
        }
    }
}
