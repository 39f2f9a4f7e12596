//! The sequential backward pass (SLQ): one sweep of the Riccati-like equations from the final
//! time to the start, integrated by the adaptive integrator of `SlqSettings::backward` across
//! grid segments (the projected LQ data linear in time inside each segment).

use super::{non_finite_value, Charges};
use crate::integrate::{hermite, IntegrationStats, Integrator, IntegratorError, OdeState, Step};
use crate::problem::{SwitchedSystem, TerminalQuadratic};
use crate::slq::riccati::{riccati_rhs, ProjectedLq, RiccatiState};
use crate::slq::SolverError;
use crate::trajectory::Trajectory;

/// Integrates the Riccati-like equations backward over grid points `lo..=hi`, starting from
/// `end` at `hi` (plus the terminal cost if a mode ends there). `value[i]` is grid point
/// `lo + i`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_range<Sys, const NX: usize, const NU: usize>(
    charges: &Charges<'_, Sys, NX>,
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    value: &mut [RiccatiState<NX>],
    integ: &mut Integrator<RiccatiState<NX>>,
    interp: &mut ProjectedLq<NX, NU>,
    term: &mut TerminalQuadratic<NX>,
    lo: usize,
    hi: usize,
    end: &RiccatiState<NX>,
) -> Result<IntegrationStats, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    integ.reset();
    let mut stats = IntegrationStats::default();
    debug_assert_eq!(value.len(), hi - lo + 1);
    value[hi - lo].copy_from(end);
    if traj.mode_ends[hi] {
        charges.add(traj, hi, term, &mut value[hi - lo]);
    }
    let times = &traj.times;
    let mut k = hi;
    while k > lo {
        let (head, tail) = value.split_at_mut(k - lo);
        if times[k] - times[k - 1] <= 1e-14 {
            // A repeated time: carry the value across, charge a mode's terminal cost.
            let y = &mut head[k - 1 - lo];
            y.copy_from(&tail[0]);
            if traj.mode_ends[k - 1] {
                charges.add(traj, k - 1, term, y);
            }
            if !y.is_finite() {
                return Err(non_finite_value(traj, proj, times[k - 1]));
            }
            k -= 1;
            continue;
        }
        // The run j..=k of strictly increasing times, integrated in one go: steps may span
        // several grid segments (the LQ data is linear inside each), and the values at the
        // grid points inside a step come from its cubic Hermite interpolant.
        let mut j = k - 1;
        while j > lo && times[j] - times[j - 1] > 1e-14 {
            j -= 1;
        }
        let mut y = tail[0].clone();
        let mut seg = k - 1;
        let mut rhs = |t: f64,
                       y: &RiccatiState<NX>,
                       dy: &mut RiccatiState<NX>|
         -> Result<(), IntegratorError> {
            while seg > j && t < times[seg] {
                seg -= 1;
            }
            while seg + 1 < k && t > times[seg + 1] {
                seg += 1;
            }
            let (ta, tb) = (times[seg], times[seg + 1]);
            interp.lerp_from(
                &proj[seg],
                &proj[seg + 1],
                ((t - ta) / (tb - ta)).clamp(0.0, 1.0),
            );
            riccati_rhs(interp, y, dy);
            Ok(())
        };
        let mut next = k - 1;
        let mut bad: Option<f64> = None;
        stats += integ
            .integrate_dense(
                &mut rhs,
                times[k],
                &mut y,
                times[j],
                |step: Step<'_, RiccatiState<NX>>| {
                    while next > j && times[next] >= step.t1 {
                        let v = &mut head[next - lo];
                        hermite(&step, times[next], v);
                        v.s_mat = (v.s_mat + v.s_mat.transpose()) * 0.5;
                        if bad.is_none() && !v.is_finite() {
                            bad = Some(times[next]);
                        }
                        next -= 1;
                    }
                    Ok(())
                },
            )
            .map_err(|e| match e {
                IntegratorError::NonFiniteState { t } => non_finite_value(traj, proj, t),
                other => {
                    let t = match other {
                        IntegratorError::StepSizeTooSmall { t, .. }
                        | IntegratorError::TooManySteps { t, .. }
                        | IntegratorError::Diverged { t, .. } => t,
                        _ => times[j],
                    };
                    let i = times[j..=k].partition_point(|&s| s < t) + j;
                    SolverError::Backward {
                        source: other,
                        mode: traj.modes[i.min(k)],
                    }
                }
            })?;
        if let Some(t) = bad {
            return Err(non_finite_value(traj, proj, t));
        }
        y.s_mat = (y.s_mat + y.s_mat.transpose()) * 0.5;
        if !y.is_finite() {
            return Err(non_finite_value(traj, proj, times[j]));
        }
        head[j - lo] = y;
        k = j;
    }
    Ok(stats)
}
