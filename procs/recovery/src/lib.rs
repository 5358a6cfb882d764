//! Recovery: hidden spares take over the missing drones and the show goes on.
//!
//! After `t_end` every fallen drone has landed or left the stage. Recovery brings the
//! picture back:
//!
//! * **Vacancies** ([`vacancies`]) are the show slots (assigned trajectories from `t_end`
//!   on) of the fallen drones and of the drones still parked.
//! * The **hidden set** ([`HiddenDrone`]) is the show's LED-off spares plus the parked
//!   drones (all parked drones are dark), each with its position and velocity at the
//!   plan's start and what it flies when it gets no slot (`idle`: its show trajectory, or
//!   hovering at its parking point).
//! * **Assignment** ([`assign`]): every pair gets the earliest rendezvous step on the
//!   slot's future trajectory that a transit within the speed and acceleration limits
//!   reaches ([`transit`]); [`Assigner::Bottleneck`] fills the most vacancies, then
//!   minimises the latest rendezvous (the time until the whole picture is back), then the
//!   total travel (Kuhn–Munkres of the `pathfinding` crate); [`Assigner::Greedy`] is the
//!   nearest-free-drone baseline. A parked drone returns to its own slot when that is best
//!   for the whole assignment, not by rule.
//! * **Merge** ([`plan_recovery`]): transits are fixed one by one, latest rendezvous
//!   first, against the planner's space-time reservation table
//!   ([`showguard_planner::reservation::Reservations`]) holding the drones that keep
//!   flying, the hidden drones that stay idle, the transits already fixed and the slot
//!   trajectories still to be joined. A conflicting transit is re-timed (a later
//!   rendezvous on the same slot), then detoured through a waypoint, then (a drone at
//!   rest) flown after a wait for the way to clear; when nothing fits,
//!   the pair is forbidden and the vacancy is assigned again in the next round. The final
//!   plan is verified once more; an assignment still in conflict is dropped, so the
//!   reported plan is collision-free ([`RecoveryPlan::collision`] says so).
//! * **LEDs**: a hidden drone is dark in transit and lit from its rendezvous on
//!   ([`Assignment::lit_from_step`]). On the `recovery` topic (the same `PlanHeader` /
//!   `PlanPoint` layout as `plan`, which has no LED field) the lit step is implied: a
//!   drone is lit from the first step from which its plan coincides, sample for sample,
//!   with a show slot's trajectory to the end ([`lit_from`]); the fleet recovers it with
//!   the show it flies.
//!
//! A slot nobody can reach before the show ends (or within
//! [`RecoveryParams::max_transit_s`]) is reported unfilled.

pub mod assign;
pub mod bench;
pub mod stage;
pub mod sweep;
pub mod transit;

use assign::{Cost, CostTable};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use showguard_planner::MotionLimits;
use showguard_planner::reservation::{Reservations, Role};
use showguard_shared::Trajectory;
use showguard_shared::footprint::Body;
use showguard_shared::grid::{Grid, Tile};
use showguard_shared::plan::{DronePlan, FormationPlan, PlanConflict};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::tracking::ShowLag;
use std::cell::{Cell, RefCell};
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock, PoisonError, RwLock, mpsc};
use transit::{Leg, PlanProbe, SlotSpeed, Transit};

/// Errors of recovery planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecoveryError {
    /// A vacancy names a drone the show does not have.
    #[error("vacancy {0} is not a drone of the show")]
    UnknownSlot(DroneId),
    /// A slot appears twice among the vacancies.
    #[error("vacancy {0} is listed twice")]
    DuplicateSlot(DroneId),
    /// A drone appears twice among the hidden drones.
    #[error("hidden drone {0} is listed twice")]
    DuplicateHidden(DroneId),
    /// The plan starts before `t_end`.
    #[error("the plan starts at step {start}, before t_end (step {t_end})")]
    StartBeforeEnd {
        /// First step of the plan.
        start: u32,
        /// End of the incident.
        t_end: u32,
    },
    /// A merge was cancelled (only the speculative greedy merge is).
    #[error("the recovery merge was cancelled")]
    Cancelled,
    /// A planning thread panicked.
    #[error("a recovery planning thread panicked")]
    Worker,
    /// The bench's show or grid cannot be built.
    #[error("bench setup: {0}")]
    Setup(String),
    /// A non-finite input value.
    #[error("{0} is not finite")]
    NotFinite(String),
    /// A planned trajectory that is not valid.
    #[error("planned trajectory of drone {drone}: {source}")]
    Trajectory {
        /// The drone.
        drone: DroneId,
        /// What is wrong.
        source: showguard_shared::trajectory::TrajectoryError,
    },
}

/// A drone of the hidden set.
#[derive(Debug, Clone, PartialEq)]
pub struct HiddenDrone {
    /// The drone.
    pub id: DroneId,
    /// Position at the plan's start step.
    pub p: Point3<f64>,
    /// Velocity at the plan's start step, m/s.
    pub v: Vector3<f64>,
    /// For a parked drone, its own show slot (a vacancy); `None` for a spare (a parked
    /// spare included: its show trajectory is no slot).
    pub own_slot: Option<DroneId>,
    /// Parked by the planner (a show drone or a spare): it hovers at its parking point
    /// when it gets no slot, which nothing in the show keeps clear of.
    pub parked: bool,
    /// What it flies when it gets no slot, from the plan's start on (a spare: its show
    /// trajectory; a parked drone: hovering at its parking point).
    pub idle: Trajectory,
}

/// Everything recovery planning needs.
#[derive(Debug, Clone)]
pub struct RecoveryInput<'a> {
    /// The show (slot trajectories).
    pub show: &'a Show,
    /// The grid of the collision checks.
    pub grid: &'a Grid,
    /// The drone body.
    pub body: Body,
    /// Speed and acceleration limits of the transits.
    pub limits: MotionLimits,
    /// End of the incident: every fallen drone is down, or every one still in the air is
    /// in [`obstacles`](Self::obstacles).
    pub t_end: u32,
    /// First step of the recovery plans (`≥ t_end`; later when the plan is made after
    /// `t_end`).
    pub start: u32,
    /// The vacant slots.
    pub vacancies: Vec<DroneId>,
    /// The hidden set.
    pub hidden: Vec<HiddenDrone>,
    /// Every other drone still in the air, with what it flies from `start` on.
    pub keep_flying: Vec<DronePlan>,
    /// Fallen drones still in the air: each of their predicted paths (rollouts, from
    /// `start` until they touch down or leave the stage). Every assigned drone keeps clear
    /// of all of them, in transit and on its slot alike; the idle drones are the
    /// planner's (it parked them clear of the same rollouts).
    pub obstacles: Vec<(DroneId, Trajectory)>,
    /// Drones of [`keep_flying`](Self::keep_flying) whose plan is not show motion yet (a
    /// transit an earlier recovery sent, until it joins its slot; an idle move): that part
    /// of their plan, from `start` on. Every assigned and idle drone keeps clear of it, in
    /// transit and on its slot alike (show trajectories keep apart by construction; these
    /// do not).
    pub commanded_transits: Vec<(DroneId, Trajectory)>,
    /// Where drones of [`keep_flying`](Self::keep_flying) flying their show may really be
    /// when they fall behind it ([`showguard_shared::tracking`]), from `start` on: transits
    /// keep clear of these as of the show itself (a drone on its slot lags as its
    /// neighbours do, so slots are not asked).
    pub lag_traces: Vec<(DroneId, Trajectory)>,
}

impl<'a> RecoveryInput<'a> {
    /// `drone` flies `plan` (a slot it took over in an earlier recovery, or another
    /// command): it is no longer hidden, keeps flying its plan, and `slot` (if given) is no
    /// longer vacant.
    pub fn with_commanded(mut self, drone: DroneId, plan: &Trajectory, slot: Option<DroneId>) -> Self {
        if let Some(slot) = slot {
            self.vacancies.retain(|s| *s != slot);
        }
        self.hidden.retain(|h| h.id != drone);
        self.keep_flying.retain(|p| p.drone != drone);
        self.commanded_transits.retain(|(d, _)| *d != drone);
        let from = self.start.min(plan.end_step());
        if let Some(w) = plan.window(from, plan.end_step()) {
            self.keep_flying.push(DronePlan { drone, trajectory: w });
        }
        // Off the show until it is on its slot (or, without a slot, to its end).
        let on_show = slot
            .and_then(|s| self.show.drone(s))
            .and_then(|d| lit_from(plan, &d.trajectory, 1e-3));
        let off_until = on_show.map_or(plan.end_step(), |s| s.saturating_sub(1));
        if off_until >= self.start
            && let Some(w) = plan.window(from, off_until)
        {
            self.commanded_transits.push((drone, w));
        }
        self
    }

    /// The show slots of `drones` are vacant too (visible drones that fly some other
    /// slot now, or nothing of the show): each hidden or unknown id is ignored. Call it
    /// before [`with_commanded`](Self::with_commanded), which takes the slots other
    /// drones fly out of the vacancies again.
    pub fn with_vacancies(mut self, drones: impl IntoIterator<Item = DroneId>) -> Self {
        let show = self.show;
        self.vacancies.extend(
            drones
                .into_iter()
                .filter(|id| show.drone(*id).is_some_and(|d| !d.hidden)),
        );
        self.vacancies.sort();
        self.vacancies.dedup();
        self
    }

    /// Parked `drone` is still on its way to where it parks, flying `plan` (a move it was
    /// sent on before `start`): it is hidden from where the plan has it at `start`, with
    /// the plan's velocity, and when it gets no slot it flies on and stays where the plan
    /// ends (or moves on from there out of the show's way). No-op unless `drone` is a
    /// parked drone of the input and `plan` covers `start`.
    pub fn with_parked_on_the_way(mut self, drone: DroneId, plan: &Trajectory) -> Self {
        let dt = self.show.dt();
        let last = self.show.n_steps().saturating_sub(1) as u32;
        let start = self.start;
        let Some(idle) = plan.held_until(last.max(start)).window(start, last.max(start)) else {
            return self;
        };
        if let Some(h) = self.hidden.iter_mut().find(|h| h.id == drone && h.parked) {
            h.p = idle.at_clamped(start);
            h.v = plan.velocity(start, dt);
            h.idle = idle;
        }
        self
    }

    /// The last step of non-show motion every assigned drone is checked against, along
    /// its slot too: the obstacles and the commanded transits (`None` without either).
    fn hazards_end(&self) -> Option<u32> {
        self.obstacles
            .iter()
            .chain(&self.commanded_transits)
            .map(|(_, t)| t.end_step())
            .max()
    }

    /// The step the transit window reaches at least: just after the hazards end, or the
    /// start without any.
    fn hazards_window_end(&self) -> u32 {
        self.hazards_end().map_or(self.start, |e| e.saturating_add(1))
    }

    /// The input of an incident flown as planned: vacancies from `fallen` and `parked`,
    /// spares where the show has them at `start`, parked drones hovering at their parking
    /// point, every other visible drone that did not fall flying its show.
    #[allow(clippy::too_many_arguments)]
    pub fn from_incident(
        show: &'a Show,
        grid: &'a Grid,
        body: Body,
        limits: MotionLimits,
        t_end: u32,
        start: u32,
        fallen: &[DroneId],
        parked: &[(DroneId, Point3<f64>)],
    ) -> Result<Self, RecoveryError> {
        let parked_ids: Vec<DroneId> = parked.iter().map(|(d, _)| *d).collect();
        let vac = vacancies(show, fallen, &parked_ids);
        let dt = show.dt();
        let last = show.n_steps().saturating_sub(1) as u32;
        let mut hidden = Vec::new();
        let mut keep_flying = Vec::new();
        for d in show.drones() {
            if fallen.contains(&d.id) || parked_ids.contains(&d.id) {
                continue;
            }
            let Some(rest) = d
                .trajectory
                .window(start.min(d.trajectory.end_step()), d.trajectory.end_step())
            else {
                continue;
            };
            if d.hidden {
                hidden.push(HiddenDrone {
                    id: d.id,
                    p: d.trajectory.at_clamped(start),
                    v: d.trajectory.velocity(start.saturating_sub(1), dt),
                    own_slot: None,
                    parked: false,
                    idle: rest,
                });
            } else {
                keep_flying.push(DronePlan {
                    drone: d.id,
                    trajectory: rest,
                });
            }
        }
        for &(id, p) in parked {
            let len = (last.max(start) - start + 1) as usize;
            let idle = Trajectory::hover(start, p, len)
                .map_err(|source| RecoveryError::Trajectory { drone: id, source })?;
            hidden.push(HiddenDrone {
                id,
                p,
                v: Vector3::zeros(),
                own_slot: show.drone(id).filter(|d| !d.hidden).map(|d| d.id),
                parked: true,
                idle,
            });
        }
        Ok(Self {
            show,
            grid,
            body,
            limits,
            t_end,
            start,
            vacancies: vac,
            hidden,
            keep_flying,
            obstacles: Vec::new(),
            commanded_transits: Vec::new(),
            lag_traces: Vec::new(),
        })
    }

    /// The lag traces of the drones of [`keep_flying`](Self::keep_flying) where they fly
    /// the show trajectory `lag` was made for, from `start` on.
    pub fn with_lag(mut self, lag: &ShowLag) -> Self {
        let start = self.start;
        self.lag_traces = self
            .keep_flying
            .iter()
            .flat_map(|p| {
                lag.traces(p.drone, &p.trajectory, start, p.trajectory.end_step())
                    .map(|t| (p.drone, t))
            })
            .collect();
        self
    }

    /// What transits keep clear of besides the hazards: the drones that keep flying and
    /// their lag traces.
    fn keep_reserved(&self) -> impl Iterator<Item = (DroneId, &Trajectory)> + '_ {
        self.keep_flying
            .iter()
            .map(|p| (p.drone, &p.trajectory))
            .chain(self.lag_traces.iter().map(|(d, t)| (*d, t)))
    }

    /// The fallen drones still in the air, as their predicted paths (see
    /// [`obstacles`](Self::obstacles)).
    pub fn with_obstacles(mut self, obstacles: Vec<(DroneId, Trajectory)>) -> Self {
        self.obstacles = obstacles;
        self
    }

    /// The last step of an obstacle (`None` without obstacles).
    fn obstacles_end(&self) -> Option<u32> {
        self.obstacles.iter().map(|(_, t)| t.end_step()).max()
    }

    /// The obstacles' table, from `start` to their end.
    fn obstacle_table(&self) -> Reservations {
        let mut t = Reservations::for_plans(self.grid, &self.body);
        for (d, traj) in &self.obstacles {
            reserve(&mut t, *d, traj, self.start, traj.end_step());
        }
        t.seal();
        t
    }
}

/// How hidden drones are assigned to vacancies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Assigner {
    /// Most vacancies filled, then the earliest full recovery, then the least travel.
    #[default]
    Bottleneck,
    /// Each vacancy in id order takes the nearest free hidden drone that can reach it.
    Greedy,
    /// No recovery: every vacancy stays empty.
    Off,
}

impl Assigner {
    /// The name used in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bottleneck => "bottleneck",
            Self::Greedy => "greedy",
            Self::Off => "off",
        }
    }

    /// Parses [`Assigner::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "bottleneck" => Some(Self::Bottleneck),
            "greedy" => Some(Self::Greedy),
            "off" | "none" => Some(Self::Off),
            _ => None,
        }
    }
}

/// Tuning of recovery planning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryParams {
    /// The assignment.
    pub assigner: Assigner,
    /// Longest transit considered, s (a rendezvous later than this after the start is
    /// out of reach).
    pub max_transit_s: f64,
    /// How much later than its earliest rendezvous a conflicting transit may arrive, s.
    pub retime_s: f64,
    /// Assignment rounds (each re-assigns the vacancies whose transits found no room).
    pub max_rounds: u32,
}

impl RecoveryParams {
    /// The re-timing budget in steps of `dt`.
    fn retime_steps(&self, dt: f64) -> u32 {
        (self.retime_s.max(0.0) / dt).round() as u32
    }
}

impl Default for RecoveryParams {
    fn default() -> Self {
        Self {
            assigner: Assigner::Bottleneck,
            max_transit_s: 60.0,
            retime_s: 3.0,
            max_rounds: 8,
        }
    }
}

/// One vacancy filled by one hidden drone.
#[derive(Debug, Clone, PartialEq)]
pub struct Assignment {
    /// The show slot (the drone whose trajectory is vacant).
    pub slot: DroneId,
    /// The hidden drone that takes it over.
    pub hidden: DroneId,
    /// Whether the hidden drone is a parked drone going back to its own slot.
    pub own_slot: bool,
    /// Step at which it joins the slot's trajectory.
    pub rendezvous_step: u32,
    /// First step with its LEDs on (the rendezvous: dark in transit).
    pub lit_from_step: u32,
    /// Its plan from the start step: transit, then exactly the slot's samples to the end.
    pub trajectory: Trajectory,
    /// Transit time, s.
    pub transit_s: f64,
    /// Length of the transit, m.
    pub travel_m: f64,
}

/// Figures of a recovery plan.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RecoveryMetrics {
    /// Vacancies.
    pub vacancies: usize,
    /// Vacancies filled.
    pub filled: usize,
    /// `filled / vacancies` (1 when there are none).
    pub fill_rate: f64,
    /// Time from `t_end` until the last filled slot is back, s (0 with nothing filled).
    pub recovery_s: f64,
    /// Per assignment, time from `t_end` until its slot is back, s (assignment order).
    pub recovery_s_each: Vec<f64>,
    /// Longest transit, s.
    pub max_transit_s: f64,
    /// Sum of the transits' lengths, m.
    pub total_travel_m: f64,
    /// Latest rendezvous of the assignment before the merge, s after `t_end` (what the
    /// assigner optimised; the merge may delay some arrivals).
    pub assigned_recovery_s: f64,
    /// Vacancies the assigner filled before the merge.
    pub assigned: usize,
    /// Transits that arrive later than their earliest rendezvous (re-timed or detoured).
    pub retimed: usize,
    /// Assignment rounds run.
    pub rounds: u32,
    /// The bottleneck assignment's merge ended later than the greedy assignment's, whose
    /// plan was kept (see [`plan_recovery`]).
    pub greedy_fallback: bool,
}

impl RecoveryMetrics {
    /// Whether this plan is at least as good as `other`: more vacancies filled, or as many
    /// and a recovery no later (within `eps` seconds).
    pub fn no_worse_than(&self, other: &Self, eps: f64) -> bool {
        self.filled > other.filled
            || (self.filled == other.filled && self.recovery_s <= other.recovery_s + eps)
    }
}

/// A recovery plan.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveryPlan {
    /// The assigner that made it.
    pub assigner: Assigner,
    /// End of the incident.
    pub t_end: u32,
    /// First step of the plans.
    pub start: u32,
    /// Filled vacancies.
    pub assignments: Vec<Assignment>,
    /// Vacancies left empty.
    pub unfilled: Vec<DroneId>,
    /// New plans of idle parked drones whose hovering would meet a show trajectory later
    /// (they land, dark); published with the assignments.
    pub idle_moves: Vec<DronePlan>,
    /// Collision check of the whole recovery formation: the assigned drones' plans, the
    /// idle hidden drones and every drone that keeps flying, from the start to the show's
    /// end, except [`RecoveryPlan::inherited`].
    pub collision: Result<(), PlanConflict>,
    /// Conflicts already there at the plan's first step, between drones whose every plan
    /// is at that place then (a drone parked where the show flies right after `t_end`),
    /// and the same pairs' conflicts during the next second while they separate: no
    /// recovery plan can avoid them; they are reported, not counted in `collision`. A
    /// conflict counts as inherited only at the steps where the drone's motion without
    /// the recovery (hovering where it is parked, or its own show path) meets someone
    /// too: a transit that steers into a drone it started beside is not excused.
    pub inherited: Vec<PlanConflict>,
    /// Figures.
    pub metrics: RecoveryMetrics,
}

impl RecoveryPlan {
    /// The plans of the assigned hidden drones and the idle moves (what the recovery topic
    /// carries).
    pub fn formation(&self) -> FormationPlan {
        FormationPlan {
            plans: self
                .assignments
                .iter()
                .map(|a| DronePlan {
                    drone: a.hidden,
                    trajectory: a.trajectory.clone(),
                })
                .chain(self.idle_moves.iter().cloned())
                .collect(),
        }
    }

    /// The whole formation from the start: the assigned drones, the idle hidden drones
    /// and the drones that keep flying (for an independent collision check).
    pub fn merged_formation(&self, input: &RecoveryInput<'_>) -> FormationPlan {
        let mut f = self.formation();
        let taken: HashSet<DroneId> = self
            .assignments
            .iter()
            .map(|a| a.hidden)
            .chain(self.idle_moves.iter().map(|m| m.drone))
            .collect();
        f.plans.extend(
            input
                .hidden
                .iter()
                .filter(|h| !taken.contains(&h.id))
                .map(|h| DronePlan {
                    drone: h.id,
                    trajectory: h.idle.clone(),
                }),
        );
        f.plans.extend(input.keep_flying.iter().cloned());
        f
    }

    /// The picture at `step` as planned: every visible slot of `show` that is shown then,
    /// with the position of the drone showing it (its own drone on the show trajectory, or
    /// the assigned hidden drone once lit); vacancies not (yet) filled are absent. For
    /// plots of the formation before the incident, at `t_end` and after recovery.
    pub fn picture_at(&self, show: &Show, vacancies: &[DroneId], step: u32) -> Vec<(DroneId, Point3<f64>)> {
        show.drones()
            .iter()
            .filter(|d| !d.hidden)
            .filter_map(|d| {
                if !vacancies.contains(&d.id) {
                    return Some((d.id, d.trajectory.at_clamped(step)));
                }
                self.assignments
                    .iter()
                    .find(|a| a.slot == d.id && step >= a.lit_from_step)
                    .map(|a| (d.id, a.trajectory.at_clamped(step)))
            })
            .collect()
    }

    /// Whether the plan is collision-free and fills every vacancy.
    pub fn complete(&self) -> bool {
        self.collision.is_ok() && self.unfilled.is_empty()
    }
}

/// The step from which a recovery may start for an incident planned at `t0`: every
/// moved drone at rest where its plan parks it, and at least `min_steps` after `t0` (the
/// time a mover needs to brake and park: `RrtDagPlanner::min_actions` actions); `t0`
/// when nobody moved.
pub fn earliest_start<'t>(plans: impl IntoIterator<Item = &'t Trajectory>, t0: u32, min_steps: u32) -> u32 {
    plans
        .into_iter()
        .map(Trajectory::at_rest_from)
        .max()
        .map_or(t0, |rest| rest.max(t0.saturating_add(min_steps)))
}

/// A fallen drone still in the air, as recovery obstacles: each of its rollouts (the first
/// point at `start_step`) from `start` on, cut where it touches down or leaves the stage
/// ([`showguard_fusion::hazard_len`], the fusion's rule).
pub fn rollout_obstacles(
    grid: &Grid,
    radius: f64,
    drone: DroneId,
    start_step: u32,
    paths: &[Vec<Point3<f64>>],
    start: u32,
) -> Vec<(DroneId, Trajectory)> {
    let Some(skip) = start.checked_sub(start_step) else {
        return Vec::new();
    };
    paths
        .iter()
        .filter_map(|path| {
            let rest = path.get(skip as usize..)?;
            let len = showguard_fusion::hazard_len(grid, radius, start, rest)?;
            (len > 0)
                .then(|| Trajectory::new(start, rest[..len].to_vec()).ok())
                .flatten()
                .map(|t| (drone, t))
        })
        .collect()
}

/// The vacant slots: fallen drones and drones still parked, in id order, that are visible
/// in the show (a hidden spare's slot is dark anyway).
pub fn vacancies(show: &Show, fallen: &[DroneId], parked: &[DroneId]) -> Vec<DroneId> {
    let mut v: Vec<DroneId> = fallen
        .iter()
        .chain(parked)
        .copied()
        .filter(|id| show.drone(*id).is_some_and(|d| !d.hidden))
        .collect();
    v.sort();
    v.dedup();
    v
}

/// The step from which `plan` flies `slot` sample for sample to the plan's end (within
/// `tol` metres, for plans that went through `f32`), if its last sample is on the slot.
pub fn lit_from(plan: &Trajectory, slot: &Trajectory, tol: f64) -> Option<u32> {
    let same = |s: u32| match (plan.at(s), slot.at(s)) {
        (Some(a), Some(b)) => (a - b).norm() <= tol,
        _ => false,
    };
    let end = plan.end_step();
    if !same(end) {
        return None;
    }
    let mut s = end;
    while s > plan.start_step() && same(s - 1) {
        s -= 1;
    }
    Some(s)
}

/// Steps after the start during which a pair already in conflict at the start step is
/// still counted as inherited (the time two drones need to separate: about 1 s at the
/// acceleration limit for the few metres of a shared cell).
const INHERITED_STEPS: u32 = 10;

/// The inherited-conflict rule ([`RecoveryPlan::inherited`]) for one plan, checked step by
/// step from `start`: a conflict at `start`, and the same pair's during the next
/// [`INHERITED_STEPS`], each only where the drone's motion without the plan meets someone
/// too.
struct Inherited {
    start: u32,
    at_start: Vec<DroneId>,
}

impl Inherited {
    fn new(start: u32) -> Self {
        Self {
            start,
            at_start: Vec::new(),
        }
    }

    /// Whether the conflict with `other` during `step` is inherited; `default_meets` says
    /// whether the drone's motion without the plan meets someone during `step`.
    fn forgives(&mut self, step: u32, other: DroneId, default_meets: impl FnOnce() -> bool) -> bool {
        if step == self.start {
            let yes = default_meets();
            if yes {
                self.at_start.push(other);
            }
            yes
        } else {
            step <= self.start.saturating_add(INHERITED_STEPS)
                && self.at_start.contains(&other)
                && default_meets()
        }
    }
}

/// How long after its rendezvous a drone's slot is asked against the drones that keep
/// flying and their lag traces (see [`RecoveryInput::lag_traces`]), s: about the time a
/// drone takes to fall behind as far as its neighbours.
const LAG_SETTLE_S: f64 = 3.0;

/// The merge's tables are `[idle, in the way, fixed, obstacles, slots, keep]` (`in the
/// way`: the idle plans of busy drones that made this vacancy's slot be given back before;
/// `fixed`: the transits earlier recoveries sent and the accepted ones up to their
/// rendezvous; `slots`: the vacant slots, accepted ones from their rendezvous and the
/// round's pairs' from their earliest, see [`slot_roles`]); the first four hold non-show
/// motion (asked along the slot after a rendezvous within the inherited steps; past them,
/// `merge_one`'s `slot_only` tables are).
const SLOT_TABLES: usize = 4;

/// A pair under consideration: vacancy row, hidden column, the transit and where it
/// arrives.
struct Candidate {
    row: usize,
    col: usize,
    rendezvous: u32,
    earliest: u32,
    transit: Transit,
    trajectory: Trajectory,
}

/// Reserves `traj` over `from..=to` when it is defined there.
fn reserve(table: &mut Reservations, owner: DroneId, traj: &Trajectory, from: u32, to: u32) {
    if traj.end_step() >= from && traj.start_step() <= to {
        table.reserve(owner, traj, from, to);
    }
}

/// A conflict of the plan `at` (position by step, `None` outside it) over `from..=to`
/// in any of `tables`, without the inherited ones (see [`RecoveryPlan::inherited`]: a
/// conflict at `start`, and the same pair's during the next [`INHERITED_STEPS`], each
/// only where `default_meets` says the drone's motion without this plan meets someone
/// too: a plan that steers into a drone its own motion would have missed is not
/// forgiven, however close the two were at the start). Not
/// necessarily the first: up to `start` the steps are visited in order, and through the
/// [`INHERITED_STEPS`] after it when a conflict at `start` was forgiven (the forgiving
/// needs the order; with none at `start`, none later can be), after that the steps
/// around `hint` (where an earlier candidate met someone) first, then every
/// [`PROBE_STRIDE`]-th step, then the ones in between (with a hint, each pass outward
/// from it: see [`outward`]). A contact lasts several steps, so a plan in conflict is
/// usually rejected after a few queries; a plan without one costs the same full scan
/// either way.
#[allow(clippy::too_many_arguments)]
fn new_conflict(
    tables: &[&Reservations],
    me: DroneId,
    at: &impl Fn(u32) -> Option<Point3<f64>>,
    (from, to): (u32, u32),
    start: u32,
    hint: Option<u32>,
    lead: &Cell<usize>,
    default_meets: &impl Fn(u32) -> bool,
) -> Option<(u32, DroneId)> {
    let query = |s: u32| conflict_with(tables, me, at, s).map(|o| (s, o));
    // Past the ordered steps only whether a step meets someone matters (not whom): the
    // table of the last conflict found is asked first, since the next candidate usually
    // meets the same drone.
    let led = |s: u32| {
        conflict_led(tables, lead.get(), me, at, s).map(|(i, o)| {
            lead.set(i);
            (s, o)
        })
    };
    // Only a pair in conflict at `start` can be forgiven after it, so the steps are
    // visited in order only from `from` up to `start` and, when such a pair was found
    // there, through the window after it.
    let mut inherited = Inherited::new(start);
    let mut ordered_end = start.min(to);
    let mut s = from;
    while s <= ordered_end {
        match query(s) {
            Some((step, other)) if inherited.forgives(step, other, || default_meets(step)) => {}
            found @ Some(_) => return found,
            None => {}
        }
        if s == start && !inherited.at_start.is_empty() {
            ordered_end = start.saturating_add(INHERITED_STEPS).min(to);
        }
        let Some(next) = s.checked_add(1) else { break };
        s = next;
    }
    let lo = from.max(ordered_end.saturating_add(1));
    if lo > to {
        return None;
    }
    let Some(h) = hint else {
        return (0..PROBE_STRIDE)
            .find_map(|phase| (lo + phase..=to).step_by(PROBE_STRIDE as usize).find_map(led));
    };
    let (a, b) = (
        h.saturating_sub(PROBE_STRIDE / 2).max(lo),
        h.saturating_add(PROBE_STRIDE / 2).min(to),
    );
    // The hint's step first, then its neighbours, nearest first: most candidates meet
    // the drone of the last one at its very step.
    let h = h.clamp(lo, to);
    if let found @ Some(_) = outward(h, a, b, 1).find_map(led) {
        return found;
    }
    // The rest outward from the hint: a candidate that misses the drone met there
    // usually meets it (or another one) a little earlier or later.
    (0..PROBE_STRIDE).find_map(|phase| {
        outward(h + phase, lo, to, PROBE_STRIDE)
            .filter(|s| *s < a || *s > b)
            .find_map(led)
    })
}

/// The steps of `lo..=to` a whole number of strides away from `centre` (`centre` itself
/// when in range), nearest first: `centre`, then one stride up, one down, two up, …
fn outward(centre: u32, lo: u32, to: u32, stride: u32) -> impl Iterator<Item = u32> {
    let (c, lo, to, stride) = (
        i64::from(centre),
        i64::from(lo),
        i64::from(to),
        i64::from(stride.max(1)),
    );
    // Enough rings to reach both ends of the range from the centre.
    let rings = ((c - lo).abs().max((to - c).abs()) / stride) + 1;
    (0..=rings)
        .flat_map(move |k| {
            let up = c + k * stride;
            let down = c - k * stride;
            [Some(up), (k > 0).then_some(down)]
        })
        .flatten()
        .filter(move |s| (lo..=to).contains(s))
        .map(|s| s as u32)
}

/// Step stride of [`new_conflict`]'s first pass.
const PROBE_STRIDE: u32 = 4;

/// [`conflict_with`], asking `tables[first]` before the others (all of them in order when
/// there is no such table): the index of the table that answered and the drone met. The
/// same step meets someone either way; only which drone is named may differ.
fn conflict_led(
    tables: &[&Reservations],
    first: usize,
    me: DroneId,
    at: &impl Fn(u32) -> Option<Point3<f64>>,
    s: u32,
) -> Option<(usize, DroneId)> {
    let a = at(s)?;
    let b = at(s + 1).unwrap_or(a);
    tables
        .get(first)
        .and_then(|t| t.conflicts(me, s, &a, &b))
        .map(|o| (first, o))
        .or_else(|| {
            tables
                .iter()
                .enumerate()
                .filter(|&(i, _)| i != first)
                .find_map(|(i, t)| t.conflicts(me, s, &a, &b).map(|o| (i, o)))
        })
}

/// The drone of `tables` that the plan `at` meets during step `s`, if any (the tables
/// asked in order: [`conflict_led`] without a table to ask first).
fn conflict_with(
    tables: &[&Reservations],
    me: DroneId,
    at: &impl Fn(u32) -> Option<Point3<f64>>,
    s: u32,
) -> Option<DroneId> {
    conflict_led(tables, usize::MAX, me, at, s).map(|(_, o)| o)
}

/// The first conflict of `traj` over `from..=to` in any of `tables`.
fn first_conflict(
    tables: &[&Reservations],
    me: DroneId,
    traj: &Trajectory,
    from: u32,
    to: u32,
) -> Option<(u32, DroneId)> {
    let from = from.max(traj.start_step());
    let to = to.min(traj.end_step());
    (from..=to).find_map(|s| conflict_at(tables, me, traj, s).map(|o| (s, o)))
}

/// The drone of `tables` that `traj` meets during step `s`, if any.
fn conflict_at(tables: &[&Reservations], me: DroneId, traj: &Trajectory, s: u32) -> Option<DroneId> {
    conflict_with(tables, me, &|s| traj.at(s), s)
}

/// Plans the recovery of `input` with `params`.
///
/// With [`Assigner::Bottleneck`], when the merge had to delay arrivals past the
/// assignment's bottleneck (transits re-timed around other drones) or filled fewer
/// vacancies than the assignment (pairs without a conflict-free transit), the greedy
/// assignment's merge is the fallback and the better plan is kept (more vacancies filled, then the
/// earlier full recovery); [`RecoveryMetrics::greedy_fallback`] tells which. The greedy
/// merge runs on a second thread beside the bottleneck one and is cancelled when it is not
/// needed (`greedy_may_win`), so on two cores it costs wall time only when it is: then
/// the plan waits for the slower of the two merges.
pub fn plan_recovery(
    input: &RecoveryInput<'_>,
    params: &RecoveryParams,
) -> Result<RecoveryPlan, RecoveryError> {
    let prep = prepare(input, params)?;
    if params.assigner != Assigner::Bottleneck {
        return merge_with(
            input,
            params,
            &prep,
            params.assigner,
            &Stop::on_two_cores(),
            Ahead::default(),
        )?
        .ok_or(RecoveryError::Cancelled);
    }
    // The greedy merge runs on the other core while the bottleneck one does, and is
    // cancelled as soon as the bottleneck plan turns out not to need it. Its first tables
    // (nearest drones arrive later: usually the longer window of the two) are made
    // first, on both cores.
    let (keep, idle, slots) = greedy_first_tables(input, params, &prep, 2)
        .map_or((None, None, None), |FirstTables { keep, idle, slots }| {
            (Some(Arc::new(keep)), Some(idle), Some(slots))
        });
    let stop = Stop::default();
    let (plan, greedy) = std::thread::scope(|s| {
        let ahead = Ahead {
            keep: keep.clone(),
            idle,
            slots,
        };
        let greedy = s.spawn(|| merge_with(input, params, &prep, Assigner::Greedy, &stop, ahead));
        // The drones that keep flying are the same for both merges: the bottleneck one
        // asks the greedy one's table too (its window is usually the shorter).
        let ahead = Ahead {
            keep,
            ..Ahead::default()
        };
        let plan = merge_with(
            input,
            params,
            &prep,
            Assigner::Bottleneck,
            &Stop::default(),
            ahead,
        );
        match &plan {
            // Told the plan to beat, the greedy merge stops before its final check when it
            // can no longer end better.
            Ok(Some(p)) if greedy_may_win(&p.metrics) => {
                let _ = stop.beat.set((p.metrics.filled, p.metrics.recovery_s));
                // This core is free now: the greedy merge takes its pairs two at a time.
                stop.second_core.store(true, Ordering::Relaxed);
            }
            _ => stop.cancel.store(true, Ordering::Relaxed),
        }
        (plan, greedy.join())
    });
    let plan = plan?.ok_or(RecoveryError::Cancelled)?;
    let m = &plan.metrics;
    if !greedy_may_win(m) {
        return Ok(plan);
    }
    let Some(greedy) = greedy.map_err(|_| RecoveryError::Worker)?? else {
        return Ok(plan);
    };
    let better = greedy.collision.is_ok()
        && fills_more_or_sooner(
            greedy.metrics.filled,
            greedy.metrics.recovery_s,
            (m.filled, m.recovery_s),
        );
    if !better {
        return Ok(plan);
    }
    tracing::debug!(
        bottleneck_s = m.recovery_s,
        greedy_s = greedy.metrics.recovery_s,
        "merged greedy plan kept"
    );
    let mut out = greedy;
    out.assigner = Assigner::Bottleneck;
    out.metrics.assigned = m.assigned;
    out.metrics.assigned_recovery_s = m.assigned_recovery_s;
    out.metrics.greedy_fallback = true;
    Ok(out)
}

/// Whether the greedy assignment's merge may end better than the bottleneck plan with
/// metrics `m`. Not when the merge filled every vacancy the assignment did (the most any
/// assignment fills) no later than the assignment's bottleneck: a greedy plan fills at
/// most as many, from pairs of the same table, each arriving no earlier than its cost, so
/// its last arrival is no earlier than the smallest bottleneck of so many pairs.
fn greedy_may_win(m: &RecoveryMetrics) -> bool {
    m.filled < m.assigned || m.recovery_s > m.assigned_recovery_s + 1e-9
}

/// What every assigner's merge starts from: the vacancies' slots, every (vacancy, hidden
/// drone) leg, the parked drones' idle plans and the cost table.
struct Prepared<'a> {
    slots: Vec<&'a Trajectory>,
    legs: Vec<Vec<Leg<'a>>>,
    idles: Vec<Trajectory>,
    idle_conflict: Vec<Option<PlanConflict>>,
    /// The vacancies each parked drone's idle plan stays in the way of ([`Idles::closes`]).
    closes: Vec<Vec<usize>>,
    /// The hidden drones whose idle plans may meet a vacant slot after the inherited
    /// steps: the parked drones [`choose_idles`] found no clear plan for. Every other idle
    /// plan keeps clear of every slot (a spare flies its own show trajectory; a parked
    /// drone's plan was checked against the slots to the show's end), so a slot is asked
    /// against these drones only.
    meets_slots: Vec<usize>,
    table: CostTable,
    /// The obstacles' table ([`RecoveryInput::obstacles`]).
    obstacles: Reservations,
}

/// Checks the input and builds what both assigners share.
fn prepare<'a>(input: &RecoveryInput<'a>, params: &RecoveryParams) -> Result<Prepared<'a>, RecoveryError> {
    check_input(input)?;
    let show = input.show;
    let dt = show.dt();
    let start = input.start;
    let slots: Vec<&'a Trajectory> = input
        .vacancies
        .iter()
        .map(|&id| {
            show.drone(id)
                .map(|d| &d.trajectory)
                .ok_or(RecoveryError::UnknownSlot(id))
        })
        .collect::<Result<_, _>>()?;
    let max_transit = (params.max_transit_s.max(0.0) / dt).round() as u32;
    let legs: Vec<Vec<Leg<'a>>> = slots
        .iter()
        .map(|&slot| {
            input
                .hidden
                .iter()
                .map(|h| Leg {
                    p: h.p,
                    v: h.v,
                    slot,
                    start,
                })
                .collect()
        })
        .collect();
    let clock = std::time::Instant::now();
    // A slot that a fallen drone still in the air may cross is joined only after that.
    let obstacles = input.obstacle_table();
    let nobody = DroneId(u32::MAX);
    let not_before: Vec<u32> = slots
        .iter()
        .map(|slot| {
            let end = input.obstacles_end().unwrap_or(start).min(slot.end_step());
            (start..=end)
                .rev()
                .find(|&s| {
                    slot.at(s).is_some_and(|a| {
                        let b = slot.at(s + 1).unwrap_or(a);
                        obstacles.conflicts(nobody, s, &a, &b).is_some()
                    })
                })
                .map_or(start, |s| s + 1)
        })
        .collect();
    tracing::debug!(
        obstacles = input.obstacles.len(),
        obstacles_end = ?input.obstacles_end(),
        crossed = not_before.iter().filter(|&&s| s > start).count(),
        latest_clear = ?not_before.iter().max(),
        "slots crossed by fallen drones still in the air"
    );
    // The parked drones' idle plans on one core first, while the cost table starts on
    // the other.
    let (table, idles) = cost_table_and(input, &legs, &not_before, max_transit, || {
        let idles = choose_idles(input, &slots);
        tracing::debug!(
            ms = clock.elapsed().as_secs_f64() * 1e3,
            "idle plans of the parked drones"
        );
        idles
    })?;
    let Idles {
        plans: idles,
        unresolved: idle_conflict,
        closes,
    } = idles?;
    tracing::debug!(ms = clock.elapsed().as_secs_f64() * 1e3, "cost table");
    let meets_slots = (0..input.hidden.len())
        .filter(|&c| input.hidden[c].parked && (idle_conflict[c].is_some() || !closes[c].is_empty()))
        .collect();
    Ok(Prepared {
        slots,
        legs,
        idles,
        idle_conflict,
        closes,
        meets_slots,
        table,
        obstacles,
    })
}

/// The greedy-nearest assignment's measure: how far a hidden drone is from a slot at the
/// start.
fn distance_of<'a>(
    input: &'a RecoveryInput<'_>,
    slots: &'a [&Trajectory],
) -> impl Fn(usize, usize) -> f64 + 'a {
    move |r, c| (input.hidden[c].p - slots[r].at_clamped(input.start)).norm()
}

/// The last step of a transit window: the latest rendezvous accepted so far or of the
/// pairs still to merge (`pairs_latest`, plus the re-timing budget `retime`), at least to
/// the end of the hazards.
fn window_end_of(
    input: &RecoveryInput<'_>,
    pairs_latest: Option<u32>,
    accepted_latest: Option<u32>,
    retime: u32,
) -> u32 {
    let start = input.start;
    accepted_latest
        .unwrap_or(start)
        .max(pairs_latest.unwrap_or(start).saturating_add(retime))
        .saturating_add(1)
        .max(input.hazards_window_end())
}

/// The tables a merge's first round builds (drones that keep flying, idle hidden drones),
/// made ahead.
struct FirstTables {
    keep: (u32, Reservations),
    idle: (u32, Reservations),
    slots: (u32, Reservations),
}

/// The greedy merge's first-round tables, made before the merges start (side by side on
/// two threads when `threads` ≥ 2): the same tables the merge would build (the same
/// window, the same segments in the same order), where the merge itself would build them
/// on its one thread while the bottleneck merge runs on the other core.
fn greedy_first_tables(
    input: &RecoveryInput<'_>,
    params: &RecoveryParams,
    prep: &Prepared<'_>,
    threads: usize,
) -> Option<FirstTables> {
    let start = input.start;
    let t = &prep.table;
    let mut pairs = assign::greedy(t, distance_of(input, &prep.slots));
    give_stuck_a_slot(t, &mut pairs, |c| prep.idle_conflict[c].is_some());
    if pairs.is_empty() {
        return None;
    }
    let retime = params.retime_steps(input.show.dt());
    let end = window_end_of(input, assign::latest(t, &pairs), None, retime);
    let build = |plans: Vec<(DroneId, &Trajectory)>| {
        let mut table = Reservations::for_plans(input.grid, &input.body);
        table.reserve_many(&plans, start, end, 1);
        table.seal();
        (end, table)
    };
    let idle_plans = || {
        input
            .hidden
            .iter()
            .zip(&prep.idles)
            .map(|(h, t)| (h.id, t))
            .collect()
    };
    // Side by side, the keep table on this thread and the idle and slot tables on the
    // other: filling and indexing a table is bound by memory (writing fresh pages), and
    // splitting each table's steps over both threads instead built seed 3's keep and idle
    // tables (450 and 150 drones × 458 steps) in 8.2 ms against 5.5 ms (`showguard bench
    // recovery`, fastest of 24 plans each).
    let others = || (build(idle_plans()), build(slot_owners(&prep.slots).collect()));
    let (keep, (idle, slots)) = if threads >= 2 {
        std::thread::scope(|s| {
            let others = s.spawn(others);
            let keep = build(input.keep_reserved().collect());
            let others = others.join().unwrap_or_else(|e| std::panic::resume_unwind(e));
            (keep, others)
        })
    } else {
        (build(input.keep_reserved().collect()), others())
    };
    Some(FirstTables { keep, idle, slots })
}

/// The tables a merge starts from instead of building them (see [`FirstTables`]).
#[derive(Default)]
struct Ahead {
    /// The drones that keep flying (with the last step they cover), read by both merges
    /// at once: a merge whose window outgrows it grows it, in place once the other merge
    /// is done with it, in a copy of its own before.
    keep: Option<Arc<(u32, Reservations)>>,
    /// The idle hidden drones, the merge's own (it sets the drones to pass over).
    idle: Option<(u32, Reservations)>,
    /// The vacant slots ([`slot_owners`]), the merge's own (it sets their roles).
    slots: Option<(u32, Reservations)>,
}

/// Whether a plan that fills `filled` vacancies with its full recovery at `recovery_s`
/// is better than one with `than` = (filled, full recovery s): more vacancies filled, or
/// as many sooner.
///
/// It also tells whether a merge whose rounds accepted `filled` assignments, the latest
/// `recovery_s` after `t_end`, may still end better than `than`: its final check only
/// takes assignments away, so it ends with at most as many, and with as many (none taken
/// away) its full recovery is that latest rendezvous.
fn fills_more_or_sooner(filled: usize, recovery_s: f64, than: (usize, f64)) -> bool {
    filled > than.0 || (filled == than.0 && recovery_s < than.1 - 1e-9)
}

/// Seconds from `t_end` to `step` (0 before it).
fn since_end(input: &RecoveryInput<'_>, step: u32) -> f64 {
    f64::from(step.saturating_sub(input.t_end)) * input.show.dt()
}

/// What stops a merge another thread runs (the default: nothing).
#[derive(Debug, Default)]
struct Stop {
    /// Set: the merge stops at its next candidate.
    cancel: AtomicBool,
    /// A plan's (filled, full recovery s): once the rounds are done, the merge stops when
    /// it cannot end better than it (see [`fills_more_or_sooner`]).
    beat: OnceLock<(usize, f64)>,
    /// Set: a second core is free, and the merge takes its pairs two at a time (see
    /// [`merge_pairs`]).
    second_core: AtomicBool,
}

impl Stop {
    /// Nothing stops the merge, and it has two cores.
    fn on_two_cores() -> Self {
        let stop = Self::default();
        stop.second_core.store(true, Ordering::Relaxed);
        stop
    }
}

/// Assigns with `assigner` and merges the transits; `None` when `stop` stopped it.
fn merge_with(
    input: &RecoveryInput<'_>,
    params: &RecoveryParams,
    prep: &Prepared<'_>,
    assigner: Assigner,
    stop: &Stop,
    ahead: Ahead,
) -> Result<Option<RecoveryPlan>, RecoveryError> {
    let start = input.start;
    let retime = params.retime_steps(input.show.dt());
    let Prepared {
        slots,
        legs,
        idles,
        idle_conflict,
        closes,
        meets_slots,
        table,
        obstacles,
    } = prep;
    let mut table = table.clone();
    let clock = std::time::Instant::now();
    let (rows, cols) = (table.rows, table.cols);
    let distance = distance_of(input, slots);
    let assign = |t: &CostTable| match assigner {
        Assigner::Bottleneck => assign::bottleneck(t),
        Assigner::Greedy => assign::greedy(t, &distance),
        Assigner::Off => Vec::new(),
    };
    let mut accepted: Vec<Candidate> = Vec::new();
    let mut first_assignment: Option<(usize, Option<u32>)> = None;
    let mut rounds = 0u32;
    // Every drone that keeps flying, over the transit window (grown with it).
    let mut keep_table = ahead.keep;
    let mut idle_table = ahead.idle;
    // Every vacant slot, reserved under its row as role (see `slot_roles`), grown with
    // the window.
    let mut slots_table = ahead.slots;
    // The transits earlier recoveries sent and those of the plans accepted so far, up to
    // their rendezvous.
    let mut fixed_table: Option<(u32, Reservations)> = None;
    // Per vacancy, the hidden drones whose idle plans met the plan that had it when its
    // slot was given back (`release_blocked`).
    let mut blockers: Vec<Vec<usize>> = vec![Vec::new(); rows];
    // The idle plans that may meet a slot ([`Prepared::meets_slots`]), grown with the window.
    let mut slot_idle_table: Option<(u32, Reservations)> = None;
    // An assigned drone is checked against the obstacles until the last one is down, and
    // against the transits earlier recoveries sent until they are on their slots (the
    // window reaches `RecoveryInput::hazards_window_end`).
    while rounds < params.max_rounds.max(1) {
        rounds += 1;
        let round_clock = std::time::Instant::now();
        // The vacancies and drones still free.
        let mut t = table.clone();
        for a in &accepted {
            for c in 0..cols {
                t.forbid(a.row, c);
            }
            for r in 0..rows {
                t.forbid(r, a.col);
            }
        }
        let mut pairs = assign(&t);
        if first_assignment.is_none() {
            first_assignment = Some((pairs.len(), assign::latest(&t, &pairs)));
        }
        if assigner != Assigner::Off {
            give_stuck_a_slot(&t, &mut pairs, |c| idle_conflict[c].is_some());
        }
        if pairs.is_empty() {
            break;
        }
        let busy: HashSet<usize> = accepted
            .iter()
            .map(|a| a.col)
            .chain(pairs.iter().map(|p| p.1))
            .collect();
        // The window in which transits fly.
        let window_end = window_end_of(
            input,
            assign::latest(&t, &pairs),
            accepted.iter().map(|a| a.rendezvous).max(),
            retime,
        );
        if rounds == 1 {
            // A table made ahead for another window: made here instead.
            for table in [&mut idle_table, &mut slots_table] {
                if table.as_ref().is_some_and(|(end, _)| *end > window_end) {
                    *table = None;
                }
            }
        }
        match &mut keep_table {
            Some(shared) if shared.0 < window_end => {
                extend(Arc::make_mut(shared), input.keep_reserved(), window_end);
            }
            Some(_) => {}
            None => {
                let table = filled(
                    Reservations::for_plans(input.grid, &input.body),
                    input.keep_reserved(),
                    start,
                    window_end,
                );
                keep_table = Some(Arc::new((window_end, table)));
            }
        }
        let Some(keep) = keep_table.as_deref().map(|(_, k)| k) else {
            break;
        };
        // Every hidden drone's idle plan, built once (grown with the window) and asked
        // with this round's busy drones passed over; the same for the idle plans that may
        // meet a slot.
        let busy_ids = || busy.iter().map(|&c| input.hidden[c].id);
        let idle = grow(
            &mut idle_table,
            || keep.empty_like(),
            input.hidden.iter().zip(idles).map(|(h, t)| (h.id, t)),
            start,
            window_end,
        );
        idle.set_ignored(busy_ids());
        let idle = &*idle;
        let slot_idle = grow(
            &mut slot_idle_table,
            || keep.empty_like(),
            meets_slots.iter().map(|&c| (input.hidden[c].id, &idles[c])),
            start,
            window_end,
        );
        slot_idle.set_ignored(busy_ids());
        let slot_idle = &*slot_idle;
        grow_transits(
            &mut fixed_table,
            || keep.empty_like(),
            input
                .commanded_transits
                .iter()
                .map(|(d, t)| (*d, t, u32::MAX))
                .chain(
                    accepted
                        .iter()
                        .map(|a| (input.hidden[a.col].id, &a.trajectory, a.rendezvous)),
                ),
            start,
            window_end,
            pairs.len(),
        );
        let Some((_, fixed)) = fixed_table.as_mut() else {
            break;
        };
        // The slots accepted so far from their rendezvous, and the slots still to be
        // joined from their earliest rendezvous.
        let slots_now = grow(
            &mut slots_table,
            || keep.empty_like(),
            slot_owners(slots),
            start,
            window_end,
        );
        slots_now.set_roles(slot_roles(
            input,
            rows,
            &accepted,
            pairs
                .iter()
                .filter_map(|&(r, c)| t.get(r, c).map(|x| (r, c, x.step))),
        ));
        let slots_now = &*slots_now;
        let tables_ms = round_clock.elapsed().as_secs_f64() * 1e3;
        // Latest rendezvous first: the bottleneck keeps its slot time.
        let mut order: Vec<(usize, usize, u32)> = pairs
            .iter()
            .filter_map(|&(r, c)| t.get(r, c).map(|x| (r, c, x.step)))
            .collect();
        order.sort_by(|a, b| b.2.cmp(&a.2).then(a.0.cmp(&b.0)));
        let mut failed = 0usize;
        let in_the_way = in_the_way_of(input, idles, &blockers, &pairs, keep, window_end);
        let nobody_in_the_way = keep.empty_like();
        let merge = |(r, c, earliest): (usize, usize, u32), fixed: &Reservations| {
            let way = in_the_way.get(&r).unwrap_or(&nobody_in_the_way);
            let tables = [idle, way, fixed, obstacles, slots_now, keep];
            let slot_only = [slot_idle, way, fixed, obstacles];
            merge_one(
                input,
                &legs[r][c],
                slots[r],
                input.hidden[c].id,
                earliest,
                retime,
                window_end,
                &tables,
                &slot_only,
                &input.hidden[c].idle,
            )
        };
        let outcome = merge_pairs(
            &order,
            fixed,
            stop,
            merge,
            |(r, c, earliest), found, fixed| {
                let me = input.hidden[c].id;
                match found {
                    Some((rendezvous, transit, trajectory)) => {
                        reserve(fixed, me, &trajectory, start, window_end.min(rendezvous));
                        fixed.seal();
                        accepted.push(Candidate {
                            row: r,
                            col: c,
                            rendezvous,
                            earliest,
                            transit,
                            trajectory,
                        });
                    }
                    None => {
                        tracing::debug!(assigner = assigner.name(), slot = %input.vacancies[r], hidden = %me, "no conflict-free transit; pair forbidden");
                        table.forbid(r, c);
                        failed += 1;
                    }
                }
            },
            |(_, c, _), ahead, accepted_plan| {
                let probe = probe_table(keep, accepted_plan, start, window_end.saturating_add(1));
                still_found(
                    input,
                    &probe,
                    (input.hidden[c].id, &input.hidden[c].idle),
                    ahead,
                    window_end,
                )
            },
        )?;
        if outcome.is_none() {
            return Ok(None);
        }
        tracing::debug!(
            assigner = assigner.name(),
            round = rounds,
            pairs = pairs.len(),
            failed,
            window = window_end - start,
            tables_ms,
            ms = round_clock.elapsed().as_secs_f64() * 1e3,
            "merge round"
        );
        if failed > 0 {
            let waiting: Vec<usize> = pairs
                .iter()
                .map(|&(_, c)| c)
                .filter(|&c| accepted.iter().all(|a| a.col != c))
                .collect();
            let released = match (fixed_table.as_mut(), slots_table.as_mut()) {
                (Some((_, fixed)), Some((_, slots_now))) => {
                    slots_now.set_roles(slot_roles(input, rows, &accepted, std::iter::empty()));
                    release_blocked(
                        input,
                        idles,
                        &mut accepted,
                        waiting,
                        [fixed, slots_now],
                        window_end,
                        &mut blockers,
                    )
                }
                _ => 0,
            };
            if released > 0 {
                fixed_table = None;
            }
            failed += released;
        }
        if failed == 0 {
            break;
        }
    }
    tracing::debug!(
        ms = clock.elapsed().as_secs_f64() * 1e3,
        rounds,
        "assigned and merged"
    );
    let latest = || {
        accepted
            .iter()
            .map(|a| since_end(input, a.rendezvous))
            .fold(0.0, f64::max)
    };
    if let Some(&b) = stop.beat.get()
        && !fills_more_or_sooner(accepted.len(), latest(), b)
    {
        tracing::debug!(
            accepted = accepted.len(),
            beat = ?b,
            "{} merge stopped before its final check: it cannot end better",
            assigner.name()
        );
        return Ok(None);
    }
    let keep = keep_table.as_deref();
    let mut collision;
    loop {
        // A parked drone left idle in the way of vacant slots keeps them vacant: a drone given
        // one of them goes idle instead (and may leave slots vacant in turn).
        loop {
            let idle_in_way: HashSet<usize> = (0..cols)
                .filter(|&c| !closes[c].is_empty() && accepted.iter().all(|a| a.col != c))
                .flat_map(|c| closes[c].iter().copied())
                .collect();
            let before = accepted.len();
            accepted.retain(|a| {
                let keep = !idle_in_way.contains(&a.row);
                if !keep {
                    tracing::debug!(slot = %input.vacancies[a.row], hidden = %input.hidden[a.col].id, "slot given back: a parked drone left idle stays in its way");
                }
                keep
            });
            if accepted.len() == before {
                break;
            }
        }
        // Final check; an assignment still in conflict (with a drone that fell back to
        // idle) is dropped and its drone goes idle, until none is left in conflict. A
        // parked drone gone idle that way may be in the way of slots others took: again.
        let checked = accepted.len();
        collision = verify(input, idles, &accepted, keep, obstacles);
        while let Err((conflict, culprit)) = &collision {
            let Some(i) = culprit.and_then(|d| accepted.iter().position(|a| input.hidden[a.col].id == d))
            else {
                tracing::warn!("recovery formation not collision-free: {conflict}");
                break;
            };
            let a = accepted.remove(i);
            tracing::debug!(slot = %input.vacancies[a.row], "assignment dropped in the final check: {conflict}");
            collision = verify(input, idles, &accepted, keep, obstacles);
        }
        if accepted.len() == checked {
            break;
        }
    }
    let taken: HashSet<usize> = accepted.iter().map(|a| a.col).collect();
    for (c, rows) in closes
        .iter()
        .enumerate()
        .filter(|(c, r)| !r.is_empty() && !taken.contains(c))
    {
        tracing::info!(
            drone = %input.hidden[c].id,
            slots = ?rows.iter().map(|&r| input.vacancies[r]).collect::<Vec<_>>(),
            "a parked drone with no way clear of the show stays in the way of vacant slots: they stay vacant"
        );
    }
    let inherited = collision.clone().unwrap_or_default();
    if !inherited.is_empty() {
        tracing::warn!(
            n = inherited.len(),
            "conflicts at the plan's start between drones no plan can move in time: {}",
            inherited[0]
        );
    }
    if collision.is_ok()
        && let Some(c) = idle_conflict
            .iter()
            .enumerate()
            .find_map(|(c, x)| x.as_ref().filter(|_| !taken.contains(&c) && closes[c].is_empty()))
    {
        // A vacant slot's path: a pair of drones once the slot is taken over.
        let c = match *c {
            PlanConflict::OnVacantSlot { drone, slot, tile } => accepted
                .iter()
                .find(|a| input.vacancies[a.row] == slot)
                .map_or(c.clone(), |a| PlanConflict::Collision {
                    a: input.hidden[a.col].id,
                    b: drone,
                    tile,
                }),
            _ => c.clone(),
        };
        tracing::warn!("an idle parked drone meets a show trajectory: {c}");
        collision = Err((c, None));
    }
    let collision = collision.map(|_| ()).map_err(|(c, _)| c);
    tracing::debug!(ms = clock.elapsed().as_secs_f64() * 1e3, "verified");
    let first = first_assignment.unwrap_or((0, None));
    let idle_moves: Vec<DronePlan> = input
        .hidden
        .iter()
        .zip(idles.iter())
        .enumerate()
        .filter(|(c, (h, idle))| !taken.contains(c) && h.idle != **idle)
        .map(|(_, (h, idle))| DronePlan {
            drone: h.id,
            trajectory: idle.clone(),
        })
        .collect();
    let mut plan = finish(input, assigner, accepted, first, rounds, collision);
    plan.idle_moves = idle_moves;
    plan.inherited = inherited;
    Ok(Some(plan))
}

/// A parked drone with nowhere to wait (`stuck`) and no pair in `pairs` takes the slot
/// it can reach soonest on `t`, from a drone that can wait (never with
/// [`Assigner::Off`]: no recovery fills no slot, whoever is in the way).
fn give_stuck_a_slot(t: &CostTable, pairs: &mut Vec<(usize, usize)>, stuck: impl Fn(usize) -> bool) {
    for c in (0..t.cols).filter(|&c| stuck(c)) {
        if pairs.iter().any(|p| p.1 == c) {
            continue;
        }
        let best = (0..t.rows)
            .filter(|&r| t.get(r, c).is_some())
            .filter(|&r| pairs.iter().find(|p| p.0 == r).is_none_or(|p| !stuck(p.1)))
            .min_by_key(|&r| t.get(r, c).map_or(u32::MAX, |x| x.step));
        if let Some(r) = best {
            pairs.retain(|p| p.0 != r);
            pairs.push((r, c));
        }
    }
}

/// Rejects inputs the planner cannot work with.
fn check_input(input: &RecoveryInput<'_>) -> Result<(), RecoveryError> {
    if input.start < input.t_end {
        return Err(RecoveryError::StartBeforeEnd {
            start: input.start,
            t_end: input.t_end,
        });
    }
    let mut slots = HashSet::new();
    if let Some(d) = input.vacancies.iter().find(|d| !slots.insert(**d)) {
        return Err(RecoveryError::DuplicateSlot(*d));
    }
    let mut seen = HashSet::new();
    for h in &input.hidden {
        if !seen.insert(h.id) {
            return Err(RecoveryError::DuplicateHidden(h.id));
        }
        if !(h.p.coords.iter().all(|x| x.is_finite()) && h.v.iter().all(|x| x.is_finite())) {
            return Err(RecoveryError::NotFinite(format!(
                "the state of hidden drone {}",
                h.id
            )));
        }
    }
    let l = &input.limits;
    if ![l.max_speed_xy, l.max_speed_z, l.max_accel]
        .iter()
        .all(|x| x.is_finite() && *x > 0.0)
    {
        return Err(RecoveryError::NotFinite(
            "a motion limit (or it is not positive)".into(),
        ));
    }
    Ok(())
}

/// The cost of every (vacancy, hidden) pair, on both cores, and what `other` returns, run
/// first on the second core ([`showguard_shared::par::map_on_two`]: the rows are handed
/// out one by one, so the first core does more of them meanwhile).
/// A rendezvous comes at most `max_transit` steps after the start, or after the slot's
/// `not_before` step.
fn cost_table_and<T: Send>(
    input: &RecoveryInput<'_>,
    legs: &[Vec<Leg<'_>>],
    not_before: &[u32],
    max_transit: u32,
    other: impl FnOnce() -> T + Send,
) -> Result<(CostTable, T), RecoveryError> {
    let dt = input.show.dt();
    let (rows, cols) = (legs.len(), input.hidden.len());
    let row_costs = |r: usize| -> Vec<Option<Cost>> {
        let from = not_before[r].max(input.start);
        let last = from.saturating_add(max_transit);
        let Some(slot) = legs[r].first().map(|l| l.slot) else {
            return Vec::new();
        };
        let speed = SlotSpeed::of(slot, from, last, dt);
        legs[r]
            .iter()
            .map(|leg| {
                leg.earliest(not_before[r], last, dt, &input.limits, input.grid, &speed)
                    .map(|(step, travel)| Cost { step, travel })
            })
            .collect()
    };
    let (per_row, t) =
        showguard_shared::par::map_on_two(rows, row_costs, other).map_err(|_| RecoveryError::Worker)?;
    let table = CostTable {
        rows,
        cols,
        cells: per_row.into_iter().flatten().collect(),
    };
    Ok((table, t))
}

/// Finds a conflict-free transit of `me` to its slot: the earliest rendezvous, later ones
/// up to `retime` steps, then detours through waypoints. `tables` are the merge's
/// (`[idle, in the way, fixed, obstacles, slots, keep]`, see [`SLOT_TABLES`]); `slot_only`
/// = `[slot idle, in the way, fixed, obstacles]` with only the motion that may meet a show
/// slot past the inherited steps: the idle plans of [`Prepared::meets_slots`], the idle
/// plans in this vacancy's way ([`in_the_way_of`]), the fixed transits up to their
/// rendezvous (an accepted drone flies its own slot from there, a show trajectory too),
/// the obstacles.
#[allow(clippy::too_many_arguments)]
fn merge_one(
    input: &RecoveryInput<'_>,
    leg: &Leg<'_>,
    slot: &Trajectory,
    me: DroneId,
    earliest: u32,
    retime: u32,
    window_end: u32,
    tables: &[&Reservations],
    slot_only: &[&Reservations],
    default: &Trajectory,
) -> Result<Option<(u32, Transit, Trajectory)>, RecoveryError> {
    let dt = input.show.dt();
    // Whether the drone's motion without a transit (hovering where it is parked, or its
    // own show path) meets someone during step `s`: only there is a transit forgiven a
    // conflict near the start.
    let default_meets = |s: u32| conflict_at(tables, me, default, s).is_some();
    let lim = &input.limits;
    let last = earliest.saturating_add(retime).min(slot.end_step());
    // The transit against every table; from the rendezvous on the drone flies a show slot,
    // which keeps apart from the other show trajectories by construction, so only the
    // tables of non-show motion (`tables[..SLOT_TABLES]`: idle hidden drones and fixed
    // transits; `slot_only` past the inherited steps) are asked there. The final check
    // asks every table anyway.
    let start = input.start;
    let stage = input.grid.stage();
    let slot_tables = &tables[..SLOT_TABLES.min(tables.len())];
    // From its rendezvous `r` on, every candidate flies the slot itself, so the slot's
    // conflicts with those tables are the same for every transit: found once here (in
    // `slot_only`, which holds every one of them past the inherited steps), and a
    // rendezvous that leaves one of them ahead is not even tried. Near the start the
    // inherited conflicts are forgiven (`new_conflict`), so those rendezvous are
    // checked candidate by candidate as before.
    let latest_r = last
        .saturating_add(DEPARTURE_WAITS.iter().copied().max().unwrap_or(0))
        .min(slot.end_step())
        .max(last);
    // Found lazily, from `earliest` on and only as far as a query needs: the conflicts
    // found so far, in step order, and the first step not asked yet.
    let slot_end = window_end.max(latest_r + 1);
    let slot_conflicts: RefCell<(Vec<(u32, DroneId)>, u32)> = RefCell::new((Vec::new(), earliest));
    let cached = |r: u32| r > start.saturating_add(INHERITED_STEPS);
    let slot_blocked = |r: u32| -> Option<(u32, DroneId)> {
        let end = window_end.max(r + 1);
        let mut memo = slot_conflicts.borrow_mut();
        let (found, next) = &mut *memo;
        if let Some(&x) = found.iter().find(|&&(s, _)| s >= r && s <= end) {
            return Some(x);
        }
        while *next <= end.min(slot_end) {
            let s = *next;
            *next += 1;
            if let Some(o) = conflict_at(slot_only, me, slot, s) {
                found.push((s, o));
                if s >= r {
                    return Some((s, o));
                }
            }
        }
        None
    };
    // Where the last candidate met someone, and its rendezvous: the next one, flown a step
    // later or through another waypoint, usually meets the same drone at the same share
    // of its transit.
    let hint: Cell<Option<(u32, u32)>> = Cell::new(None);
    let hint_for = |r: u32| {
        hint.get().map(|(step, was)| {
            if step >= was || was <= start {
                return step;
            }
            let share = f64::from(step - start) / f64::from(was - start);
            start + (share * f64::from(r - start)).round() as u32
        })
    };
    // The table of the last conflict found past the ordered steps (see `new_conflict`).
    let lead = Cell::new(0usize);
    // With lag traces, the slot's first steps are asked against every table too: a drone
    // that joins its slot on the show's nominal position while its neighbours lag behind
    // theirs (a fast stretch into the wind) meets them where they really are, until it
    // lags as they do.
    let settle = if input.lag_traces.is_empty() {
        0
    } else {
        (LAG_SETTLE_S / dt).round() as u32
    };
    let conflict = |probe: &PlanProbe<'_>, r: u32| {
        let at = |s: u32| probe.at(s);
        let found = new_conflict(
            tables,
            me,
            &at,
            (start, (r + settle).min(window_end.max(r)).saturating_sub(1)),
            start,
            hint_for(r),
            &lead,
            &default_meets,
        )
        .or_else(|| {
            if cached(r) {
                slot_blocked(r)
            } else {
                new_conflict(
                    slot_tables,
                    me,
                    &at,
                    (r, window_end.max(r + 1)),
                    start,
                    None,
                    &lead,
                    &default_meets,
                )
            }
        })
        .or_else(|| {
            // The transit's samples must stay in the stage: the Hermite pieces are checked
            // at a few points only, and one that comes down onto a slot near the ground can
            // dip a millimetre below it between them (reported as the drone meeting
            // itself). Asked last: a candidate that meets someone is rejected either way.
            let i = probe.transit_samples().position(|p| !stage.contains(&p))?;
            Some((start + i as u32, me))
        });
        if let Some((step, _)) = found {
            hint.set(Some((step, r)));
        }
        found
    };
    // Whether no candidate with rendezvous `r` can be conflict-free.
    let hopeless = |r: u32| cached(r) && slot_blocked(r).is_some();
    let try_transit = |r: u32, tr: Transit| -> Result<Option<(u32, Transit, Trajectory)>, RecoveryError> {
        let probe = PlanProbe::new(&tr, start, r, slot, dt);
        if let Some((step, other)) = conflict(&probe, r) {
            tracing::trace!(drone = %me, r, step, other = %other, "transit conflict");
            return Ok(None);
        }
        let traj = probe.assemble(me)?;
        Ok(Some((r, tr, traj)))
    };
    // Detours: through a point beside, above or below the straight line's midpoint.
    let offsets = [
        Vector3::new(0.0, 0.0, 3.0),
        Vector3::new(0.0, 0.0, -3.0),
        Vector3::new(0.0, 4.0, 0.0),
        Vector3::new(0.0, -4.0, 0.0),
        Vector3::new(4.0, 0.0, 0.0),
        Vector3::new(-4.0, 0.0, 0.0),
        Vector3::new(0.0, 0.0, 6.0),
        Vector3::new(0.0, 0.0, -6.0),
        Vector3::new(6.0, 6.0, 0.0),
        Vector3::new(-6.0, 6.0, 0.0),
    ];
    for r in earliest..=last {
        if hopeless(r) {
            continue;
        }
        if let Some(tr) = leg.direct(r, dt, lim, input.grid)
            && let Some(found) = try_transit(r, tr)?
        {
            return Ok(Some(found));
        }
        // Detours at the earliest rendezvous, half-way through the re-timing budget and at
        // its end only (each is ten candidates).
        if r != earliest && r != last && r != earliest + (last - earliest) / 2 {
            continue;
        }
        let (q, _) = leg.target(r, dt);
        let mid = leg.p + (q - leg.p) * 0.5;
        for off in &offsets {
            if let Some(tr) = leg.via(r, mid + off, dt, lim, input.grid)
                && let Some(found) = try_transit(r, tr)?
            {
                return Ok(Some(found));
            }
        }
    }
    // A drone at rest whose every way out meets someone passing by waits for them to pass:
    // it hovers for a while, then flies the direct transit (at the earliest rendezvous
    // that wait allows, and within the re-timing budget after it).
    if leg.v.norm() <= REST_SPEED {
        for wait in DEPARTURE_WAITS {
            let late = Leg {
                start: start + wait,
                ..*leg
            };
            let first = earliest + wait;
            let latest = (last + wait).min(slot.end_step());
            for r in [first, first + (latest.saturating_sub(first)) / 2, latest] {
                if r > latest || hopeless(r) {
                    continue;
                }
                if let Some(tr) = late.direct(r, dt, lim, input.grid)
                    && let Some(found) = try_transit(r, Transit::after_hold(leg.p, f64::from(wait) * dt, tr))?
                {
                    return Ok(Some(found));
                }
            }
        }
    }
    Ok(None)
}

/// How many steps before hovering would meet someone a parked drone with no clear move
/// at once tries to leave (see [`choose_idles`]), in the order tried.
const LATE_DEPARTURES: [u32; 4] = [10, 30, 80, 160];

/// The targets (the fixed moves, then the rest spots nearest first) tried at each late
/// departure.
const MAX_LATE_TARGETS: usize = 46;

/// A hidden drone slower than this (m/s) can hover where it is before it leaves.
const REST_SPEED: f64 = 0.05;

/// The waits (steps) a drone at rest tries before it leaves, when leaving at once meets
/// someone.
const DEPARTURE_WAITS: [u32; 3] = [5, 10, 20];

/// The stand-in owner of vacancy `r`'s slot in [`choose_idles`]' index: a parked drone's
/// own slot bears its own id, yet it must keep clear of it too (another drone may take
/// the slot over).
fn slot_owner(r: usize) -> DroneId {
    DroneId(u32::MAX - r as u32)
}

/// What [`choose_idles`] decided, per hidden drone.
struct Idles {
    /// The idle plan.
    plans: Vec<Trajectory>,
    /// The first conflict of a parked drone no clear choice avoids.
    unresolved: Vec<Option<PlanConflict>>,
    /// The vacancies (indices) whose slots such a drone's plan meets, when it meets no
    /// one else: they stay vacant unless the drone takes one itself.
    closes: Vec<Vec<usize>>,
}

/// The idle plan of every hidden drone: its own, except for a parked drone whose
/// hovering would meet a show trajectory (of the drones that keep flying, the idle spares
/// or any vacant slot, its own included) before the show ends; it moves out of the way
/// instead (straight down, up, to the rear or a side edge, then the rest spots of a stage
/// lattice nearest first: the first clear one, see [`rest_spots`]). When every move
/// leaving at once meets someone, it hovers on and leaves later, a while before hovering
/// would meet someone ([`LATE_DEPARTURES`]). When none is clear, the choice that meets
/// vacant slots only, the fewest of them (they are to stay vacant, [`Idles::closes`]); the
/// first conflict no clear choice avoids is reported either way. An option's first
/// conflict is the earliest over the index, the other idle plans and the undecided
/// drones' hovering (a forgiven later one never hides an earlier one).
fn choose_idles(input: &RecoveryInput<'_>, slots: &[&Trajectory]) -> Result<Idles, RecoveryError> {
    let mut idles: Vec<Trajectory> = input.hidden.iter().map(|h| h.idle.clone()).collect();
    let mut unresolved = vec![None; input.hidden.len()];
    let mut closes = vec![Vec::new(); input.hidden.len()];
    let parked: Vec<usize> = (0..input.hidden.len())
        .filter(|&c| input.hidden[c].parked)
        .collect();
    if parked.is_empty() {
        return Ok(Idles {
            plans: idles,
            unresolved,
            closes,
        });
    }
    let start = input.start;
    let end = input
        .keep_flying
        .iter()
        .map(|p| p.trajectory.end_step())
        .chain(input.hidden.iter().map(|h| h.idle.end_step()))
        .chain(slots.iter().map(|t| t.end_step()))
        .max()
        .unwrap_or(start);
    let shows = input
        .keep_reserved()
        .chain(input.hidden.iter().filter(|h| !h.parked).map(|h| (h.id, &h.idle)))
        .chain(
            (0..input.vacancies.len())
                .zip(slots)
                .map(|(r, t)| (slot_owner(r), *t)),
        );
    // Bodies as large as the merge's tables have them (planning radius), so that a move
    // chosen here passes the final check.
    let body = Body::of_radius(input.body.planning_radius() + showguard_planner::reservation::WIRE_MARGIN);
    let index = sweep::SweepIndex::new(input.grid, &body, shows, start, end);
    // The drone a stand-in id of `slot_owner` names in a report: the slot.
    let named = |d: DroneId| {
        let r = (u32::MAX - d.0) as usize;
        if r < input.vacancies.len() {
            input.vacancies[r]
        } else {
            d
        }
    };
    let mut others = sweep::SweepIndex::new(input.grid, &body, std::iter::empty(), start, end);
    // The parked drones not decided yet hover where they are: a move of one decided
    // earlier must not meet them (a drone landing onto one parked below it).
    let hovers = sweep::SweepIndex::new(
        input.grid,
        &body,
        parked
            .iter()
            .map(|&c| (input.hidden[c].id, &input.hidden[c].idle)),
        start,
        end,
    );
    let mut decided: HashSet<DroneId> = HashSet::new();
    let undecided_hover = |me: DroneId, ahead: &Trajectory, decided: &HashSet<DroneId>| {
        let mut from = ahead.start_step();
        loop {
            let rest = ahead.window(from, ahead.end_step())?;
            match hovers.first_conflict(me, &rest) {
                Some((step, other)) if decided.contains(&other) => from = step + 1,
                found => return found,
            }
        }
    };
    let dt = input.show.dt();
    let (lo, hi) = (input.grid.stage().min(), input.grid.stage().max());
    let margin = input.body.radius + 0.5;
    for &c in &parked {
        let h = &input.hidden[c];
        // Where it comes to rest: at once, or where the move it is still on ends (see
        // `RecoveryInput::with_parked_on_the_way`); any other choice leaves from there.
        let rest = h.idle.at_rest_from().clamp(start, end);
        let p = h.idle.at_clamped(rest);
        // Hover, land straight down, climb to the ceiling, back off to the stage's rear
        // edge (at its height or down at the floor), or to a side edge; when none is
        // clear, the rest spots of a lattice over the stage, nearest first.
        let rear = (hi.y - margin).max(p.y);
        let fixed = [
            Point3::new(p.x, p.y, (lo.z + margin).min(p.z)),
            Point3::new(p.x, p.y, (hi.z - margin).max(p.z)),
            Point3::new(p.x, rear, p.z),
            Point3::new(p.x, rear, (lo.z + margin).min(p.z)),
            Point3::new((lo.x + margin).min(p.x), p.y, p.z),
            Point3::new((hi.x - margin).max(p.x), p.y, p.z),
        ];
        let spacing = input.limits.parking_spacing.max(2.0 * body.radius) * REST_LATTICE_SPACINGS;
        // A move that leaves at step `depart` (≥ `rest`): the idle plan until then.
        let move_to = |to: Point3<f64>, depart: u32| -> Result<Trajectory, RecoveryError> {
            let moved = showguard_planner::straight_move(h.id, p, to, depart, end, dt, &input.limits)
                .map_err(|e| RecoveryError::Setup(e.to_string()))?;
            match h
                .idle
                .window(start, depart.saturating_sub(1))
                .filter(|_| depart > start)
            {
                None => Ok(moved),
                Some(before) => {
                    let points = before.points().iter().chain(moved.points()).copied().collect();
                    Trajectory::new(start, points)
                        .map_err(|source| RecoveryError::Trajectory { drone: h.id, source })
                }
            }
        };
        // (The lattice is built only when the fixed moves are spent.)
        let targets = || {
            let lattice = std::iter::once(()).flat_map(|()| rest_spots(&p, &lo, &hi, margin, spacing));
            fixed.into_iter().chain(lattice.take(MAX_REST_SPOTS))
        };
        let options = || std::iter::once(Ok(h.idle.clone())).chain(targets().map(|to| move_to(to, rest)));
        // Where and whom each option met first.
        let mut hits: Vec<(u32, DroneId)> = Vec::new();
        let mut pick = None;
        // Whether hovering on where it is parked meets someone during step `s`: only
        // there is a move forgiven a conflict near the start.
        let idle_meets = |s: u32| {
            h.idle.window(s, s).is_some_and(|w| {
                index.first_conflict(h.id, &w).is_some()
                    || others.first_conflict(h.id, &w).is_some()
                    || undecided_hover(h.id, &w, &decided).is_some()
            })
        };
        // Where `option` first meets someone. A conflict of a pair already in conflict at
        // the start step, while the two separate, is inherited (see
        // `RecoveryPlan::inherited`), where hovering on would meet someone too.
        let first_hit = |option: &Trajectory| {
            let mut from = start;
            let mut inherited = Inherited::new(start);
            loop {
                // The earliest of the three, each asked up to the step found before it.
                let ahead = option.window(from, option.end_step())?;
                let upto = |hit: Option<(u32, DroneId)>| match hit {
                    Some((s, _)) => ahead
                        .window(from, (s + 1).min(ahead.end_step()))
                        .map(std::borrow::Cow::Owned),
                    None => Some(std::borrow::Cow::Borrowed(&ahead)),
                };
                let earlier = |hit: Option<(u32, DroneId)>, x: Option<(u32, DroneId)>| match (hit, x) {
                    (Some((s, _)), Some((t, _))) if t < s => x,
                    (None, x) => x,
                    (hit, _) => hit,
                };
                let mut hit = index.first_conflict(h.id, &ahead);
                hit = earlier(hit, upto(hit).and_then(|w| others.first_conflict(h.id, &w)));
                hit = earlier(hit, upto(hit).and_then(|w| undecided_hover(h.id, &w, &decided)));
                let (step, other) = hit?;
                if !inherited.forgives(step, other, || idle_meets(step)) {
                    return hit;
                }
                // Forgiven: so must be everyone else it meets during that step.
                let everyone = index
                    .conflicts_at(h.id, option, step)
                    .into_iter()
                    .chain(others.conflicts_at(h.id, option, step))
                    .chain(
                        hovers
                            .conflicts_at(h.id, option, step)
                            .into_iter()
                            .filter(|d| !decided.contains(d)),
                    );
                for o in everyone.filter(|&o| o != other) {
                    if !inherited.forgives(step, o, || idle_meets(step)) {
                        return Some((step, o));
                    }
                }
                from = step + 1;
            }
        };
        for option in options() {
            let option = option?;
            match first_hit(&option) {
                None => {
                    pick = Some(option);
                    break;
                }
                Some(x) => hits.push(x),
            }
        }
        // Every move leaving at once meets someone, but hovering is clear for a while: it
        // hovers on and leaves later, shortly before hovering would meet someone (the
        // formation has moved on by then).
        if pick.is_none()
            && let Some(&(hover_hit, _)) = hits.first()
        {
            let departs = LATE_DEPARTURES
                .iter()
                .filter_map(|&lead| hover_hit.checked_sub(lead))
                .filter(|&d| d > rest);
            'late: for depart in departs {
                for to in targets().take(MAX_LATE_TARGETS) {
                    let option = move_to(to, depart)?;
                    if first_hit(&option).is_none() {
                        tracing::debug!(drone = %h.id, depart, hover_hit, "a parked drone hovers on and moves out of the way later");
                        pick = Some(option);
                        break 'late;
                    }
                }
            }
        }
        // With no clear choice: the one that meets vacant slots only, the fewest of them
        // (each then stays vacant: nobody flies it past the drone).
        if pick.is_none() {
            let mut fewest: Option<(Trajectory, Vec<usize>)> = None;
            // (An option that met a drone first meets it here too.)
            let slots_first = options()
                .zip(&hits)
                .filter(|(_, (_, other))| named(*other) != *other);
            for (option, _) in slots_first {
                let option = option?;
                // Only vacant slots may be met: no other parked drone (decided, or hovering
                // until it is) and no one flying.
                let slot = |d: DroneId| named(d) != d;
                let clear_of_parked = others.all_conflicts(h.id, &option, slot).is_some()
                    && hovers
                        .all_conflicts(h.id, &option, |d| decided.contains(&d))
                        .is_some();
                let Some(met) = clear_of_parked
                    .then(|| index.all_conflicts(h.id, &option, slot))
                    .flatten()
                else {
                    continue;
                };
                let mut slots_met: Vec<usize> = met.iter().map(|(_, d)| (u32::MAX - d.0) as usize).collect();
                slots_met.sort_unstable();
                slots_met.dedup();
                if fewest.as_ref().is_none_or(|(_, f)| slots_met.len() < f.len()) {
                    let done = slots_met.len() <= 1;
                    fewest = Some((option, slots_met));
                    if done {
                        break;
                    }
                }
            }
            match fewest {
                Some((t, slots_met)) if slots_met.is_empty() => pick = Some(t),
                Some((t, slots_met)) => {
                    tracing::debug!(
                        drone = %h.id,
                        slots = ?slots_met.iter().map(|&r| input.vacancies[r]).collect::<Vec<_>>(),
                        "a parked drone with no clear idle plan stays in the way of vacant slots only"
                    );
                    idles[c] = t;
                    closes[c] = slots_met;
                }
                None => {}
            }
        }
        match pick {
            Some(t) => idles[c] = t,
            None => {
                if let Some(&(step, other)) = hits.first() {
                    let at = h.idle.at_clamped(step);
                    unresolved[c] = Some(match input.grid.cell_of(&at) {
                        Ok(cell) if named(other) != other => PlanConflict::OnVacantSlot {
                            drone: h.id,
                            slot: named(other),
                            tile: Tile { cell, step },
                        },
                        Ok(cell) => PlanConflict::Collision {
                            a: other,
                            b: h.id,
                            tile: Tile { cell, step },
                        },
                        Err(source) => PlanConflict::OutOfStage {
                            drone: h.id,
                            step,
                            source,
                        },
                    });
                    tracing::debug!(drone = %h.id, step, other = %named(other), "a parked drone has no idle plan clear of everyone");
                }
            }
        }
        others.push(h.id, std::borrow::Cow::Owned(idles[c].clone()));
        decided.insert(h.id);
    }
    Ok(Idles {
        plans: idles,
        unresolved,
        closes,
    })
}

/// Rest spots tried for an idle parked drone once its fixed moves all meet someone, at
/// most this many.
const MAX_REST_SPOTS: usize = 160;

/// The rest-spot lattice's spacing in parking spacings (coarser than the parking
/// spacing: nearby spots see the same traffic).
const REST_LATTICE_SPACINGS: f64 = 2.0;

/// The points of a lattice of spacing `spacing` over the stage `lo..hi` (kept `margin`
/// inside it), nearest to `p` first; the floor layer (at `lo.z + margin`) is on the
/// lattice whatever the spacing.
fn rest_spots(
    p: &Point3<f64>,
    lo: &Point3<f64>,
    hi: &Point3<f64>,
    margin: f64,
    spacing: f64,
) -> Vec<Point3<f64>> {
    let axis = |a: f64, b: f64| -> Vec<f64> {
        let (a, b) = (a + margin, b - margin);
        if b < a || spacing <= 0.0 {
            return Vec::new();
        }
        let n = ((b - a) / spacing).floor() as usize;
        (0..=n).map(|i| a + i as f64 * spacing).collect()
    };
    let (xs, ys, zs) = (axis(lo.x, hi.x), axis(lo.y, hi.y), axis(lo.z, hi.z));
    let mut spots = Vec::with_capacity(xs.len() * ys.len() * zs.len());
    for &z in &zs {
        for &x in &xs {
            spots.extend(ys.iter().map(|&y| Point3::new(x, y, z)));
        }
    }
    spots.sort_by(|a, b| (a - p).norm_squared().total_cmp(&(b - p).norm_squared()));
    spots
}

/// Grows `table` (made by `new` when there is none yet) to hold `plans` over
/// `start..=window_end`: only the steps after its current end are added and indexed, so
/// the table is the one a build over the whole window would give.
fn grow<'t, 'p>(
    table: &'t mut Option<(u32, Reservations)>,
    new: impl FnOnce() -> Reservations,
    plans: impl Iterator<Item = (DroneId, &'p Trajectory)>,
    start: u32,
    window_end: u32,
) -> &'t mut Reservations {
    let grown = match table {
        Some(t) => {
            extend(t, plans, window_end);
            t
        }
        None => table.insert((window_end, filled(new(), plans, start, window_end))),
    };
    &mut grown.1
}

/// Grows a table holding `plans` up to step `end` to hold them up to `window_end` (a
/// table that covers it already stays as it is): see [`grow`].
fn extend<'p>(
    (end, table): &mut (u32, Reservations),
    plans: impl Iterator<Item = (DroneId, &'p Trajectory)>,
    window_end: u32,
) {
    if *end < window_end {
        fill(table, plans, *end + 1, window_end);
        *end = window_end;
    }
}

/// Per vacancy of the round's `pairs` (row, hidden column), the table (like `like`, over
/// `start..=window_end`) of the idle plans of its `blockers` that are busy with another
/// pair of the round. A vacancy given back because its plan met the idle plan of a drone
/// whose own transit had failed is asked against that plan again while the drone is busy
/// with another pair (the round's idle table passes over it): when that transit fails
/// too, the drone stays where its idle plan has it, and a transit merged through there
/// would only be given back once more (round after round, while the drone is paired anew
/// and fails again).
fn in_the_way_of(
    input: &RecoveryInput<'_>,
    idles: &[Trajectory],
    blockers: &[Vec<usize>],
    pairs: &[(usize, usize)],
    like: &Reservations,
    window_end: u32,
) -> HashMap<usize, Reservations> {
    let busy: HashSet<usize> = pairs.iter().map(|p| p.1).collect();
    pairs
        .iter()
        .filter_map(|&(r, c)| {
            let ws: Vec<(DroneId, &Trajectory)> = blockers[r]
                .iter()
                .filter(|&&w| w != c && busy.contains(&w))
                .map(|&w| (input.hidden[w].id, &idles[w]))
                .collect();
            (!ws.is_empty()).then(|| {
                (
                    r,
                    filled(like.empty_like(), ws.into_iter(), input.start, window_end),
                )
            })
        })
        .collect()
}

/// The vacant slots, each owned by its row (as [`Role`] index, see [`slot_roles`]).
fn slot_owners<'p>(slots: &'p [&'p Trajectory]) -> impl Iterator<Item = (DroneId, &'p Trajectory)> + 'p {
    slots.iter().enumerate().map(|(r, t)| (DroneId(r as u32), *t))
}

/// The roles of the slots' table ([`slot_owners`]) in a merge round: an accepted slot is
/// its drone's from its rendezvous on; a slot still to be joined (`pending`: row, hidden
/// column, earliest rendezvous) is the drone's it is paired with from its earliest
/// rendezvous on (where any transit of the pair joins it at the soonest); every other
/// slot is nobody's.
fn slot_roles(
    input: &RecoveryInput<'_>,
    rows: usize,
    accepted: &[Candidate],
    pending: impl Iterator<Item = (usize, usize, u32)>,
) -> Vec<Role> {
    let mut roles = vec![
        Role {
            drone: DroneId(u32::MAX),
            from: u32::MAX,
        };
        rows
    ];
    let taken = accepted.iter().map(|a| (a.row, a.col, a.rendezvous));
    for (r, c, from) in taken.chain(pending) {
        roles[r] = Role {
            drone: input.hidden[c].id,
            from,
        };
    }
    roles
}

/// [`grow`] for the table of transits: `plans` are (drone, plan, the step it flies a
/// show trajectory from; `u32::MAX` for never), each reserved up to that step. Each step
/// makes room for `room` more plans (the round's pairs), so that fixing them one by one
/// does not grow every step's buffer again.
fn grow_transits<'p>(
    table: &mut Option<(u32, Reservations)>,
    new: impl Fn() -> Reservations,
    plans: impl Iterator<Item = (DroneId, &'p Trajectory, u32)>,
    start: u32,
    window_end: u32,
    room: usize,
) {
    let from = match table {
        Some((end, _)) if *end >= window_end => None,
        Some((end, _)) => Some(*end + 1),
        None => Some(start),
    };
    let (end, transits) = table.get_or_insert_with(|| (start, new()));
    if let Some(from) = from {
        let plans: Vec<(DroneId, &Trajectory, u32)> = plans.collect();
        transits.reserve_capacity(from, window_end, plans.len());
        for &(d, t, show_from) in &plans {
            if show_from >= from {
                reserve(transits, d, t, from, window_end.min(show_from));
            }
        }
        transits.seal();
        *end = window_end;
    }
    transits.reserve_capacity(start, window_end, room);
}

/// Reserves `plans` over `from..=to` in `table` and seals it: step by step
/// ([`Reservations::reserve_many`] on this thread: each step's segments written in one
/// place), in the order reserving the plans one after the other would give.
fn fill<'p>(
    table: &mut Reservations,
    plans: impl Iterator<Item = (DroneId, &'p Trajectory)>,
    from: u32,
    to: u32,
) {
    let plans: Vec<(DroneId, &Trajectory)> = plans.collect();
    table.reserve_many(&plans, from, to, 1);
    table.seal();
}

/// `table` with `plans` reserved over `from..=to` ([`fill`]).
fn filled<'p>(
    mut table: Reservations,
    plans: impl Iterator<Item = (DroneId, &'p Trajectory)>,
    from: u32,
    to: u32,
) -> Reservations {
    fill(&mut table, plans, from, to);
    table
}

/// What [`merge_one`] finds for a pair: the rendezvous, the transit and the drone's plan.
type Found = Option<(u32, Transit, Trajectory)>;

/// The pairs sent to [`merge_pairs`]' helper thread, and what it found for them.
type Helper<P> = (mpsc::Sender<P>, mpsc::Receiver<Result<Found, RecoveryError>>);

/// Merges the pairs of `order` one after the other into `fixed` (`merge` finds a pair's
/// transit against `fixed`, `accept` takes it, adding an accepted transit to `fixed`),
/// with the same result as merging them one by one in that order; `None` when `stop`
/// cancelled it.
///
/// While [`Stop::second_core`] is set the pairs go two at a time: the second is merged by
/// a helper thread (started once, fed over a channel: starting a thread costs about a
/// tenth of a millisecond here, as much as a pair's merge) against `fixed` as it was
/// before the first, and its result is kept when the first found nothing (`fixed` did
/// not change) or when the first's plan changes nothing the second's search depends on
/// (`unchanged(second, its result, the first's plan)`); otherwise the second is merged
/// again.
fn merge_pairs<P: Copy + Send + Sync>(
    order: &[P],
    fixed: &mut Reservations,
    stop: &Stop,
    merge: impl Fn(P, &Reservations) -> Result<Found, RecoveryError> + Sync,
    mut accept: impl FnMut(P, Found, &mut Reservations),
    unchanged: impl Fn(P, &Found, &Trajectory) -> bool,
) -> Result<Option<()>, RecoveryError> {
    let shared = RwLock::new(std::mem::replace(fixed, fixed.empty_like()));
    let read = || shared.read().unwrap_or_else(PoisonError::into_inner);
    let write = || shared.write().unwrap_or_else(PoisonError::into_inner);
    let merge = &merge;
    let out = std::thread::scope(|s| -> Result<Option<()>, RecoveryError> {
        // Jobs to the helper and its results, once it is started.
        let mut helper: Option<Helper<P>> = None;
        let mut i = 0;
        while i < order.len() {
            if stop.cancel.load(Ordering::Relaxed) {
                return Ok(None);
            }
            let first = order[i];
            let Some(&second) = order
                .get(i + 1)
                .filter(|_| stop.second_core.load(Ordering::Relaxed))
            else {
                let found = merge(first, &read())?;
                accept(first, found, &mut write());
                i += 1;
                continue;
            };
            let (jobs, results) = helper.get_or_insert_with(|| {
                let (jobs, inbox) = mpsc::channel::<P>();
                let (outbox, results) = mpsc::channel();
                let read = &read;
                s.spawn(move || {
                    for job in inbox {
                        let found = merge(job, &read());
                        if outbox.send(found).is_err() {
                            break;
                        }
                    }
                });
                (jobs, results)
            });
            jobs.send(second).map_err(|_| RecoveryError::Worker)?;
            let found = merge(first, &read());
            let ahead = results.recv().map_err(|_| RecoveryError::Worker)?;
            let (found, ahead) = (found?, ahead?);
            let kept = match &found {
                None => true,
                Some((_, _, plan)) => unchanged(second, &ahead, plan),
            };
            tracing::trace!(kept, "second pair merged ahead");
            accept(first, found, &mut write());
            let ahead = if kept { ahead } else { merge(second, &read())? };
            accept(second, ahead, &mut write());
            i += 2;
        }
        Ok(Some(()))
    });
    *fixed = shared.into_inner().unwrap_or_else(PoisonError::into_inner);
    out
}

/// A table like `like` holding only `trajectory` over `from..=to` (owned by a stand-in
/// nobody else is).
fn probe_table(like: &Reservations, trajectory: &Trajectory, from: u32, to: u32) -> Reservations {
    let mut t = like.empty_like();
    reserve(&mut t, DroneId(u32::MAX), trajectory, from, to);
    t.seal();
    t
}

/// Whether [`merge_one`] for the drone `me` (whose motion without a plan is `default`)
/// finds `ahead` again once the plan held by `probe` (accepted just before, against
/// which `ahead` was not checked) is fixed too. More reservations only reject more
/// candidates, so the result stands when the accepted candidate of `ahead` (if any)
/// keeps clear of that plan, and the plan cannot change which conflicts near the start
/// are forgiven: it does not meet `default` there.
fn still_found(
    input: &RecoveryInput<'_>,
    probe: &Reservations,
    (me, default): (DroneId, &Trajectory),
    ahead: &Found,
    window_end: u32,
) -> bool {
    let start = input.start;
    let tables = [probe];
    let forgiving = start.saturating_add(INHERITED_STEPS);
    if first_conflict(&tables, me, default, start, forgiving).is_some() {
        return false;
    }
    match ahead {
        None => true,
        Some((_, _, plan)) => {
            first_conflict(&tables, me, plan, start, window_end.saturating_add(1)).is_none()
        }
    }
}

/// Gives back the slots of the transits that meet a drone of `waiting` on its idle plan
/// (drones whose transit failed in this round: the round's transits were merged while they
/// were busy, so not against their idle plans), and of the transits that meet a drone
/// given back in turn. Their vacancies are assigned again in the next round, against the
/// idle plans; without this the final check would drop them with nobody to take over.
/// The drones whose idle plans a given-back plan met are added to the vacancy's
/// `blockers`. `transits` is the round's table of fixed transits (the earlier recoveries' and
/// `accepted`'s up to their rendezvous, over the round's window), `slots` its table of the
/// slots with each of `accepted`'s slots its drone's from the rendezvous on
/// ([`slot_roles`]): asked with the earlier recoveries' transits and the ones given back
/// passed over, the two hold the accepted plans still standing. Returns how many were
/// given back.
fn release_blocked(
    input: &RecoveryInput<'_>,
    idles: &[Trajectory],
    accepted: &mut Vec<Candidate>,
    mut waiting: Vec<usize>,
    [transits, slots]: [&mut Reservations; 2],
    window_end: u32,
    blockers: &mut [Vec<usize>],
) -> usize {
    let start = input.start;
    let mut released = 0;
    let mut given_back: Vec<DroneId> = Vec::new();
    while !waiting.is_empty() {
        let passed_over = || {
            input
                .commanded_transits
                .iter()
                .map(|(d, _)| *d)
                .chain(given_back.iter().copied())
        };
        transits.set_ignored(passed_over());
        slots.set_ignored(passed_over());
        let tables = [&*transits, &*slots];
        let mut blocked: Vec<(DroneId, Vec<usize>)> = Vec::new();
        for c in waiting.drain(..) {
            let me = input.hidden[c].id;
            let idle = &idles[c];
            // Conflicts where the drone's motion without a plan already meets that
            // drone at the start are inherited, as in the final check.
            let mut rule = Inherited::new(start);
            let mut from = start;
            while let Some((step, other)) = first_conflict(&tables, me, idle, from, window_end) {
                if rule.forgives(step, other, || {
                    conflict_at(&tables, me, &input.hidden[c].idle, step).is_some()
                }) {
                    from = step + 1;
                    continue;
                }
                match blocked.iter_mut().find(|(d, _)| *d == other) {
                    Some((_, by)) => by.push(c),
                    None => blocked.push((other, vec![c])),
                }
                break;
            }
        }
        for (d, by) in blocked {
            if let Some(i) = accepted.iter().position(|a| input.hidden[a.col].id == d) {
                let a = accepted.remove(i);
                for c in by {
                    if !blockers[a.row].contains(&c) {
                        blockers[a.row].push(c);
                    }
                }
                tracing::debug!(slot = %input.vacancies[a.row], hidden = %d, "transit meets a drone left idle; slot given back");
                waiting.push(a.col);
                given_back.push(d);
                released += 1;
            }
        }
    }
    transits.set_ignored(std::iter::empty());
    slots.set_ignored(std::iter::empty());
    released
}

/// Checks the recovery formation over the transit window: every assigned plan and every
/// idle hidden drone's against everything else (the idle parked drones' plans are checked
/// long-range by [`choose_idles`]; after its rendezvous an assigned drone flies a show
/// slot, and show trajectories keep apart by construction: a validated show keeps its
/// drones further apart than two bodies can share a cell, so an idle spare on its own show
/// trajectory is met only by plans checked from their side, unless earlier recoveries'
/// transits fly). Returns the conflict and the assigned drone in it, if one is.
fn verify(
    input: &RecoveryInput<'_>,
    idles: &[Trajectory],
    accepted: &[Candidate],
    keep: Option<&(u32, Reservations)>,
    obstacles: &Reservations,
) -> Result<Vec<PlanConflict>, (PlanConflict, Option<DroneId>)> {
    let start = input.start;
    let window_end = window_end_of(input, None, accepted.iter().map(|a| a.rendezvous).max(), 0);
    let built;
    let keep = match keep {
        Some((end, k)) if *end >= window_end => k,
        _ => {
            built = filled(
                Reservations::for_plans(input.grid, &input.body),
                input.keep_reserved(),
                start,
                window_end,
            );
            &built
        }
    };
    let assigned: HashSet<usize> = accepted.iter().map(|a| a.col).collect();
    // The hidden drones left idle, with their columns.
    let idle_hidden = || {
        input
            .hidden
            .iter()
            .enumerate()
            .filter(|(c, _)| !assigned.contains(c))
    };
    // Recovery and idle motion: earlier recoveries' transits, the idle hidden drones, the
    // assigned drones' plans.
    let rest = filled(
        keep.empty_like(),
        input
            .commanded_transits
            .iter()
            .map(|(d, t)| (*d, t))
            .chain(idle_hidden().map(|(c, h)| (h.id, &idles[c])))
            .chain(accepted.iter().map(|a| (input.hidden[a.col].id, &a.trajectory))),
        start,
        window_end,
    );
    let is_assigned = |d: DroneId| accepted.iter().any(|a| input.hidden[a.col].id == d);
    let collision = |me: DroneId, other: DroneId, traj: &Trajectory, step: u32| {
        let cell = input
            .grid
            .cell_of(&traj.at_clamped(step))
            .map_err(|source| PlanConflict::OutOfStage {
                drone: me,
                step,
                source,
            });
        match cell {
            Ok(cell) => PlanConflict::Collision {
                a: other,
                b: me,
                tile: Tile { cell, step },
            },
            Err(e) => e,
        }
    };
    // Conflicts at the start step between drones whose every plan is there then are
    // inherited; the check goes on from the next step.
    // From `show_from` on a trajectory is a show trajectory (a slot, or an idle spare's
    // own): it keeps apart from the other show trajectories of `keep` by construction, so
    // only `rest` (recovery and idle motion) is asked there.
    // Assigned drones are asked about the obstacles too, all the way.
    // A conflict is inherited only where the drone's motion without the plan (`default`)
    // meets someone too.
    let check = |&(me, traj, default, show_from, assigned): &Item<'_>| -> Checked {
        let mut inherited = Vec::new();
        let mut from = start;
        let mut rule = Inherited::new(start);
        let n = if assigned { 2 } else { 1 };
        let default_meets =
            |s: u32| conflict_at(&[keep, &rest, obstacles][..n + 1], me, default, s).is_some();
        loop {
            let before_show = if from < show_from {
                first_conflict(&[keep, &rest, obstacles][..n + 1], me, traj, from, show_from - 1)
            } else {
                None
            };
            let found = before_show.or_else(|| {
                first_conflict(
                    &[&rest, obstacles][..n],
                    me,
                    traj,
                    from.max(show_from),
                    window_end,
                )
            });
            match found {
                Some((step, other)) if rule.forgives(step, other, || default_meets(step)) => {
                    if step == start {
                        inherited.push(collision(me, other, traj, step));
                    }
                    from = step + 1;
                }
                found => return (found, inherited),
            }
        }
    };
    // (drone, plan, its motion without the plan, show from, assigned): the assigned
    // drones, then the idle hidden ones. An idle spare flying its own show trajectory
    // keeps apart from the other show trajectories by construction, and the plans of
    // the assigned drones and the idle parked ones are checked against it from their
    // side: it is checked itself only when earlier recoveries' transits (checked from no
    // other side) fly.
    type Item<'t> = (DroneId, &'t Trajectory, &'t Trajectory, u32, bool);
    type Checked = (Option<(u32, DroneId)>, Vec<PlanConflict>);
    let items: Vec<Item<'_>> = accepted
        .iter()
        .map(|a| {
            (
                input.hidden[a.col].id,
                &a.trajectory,
                &input.hidden[a.col].idle,
                a.rendezvous,
                true,
            )
        })
        .chain(idle_hidden().filter_map(|(c, h)| {
            let flies_show = !h.parked && idles[c] == h.idle;
            if flies_show && input.commanded_transits.is_empty() {
                return None;
            }
            let show_from = if flies_show { start } else { window_end + 1 };
            Some((h.id, &idles[c], &h.idle, show_from, false))
        }))
        .collect();
    // The drones are checked independently, on both cores (each thread takes the next
    // one, and none past the first conflict found); the answer is the one of checking
    // them in order.
    let next = AtomicUsize::new(0);
    let first_bad = AtomicUsize::new(usize::MAX);
    let work = || {
        let mut out: Vec<(usize, Checked)> = Vec::new();
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(item) = items.get(i).filter(|_| i < first_bad.load(Ordering::Relaxed)) else {
                break;
            };
            let checked = check(item);
            if checked.0.is_some() {
                first_bad.fetch_min(i, Ordering::Relaxed);
            }
            out.push((i, checked));
        }
        out
    };
    let mut results: Vec<(usize, Checked)> = std::thread::scope(|s| {
        let other = s.spawn(work);
        let mut mine = work();
        // A panic on the other thread (a bug) loses nothing: its items are checked here,
        // in order, up to the first conflict (whatever it had found is lost with it).
        match other.join() {
            Ok(theirs) => mine.extend(theirs),
            Err(_) => {
                let done: HashSet<usize> = mine.iter().map(|(i, _)| *i).collect();
                for i in (0..items.len()).filter(|i| !done.contains(i)) {
                    let checked = check(&items[i]);
                    let bad = checked.0.is_some();
                    mine.push((i, checked));
                    if bad {
                        break;
                    }
                }
            }
        }
        mine
    });
    results.sort_by_key(|(i, _)| *i);
    let mut inherited = Vec::new();
    // Every item before the first conflict was checked (they are taken in order).
    for (i, (found, inh)) in results {
        let (me, traj, _, _, assigned) = items[i];
        inherited.extend(inh);
        if let Some((step, other)) = found {
            let culprit = if assigned {
                Some(me)
            } else {
                is_assigned(other).then_some(other)
            };
            return Err((collision(me, other, traj, step), culprit));
        }
    }
    Ok(inherited)
}

/// Builds the plan and its figures from the accepted transits.
#[allow(clippy::too_many_arguments)]
fn finish(
    input: &RecoveryInput<'_>,
    assigner: Assigner,
    mut accepted: Vec<Candidate>,
    first: (usize, Option<u32>),
    rounds: u32,
    collision: Result<(), PlanConflict>,
) -> RecoveryPlan {
    let dt = input.show.dt();
    accepted.sort_by_key(|a| input.vacancies[a.row]);
    let assignments: Vec<Assignment> = accepted
        .iter()
        .map(|a| {
            let h = &input.hidden[a.col];
            Assignment {
                slot: input.vacancies[a.row],
                hidden: h.id,
                own_slot: h.own_slot == Some(input.vacancies[a.row]),
                rendezvous_step: a.rendezvous,
                lit_from_step: a.rendezvous,
                trajectory: a.trajectory.clone(),
                transit_s: f64::from(a.rendezvous - input.start) * dt,
                travel_m: a.transit.length(),
            }
        })
        .collect();
    let filled: HashSet<usize> = accepted.iter().map(|a| a.row).collect();
    let retimed = accepted
        .iter()
        .filter(|a| a.rendezvous != a.earliest || a.transit.pieces.len() > 1)
        .count();
    let unfilled: Vec<DroneId> = (0..input.vacancies.len())
        .filter(|r| !filled.contains(r))
        .map(|r| input.vacancies[r])
        .collect();
    let each: Vec<f64> = assignments
        .iter()
        .map(|a| since_end(input, a.rendezvous_step))
        .collect();
    let n = input.vacancies.len();
    let metrics = RecoveryMetrics {
        vacancies: n,
        filled: assignments.len(),
        fill_rate: if n == 0 {
            1.0
        } else {
            assignments.len() as f64 / n as f64
        },
        recovery_s: each.iter().copied().fold(0.0, f64::max),
        max_transit_s: assignments.iter().map(|a| a.transit_s).fold(0.0, f64::max),
        total_travel_m: assignments.iter().map(|a| a.travel_m).sum(),
        recovery_s_each: each,
        assigned_recovery_s: first.1.map_or(0.0, |s| since_end(input, s)),
        assigned: first.0,
        retimed,
        rounds,
        greedy_fallback: false,
    };
    tracing::info!(
        assigner = assigner.name(),
        vacancies = n,
        filled = metrics.filled,
        recovery_s = metrics.recovery_s,
        retimed,
        collision_free = collision.is_ok(),
        "recovery planned"
    );
    RecoveryPlan {
        assigner,
        t_end: input.t_end,
        start: input.start,
        assignments,
        unfilled,
        idle_moves: Vec::new(),
        inherited: Vec::new(),
        collision,
        metrics,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::grid::GridSpec;
    use showguard_shared::showgen::{GenerateParams, generate};

    /// A generated show of 60 visible drones and 6 spares, and its grid.
    fn sixty() -> (Show, Grid) {
        let show = generate(&GenerateParams {
            drones: 60,
            spares: Some(6),
            seed: 2,
            ..GenerateParams::default()
        })
        .unwrap();
        let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
        (show, grid)
    }

    /// Mid-show, drones 3 and 10 of [`sixty`] fallen: the step and the input.
    fn two_fallen<'a>(show: &'a Show, grid: &'a Grid) -> (u32, RecoveryInput<'a>) {
        mid_show(show, grid, &[DroneId(3), DroneId(10)], &[])
    }

    /// The input at the middle step of `show` (default body and limits), `fallen` down and
    /// `parked` parked: the step and the input.
    fn mid_show<'a>(
        show: &'a Show,
        grid: &'a Grid,
        fallen: &[DroneId],
        parked: &[(DroneId, Point3<f64>)],
    ) -> (u32, RecoveryInput<'a>) {
        let start = (show.n_steps() / 2) as u32;
        let input = RecoveryInput::from_incident(
            show,
            grid,
            Body::default(),
            MotionLimits::default(),
            start,
            start,
            fallen,
            parked,
        )
        .unwrap();
        (start, input)
    }

    /// Runs `check` on the input of the bench's incident of `seed` (`showguard bench
    /// recovery`: 50 vacancies, 150 hidden drones) and what both assigners start from.
    fn on_bench_incident(seed: u64, check: impl FnOnce(&RecoveryInput<'_>, &Prepared<'_>)) {
        let bp = crate::bench::BenchParams {
            seed,
            ..Default::default()
        };
        let work = crate::bench::Workload::new(&bp).unwrap();
        let input = work.input(&bp).unwrap();
        let prep = prepare(&input, &RecoveryParams::default()).unwrap();
        check(&input, &prep);
    }

    /// A vacancy's in-the-way table holds the idle plans of its blockers that are busy with
    /// another pair of the round, and no one else's.
    #[test]
    fn a_vacancy_is_asked_against_the_idle_plans_of_its_busy_blockers() {
        on_bench_incident(3, |input, prep| {
            let window_end = input.start + 200;
            let keep = Reservations::for_plans(input.grid, &input.body);
            // Vacancy 0 is paired with drone 0 and was given back because of drones 0
            // (itself), 1 (paired with vacancy 1 this round) and 2 (not paired); vacancy 1
            // has no blockers.
            let mut blockers = vec![Vec::new(); prep.slots.len()];
            blockers[0] = vec![0, 1, 2];
            let pairs = [(0, 0), (1, 1)];
            let way = in_the_way_of(input, &prep.idles, &blockers, &pairs, &keep, window_end);
            assert_eq!(way.keys().copied().collect::<Vec<_>>(), vec![0]);
            let table = &way[&0];
            let met = |c: usize| {
                first_conflict(
                    &[table],
                    DroneId(u32::MAX),
                    &prep.idles[c],
                    input.start,
                    window_end,
                )
            };
            // Each idle plan meets itself in the table exactly when it is there.
            assert_eq!(met(1).map(|(_, o)| o), Some(input.hidden[1].id));
            let others: HashSet<DroneId> = [0, 2].iter().map(|&c| input.hidden[c].id).collect();
            for c in [0, 2] {
                assert!(
                    met(c).is_none_or(|(_, o)| !others.contains(&o)),
                    "drone {c} is in the table"
                );
            }
        });
    }

    /// What `merge_one` leaves out when it asks a slot (`slot_only`) meets no slot: the
    /// idle plans of the hidden drones outside [`Prepared::meets_slots`] keep clear of every
    /// slot past the inherited steps, to the show's end, and an assigned drone flies its
    /// slot's samples from its rendezvous on (the part of an accepted plan the slots' table
    /// stands for).
    #[test]
    fn what_a_slot_is_not_asked_against_never_meets_it() {
        for seed in [1, 2, 3] {
            on_bench_incident(seed, |input, prep| {
                let from = input.start + INHERITED_STEPS + 1;
                let end = prep.slots.iter().map(|t| t.end_step()).max().unwrap();
                let mut table = Reservations::for_plans(input.grid, &input.body);
                for (c, h) in input.hidden.iter().enumerate() {
                    if !prep.meets_slots.contains(&c) {
                        reserve(&mut table, h.id, &prep.idles[c], from, end);
                    }
                }
                table.seal();
                let nobody = DroneId(u32::MAX);
                for (r, slot) in prep.slots.iter().enumerate() {
                    assert_eq!(
                        first_conflict(&[&table], nobody, slot, from, end),
                        None,
                        "seed {seed}: slot {} meets an idle plan",
                        input.vacancies[r]
                    );
                }
                let plan = plan_recovery(input, &RecoveryParams::default()).unwrap();
                assert!(
                    plan.assignments.len() > 40,
                    "seed {seed}: {}",
                    plan.assignments.len()
                );
                for a in &plan.assignments {
                    let slot = &input.show.drone(a.slot).unwrap().trajectory;
                    for s in a.rendezvous_step..=slot.end_step() {
                        assert_eq!(
                            a.trajectory.at(s),
                            slot.at(s),
                            "seed {seed}: {} at step {s}",
                            a.hidden
                        );
                    }
                }
            });
        }
    }

    /// `a` and `b` assign, move, leave vacant and check alike.
    fn assert_same_plan(a: &RecoveryPlan, b: &RecoveryPlan, what: &str) {
        assert_eq!(a.assignments, b.assignments, "{what}");
        assert_eq!(a.idle_moves, b.idle_moves, "{what}");
        assert_eq!(a.unfilled, b.unfilled, "{what}");
        assert_eq!(a.collision, b.collision, "{what}");
    }

    /// The greedy merge's first tables made ahead on two threads ([`greedy_first_tables`])
    /// give the plan the merge gives when it builds them itself, on the bench's incidents;
    /// so does the bottleneck merge asking the greedy one's table of the drones that keep
    /// flying. Seed 3 has rounds of failed transits and slots given back, and its greedy
    /// window grows past the table made ahead; on seed 9 the bottleneck window outgrows
    /// the greedy one's.
    #[test]
    fn the_tables_made_ahead_give_the_same_plans() {
        let params = RecoveryParams::default();
        for seed in [2, 3, 9] {
            on_bench_incident(seed, |input, prep| {
                let first = greedy_first_tables(input, &params, prep, 2);
                let Some(FirstTables { keep, idle, slots }) = first else {
                    panic!("seed {seed}: no greedy assignment");
                };
                // Held here too, as the other merge would: a merge that outgrows it copies it.
                let keep = Arc::new(keep);
                for assigner in [Assigner::Greedy, Assigner::Bottleneck] {
                    let own = merge_with(input, &params, prep, assigner, &Stop::default(), Ahead::default())
                        .unwrap()
                        .unwrap();
                    let ahead = Ahead {
                        keep: Some(Arc::clone(&keep)),
                        idle: (assigner == Assigner::Greedy).then(|| idle.clone()),
                        slots: (assigner == Assigner::Greedy).then(|| slots.clone()),
                    };
                    let with = merge_with(input, &params, prep, assigner, &Stop::default(), ahead)
                        .unwrap()
                        .unwrap();
                    assert!(own.metrics.filled > 0, "seed {seed}");
                    assert_same_plan(&own, &with, &format!("seed {seed} {assigner:?}"));
                }
            });
        }
    }

    #[test]
    fn pairs_merged_two_at_a_time_give_the_plan_of_one_at_a_time() {
        let params = RecoveryParams::default();
        // Seed 8 has a pair merged ahead that the transit accepted beside it changes.
        for seed in [3, 8] {
            on_bench_incident(seed, |input, prep| {
                for assigner in [Assigner::Bottleneck, Assigner::Greedy] {
                    let one = merge_with(input, &params, prep, assigner, &Stop::default(), Ahead::default())
                        .unwrap()
                        .unwrap();
                    let two = merge_with(
                        input,
                        &params,
                        prep,
                        assigner,
                        &Stop::on_two_cores(),
                        Ahead::default(),
                    )
                    .unwrap()
                    .unwrap();
                    // Pairs fail on these incidents, and transits accepted next to each other.
                    assert!(one.metrics.rounds > 1, "seed {seed}: {:?}", one.metrics);
                    assert_same_plan(&one, &two, &format!("seed {seed} {assigner:?}"));
                }
            });
        }
    }

    #[test]
    fn a_plan_is_better_with_more_vacancies_filled_or_as_many_sooner() {
        let than = (46, 10.4);
        assert!(fills_more_or_sooner(47, 40.0, than));
        assert!(fills_more_or_sooner(46, 10.0, than));
        assert!(
            !fills_more_or_sooner(46, 10.4, than),
            "as many as soon is no better"
        );
        assert!(
            !fills_more_or_sooner(46, 10.4 - 1e-12, than),
            "rounding is no better"
        );
        assert!(!fills_more_or_sooner(46, 12.0, than));
        assert!(
            !fills_more_or_sooner(45, 1.0, than),
            "fewer filled never wins on time"
        );
    }

    /// A greedy merge told the bottleneck plan's figures stops before its final check
    /// only when it cannot end better, so the plan is the one it gives when it runs on.
    #[test]
    fn a_greedy_merge_that_cannot_end_better_stops_and_the_plan_is_the_same() {
        let (show, grid) = sixty();
        let (_, input) = two_fallen(&show, &grid);
        let params = RecoveryParams::default();
        let prep = prepare(&input, &params).unwrap();
        let full = merge_with(
            &input,
            &params,
            &prep,
            Assigner::Greedy,
            &Stop::default(),
            Ahead::default(),
        )
        .unwrap()
        .expect("not cancelled");
        let (filled, rec) = (full.metrics.filled, full.metrics.recovery_s);
        assert!(filled > 0 && rec > 0.0, "{:?}", full.metrics);
        let told = |than: (usize, f64)| {
            let stop = Stop::default();
            stop.beat.set(than).unwrap();
            merge_with(&input, &params, &prep, Assigner::Greedy, &stop, Ahead::default()).unwrap()
        };
        // Against a plan at least as good it stops; against a worse one it runs on to the
        // same plan as without.
        assert!(told((filled, rec)).is_none());
        assert!(told((filled + 1, rec + 100.0)).is_none());
        for worse in [(filled.saturating_sub(1), 0.0), (filled, rec + 1.0)] {
            let on = told(worse).expect("a merge that may end better runs on");
            assert_eq!(on.assignments, full.assignments);
            assert_eq!(on.metrics, full.metrics);
        }
    }

    #[test]
    fn outward_visits_every_step_of_its_phase_once_nearest_first() {
        for (centre, lo, to) in [
            (50, 10, 90),
            (10, 10, 90),
            (90, 10, 90),
            (200, 10, 90),
            (0, 10, 90),
            (7, 7, 7),
        ] {
            let mut all = Vec::new();
            for phase in 0..PROBE_STRIDE {
                let steps: Vec<u32> = outward(centre + phase, lo, to, PROBE_STRIDE).collect();
                let d: Vec<u32> = steps.iter().map(|s| s.abs_diff(centre + phase)).collect();
                assert!(d.windows(2).all(|w| w[0] <= w[1]), "{centre} {phase}: {steps:?}");
                assert!(
                    steps
                        .iter()
                        .all(|s| (s % PROBE_STRIDE) == (centre + phase) % PROBE_STRIDE)
                );
                all.extend(steps);
            }
            all.sort_unstable();
            assert_eq!(all, (lo..=to).collect::<Vec<_>>(), "centre {centre}");
        }
    }

    /// A merge whose window outgrows the table of the drones that keep flying made ahead
    /// grows it from the step after its end: every step is asked as in a table built over
    /// the whole window at once, the grown steps included; the other merge, still asking
    /// the table made ahead, sees it as it was.
    #[test]
    fn a_table_made_ahead_grows_into_the_table_of_the_whole_window() {
        let grid = crate::transit::tests::grid();
        // Drone 1 crosses x = 0 at step 130, past the end of the table made ahead.
        let cross = Trajectory::new(
            0,
            (0..=200)
                .map(|s| Point3::new(-13.0 + 0.1 * f64::from(s), 0.0, 10.0))
                .collect(),
        )
        .unwrap();
        let hover = Trajectory::hover(0, Point3::new(5.0, 5.0, 10.0), 201).unwrap();
        let plans = [(DroneId(1), &cross), (DroneId(3), &hover)];
        let (start, ahead_end, window_end) = (20, 100, 160);
        let build = |end| {
            filled(
                Reservations::for_plans(&grid, &Body::default()),
                plans.into_iter(),
                start,
                end,
            )
        };
        let whole = build(window_end);
        let other = Arc::new((ahead_end, build(ahead_end)));
        let mut mine = Arc::clone(&other);
        extend(Arc::make_mut(&mut mine), plans.into_iter(), window_end);
        assert_eq!((mine.0, other.0), (window_end, ahead_end));
        let me = DroneId(2);
        let mut met = 0;
        for s in start..=window_end + 5 {
            for p in [Point3::new(0.0, 0.0, 10.0), Point3::new(5.0, 5.0, 10.0)] {
                let want = whole.conflicts(me, s, &p, &p);
                assert_eq!(mine.1.conflicts(me, s, &p, &p), want, "step {s} at {p}");
                if s > ahead_end {
                    assert_eq!(other.1.conflicts(me, s, &p, &p), None, "step {s} at {p}");
                }
                met += usize::from(want.is_some());
            }
        }
        // The crossing past the table made ahead is found, and so is the hovering drone.
        let x0 = Point3::new(0.0, 0.0, 10.0);
        assert_eq!(whole.conflicts(me, 130, &x0, &x0), Some(DroneId(1)));
        assert!(met > (window_end - start) as usize);
    }

    #[test]
    fn the_table_asked_first_changes_which_drone_is_named_never_the_step_found() {
        let grid = crate::transit::tests::grid();
        let (a, b, far) = (
            Point3::new(0.0, 0.0, 10.0),
            Point3::new(0.0, 8.0, 10.0),
            Point3::new(20.0, 0.0, 10.0),
        );
        // Two tables: drone 1 hovers at `a`, drone 3 at `b`.
        let hover = |owner: u32, p: Point3<f64>| {
            let mut t = Reservations::for_plans(&grid, &Body::default());
            t.reserve(DroneId(owner), &Trajectory::hover(0, p, 201).unwrap(), 0, 200);
            t.seal();
            t
        };
        let (t1, t3) = (hover(1, a), hover(3, b));
        let tables = [&t1, &t3];
        let me = DroneId(2);
        let start = 50;
        // On `b` during 90..=92, on `a` during 120..=122, far away otherwise.
        let at = |s: u32| {
            (s <= 200).then_some(match s {
                90..=92 => b,
                120..=122 => a,
                _ => far,
            })
        };
        let plain = (start..=180).find_map(|s| conflict_with(&tables, me, &at, s).map(|o| (s, o)));
        assert_eq!(plain.map(|x| x.1), Some(DroneId(3)));
        for first in 0..3 {
            let lead = Cell::new(first);
            let found = new_conflict(&tables, me, &at, (start, 180), start, None, &lead, &|_| true);
            let (step, who) = found.unwrap_or_else(|| panic!("lead {first}: contact missed"));
            assert!(
                (89..=92).contains(&step) || (119..=122).contains(&step),
                "lead {first}: {step}"
            );
            // The table that answered leads the next query.
            assert_eq!(who, [DroneId(1), DroneId(3)][lead.get()], "lead {first}");
            // The same steps meet someone whichever table is asked first.
            for s in start..=180 {
                assert_eq!(
                    conflict_led(&tables, first, me, &at, s).is_some(),
                    conflict_with(&tables, me, &at, s).is_some(),
                    "step {s}, lead {first}"
                );
            }
        }
    }

    #[test]
    fn new_conflict_finds_a_contact_wherever_it_is_and_forgives_only_inherited_ones() {
        let grid = crate::transit::tests::grid();
        let (near, far) = (Point3::new(0.0, 0.0, 10.0), Point3::new(20.0, 0.0, 10.0));
        let other = DroneId(1);
        let mut table = Reservations::for_plans(&grid, &Body::default());
        table.reserve(other, &Trajectory::hover(0, near, 201).unwrap(), 0, 200);
        table.seal();
        let me = DroneId(2);
        let start = 50;
        // At `near` (on the other drone) during the steps of `on`, far away otherwise.
        let plan = |on: &[std::ops::RangeInclusive<u32>]| {
            let on = on.to_vec();
            move |s: u32| {
                (s <= 200).then(|| {
                    if on.iter().any(|r| r.contains(&s)) {
                        near
                    } else {
                        far
                    }
                })
            }
        };
        let find = |at: &dyn Fn(u32) -> Option<Point3<f64>>, hint| {
            new_conflict(
                &[&table],
                me,
                &at,
                (start, 180),
                start,
                hint,
                &Cell::new(0),
                &|_| true,
            )
        };
        assert_eq!(find(&plan(&[]), None), None);
        for k in (52..=170).step_by(7) {
            let at = plan(&[k..=k + 2]);
            for hint in [None, Some(30), Some(k), Some(k + 40), Some(400)] {
                let (step, who) =
                    find(&at, hint).unwrap_or_else(|| panic!("contact at {k} missed, hint {hint:?}"));
                assert_eq!(who, other);
                // Flying in during step k − 1 and out during step k + 2.
                assert!(
                    (k - 1..=k + 2).contains(&step),
                    "contact at {k}..{}, found {step}",
                    k + 2
                );
            }
        }
        // In contact at the start and for a few steps after: inherited, forgiven.
        assert_eq!(find(&plan(&[start..=start + 5]), None), None);
        assert_eq!(find(&plan(&[start..=start + 5]), Some(start + 3)), None);
        // The same pair again later, or a contact that was not there at the start: found.
        assert!(find(&plan(&[start..=start + 5, 100..=101]), Some(start + 3)).is_some());
        assert!(find(&plan(&[start + 4..=start + 6]), None).is_some());
        // Forgiven only where the drone's motion without the plan meets someone too: a
        // plan that steers into a drone its own motion misses is not, even from the start.
        let judged = |at: &dyn Fn(u32) -> Option<Point3<f64>>, own: &dyn Fn(u32) -> bool| {
            new_conflict(&[&table], me, &at, (start, 180), start, None, &Cell::new(0), &own)
        };
        let contact = plan(&[start..=start + 5]);
        assert_eq!(judged(&contact, &|_| false), Some((start, other)));
        assert_eq!(judged(&contact, &|s| s <= start + 2), Some((start + 3, other)));
        assert_eq!(judged(&contact, &|s| s <= start + 5), None);
    }

    /// The rendezvous step on slot 3, if someone is assigned to it.
    fn slot3_joined(p: &RecoveryPlan) -> Option<u32> {
        p.assignments
            .iter()
            .find(|a| a.slot == DroneId(3))
            .map(|a| a.rendezvous_step)
    }

    /// No assigned drone of `plan` comes within a contact of `other`, sample by sample.
    fn keeps_clear_of(plan: &RecoveryPlan, other: &Trajectory, what: &str) {
        let contact = 2.0 * Body::default().radius;
        for a in &plan.assignments {
            for s in other.start_step()..=other.end_step() {
                if let (Some(p), Some(q)) = (a.trajectory.at(s), other.at(s)) {
                    assert!(
                        (p - q).norm() >= contact,
                        "{} meets {what} at step {s}: {:.2} m",
                        a.hidden,
                        (p - q).norm()
                    );
                }
            }
        }
    }

    #[test]
    fn spares_fill_the_vacancies_join_their_slots_and_light_up() {
        let (show, grid) = sixty();
        let t_end = (show.n_steps() / 2) as u32;
        let fallen = [DroneId(3), DroneId(10)];
        let input = RecoveryInput::from_incident(
            &show,
            &grid,
            Body::default(),
            MotionLimits::default(),
            t_end,
            t_end,
            &fallen,
            &[],
        )
        .unwrap();
        assert_eq!(input.vacancies, fallen);
        let plan = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        assert!(plan.complete(), "{:?} {:?}", plan.unfilled, plan.collision);
        for a in &plan.assignments {
            assert!(show.drone(a.hidden).unwrap().hidden);
            let slot = &show.drone(a.slot).unwrap().trajectory;
            assert_eq!(lit_from(&a.trajectory, slot, 1e-9), Some(a.lit_from_step));
        }
        // The picture: two holes at t_end, none once everyone is lit.
        let lit = plan.assignments.iter().map(|a| a.lit_from_step).max().unwrap();
        assert_eq!(plan.picture_at(&show, &input.vacancies, t_end).len(), 58);
        assert_eq!(plan.picture_at(&show, &input.vacancies, lit).len(), 60);
        let off = plan_recovery(
            &input,
            &RecoveryParams {
                assigner: Assigner::Off,
                ..RecoveryParams::default()
            },
        )
        .unwrap();
        assert_eq!(off.unfilled, fallen);
        assert_eq!(off.picture_at(&show, &input.vacancies, lit).len(), 58);
        // A second recovery later (another drone fell): the slots taken over are not
        // vacant again, their drones fly their plans and are avoided, not re-assigned.
        let later = lit + 20;
        let fallen2 = [DroneId(3), DroneId(10), DroneId(20)];
        let mut again = RecoveryInput::from_incident(
            &show,
            &grid,
            Body::default(),
            MotionLimits::default(),
            later,
            later,
            &fallen2,
            &[],
        )
        .unwrap();
        for a in &plan.assignments {
            again = again.with_commanded(a.hidden, &a.trajectory, Some(a.slot));
        }
        assert_eq!(again.vacancies, vec![DroneId(20)]);
        for a in &plan.assignments {
            assert!(again.hidden.iter().all(|h| h.id != a.hidden));
            let kept = again.keep_flying.iter().find(|p| p.drone == a.hidden).unwrap();
            assert_eq!(kept.trajectory.start_step(), later);
            assert_eq!(kept.trajectory.at(later), a.trajectory.at(later));
        }
        let second = plan_recovery(&again, &RecoveryParams::default()).unwrap();
        assert!(second.complete(), "{:?} {:?}", second.unfilled, second.collision);
        assert!(
            second
                .assignments
                .iter()
                .all(|b| plan.assignments.iter().all(|a| a.hidden != b.hidden))
        );
    }

    #[test]
    fn assigned_drones_keep_clear_of_the_fallen_drones_still_in_the_air() {
        let (show, grid) = sixty();
        let (start, input) = two_fallen(&show, &grid);
        let free = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        let slot3 = &show.drone(DroneId(3)).unwrap().trajectory;
        let at = |p: &RecoveryPlan| slot3_joined(p).unwrap();
        let blocked_until = start + 150;
        assert!(
            at(&free) < blocked_until,
            "precondition: slot 3 is joined at {}",
            at(&free)
        );
        // Drone 3 did not come down: it drifts along its own slot for 15 s; and another
        // path sweeps straight through the middle of the formation at the same time.
        let drift = slot3.window(start, blocked_until).unwrap();
        let c = Point3::from(
            show.drones()
                .iter()
                .map(|d| d.trajectory.at_clamped(start).coords)
                .sum::<Vector3<f64>>()
                / show.drones().len() as f64,
        );
        let sweep = Trajectory::new(
            start,
            (0..=100)
                .map(|k| c + Vector3::new(-20.0 + 0.4 * f64::from(k), 0.0, 0.0))
                .collect(),
        )
        .unwrap();
        let obstacles = vec![(DroneId(3), drift), (DroneId(10), sweep)];
        let blocked = input.with_obstacles(obstacles.clone());
        let plan = plan_recovery(&blocked, &RecoveryParams::default()).unwrap();
        assert!(plan.complete(), "{:?} {:?}", plan.unfilled, plan.collision);
        assert!(
            at(&plan) >= blocked_until,
            "slot 3 joined at {} while its drone still flies there",
            at(&plan)
        );
        for (d, o) in &obstacles {
            keeps_clear_of(&plan, o, &format!("fallen {d}"));
        }
    }

    #[test]
    fn assigned_drones_keep_clear_of_the_transits_an_earlier_recovery_sent() {
        let (show, grid) = sixty();
        let (start, input) = two_fallen(&show, &grid);
        let free = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        let joined = slot3_joined(&free).unwrap();
        // A spare an earlier recovery sent waits where it is, then flies along slot 3 for
        // 11 s, from 4 s after slot 3 would be joined: off the show all that time, and
        // after the new plan's transits are over (a stand-in for a transit: only where
        // it is matters here).
        let (busy_from, busy_until) = (joined + 40, joined + 150);
        let spare = show.drones().iter().find(|d| d.hidden).unwrap();
        let slot3 = &show.drone(DroneId(3)).unwrap().trajectory;
        let wait = spare.trajectory.at_clamped(start);
        let transit = Trajectory::new(
            start,
            (start..=busy_until)
                .map(|s| if s < busy_from { wait } else { slot3.at_clamped(s) })
                .collect(),
        )
        .unwrap();
        let spare = spare.id;
        let again = input.with_commanded(spare, &transit, None);
        assert_eq!(again.commanded_transits.len(), 1);
        let plan = plan_recovery(&again, &RecoveryParams::default()).unwrap();
        assert!(plan.collision.is_ok(), "{:?}", plan.collision);
        assert!(plan.assignments.iter().all(|a| a.hidden != spare));
        keeps_clear_of(&plan, &transit, "the earlier transit");
        assert!(
            slot3_joined(&plan).is_none_or(|s| s >= busy_until),
            "slot 3 joined at {:?} while the earlier transit still flies there",
            slot3_joined(&plan)
        );
    }

    #[test]
    fn transits_and_fresh_joins_keep_clear_of_where_lagging_drones_may_be() {
        let (show, grid) = sixty();
        let (start, input) = two_fallen(&show, &grid);
        let free = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        let joined = slot3_joined(&free).unwrap();
        let a = free.assignments.iter().find(|a| a.slot == DroneId(3)).unwrap();
        // A drone that keeps flying may lag to the middle of that transit while it is
        // flown, and to where slot 3 is just after it is joined.
        let owner = input
            .keep_flying
            .iter()
            .find(|p| p.drone != a.hidden)
            .unwrap()
            .drone;
        let mid = a.trajectory.at_clamped((start + joined) / 2);
        let in_transit = Trajectory::hover(start, mid, (joined - start) as usize).unwrap();
        let slot3 = &show.drone(DroneId(3)).unwrap().trajectory;
        let after_join = Trajectory::new(
            joined,
            (joined..joined + 10).map(|s| slot3.at_clamped(s)).collect(),
        )
        .unwrap();
        let mut lagging = input.clone();
        lagging.lag_traces = vec![(owner, in_transit.clone()), (owner, after_join.clone())];
        let plan = plan_recovery(&lagging, &RecoveryParams::default()).unwrap();
        assert!(plan.collision.is_ok(), "{:?}", plan.collision);
        assert!(slot3_joined(&plan).is_some(), "slot 3 is still filled");
        keeps_clear_of(&plan, &in_transit, "a lag trace across the transit");
        keeps_clear_of(&plan, &after_join, "a lag trace on the slot just after the join");
        // The lag traces are not plans: the merged formation has one plan per drone.
        let f = plan.merged_formation(&lagging);
        let mut ids: Vec<DroneId> = f.plans.iter().map(|p| p.drone).collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), f.plans.len(), "a drone twice in the formation");
    }

    /// A visible drone of `show` and a point `ok` accepts that its own slot passes `k`
    /// steps after `start` (for a `k` of `ks`), more than 4 m from where the slot is at
    /// `start`, and that no other drone comes within 2 m of from `start` on.
    fn own_slot_point(
        show: &Show,
        start: u32,
        ks: impl Iterator<Item = u32> + Clone,
        ok: impl Fn(&Point3<f64>) -> bool,
    ) -> Option<(DroneId, Point3<f64>)> {
        let clear_of_others = |me: DroneId, p: &Point3<f64>| {
            show.drones().iter().filter(|d| d.id != me).all(|d| {
                (start..=d.trajectory.end_step()).all(|s| (d.trajectory.at_clamped(s) - p).norm() > 2.0)
            })
        };
        (0..show.drones().len() as u32)
            .map(DroneId)
            .filter(|d| !show.drone(*d).unwrap().hidden)
            .find_map(|d| {
                let slot = &show.drone(d).unwrap().trajectory;
                ks.clone()
                    .filter_map(|k| slot.at(start + k))
                    .find(|p| (slot.at_clamped(start) - p).norm() > 4.0 && ok(p) && clear_of_others(d, p))
                    .map(|p| (d, p))
            })
    }

    #[test]
    fn a_parked_drone_does_not_hover_where_its_own_slot_flies_later() {
        let (show, grid) = sixty();
        let start = (show.n_steps() / 2) as u32;
        // Parked where its own slot will pass later and no other drone ever does.
        let (me, at) = own_slot_point(&show, start, (50..400).step_by(25), |_| true)
            .expect("precondition: a point only its own slot passes");
        let slot = &show.drone(me).unwrap().trajectory;
        let (_, input) = mid_show(&show, &grid, &[], &[(me, at)]);
        assert_eq!(input.vacancies, vec![me]);
        let c = input.hidden.iter().position(|h| h.id == me).unwrap();
        let slots: Vec<&Trajectory> = vec![slot];
        let Idles {
            plans: idles,
            unresolved,
            ..
        } = choose_idles(&input, &slots).unwrap();
        // Whoever takes the slot over would meet it: it moves away, or says it cannot.
        assert!(
            idles[c] != input.hidden[c].idle || unresolved[c].is_some(),
            "it hovers on its own slot's path"
        );
        // Said as what it is: the path of a vacant slot, not a drone meeting itself.
        if let Some(u) = &unresolved[c] {
            assert!(
                matches!(u, PlanConflict::OnVacantSlot { drone, slot, .. } if *drone == me && *slot == me),
                "{u}"
            );
        }
        if idles[c] != input.hidden[c].idle {
            for s in start..=slot.end_step() {
                if let (Some(p), Some(q)) = (idles[c].at(s), slot.at(s)) {
                    assert!(
                        (p - q).norm() > 2.0 * Body::default().radius,
                        "meets its slot at step {s}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_parked_drone_still_on_its_way_goes_on_from_where_it_is_and_moves_on_from_where_it_stops() {
        let (show, grid) = sixty();
        let start = (show.n_steps() / 2) as u32;
        // On its way to a point its own slot passes later (and no other drone does),
        // 3 m below it: it arrives after the recovery's start.
        let (me, at) = own_slot_point(&show, start, (80..400).step_by(25), |p| p.z > 8.0)
            .expect("precondition: a point only its own slot passes");
        let from = at - nalgebra::Vector3::new(0.0, 0.0, 3.0);
        let limits = MotionLimits::default();
        let on_its_way =
            showguard_planner::straight_move(me, from, at, start - 5, start + 60, show.dt(), &limits)
                .unwrap();
        let arrives = on_its_way.at_rest_from();
        assert!(
            arrives > start + 1,
            "precondition: still moving at the start ({arrives})"
        );
        let (_, input) = mid_show(&show, &grid, &[], &[(me, on_its_way.at_clamped(start))]);
        let input = input.with_parked_on_the_way(me, &on_its_way);
        let c = input.hidden.iter().position(|h| h.id == me).unwrap();
        let h = &input.hidden[c];
        assert!(h.parked && h.own_slot == Some(me));
        assert_eq!(h.p, on_its_way.at_clamped(start));
        assert_eq!(h.v, on_its_way.velocity(start, show.dt()));
        assert!(h.v.norm() > 0.0);
        // Idle, it flies on and stays where its move ends.
        assert_eq!(h.idle.at(arrives), Some(at));
        assert_eq!(h.idle.end_step(), show.n_steps() as u32 - 1);
        assert_eq!(h.idle.at(h.idle.end_step()), Some(at));
        // Where it stops the slot passes later: it moves on from there (the way it was
        // going until it stops), or says it cannot.
        let slot = &show.drone(me).unwrap().trajectory;
        let Idles {
            plans: idles,
            unresolved,
            ..
        } = choose_idles(&input, &[slot]).unwrap();
        assert!(
            idles[c] != h.idle || unresolved[c].is_some(),
            "it stays on its slot's path"
        );
        if idles[c] != h.idle {
            assert_eq!(idles[c].start_step(), start);
            for s in start..=arrives {
                assert_eq!(idles[c].at(s), on_its_way.at(s), "off its way at step {s}");
            }
            for s in start..=slot.end_step() {
                if let (Some(p), Some(q)) = (idles[c].at(s), slot.at(s)) {
                    assert!(
                        (p - q).norm() > 2.0 * Body::default().radius,
                        "meets its slot at step {s}"
                    );
                }
            }
        }
        // A drone that is no parked drone of the input is left as it is.
        let spare = input.hidden.iter().find(|h| !h.parked).unwrap().clone();
        let same = input.clone().with_parked_on_the_way(spare.id, &on_its_way);
        assert_eq!(same.hidden.iter().find(|h| h.id == spare.id), Some(&spare));
    }

    #[test]
    fn a_parked_drone_with_no_way_out_keeps_the_slots_it_is_in_the_way_of_vacant() {
        let (show, grid) = sixty();
        let start = (show.n_steps() / 2) as u32;
        let end = show.n_steps() as u32 - 1;
        let (lo, hi) = (grid.stage().min(), grid.stage().max());
        let inside = |p: &Point3<f64>| (0..3).all(|a| p[a] - lo[a] > 3.0 && hi[a] - p[a] > 3.0);
        // Parked where its own slot passes later, away from everyone else.
        let (me, at) = own_slot_point(&show, start, (100..end - start).step_by(10), inside)
            .expect("precondition: a point only its own slot passes");
        let (_, mut input) = mid_show(&show, &grid, &[], &[(me, at)]);
        assert_eq!(input.vacancies, vec![me]);
        // A shell of hovering drones 2.5 m around it: every way out meets one of them,
        // hovering meets none (only its slot, later).
        let n = 80;
        for k in 0..n {
            let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
            let phi = k as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
            let r = (1.0 - z * z).sqrt();
            let dir = Vector3::new(r * phi.cos(), r * phi.sin(), z);
            input.keep_flying.push(hovering(&show, k, at + 2.5 * dir, start));
        }
        let c = input.hidden.iter().position(|h| h.id == me).unwrap();
        let slot = &show.drone(me).unwrap().trajectory;
        let idles = choose_idles(&input, &[slot]).unwrap();
        assert!(
            idles.unresolved[c].is_some(),
            "precondition: no way clear of everyone"
        );
        assert_eq!(
            idles.closes[c],
            vec![0],
            "it stays in the way of its own slot only"
        );
        assert_eq!(idles.plans[c], input.hidden[c].idle, "it hovers on");
        let prep = prepare(&input, &RecoveryParams::default()).unwrap();
        assert_eq!(
            prep.meets_slots,
            vec![c],
            "a slot is asked against the idle plan that stays in its way"
        );
        // The spares would take the slot over and fly into it: nobody does.
        let plan = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        assert_eq!(plan.collision, Ok(()));
        assert!(
            plan.assignments.iter().all(|a| a.slot != me),
            "{:?}",
            plan.assignments
        );
        assert_eq!(plan.unfilled, vec![me]);
        let contact = 2.0 * Body::default().radius;
        for a in &plan.assignments {
            for s in start..=a.trajectory.end_step() {
                if let Some(p) = a.trajectory.at(s) {
                    assert!((p - at).norm() > contact, "{} meets it at step {s}", a.hidden);
                }
            }
        }
    }

    /// Drone `me` of [`sixty`] parked mid-stage at the middle step, and nobody else flying
    /// (the tests add their own blockers, see [`hovering`]): the start, the parking point
    /// and the input.
    fn parked_alone<'a>(
        show: &'a Show,
        grid: &'a Grid,
        me: DroneId,
    ) -> (u32, Point3<f64>, RecoveryInput<'a>) {
        let (lo, hi) = (grid.stage().min(), grid.stage().max());
        let p = Point3::new(
            0.5 * (lo.x + hi.x),
            lo.y + 0.35 * (hi.y - lo.y),
            0.5 * (lo.z + hi.z),
        );
        let (start, mut input) = mid_show(show, grid, &[], &[(me, p)]);
        input.keep_flying.clear();
        (start, p, input)
    }

    /// The first hidden spare of `show`.
    fn first_spare(show: &Show) -> DroneId {
        show.drones()
            .iter()
            .find(|d| d.hidden)
            .expect("precondition: a spare")
            .id
    }

    /// `plan` keeps more than a contact from each of `others` at every step from `start`.
    fn assert_clear_of<'a>(plan: &Trajectory, others: impl IntoIterator<Item = &'a Trajectory>, start: u32) {
        let contact = 2.0 * Body::default().radius;
        for b in others {
            for s in start..=b.end_step() {
                if let (Some(a), Some(q)) = (plan.at(s), b.at(s)) {
                    assert!((a - q).norm() > contact, "meets a blocker at step {s}");
                }
            }
        }
    }

    /// Blocker `k`: hovering at `at` from step `from` to the end of `show`.
    fn hovering(show: &Show, k: u32, at: Point3<f64>, from: u32) -> DronePlan {
        let n = (show.n_steps() as u32).saturating_sub(from).max(1) as usize;
        DronePlan {
            drone: DroneId(10_000 + k),
            trajectory: Trajectory::new(from, vec![at; n]).unwrap(),
        }
    }

    #[test]
    fn a_parked_drone_boxed_in_on_every_fixed_move_finds_a_rest_spot() {
        let (show, grid) = sixty();
        let me = DroneId(0);
        let (start, p, mut input) = parked_alone(&show, &grid, me);
        let (lo, hi) = (grid.stage().min(), grid.stage().max());
        // Only the blockers fly: every fixed move of `choose_idles` meets one.
        let block = |k: u32, at: Point3<f64>, from: u32| hovering(&show, k, at, from);
        let margin = Body::default().radius + 0.5;
        let fixed = [
            Point3::new(p.x, p.y, lo.z + margin),
            Point3::new(p.x, p.y, hi.z - margin),
            Point3::new(p.x, hi.y - margin, p.z),
            Point3::new(p.x, hi.y - margin, lo.z + margin),
            Point3::new(lo.x + margin, p.y, p.z),
            Point3::new(hi.x - margin, p.y, p.z),
        ];
        // Hovering is met later (someone flies to its spot), each straight move 3 m out.
        input.keep_flying.push(block(0, p, start + 100));
        for (k, to) in fixed.iter().enumerate() {
            input
                .keep_flying
                .push(block(k as u32 + 1, p + 3.0 * (to - p).normalize(), start));
        }
        let c = input.hidden.iter().position(|h| h.id == me).unwrap();
        let slot = &show.drone(me).unwrap().trajectory;
        let Idles {
            plans: idles,
            unresolved,
            ..
        } = choose_idles(&input, &[slot]).unwrap();
        assert!(unresolved[c].is_none(), "no rest spot: {:?}", unresolved[c]);
        let rest = *idles[c].points().last().unwrap();
        assert!(
            fixed.iter().all(|f| (f - rest).norm() > 1.0),
            "a fixed move got through"
        );
        assert_clear_of(
            &idles[c],
            input.keep_flying.iter().map(|b| &b.trajectory).chain([slot]),
            start,
        );
    }

    #[test]
    fn a_parked_drone_caged_for_a_while_hovers_on_and_leaves_later() {
        let (show, grid) = sixty();
        let spare = first_spare(&show);
        let (start, p, mut input) = parked_alone(&show, &grid, spare);
        // A cage of blockers on a sphere around it (no cell shared with its hovering, no
        // gap a body gets through) until `open`; someone flies to its spot at `met`.
        let (open, met) = (start + 150, start + 300);
        let n = 220;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        for k in 0..n {
            let y = 1.0 - 2.0 * (f64::from(k) + 0.5) / f64::from(n);
            let r = (1.0 - y * y).sqrt();
            let a = golden * f64::from(k);
            let at = p + 1.7 * Vector3::new(r * a.cos(), y, r * a.sin());
            let len = (open - start) as usize;
            input.keep_flying.push(DronePlan {
                drone: DroneId(20_000 + k),
                trajectory: Trajectory::new(start, vec![at; len]).unwrap(),
            });
        }
        input.keep_flying.push(hovering(&show, 0, p, met));
        let c = input.hidden.iter().position(|h| h.id == spare).unwrap();
        let Idles {
            plans: idles,
            unresolved,
            ..
        } = choose_idles(&input, &[]).unwrap();
        assert!(unresolved[c].is_none(), "no way out: {:?}", unresolved[c]);
        let plan = &idles[c];
        assert!((plan.at(open).unwrap() - p).norm() < 1e-9, "it left while caged");
        assert!((plan.at(met).unwrap() - p).norm() > 1.0, "still there when met");
        assert_clear_of(plan, input.keep_flying.iter().map(|b| &b.trajectory), start);
    }

    #[test]
    fn a_parked_spare_does_not_hover_where_the_show_flies_later() {
        let (show, grid) = sixty();
        let spare = first_spare(&show);
        let (start, p, mut input) = parked_alone(&show, &grid, spare);
        // A show drone flies through its parking point later.
        let later = hovering(&show, 0, p, start + 100);
        input.keep_flying.push(later.clone());
        let later = later.trajectory;
        let c = input.hidden.iter().position(|h| h.id == spare).unwrap();
        assert!(input.hidden[c].parked && input.hidden[c].own_slot.is_none());
        let Idles {
            plans: idles,
            unresolved,
            ..
        } = choose_idles(&input, &[]).unwrap();
        assert!(unresolved[c].is_none(), "no way out: {:?}", unresolved[c]);
        assert!(idles[c] != input.hidden[c].idle, "it hovers where the show flies");
        assert_clear_of(&idles[c], [&later], later.start_step());
    }

    #[test]
    fn a_stuck_parked_drone_takes_the_slot_it_reaches_soonest_from_one_that_can_wait() {
        // Two vacancies, three drones; drone 2 is stuck and reaches both, vacancy 1 sooner.
        let cost = |step| Some(Cost { step, travel: 1.0 });
        let t = CostTable {
            rows: 2,
            cols: 3,
            cells: vec![cost(10), cost(12), cost(30), cost(11), None, cost(20)],
        };
        let stuck = |c: usize| c == 2;
        let mut pairs = vec![(0, 0), (1, 1)];
        give_stuck_a_slot(&t, &mut pairs, stuck);
        assert_eq!(pairs, vec![(0, 0), (1, 2)]);
        // Already paired, or stuck itself: nothing changes.
        let mut pairs = vec![(0, 2)];
        give_stuck_a_slot(&t, &mut pairs, stuck);
        assert_eq!(pairs, vec![(0, 2)]);
        let mut pairs = vec![(0, 0), (1, 2)];
        give_stuck_a_slot(&t, &mut pairs, |c| c != 1);
        assert_eq!(pairs, vec![(0, 0), (1, 2)]);
    }

    #[test]
    fn with_recovery_off_no_slot_is_filled() {
        let (show, grid) = sixty();
        let spare = first_spare(&show);
        let (start, p, mut input) = parked_alone(&show, &grid, spare);
        // Someone flies to its spot 5 steps on and stays: the parked spare must get away.
        input.keep_flying.push(hovering(&show, 0, p, start + 5));
        input.vacancies = vec![DroneId(3)];
        let params = |assigner| RecoveryParams {
            assigner,
            ..RecoveryParams::default()
        };
        let off = plan_recovery(&input, &params(Assigner::Off)).unwrap();
        assert!(off.assignments.is_empty(), "{:?}", off.assignments);
        assert_eq!(off.unfilled, vec![DroneId(3)]);
        let on = plan_recovery(&input, &params(Assigner::Bottleneck)).unwrap();
        assert_eq!(on.assignments.len(), 1, "{:?}", on.unfilled);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let show = generate(&GenerateParams {
            drones: 20,
            seed: 1,
            ..GenerateParams::default()
        })
        .unwrap();
        let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
        let mut input = RecoveryInput::from_incident(
            &show,
            &grid,
            Body::default(),
            MotionLimits::default(),
            100,
            100,
            &[DroneId(0)],
            &[],
        )
        .unwrap();
        input.start = 99;
        assert!(matches!(
            plan_recovery(&input, &RecoveryParams::default()),
            Err(RecoveryError::StartBeforeEnd { .. })
        ));
        input.start = 100;
        input.vacancies.push(DroneId(999));
        assert_eq!(
            plan_recovery(&input, &RecoveryParams::default()),
            Err(RecoveryError::UnknownSlot(DroneId(999)))
        );
        input.vacancies.pop();
        input.vacancies.push(DroneId(0));
        assert_eq!(
            plan_recovery(&input, &RecoveryParams::default()),
            Err(RecoveryError::DuplicateSlot(DroneId(0)))
        );
        input.vacancies.pop();
        input.hidden.clear();
        let plan = plan_recovery(&input, &RecoveryParams::default()).unwrap();
        assert_eq!(plan.unfilled, vec![DroneId(0)]);
        assert_eq!(plan.metrics.fill_rate, 0.0);
    }
}
