//! The solver's buffers: allocated once per problem size, reused across iterations and solves.

use super::backward::partitioned::Partition;
use super::junction::JunctionScratch;
use super::lq_phase::LqAt;
use super::multipliers::Multipliers;
use super::riccati::{ControllerUpdate, ProjectedLq, RiccatiState};
use super::rollout::Rollout;
use super::{LineSearchSettings, SlqSettings};
use crate::integrate::Integrator;
use crate::problem::{InequalityLq, LqPoint, SwitchedSystem, TerminalQuadratic};
use nalgebra::{DVector, SVector};
use std::sync::Mutex;
// Named by the doc comments only.
#[cfg(doc)]
use super::lq_phase::rollout_with_lq;

/// Solver-owned buffers, allocated on first use and reused.
pub(super) struct Workspace<const NX: usize, const NU: usize> {
    pub(super) breaks: Vec<(f64, bool)>,
    pub(super) partition_starts: Vec<f64>,
    pub(super) partitions: Vec<Partition<NX, NU>>,
    pub(super) nominal: Rollout<NX, NU>,
    pub(super) candidates: Vec<Rollout<NX, NU>>,
    pub(super) candidate_failed: Vec<bool>,
    /// LQ data of the points whose pinned inequalities the controller update reads again
    /// (the other points' data is built in `lq_scratch`, and what is left here is stale).
    pub(super) lq: Vec<LqPoint<NX, NU>>,
    /// One LQ point per solver thread, where the LQ phase builds the points it projects once.
    pub(super) lq_scratch: Vec<Mutex<LqPoint<NX, NU>>>,
    /// The warm start's grid points in the order they became final, handed from its rollout
    /// to the LQ model built meanwhile, and which have their LQ model ([`rollout_with_lq`]).
    pub(super) lq_queue: Mutex<Vec<(usize, LqAt<NX, NU>)>>,
    pub(super) lq_done: Vec<bool>,
    /// `lq_done` holds for the current nominal (until its LQ phase has run).
    pub(super) lq_overlapped: bool,
    pub(super) proj: Vec<ProjectedLq<NX, NU>>,
    /// Projection without the pinned inequalities, at points where some are pinned.
    pub(super) proj_free: Vec<ProjectedLq<NX, NU>>,
    /// Number of inequality rows appended to the equalities at each point (projection method).
    pub(super) pinned: Vec<usize>,
    pub(super) value: Vec<RiccatiState<NX>>,
    pub(super) update: Vec<ControllerUpdate<NX, NU>>,
    pub(super) backward: Integrator<RiccatiState<NX>>,
    pub(super) interp: ProjectedLq<NX, NU>,
    pub(super) terminal: TerminalQuadratic<NX>,
    pub(super) inequality_capacity: usize,
    /// Which curvature `lq`/`proj` hold for the current nominal: `Some(true)` the
    /// Hamiltonian's, `Some(false)` Gauss-Newton's, `None` not computed yet.
    pub(super) lq_hamiltonian: Option<bool>,
    /// The augmented-Lagrangian multipliers (kept across warm solves).
    pub(super) multipliers: Multipliers,
    /// Constraint values for the multiplier update.
    pub(super) g2: SVector<f64, NX>,
    pub(super) h: DVector<f64>,
    /// Linearised inequalities for the feasibility check of the initial nominal.
    pub(super) feasibility: InequalityLq,
    pub(super) state_capacity: usize,
    /// Junction evaluations and the junction terms' expansions by time (augmented-Lagrangian
    /// state-only equalities).
    pub(super) junction: Box<JunctionScratch<NX, NU>>,
    pub(super) junction_lq: Vec<(f64, TerminalQuadratic<NX>)>,
}

impl<const NX: usize, const NU: usize> Workspace<NX, NU> {
    pub(super) fn new(
        settings: &SlqSettings,
        inequality_capacity: usize,
        state_capacity: usize,
    ) -> Self {
        let batch = settings.line_search.batch;
        let n_alpha = alpha_count(&settings.line_search);
        let n_cand = batch.clamp(1, n_alpha);
        Self {
            breaks: Vec::new(),
            partition_starts: Vec::new(),
            partitions: Vec::new(),
            nominal: Rollout::new(settings, inequality_capacity),
            candidates: (0..n_cand)
                .map(|_| Rollout::new(settings, inequality_capacity))
                .collect(),
            candidate_failed: vec![false; n_cand],
            lq: Vec::new(),
            lq_scratch: Vec::new(),
            lq_queue: Mutex::new(Vec::new()),
            lq_done: Vec::new(),
            lq_overlapped: false,
            proj: Vec::new(),
            proj_free: Vec::new(),
            pinned: Vec::new(),
            value: Vec::new(),
            update: Vec::new(),
            backward: Integrator::new(settings.backward.clone(), &RiccatiState::default()),
            interp: ProjectedLq::default(),
            terminal: TerminalQuadratic::default(),
            inequality_capacity,
            lq_hamiltonian: None,
            multipliers: Multipliers::new(state_capacity, inequality_capacity),
            g2: SVector::zeros(),
            h: DVector::zeros(inequality_capacity),
            feasibility: InequalityLq::new(inequality_capacity, NX, NU),
            state_capacity,
            junction: Box::default(),
            junction_lq: Vec::new(),
        }
    }

    /// Room for the LQ data of `n` grid points, and a scratch point for each thread.
    pub(super) fn grow<Sys: SwitchedSystem<NX, NU>>(&mut self, sys: &Sys, n: usize) {
        while self.lq_scratch.len() < rayon::current_num_threads().max(1) {
            self.lq_scratch.push(Mutex::new(sys.create_lq_point()));
        }
        while self.lq.len() < n {
            self.lq.push(sys.create_lq_point());
            self.proj.push(ProjectedLq::default());
            self.proj_free.push(ProjectedLq::default());
            self.pinned.push(0);
            self.value.push(RiccatiState::default());
            self.update.push(ControllerUpdate::default());
        }
    }
}

pub(super) fn alpha_count(ls: &LineSearchSettings) -> usize {
    let mut n = 0;
    let mut a = ls.max_step;
    while a >= ls.min_step * (1.0 - 1e-12) {
        n += 1;
        a *= 0.5;
    }
    n.max(1)
}
