//! The LQ approximation of problem (1) at the nominal's grid points (step 1 of an iteration):
//! the model's expansion, the relaxed barrier's and the augmented Lagrangian's terms, the
//! Hamiltonian curvature, and the projection onto the constraints with the active
//! inequalities pinned; also built while a warm start's rollout runs.

use super::multipliers::phr;
use super::riccati::{ControllerUpdate, ProjectedLq, ProjectionFailure};
use super::rollout::{relaxed_barrier, rollout_observed, Control, Horizon, Lagrangian};
use super::workspace::Workspace;
use super::{BackwardForm, SlqSettings, SolverError};
use crate::problem::{CostQuadratic, LqPoint, Mode, SwitchedSystem};
use crate::trajectory::{all_finite, Policy, Trajectory, ValueFunction};
use nalgebra::{DMatrix, SVector};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// Tolerance on `h` below which a projected inequality counts as active.
const ACTIVE_TOLERANCE: f64 = 1e-6;

/// Appends the active linearised inequalities of a projected point to its state-input
/// equalities (so the backward pass models the projection); returns how many.
fn pin_active_inequalities<const NX: usize, const NU: usize>(lq: &mut LqPoint<NX, NU>) -> usize {
    let LqPoint {
        state_input_eq: eq,
        ineq,
        ..
    } = lq;
    let mut added = 0;
    for i in 0..ineq.count {
        if eq.count >= NU {
            break;
        }
        if ineq.value[i] <= ACTIVE_TOLERANCE {
            let row = eq.count;
            for j in 0..NX {
                eq.c[(row, j)] = ineq.dx[(i, j)];
            }
            for j in 0..NU {
                eq.d[(row, j)] = ineq.du[(i, j)];
            }
            eq.e[row] = ineq.value[i];
            eq.count += 1;
            added += 1;
        }
    }
    added
}

/// Whether the full feedforward step `l + lₑ` of `up` satisfies the last `pinned` rows of the
/// linearised equalities as inequalities, `e + D δu ≥ 0`.
pub(super) fn free_step_is_feasible<const NX: usize, const NU: usize>(
    lq: &LqPoint<NX, NU>,
    pinned: usize,
    up: &ControllerUpdate<NX, NU>,
) -> bool {
    let eq = &lq.state_input_eq;
    let du = up.l + up.le;
    (eq.count - pinned..eq.count).all(|i| eq.e[i] + (eq.d.row(i) * du)[0] >= -ACTIVE_TOLERANCE)
}

/// The LQ model and its projection at every grid point, in parallel.
#[allow(clippy::too_many_arguments)]
pub(super) fn lq_step<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    traj: &Trajectory<NX, NU>,
    projected: &[bool],
    costate: Option<&ValueFunction<NX>>,
    operating: bool,
    rho: f64,
    lagrangian: Option<Lagrangian<'_>>,
    skip: &[bool],
    lq: &mut [LqPoint<NX, NU>],
    lq_scratch: &[Mutex<LqPoint<NX, NU>>],
    proj: &mut [ProjectedLq<NX, NU>],
    proj_free: &mut [ProjectedLq<NX, NU>],
    pinned: &mut [usize],
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let how = LqHow::new(settings, costate, operating, rho, lagrangian);
    lq.par_iter_mut()
        .zip(proj.par_iter_mut())
        .zip(proj_free.par_iter_mut().zip(pinned.par_iter_mut()))
        .enumerate()
        .try_for_each(|(k, ((lq_k, pj), (pj_free, pinned)))| {
            if skip.get(k).copied().unwrap_or(false) {
                // Built during the warm start's rollout.
                return Ok(());
            }
            let at = LqAt {
                t: traj.times[k],
                mode: traj.modes[k],
                x: traj.states[k],
                u: traj.inputs[k],
                projected: k < projected.len() && projected[k],
                mode_end: traj.mode_ends[k],
            };
            lq_point(sys, &how, &at, lq_k, lq_scratch, pj, pj_free, pinned)
        })
}

/// What every point of one LQ phase shares.
struct LqHow<'a, const NX: usize> {
    barrier: Option<(f64, f64)>,
    lagrangian: Option<Lagrangian<'a>>,
    costate: Option<&'a ValueFunction<NX>>,
    operating: bool,
    rho: f64,
    /// The discrete backward pass and its controller update work with `W = ZZᵀ`.
    low_rank: bool,
}

impl<'a, const NX: usize> LqHow<'a, NX> {
    fn new(
        settings: &SlqSettings,
        costate: Option<&'a ValueFunction<NX>>,
        operating: bool,
        rho: f64,
        lagrangian: Option<Lagrangian<'a>>,
    ) -> Self {
        LqHow {
            barrier: settings.inequality.barrier(),
            lagrangian,
            costate,
            operating,
            rho,
            low_rank: settings.backward_form == BackwardForm::Discrete,
        }
    }
}

/// A grid point of the nominal, by value (the pipelined LQ phase reads it while the rollout
/// goes on writing the trajectory).
#[derive(Clone, Copy, Debug)]
pub(super) struct LqAt<const NX: usize, const NU: usize> {
    t: f64,
    mode: Mode,
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
    /// The rollout projected this point's input onto the inequalities.
    projected: bool,
    /// A mode ends at this point.
    mode_end: bool,
}

/// The LQ model of one grid point and its projection (the body of [`lq_step`]).
#[allow(clippy::too_many_arguments)]
fn lq_point<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    how: &LqHow<'_, NX>,
    at: &LqAt<NX, NU>,
    lq_k: &mut LqPoint<NX, NU>,
    lq_scratch: &[Mutex<LqPoint<NX, NU>>],
    pj: &mut ProjectedLq<NX, NU>,
    pj_free: &mut ProjectedLq<NX, NU>,
    pinned: &mut usize,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let LqAt {
        t,
        mode,
        ref x,
        ref u,
        projected: projected_here,
        mode_end,
    } = *at;
    let rho = how.rho;
    // The LQ data of a point is read once, by the projection below, except where
    // inequalities may be pinned (the controller update reads them again): build it in this
    // thread's scratch point, which stays in cache, instead of the point's own ~50 kB (HyQ)
    // that the model would first zero in memory. A scratch point already taken (a model
    // that runs rayon inside `lq_model`) falls back to the point's own storage; the results
    // are the same.
    let slot = rayon::current_thread_index().unwrap_or(0) % lq_scratch.len();
    let mut scratch = (!projected_here)
        .then(|| lq_scratch[slot].try_lock().ok())
        .flatten();
    let lq = match scratch.as_deref_mut() {
        Some(s) => s,
        None => lq_k,
    };
    sys.lq_model(mode, t, x, u, lq)?;
    if let Some((mu, delta)) = how.barrier {
        add_barrier(lq, mu, delta);
    }
    if let Some(al) = &how.lagrangian {
        add_lagrangian_terms(lq, al, mode_end);
    }
    if let Some(v) = how.costate {
        add_costate_curvature(sys, lq, &v.gradient_at(t, x), x, u);
    }
    if !lq_is_finite(lq) {
        return Err(SolverError::NonFiniteModel { t, mode });
    }
    let failure = |f| match f {
        ProjectionFailure::InputCost => SolverError::InputCostNotPositiveDefinite { t, mode },
        ProjectionFailure::Constraints => SolverError::SingularConstraintJacobian { t, mode },
    };
    *pinned = 0;
    if projected_here {
        pj_free.project(lq, rho).map_err(failure)?;
        *pinned = pin_active_inequalities(lq);
        if *pinned == 0 || pj.project(lq, rho).is_err() {
            // Dependent on the equalities already there: do not pin.
            lq.state_input_eq.count -= *pinned;
            *pinned = 0;
            pj.clone_from(pj_free);
        }
    } else {
        pj.project(lq, rho).map_err(failure)?;
    }
    if how.low_rank {
        pj.factor_w();
        if *pinned > 0 {
            pj_free.factor_w();
        }
    }
    if how.operating {
        // The operating nominal stands still: dx̄/dt = 0, so the bias is f itself.
        pj.bias = lq.flow.value;
        pj_free.bias = lq.flow.value;
    }
    Ok(())
}

/// The warm start's rollout, with the LQ model of its grid points built meanwhile on another
/// thread of the pool (the rollout itself is sequential and leaves the other threads idle).
/// Marks in `ws.lq_done` the points whose LQ model, projection and pinned rows are built,
/// exactly as [`lq_step`] builds them (the same function per point, so the same numbers),
/// and returns how many; the LQ phase does the others. Points beyond the workspace's storage
/// (a grid longer than any before) and every point after a failed one are left to the LQ
/// phase, which then reports the failure itself.
///
/// `rayon::join` of the rollout and one consumer, which takes the points in the order they
/// become final ([`rollout_observed`]) from a queue with its storage in the workspace: no
/// allocation. The consumer stops as soon as the rollout ends, so that the remaining points
/// are shared by all threads.
#[allow(clippy::too_many_arguments)]
pub(super) fn rollout_with_lq<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    policy: &Policy<NX, NU>,
    rho: f64,
    ws: &mut Workspace<NX, NU>,
) -> Result<usize, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let how = LqHow::new(settings, None, false, rho, horizon.lagrangian);
    let Workspace {
        nominal,
        lq,
        lq_scratch,
        lq_queue,
        lq_done,
        proj,
        proj_free,
        pinned,
        ..
    } = ws;
    while lq_scratch.len() < rayon::current_num_threads() {
        lq_scratch.push(Mutex::new(sys.create_lq_point()));
    }
    let cap = lq.len();
    lq_done.clear();
    lq_done.resize(cap, false);
    let storage = lq_queue.get_mut().unwrap_or_else(|e| e.into_inner());
    storage.clear();
    storage.reserve(cap);
    let (lq_scratch, lq_queue) = (&lq_scratch[..], &*lq_queue);
    let queue = || lq_queue.lock().unwrap_or_else(|e| e.into_inner());
    let finished = AtomicBool::new(false);
    /// Marks the rollout finished however it ends (a panic included: the consumer would
    /// otherwise wait for ever).
    struct Finish<'a>(&'a AtomicBool);
    impl Drop for Finish<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let (rolled, done) = rayon::join(
        || {
            let _finish = Finish(&finished);
            rollout_observed(
                sys,
                horizon,
                x0,
                &Control::Policy(policy),
                settings,
                nominal,
                |traj, projected, k| {
                    if k < cap {
                        let at = LqAt {
                            t: traj.times[k],
                            mode: traj.modes[k],
                            x: traj.states[k],
                            u: traj.inputs[k],
                            projected: projected[k],
                            mode_end: traj.mode_ends[k],
                        };
                        // Within the capacity reserved above: no allocation.
                        queue().push((k, at));
                    }
                },
            )
        },
        || {
            let mut taken = 0;
            while !finished.load(Ordering::Acquire) {
                let Some((k, at)) = queue().get(taken).copied() else {
                    std::thread::yield_now();
                    continue;
                };
                taken += 1;
                let ok = lq_point(
                    sys,
                    &how,
                    &at,
                    &mut lq[k],
                    lq_scratch,
                    &mut proj[k],
                    &mut proj_free[k],
                    &mut pinned[k],
                );
                if ok.is_err() {
                    break;
                }
                lq_done[k] = true;
            }
            lq_done.iter().filter(|&&d| d).count()
        },
    );
    rolled?;
    Ok(done)
}

/// Adds `∇²(λᵀf)` to the cost's Hessian where the model provides it and `R` stays positive
/// definite (else the point keeps Gauss-Newton's curvature).
fn add_costate_curvature<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    lq: &mut LqPoint<NX, NU>,
    costate: &SVector<f64, NX>,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
) where
    Sys: SwitchedSystem<NX, NU>,
{
    let mut h = CostQuadratic::<NX, NU>::default();
    if !sys.flow_costate_quadratic(lq.mode, lq.t, x, u, costate, &mut h) {
        return;
    }
    let r = lq.cost.duu + h.duu;
    if r.cholesky().is_some() {
        lq.cost.dxx += h.dxx;
        lq.cost.duu = r;
        lq.cost.dxu += h.dxu;
    }
}

fn lq_is_finite<const NX: usize, const NU: usize>(lq: &LqPoint<NX, NU>) -> bool {
    let fin = all_finite;
    let ineq = &lq.ineq;
    let n = ineq.count;
    // The first `n` rows of each column-major Jacobian column.
    let rows_finite = |m: &DMatrix<f64>| {
        let s = m.as_slice();
        (0..m.ncols()).all(|j| fin(&s[j * m.nrows()..j * m.nrows() + n]))
    };
    let ineq_finite =
        fin(&ineq.value.as_slice()[..n]) && rows_finite(&ineq.dx) && rows_finite(&ineq.du);
    lq.cost.value.is_finite()
        && fin(lq.flow.a.as_slice())
        && fin(lq.flow.b.as_slice())
        && fin(lq.cost.dx.as_slice())
        && fin(lq.cost.du.as_slice())
        && fin(lq.cost.dxx.as_slice())
        && fin(lq.cost.duu.as_slice())
        && fin(lq.cost.dxu.as_slice())
        && fin(lq.state_input_eq.c.as_slice())
        && fin(lq.state_input_eq.d.as_slice())
        && fin(lq.state_input_eq.e.as_slice())
        && fin(lq.state_eq.f.as_slice())
        && fin(lq.state_eq.h.as_slice())
        && ineq_finite
}

/// Adds the augmented-Lagrangian terms at one point: for the state-only equalities the
/// multiplier shifts the penalty's target, `ρFᵀ(h + ν/ρ) = ρFᵀh + Fᵀν` (so the projection's
/// `ρ` terms carry it); for each inequality row the Gauss-Newton expansion of
/// `ψ(h, λ)`: gradient `−max(0, λ − ρh) ∇h`, curvature `ρ ∇h ∇hᵀ` where `λ − ρh > 0`.
fn add_lagrangian_terms<const NX: usize, const NU: usize>(
    lq: &mut LqPoint<NX, NU>,
    al: &Lagrangian<'_>,
    left: bool,
) {
    let t = lq.t;
    if let Some(rho) = al.state_rho {
        let eq = &mut lq.state_eq;
        for r in 0..eq.count {
            eq.h[r] += al.multipliers.state_row_at(t, left, r) / rho;
        }
    }
    if let Some(rho) = al.ineq_rho {
        let LqPoint { cost, ineq, .. } = lq;
        for i in 0..ineq.count {
            let lambda = al.multipliers.ineq_row_at(t, left, i);
            let (psi, dpsi) = phr(ineq.value[i], lambda, rho);
            cost.value += psi;
            if dpsi == 0.0 {
                continue;
            }
            let hx = SVector::<f64, NX>::from_fn(|j, _| ineq.dx[(i, j)]);
            let hu = SVector::<f64, NU>::from_fn(|j, _| ineq.du[(i, j)]);
            cost.dx += hx * dpsi;
            cost.du += hu * dpsi;
            cost.dxx += hx * hx.transpose() * rho;
            cost.duu += hu * hu.transpose() * rho;
            cost.dxu += hx * hu.transpose() * rho;
        }
    }
}

/// Adds the relaxed barrier's second-order expansion (Gauss-Newton in `h`) to the cost.
fn add_barrier<const NX: usize, const NU: usize>(lq: &mut LqPoint<NX, NU>, mu: f64, delta: f64) {
    let LqPoint { cost, ineq, .. } = lq;
    for i in 0..ineq.count {
        let (b, db, ddb) = relaxed_barrier(ineq.value[i], delta);
        let hx = SVector::<f64, NX>::from_fn(|j, _| ineq.dx[(i, j)]);
        let hu = SVector::<f64, NU>::from_fn(|j, _| ineq.du[(i, j)]);
        cost.value += mu * b;
        cost.dx += hx * (mu * db);
        cost.du += hu * (mu * db);
        cost.dxx += hx * hx.transpose() * (mu * ddb);
        cost.duu += hu * hu.transpose() * (mu * ddb);
        cost.dxu += hx * hu.transpose() * (mu * ddb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::SMatrix;

    #[test]
    fn all_finite_finds_every_non_finite_entry() {
        for len in [0, 1, 7, 8, 9, 24, 576] {
            let mut v = vec![1.5e300; len];
            assert!(all_finite(&v));
            for i in 0..len {
                for bad in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
                    v[i] = bad;
                    assert!(!all_finite(&v), "len {len}, entry {i}: {bad}");
                }
                v[i] = -0.0;
            }
            assert!(all_finite(&v));
        }
    }

    /// `ẋ = Ax + Bu` with a state-dependent `A` (so points differ) and a quadratic cost.
    struct Drift;
    impl SwitchedSystem<2, 1> for Drift {
        fn flow(
            &self,
            _: Mode,
            _: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
        ) -> SVector<f64, 2> {
            SVector::from([x[1], -x[0].sin() + u[0]])
        }
        fn flow_linear(
            &self,
            mode: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
            out: &mut crate::FlowLinear<2, 1>,
        ) {
            out.value = self.flow(mode, t, x, u);
            out.a = SMatrix::from([[0.0, -x[0].cos()], [1.0, 0.0]]);
            out.b = SMatrix::from([[0.0, 1.0]]);
        }
        fn running_cost(&self, _: Mode, _: f64, x: &SVector<f64, 2>, u: &SVector<f64, 1>) -> f64 {
            0.5 * (x.norm_squared() + 0.1 * u[0] * u[0])
        }
        fn running_cost_quadratic(
            &self,
            mode: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
            out: &mut CostQuadratic<2, 1>,
        ) {
            out.value = self.running_cost(mode, t, x, u);
            out.dx = *x;
            out.du = u * 0.1;
            out.dxx = SMatrix::identity();
            out.duu = SMatrix::from([[0.1]]);
            out.dxu = SMatrix::zeros();
        }
    }

    #[test]
    fn the_lq_phase_gives_the_same_points_with_its_scratch_taken() {
        let sys = Drift;
        let settings = SlqSettings {
            backward_form: BackwardForm::Discrete,
            ..SlqSettings::default()
        };
        let mut traj = Trajectory::<2, 1>::default();
        for k in 0..9 {
            let t = 0.1 * k as f64;
            traj.push(
                t,
                SVector::from([t.sin(), t.cos()]),
                SVector::from([t]),
                Mode(0),
                false,
            );
        }
        let n = traj.len();
        // On one thread, as the solver with `threads = 1`: one scratch point, never contended.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let run = |scratch: &[Mutex<LqPoint<2, 1>>]| {
            let mut lq = vec![sys.create_lq_point(); n];
            let mut proj = vec![ProjectedLq::default(); n];
            let mut proj_free = vec![ProjectedLq::default(); n];
            let mut pinned = vec![0; n];
            pool.install(|| {
                lq_step(
                    &sys,
                    &settings,
                    &traj,
                    &[],
                    None,
                    false,
                    0.0,
                    None,
                    &[],
                    &mut lq,
                    scratch,
                    &mut proj,
                    &mut proj_free,
                    &mut pinned,
                )
            })
            .unwrap();
            (lq, proj)
        };
        let scratch = [Mutex::new(sys.create_lq_point())];
        let (lq_free, proj_free) = run(&scratch);
        // Built in the scratch point: the points' own storage stays untouched.
        let zero = SMatrix::<f64, 2, 2>::zeros();
        assert!(lq_free.iter().all(|p| p.flow.a == zero));
        // A scratch point already taken (a nested task): the points' own storage, same data.
        let guard = scratch[0].lock().unwrap();
        let (lq_taken, proj_taken) = run(&scratch);
        drop(guard);
        assert_eq!(proj_taken, proj_free);
        assert!(lq_taken.iter().all(|p| p.flow.a != zero));
        assert!(proj_free.iter().all(|p| p.w_rank == Some(1)));
    }

    #[test]
    fn lq_is_finite_reads_only_the_active_inequality_rows() {
        let mut lq = LqPoint::<3, 2>::new(4);
        lq.ineq.count = 2;
        assert!(lq_is_finite(&lq));
        lq.ineq.dx[(3, 1)] = f64::NAN;
        lq.ineq.du[(2, 0)] = f64::INFINITY;
        lq.ineq.value[2] = f64::NAN;
        assert!(lq_is_finite(&lq));
        lq.ineq.du[(1, 1)] = f64::NAN;
        assert!(!lq_is_finite(&lq));
        lq.ineq.du[(1, 1)] = 0.0;
        lq.ineq.value[1] = f64::INFINITY;
        assert!(!lq_is_finite(&lq));
        lq.ineq.value[1] = 0.0;
        lq.flow.b[(2, 1)] = f64::NEG_INFINITY;
        assert!(!lq_is_finite(&lq));
    }
}
