//! Infinite-horizon LQR: the stabilising solution of the continuous algebraic Riccati equation
//! (CARE), for the MPC's terminal value (paper, section II-D: the terminal cost is incremented
//! with "the value function of a fictitiously infinite-time LQR solution defined at the final
//! state").
//!
//! # Problems
//!
//! **Standard form** ([`care`], [`CareSolver::solve`]). For `ẋ = Ax + Bu` and the running cost
//! `½xᵀQx + xᵀNu + ½uᵀRu` (`Q = Qᵀ`, `R = Rᵀ ≻ 0`), the value is `V(x) = ½xᵀSx` with the
//! stabilising `S = Sᵀ` of
//!
//! ```text
//! AᵀS + SA − (SB + N)R⁻¹(BᵀS + Nᵀ) + Q = 0,      K = −R⁻¹(BᵀS + Nᵀ),   u = Kx,
//! ```
//!
//! "stabilising" meaning every eigenvalue of `A + BK` has a negative real part. `S ⪰ 0` when
//! the cost is convex (`[Q N; Nᵀ R] ⪰ 0`).
//!
//! **Projected form** ([`care_projected`], [`CareSolver::solve_projected`]): the stationary
//! point of the SLQ solver's Riccati-like equation (`slq::riccati` module docs), read from the
//! [`ProjectedLq`] of one grid point (the state-input equalities `Cx + Du = 0` projected out):
//!
//! ```text
//! 0 = ÃᵀS + SÃ − MᵀWM + Q̃,   M = Pᵀ + BᵀS,   L = −WM − C̃,   u = Lx,
//! ```
//!
//! with `Ã = A − BC̃` and `W = (I − D̃)R⁻¹` symmetric positive *semi*-definite: singular in the
//! constrained input directions, so there is no `R` to invert. The standard form is the special
//! case `W = R⁻¹`, `Pᵀ = Nᵀ`, `C̃ = 0`, and both are solved as one.
//!
//! # Reduction to `ÂᵀS + SÂ − SGS + Q̂ = 0`
//!
//! Expanding `MᵀWM` with `P = (Pᵀ)ᵀ` and `W = Wᵀ`:
//!
//! ```text
//! MᵀWM = (P + SB) W (Pᵀ + BᵀS) = PWPᵀ + PWBᵀS + SBWPᵀ + SBWBᵀS,
//! ```
//!
//! so, collecting the terms linear in `S` into `(BWPᵀ)ᵀS + S(BWPᵀ)`:
//!
//! ```text
//! 0 = (Ã − BWPᵀ)ᵀS + S(Ã − BWPᵀ) − S(BWBᵀ)S + (Q̃ − PWPᵀ)
//!   =      ÂᵀS     +     SÂ      −   SGS    +     Q̂,
//! Â = Ã − BWPᵀ,   G = BWBᵀ ⪰ 0,   Q̂ = Q̃ − PWPᵀ.
//! ```
//!
//! Note that the cross term changes the drift `Â` as well as the state weight `Q̂` (`−PWPᵀ` is
//! the Schur complement that makes `Q̂ ⪰ 0` for a convex cost). The closed loop is the same in
//! both forms: `Ã + B(L + C̃) = Ã − BWM = Â − GS`. The stabilising solution exists (and is
//! unique) iff `(Â, G)` is stabilisable — equivalently `(Ã, BW)`: no mode with `Re λ ≥ 0` that
//! the free input directions cannot move — and the Hamiltonian
//!
//! ```text
//! H = [ Â  −G ]
//!     [ −Q̂ −Âᵀ]
//! ```
//!
//! has no eigenvalue on the imaginary axis; then `[I; S]` spans its stable invariant subspace.
//!
//! # Method
//!
//! 1. **Matrix sign function of `H`** by Newton's iteration `H ← ½(H/c + cH⁻¹)` with
//!    determinant scaling `c = |det H|^{1/2n}` (Byers 1987), run in Byers' symmetric form on
//!    `Z = JH = [−Q̂ −Âᵀ; −Â G]` (`J = [0 I; −I 0]`): `Z ← ½(Z/c + c·JZ⁻¹J)` stays symmetric, so
//!    the Hamiltonian structure is restored at every step by symmetrising. The stable subspace
//!    is `ker(sign H + I)`, and `S` solves the `2n × n` least-squares system
//!    `[W₁₂; W₂₂ + I] S = −[W₁₁ + I; W₂₁]` (Householder QR), for `sign H = [W₁₁ W₁₂; W₂₁ W₂₂]`.
//!    Chosen over the Schur method because it needs only LU factorisations (nalgebra has no
//!    ordered real Schur form), its failures say *why* (a singular iterate or no convergence:
//!    eigenvalues on the imaginary axis; a rank-deficient least-squares matrix: an
//!    uncontrollable unstable mode), and it runs on buffers allocated once, in
//!    [`CareSolver::new`].
//! 2. **Newton–Kleinman refinement** in residual-correction form: with the residual `𝓡(S)` of
//!    the equation above and the closed loop `F = Â − GS`, solve the Lyapunov equation
//!    `FᵀΔ + ΔF + 𝓡(S) = 0` and set `S ← S + Δ`; then `𝓡(S + Δ) = −ΔGΔ`, so the residual
//!    converges quadratically to roundoff. The Lyapunov equation is solved by the sign function
//!    of `[F 0; 𝓡 −Fᵀ]` on the fixed-size `n × n` blocks, which fails (rather than returning a
//!    meaningless `Δ`) when `F` is not stable, certifying each Newton step's closed loop.
//! 3. **Warm start** (`warm = Some(S₀)`, e.g. the previous MPC cycle's `S`): Newton–Kleinman
//!    straight from `S₀`, skipping the sign function, if `S₀`'s relative residual is at most
//!    [`CareSettings::warm_start_max_residual`] (beyond it Newton needs more steps than the
//!    cold path costs). If `S₀` is too far, not stabilising for the new data, or Newton does not
//!    converge, the solver falls back to the cold path and says so in [`CareSolution::start`]
//!    ([`CareStart::WarmRejected`]).
//!
//! Every solution is finally checked: the closed loop's spectral abscissa (Hessenberg reduction
//! and Francis double-shift QR, eigenvalues only; nalgebra's `Schur` needs typenum bounds on
//! `NX` that would spread to every generic caller) must be negative (below `ε`, see next
//! section) and the relative residual at most [`CareSettings::tolerance`].
//!
//! At HyQ size (`NX = NU = 24`, 14 state-input constraints, dense data) a cold solve takes
//! about 0.5 ms (7–8 sign iterations of the 48 × 48 Hamiltonian; no Newton step was needed)
//! and a warm one from the previous cycle's `S` about 0.37 ms (two Newton steps of about
//! 0.15 ms each) on one core of the development machine
//! (`cargo bench -p ocs-core --bench care`).
//!
//! # Discount: marginal modes of legged robots
//!
//! A legged-robot model in full stance has uncontrollable marginal modes: the stance feet's
//! world positions are invariant (eigenvalue exactly 0, uncontrollable by any input). Then the
//! Hamiltonian has a zero eigenvalue, no stabilising solution exists, and the plain CARE returns
//! an error ([`LqrError::ImaginaryAxisEigenvalues`] or [`LqrError::NotStabilising`]) — the
//! infinite-horizon cost of a non-zero foot offset is infinite.
//!
//! [`CareSettings::discount`] `= ε ≥ 0` solves the *exponentially discounted* LQR instead,
//! `min ∫₀^∞ e^{−2εt} (½xᵀQx + xᵀNu + ½uᵀRu) dt`. With `x̃ = e^{−εt}x`, `ũ = e^{−εt}u` the
//! discounted cost is the undiscounted one of `x̃' = (A − εI)x̃ + Bũ`, so the solver solves the
//! CARE (either form) with `A − εI` (`Ã − εI`) in place of `A` (`Ã`): every mode is shifted
//! left by `ε`, the marginal ones become stable, and a decoupled uncontrollable mode at 0 with
//! weight `q` gets the finite value `s = q/(2ε)`. The gain is applied unchanged, `u = Kx`; the
//! closed loop `A + BK` of the *undiscounted* system then has spectral abscissa below `ε` (not
//! necessarily below 0: the uncontrollable modes stay where they are), which is what
//! [`CareSolution::spectral_abscissa`] reports.
//!
//! (The opposite shift, `A + εI`, is Anderson & Moore's "prescribed degree of stability": it
//! forces the closed-loop eigenvalues left of `−ε` and so has *no* solution when a mode is
//! uncontrollable at 0. It is not what the MPC's terminal value needs.)
//!
//! A small `ε` (e.g. 0.01–0.1 s⁻¹ against an MPC horizon of about a second) changes the
//! controllable part little and keeps the marginal part's weight at `q/(2ε)`; the larger `ε`,
//! the less the terminal cost penalises drift of the uncontrollable coordinates.

mod kernels;
#[cfg(test)]
mod tests;

use crate::slq::riccati::ProjectedLq;
use kernels::{LyapunovFailure, SignFailure, SignWorkspace, SubspaceFailure};
use nalgebra::{Cholesky, SMatrix};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Settings of the CARE solver. Every field has a default; a TOML table names only what it
/// changes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CareSettings {
    /// Discount rate `ε ≥ 0` [1/s]: solve for `A − εI` (module docs, "Discount"). Default 0
    /// (the plain CARE). A positive value makes the value finite for uncontrollable marginal
    /// modes (stance feet), at the price of a weaker terminal penalty on slow modes.
    pub discount: f64,
    /// Relative residual `‖𝓡(S)‖_F / (‖Q̃‖_F + 2‖ÃᵀS‖_F + ‖MᵀWM‖_F)` a solution must reach.
    /// Default `1e-11`; Newton's quadratic convergence usually gives roundoff (`1e-14`–`1e-16`)
    /// one step after the first one below `1e-7`, so tightening costs little until it hits the
    /// roundoff floor of an ill-conditioned problem (then [`LqrError::NotConverged`]).
    pub tolerance: f64,
    /// Iteration limit of the sign iterations (the Hamiltonian's and each Lyapunov solve's).
    /// Default 100; with determinant scaling a well-posed problem needs 6–15. Reaching the limit
    /// means eigenvalues on or near the imaginary axis.
    pub max_sign_iterations: usize,
    /// Newton–Kleinman steps allowed after the sign function or from a warm start. Default 10;
    /// usually 0–3 are needed. A warm start that needs more falls back to the cold path.
    pub max_newton_iterations: usize,
    /// A warm start whose relative residual exceeds this goes straight to the cold path
    /// ([`WarmRejection::ResidualTooLarge`]). Default `5e-4`. Newton converges quadratically,
    /// but at HyQ size one step (a Lyapunov solve) costs about a quarter of a cold solve: on
    /// the bench data, from `1.5e-4` two steps reach roundoff (about 0.6 of a cold solve), from
    /// `1.5e-3` three (as slow as cold), from `1.5e-2` four. `f64::INFINITY` always tries the
    /// warm start.
    pub warm_start_max_residual: f64,
}

impl Default for CareSettings {
    fn default() -> Self {
        Self {
            discount: 0.0,
            tolerance: 1e-11,
            max_sign_iterations: 100,
            max_newton_iterations: 10,
            warm_start_max_residual: 5e-4,
        }
    }
}

/// A field of [`CareSettings`], named by an invalid-settings error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CareSetting {
    /// [`CareSettings::discount`]: must be finite and `≥ 0`.
    Discount,
    /// [`CareSettings::tolerance`]: must be finite and `> 0`.
    Tolerance,
    /// [`CareSettings::max_sign_iterations`]: must be `≥ 1`.
    MaxSignIterations,
    /// [`CareSettings::warm_start_max_residual`]: must be `> 0` (may be infinite).
    WarmStartMaxResidual,
}

impl CareSettings {
    /// Checks every field; the error names the first invalid one.
    pub fn validate(&self) -> Result<(), LqrError> {
        if !(self.discount.is_finite() && self.discount >= 0.0) {
            return Err(LqrError::InvalidSetting {
                field: CareSetting::Discount,
            });
        }
        if !(self.tolerance.is_finite() && self.tolerance > 0.0) {
            return Err(LqrError::InvalidSetting {
                field: CareSetting::Tolerance,
            });
        }
        if self.max_sign_iterations == 0 {
            return Err(LqrError::InvalidSetting {
                field: CareSetting::MaxSignIterations,
            });
        }
        if self.warm_start_max_residual.is_nan() || self.warm_start_max_residual <= 0.0 {
            return Err(LqrError::InvalidSetting {
                field: CareSetting::WarmStartMaxResidual,
            });
        }
        Ok(())
    }
}

/// An input of the CARE, named by a non-finite-input error. In the projected form `A`, `Q` and
/// `CrossTerm` stand for `Ã`, `Q̃` and `Pᵀ`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LqrInput {
    /// The drift `A` (`Ã`).
    A,
    /// The input matrix `B`.
    B,
    /// The state weight `Q` (`Q̃`).
    Q,
    /// The input weight `R`.
    R,
    /// The cross weight `N` (`Pᵀ`).
    CrossTerm,
    /// The projected inverse input weight `W`.
    W,
    /// The constraint feedback `C̃`.
    C,
    /// The warm start `S₀`.
    WarmStart,
}

/// Why the CARE has no (computable) stabilising solution.
#[derive(Clone, Copy, Debug, PartialEq, Error)]
pub enum LqrError {
    /// A setting is out of range.
    #[error("CARE setting {field:?} is out of range")]
    InvalidSetting {
        /// The offending field.
        field: CareSetting,
    },
    /// An input has a NaN or infinite entry.
    #[error("CARE input {input:?} has a non-finite entry")]
    NonFinite {
        /// The offending input.
        input: LqrInput,
    },
    /// `R` (symmetrised) is not positive definite: its Cholesky factorisation failed.
    #[error("the input weight R is not positive definite")]
    InputWeightNotPositiveDefinite,
    /// `W` (symmetrised) has a negative eigenvalue beyond roundoff (`W + 10⁻¹⁰‖W‖I` is not
    /// positive definite).
    #[error("the projected inverse input weight W is not positive semi-definite")]
    WeightNotPositiveSemidefinite,
    /// The Hamiltonian has (numerically) an eigenvalue on the imaginary axis: a sign iterate was
    /// singular (eigenvalue at 0) or the iteration did not converge. Typical causes: an
    /// uncontrollable mode on the imaginary axis (a stance foot's position: consider
    /// [`CareSettings::discount`]), or a marginal mode with no state weight.
    #[error(
        "the Hamiltonian has an eigenvalue on the imaginary axis (sign iteration stopped after \
         {iterations} iterations): a marginal mode is uncontrollable or unweighted; \
         a positive `discount` makes an uncontrollable marginal mode's value finite"
    )]
    ImaginaryAxisEigenvalues {
        /// Sign iterations done.
        iterations: usize,
    },
    /// `(A, B)` is not stabilisable: the Hamiltonian's stable invariant subspace is not a
    /// graph `[I; S]`, because a mode with `Re λ > 0` cannot be moved by the (free) inputs.
    #[error("(A, B) is not stabilisable: an unstable mode is uncontrollable")]
    NotStabilisable,
    /// The computed `S` does not stabilise: the closed loop `A − εI + BK` has an eigenvalue
    /// with `Re λ ≥ 0` (or the Newton step's Lyapunov solve found one). Happens when an
    /// eigenvalue is on or within roundoff of the imaginary axis.
    #[error(
        "no stabilising solution: closed-loop spectral abscissa {abscissa:e} (discounted); \
         a marginal mode is uncontrollable or unweighted"
    )]
    NotStabilising {
        /// Max real part of the eigenvalues of the (discounted) closed loop at the last `S`.
        abscissa: f64,
    },
    /// Newton–Kleinman did not reach [`CareSettings::tolerance`] within
    /// [`CareSettings::max_newton_iterations`] steps (or stagnated at the roundoff floor above
    /// it: an ill-conditioned problem).
    #[error(
        "CARE did not converge in {iterations} Newton steps: relative residual \
         {relative_residual:e}"
    )]
    NotConverged {
        /// Newton steps done.
        iterations: usize,
        /// Best relative residual reached.
        relative_residual: f64,
    },
    /// The QR algorithm for the closed loop's eigenvalues did not converge.
    #[error("the closed-loop eigenvalue iteration did not converge")]
    EigenvaluesNotConverged,
}

/// Why a warm start was not used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WarmRejection {
    /// Its relative residual is above [`CareSettings::warm_start_max_residual`]: Newton from it
    /// would cost more than the cold path.
    ResidualTooLarge {
        /// The warm start's relative residual.
        relative_residual: f64,
    },
    /// `S₀` (or a Newton iterate from it) does not stabilise the new data.
    NotStabilising,
    /// Newton–Kleinman from `S₀` did not reach the tolerance in the allowed steps.
    NotConverged,
}

/// How a solve started.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CareStart {
    /// Sign function of the Hamiltonian, then Newton (no warm start given).
    Cold,
    /// Newton from the given warm start only.
    Warm,
    /// A warm start was given but rejected; the cold path ran.
    WarmRejected(WarmRejection),
}

/// The stabilising solution and what it took.
#[derive(Clone, Debug, PartialEq)]
pub struct CareSolution<const NX: usize, const NU: usize> {
    /// `S = Sᵀ` (value `½xᵀSx`).
    pub s: SMatrix<f64, NX, NX>,
    /// The feedback, `u = gain · x`: `K = −R⁻¹(BᵀS + Nᵀ)` (standard form) or
    /// `L = −WM − C̃` (projected form).
    pub gain: SMatrix<f64, NU, NX>,
    /// Max real part of the eigenvalues of the undiscounted closed loop `A + B·gain`
    /// (projected: `Ã − BWM`). Negative without discount; below `ε` with it.
    pub spectral_abscissa: f64,
    /// `‖𝓡(S)‖_F`, the Frobenius norm of the equation's left side in the form solved
    /// (with `A − εI`).
    pub residual: f64,
    /// `‖𝓡(S)‖_F / (‖Q̃‖_F + 2‖ÃᵀS‖_F + ‖MᵀWM‖_F)` (the tolerance's measure).
    pub relative_residual: f64,
    /// Iterations of the Hamiltonian's sign function (0 on a warm start).
    pub sign_iterations: usize,
    /// Newton–Kleinman steps (of the path that produced the solution).
    pub newton_iterations: usize,
    /// Cold, warm, or warm start rejected.
    pub start: CareStart,
}

/// The data of one solve in the projected form (module docs); the standard form has
/// `W = R⁻¹`, `Pᵀ = Nᵀ`, `C̃ = 0`.
struct Form<'a, const NX: usize, const NU: usize> {
    a: &'a SMatrix<f64, NX, NX>,
    b: &'a SMatrix<f64, NX, NU>,
    q: SMatrix<f64, NX, NX>,
    pt: SMatrix<f64, NU, NX>,
    w: SMatrix<f64, NU, NU>,
    c: Option<&'a SMatrix<f64, NU, NX>>,
}

/// The CARE solver: settings plus the sign function's `2NX × 2NX` buffers, allocated once by
/// [`CareSolver::new`]. A solve allocates nothing.
#[derive(Clone, Debug)]
pub struct CareSolver<const NX: usize, const NU: usize> {
    settings: CareSettings,
    sign: SignWorkspace,
}

fn finite<const R: usize, const C: usize>(
    m: &SMatrix<f64, R, C>,
    input: LqrInput,
) -> Result<(), LqrError> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(LqrError::NonFinite { input })
    }
}

fn sym<const N: usize>(m: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    (m + m.transpose()) * 0.5
}

/// Residual of the (shifted) projected-form equation and its relative size.
struct Residual<const NX: usize> {
    r: SMatrix<f64, NX, NX>,
    abs: f64,
    rel: f64,
}

impl<const NX: usize, const NU: usize> CareSolver<NX, NU> {
    /// A solver with validated settings and its workspace.
    pub fn new(settings: CareSettings) -> Result<Self, LqrError> {
        settings.validate()?;
        Ok(Self {
            settings,
            sign: SignWorkspace::new(NX),
        })
    }

    /// The settings.
    pub fn settings(&self) -> &CareSettings {
        &self.settings
    }

    /// Replaces the settings (validated first; the workspace is kept).
    pub fn update_settings(&mut self, settings: CareSettings) -> Result<(), LqrError> {
        settings.validate()?;
        self.settings = settings;
        Ok(())
    }

    /// Solves the standard-form CARE `AᵀS + SA − (SB + N)R⁻¹(BᵀS + Nᵀ) + Q = 0` (with
    /// `A − εI` when discounted), `n = None` meaning `N = 0`, optionally warm-started from
    /// `warm`. `Q` and `R` are symmetrised. Returns `S`, `K = −R⁻¹(BᵀS + Nᵀ)` and diagnostics.
    pub fn solve(
        &mut self,
        a: &SMatrix<f64, NX, NX>,
        b: &SMatrix<f64, NX, NU>,
        q: &SMatrix<f64, NX, NX>,
        r: &SMatrix<f64, NU, NU>,
        n: Option<&SMatrix<f64, NX, NU>>,
        warm: Option<&SMatrix<f64, NX, NX>>,
    ) -> Result<CareSolution<NX, NU>, LqrError> {
        finite(a, LqrInput::A)?;
        finite(b, LqrInput::B)?;
        finite(q, LqrInput::Q)?;
        finite(r, LqrInput::R)?;
        if let Some(n) = n {
            finite(n, LqrInput::CrossTerm)?;
        }
        let chol = Cholesky::new(sym(r)).ok_or(LqrError::InputWeightNotPositiveDefinite)?;
        let w = sym(&chol.inverse());
        let form = Form {
            a,
            b,
            q: sym(q),
            pt: n.map_or_else(SMatrix::zeros, |n| n.transpose()),
            w,
            c: None,
        };
        self.solve_form(&form, warm)
    }

    /// Solves the projected-form CARE `0 = ÃᵀS + SÃ − MᵀWM + Q̃`, `M = Pᵀ + BᵀS` (with
    /// `Ã − εI` when discounted) on the data of one grid point, e.g. the horizon's final time,
    /// optionally warm-started. `Q̃` and `W` are symmetrised. Returns `S`, `L = −WM − C̃` and
    /// diagnostics. Only `a`, `b`, `q`, `pt`, `w` and `c` of `lq` are read.
    pub fn solve_projected(
        &mut self,
        lq: &ProjectedLq<NX, NU>,
        warm: Option<&SMatrix<f64, NX, NX>>,
    ) -> Result<CareSolution<NX, NU>, LqrError> {
        finite(&lq.a, LqrInput::A)?;
        finite(&lq.b, LqrInput::B)?;
        finite(&lq.q, LqrInput::Q)?;
        finite(&lq.pt, LqrInput::CrossTerm)?;
        finite(&lq.w, LqrInput::W)?;
        finite(&lq.c, LqrInput::C)?;
        let w = sym(&lq.w);
        // Positive semi-definite up to roundoff.
        let scale = w.amax().max(f64::MIN_POSITIVE);
        let shifted = w + SMatrix::<f64, NU, NU>::identity() * (1e-10 * scale);
        if NU > 0 && Cholesky::new(shifted).is_none() {
            return Err(LqrError::WeightNotPositiveSemidefinite);
        }
        let form = Form {
            a: &lq.a,
            b: &lq.b,
            q: sym(&lq.q),
            pt: lq.pt,
            w,
            c: Some(&lq.c),
        };
        self.solve_form(&form, warm)
    }

    fn solve_form(
        &mut self,
        f: &Form<'_, NX, NU>,
        warm: Option<&SMatrix<f64, NX, NX>>,
    ) -> Result<CareSolution<NX, NU>, LqrError> {
        let mut start = CareStart::Cold;
        if let Some(s0) = warm {
            finite(s0, LqrInput::WarmStart)?;
            let s0 = sym(s0);
            let rel = self.residual(f, &s0).rel;
            let outcome = if rel.is_nan() || rel > self.settings.warm_start_max_residual {
                Err(WarmRejection::ResidualTooLarge {
                    relative_residual: rel,
                })
            } else {
                Ok(())
            };
            match outcome.map(|()| self.newton(f, s0)) {
                Err(reason) => start = CareStart::WarmRejected(reason),
                Ok(newton) => match newton {
                    Ok((s, it)) => match self.finish(f, s, 0, it, CareStart::Warm) {
                        Ok(sol) => return Ok(sol),
                        Err(_) => start = CareStart::WarmRejected(WarmRejection::NotStabilising),
                    },
                    Err(NewtonFailure::NotStabilising) => {
                        start = CareStart::WarmRejected(WarmRejection::NotStabilising)
                    }
                    Err(NewtonFailure::NotConverged { .. }) => {
                        start = CareStart::WarmRejected(WarmRejection::NotConverged)
                    }
                },
            }
        }
        let eps = self.settings.discount;
        let wpt = f.w * f.pt;
        let mut a_hat = f.a - f.b * wpt;
        for i in 0..NX {
            a_hat[(i, i)] -= eps;
        }
        let g = sym(&(f.b * f.w * f.b.transpose()));
        let q_hat = sym(&(f.q - f.pt.tr_mul(&wpt)));
        let (s0, sign_iterations) = kernels::stable_subspace(
            &mut self.sign,
            &a_hat,
            &g,
            &q_hat,
            self.settings.max_sign_iterations,
        )
        .map_err(|e| match e {
            SubspaceFailure::Sign(
                SignFailure::Singular { iterations } | SignFailure::NotConverged { iterations },
            ) => LqrError::ImaginaryAxisEigenvalues { iterations },
            SubspaceFailure::NotGraph => LqrError::NotStabilisable,
        })?;
        if s0.iter().any(|v| !v.is_finite()) {
            return Err(LqrError::NotStabilisable);
        }
        let (s, it) = match self.newton(f, s0) {
            Ok(v) => v,
            Err(NewtonFailure::NotStabilising) => {
                let abscissa = self.closed_loop(f, &s0).1.unwrap_or(f64::NAN) - eps;
                return Err(LqrError::NotStabilising { abscissa });
            }
            Err(NewtonFailure::NotConverged {
                iterations,
                relative_residual,
            }) => {
                return Err(LqrError::NotConverged {
                    iterations,
                    relative_residual,
                })
            }
        };
        self.finish(f, s, sign_iterations, it, start)
    }

    /// `S`'s gain and undiscounted closed loop's spectral abscissa (`None` if the QR
    /// algorithm failed).
    fn closed_loop(
        &self,
        f: &Form<'_, NX, NU>,
        s: &SMatrix<f64, NX, NX>,
    ) -> (SMatrix<f64, NU, NX>, Option<f64>) {
        let wm = f.w * (f.pt + f.b.tr_mul(s));
        let gain = match f.c {
            Some(c) => -wm - c,
            None => -wm,
        };
        let acl = f.a - f.b * wm;
        let mut h = acl;
        let mut v = [0.0; NX];
        let abscissa = kernels::spectral_abscissa(h.as_mut_slice(), NX, &mut v);
        (gain, abscissa)
    }

    fn finish(
        &self,
        f: &Form<'_, NX, NU>,
        s: SMatrix<f64, NX, NX>,
        sign_iterations: usize,
        newton_iterations: usize,
        start: CareStart,
    ) -> Result<CareSolution<NX, NU>, LqrError> {
        let (gain, abscissa) = self.closed_loop(f, &s);
        let abscissa = abscissa.ok_or(LqrError::EigenvaluesNotConverged)?;
        if abscissa.is_nan() || abscissa - self.settings.discount >= 0.0 {
            return Err(LqrError::NotStabilising {
                abscissa: abscissa - self.settings.discount,
            });
        }
        let res = self.residual(f, &s);
        Ok(CareSolution {
            s,
            gain,
            spectral_abscissa: abscissa,
            residual: res.abs,
            relative_residual: res.rel,
            sign_iterations,
            newton_iterations,
            start,
        })
    }

    /// `𝓡(S) = (Ã − εI)ᵀS + S(Ã − εI) − MᵀWM + Q̃`, computed in the given form (not the
    /// reduced one), and its relative size.
    fn residual(&self, f: &Form<'_, NX, NU>, s: &SMatrix<f64, NX, NX>) -> Residual<NX> {
        let m = f.pt + f.b.tr_mul(s);
        let mwm = m.tr_mul(&(f.w * m));
        let mut ats = f.a.tr_mul(s);
        for i in 0..NX {
            for j in 0..NX {
                ats[(i, j)] -= self.settings.discount * s[(i, j)];
            }
        }
        let r = sym(&(ats + ats.transpose() - mwm + f.q));
        let abs = r.norm();
        let den = f.q.norm() + 2.0 * ats.norm() + mwm.norm();
        let rel = if abs == 0.0 { 0.0 } else { abs / den };
        Residual { r, abs, rel }
    }

    /// Newton–Kleinman in residual-correction form from `s` (module docs, step 2).
    fn newton(
        &self,
        f: &Form<'_, NX, NU>,
        mut s: SMatrix<f64, NX, NX>,
    ) -> Result<(SMatrix<f64, NX, NX>, usize), NewtonFailure> {
        let tol = self.settings.tolerance;
        let mut res = self.residual(f, &s);
        let mut best = (s, res.rel);
        let mut it = 0;
        while res.rel.is_finite() && res.rel > tol && it < self.settings.max_newton_iterations {
            let wm = f.w * (f.pt + f.b.tr_mul(&s));
            let mut acl = f.a - f.b * wm;
            for i in 0..NX {
                acl[(i, i)] -= self.settings.discount;
            }
            let delta = kernels::lyapunov(&acl, &res.r, self.settings.max_sign_iterations)
                .map_err(|e| match e {
                    LyapunovFailure::Unstable | LyapunovFailure::NotConverged => {
                        NewtonFailure::NotStabilising
                    }
                })?;
            s = sym(&(s + delta));
            it += 1;
            let prev = res.rel;
            res = self.residual(f, &s);
            if res.rel < best.1 {
                best = (s, res.rel);
            }
            // The roundoff floor: a further step would not help.
            if res.rel >= prev && prev < 1e-8 {
                break;
            }
        }
        if best.1 <= tol {
            Ok((best.0, it))
        } else {
            Err(NewtonFailure::NotConverged {
                iterations: it,
                relative_residual: if best.1.is_finite() { best.1 } else { res.rel },
            })
        }
    }
}

/// Why Newton–Kleinman stopped.
#[derive(Clone, Copy, Debug, PartialEq)]
enum NewtonFailure {
    /// A Newton iterate's closed loop is not stable.
    NotStabilising,
    /// The tolerance was not reached.
    NotConverged {
        iterations: usize,
        relative_residual: f64,
    },
}

/// Solves the standard-form CARE once (see [`CareSolver::solve`]); builds a solver, so it
/// allocates: use a [`CareSolver`] in a loop.
pub fn care<const NX: usize, const NU: usize>(
    a: &SMatrix<f64, NX, NX>,
    b: &SMatrix<f64, NX, NU>,
    q: &SMatrix<f64, NX, NX>,
    r: &SMatrix<f64, NU, NU>,
    n: Option<&SMatrix<f64, NX, NU>>,
    settings: &CareSettings,
) -> Result<CareSolution<NX, NU>, LqrError> {
    CareSolver::new(settings.clone())?.solve(a, b, q, r, n, None)
}

/// Solves the projected-form CARE of one grid point once (see
/// [`CareSolver::solve_projected`]); builds a solver, so it allocates: use a [`CareSolver`] in
/// a loop.
pub fn care_projected<const NX: usize, const NU: usize>(
    lq: &ProjectedLq<NX, NU>,
    settings: &CareSettings,
) -> Result<CareSolution<NX, NU>, LqrError> {
    CareSolver::new(settings.clone())?.solve_projected(lq, None)
}
