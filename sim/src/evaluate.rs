//! Closed-loop scoring: the API every evacuation strategy is judged by.
//!
//! [`evaluate`] flies a [`Scenario`]: the fleet follows the show, failures fire, and every
//! time the base station detects new failures the strategy gets the telemetry (noisy,
//! delayed poses and the detected drones — never the ground-truth mode) and may return a
//! formation plan that the active drones then fly. The [`Outcome`] counts what happened.

use crate::fleet::{Contact, FailureCause, Fleet, Status};
use crate::params::SimParams;
use crate::scenario::Scenario;
use crate::telemetry::{Telemetry, TelemetryFrame};
use serde::{Deserialize, Serialize};
use showguard_shared::footprint::Body;
use showguard_shared::grid::{Grid, GridSpec};
use showguard_shared::plan::FormationPlan;
use showguard_shared::show::{DroneId, Show};
use std::collections::VecDeque;
use std::io::Write;
use std::time::Instant;

/// What a strategy sees when failures are detected.
pub struct Incident<'a> {
    /// The show being flown.
    pub show: &'a Show,
    /// The grid (stage and resolution) plans are expressed on.
    pub grid: &'a Grid,
    /// Current step.
    pub step: u32,
    /// The step the answer takes effect: the current step plus the evaluation's
    /// [`EvalConfig::latency_s`]. Plans start here (the drones fly their trajectories as
    /// commanded until then).
    pub plan_from: u32,
    /// Recent telemetry, oldest first, newest (this step's) last.
    pub telemetry: &'a VecDeque<TelemetryFrame>,
    /// Drones detected as failed since the strategy was last called.
    pub newly_detected: &'a [DroneId],
    /// Every drone detected as failed so far (sorted).
    pub detected: &'a [DroneId],
    /// The simulated fleet itself: ground truth (true states, failure modes, and — by
    /// cloning it and flying the clone on — the future). Only an **oracle** strategy, the
    /// upper bound of the evaluation, may look; every real strategy uses the telemetry.
    pub truth: &'a Fleet,
}

/// A strategy's answer.
#[derive(Debug, Clone, Default)]
pub struct Response {
    /// Plans for the drones that should leave the show trajectory (from the current step on).
    pub plan: Option<FormationPlan>,
    /// The strategy's own estimate of each planned drone's hit probability
    /// (`1 − Psafe` of its plan under the strategy's occupancy); a later response
    /// replaces a drone's earlier estimate.
    pub hit_probability: Vec<(DroneId, f64)>,
    /// The incident's end as the strategy sees it (its fusion's `t_end`): from this step
    /// on, when no detection is pending, the evaluation asks it to [`recover`](Strategy::recover).
    pub t_end: Option<u32>,
    /// The step from which the strategy can recover, when that is before `t_end` (it
    /// plans its recovery around the fallen drones still in the air); the evaluation then
    /// asks it to recover from this step on, and once more at `t_end`.
    pub recover_at: Option<u32>,
    /// Drones that had to move but got no plan (they keep flying the show).
    pub unplaced: usize,
}

/// A strategy's recovery: hidden drones (spares, parked drones) that take over vacant
/// show slots.
#[derive(Debug, Clone, Default)]
pub struct Recovery {
    /// Plans of the drones that move (transit, then the slot's show trajectory).
    pub plan: FormationPlan,
    /// The vacant slots the strategy counted.
    pub vacancies: Vec<DroneId>,
    /// `(slot, drone, rendezvous step)` of every filled slot.
    pub assignments: Vec<(DroneId, DroneId, u32)>,
    /// Hidden drones that could have taken a slot (spares and parked drones).
    pub hidden: usize,
}

/// Why a strategy could not answer (its own error, boxed: strategies live in other crates).
pub type StrategyError = Box<dyn std::error::Error + Send + Sync>;

/// An evacuation strategy.
pub trait Strategy {
    /// Name in reports.
    fn name(&self) -> &str;
    /// Called before each scenario with its seed: forget the previous scenario.
    fn reset(&mut self, _seed: u64) {}
    /// Called when new failures have been detected (at most every
    /// [`EvalConfig::detection_interval`]), and when [`stale`](Strategy::stale) says so.
    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError>;
    /// Called when no detection is pending but some drone has failed (at most every
    /// [`EvalConfig::replan_interval`]): whether what the strategy assumed about the
    /// fallen drones no longer matches the telemetry, so that it wants to
    /// [`respond`](Strategy::respond) again with no new detection. The default: never.
    fn stale(&mut self, _incident: &Incident<'_>) -> bool {
        false
    }
    /// Called once the incident is over (the newest response's `t_end` has passed and no
    /// detection is pending). The default is "no recovery": the show goes on with holes.
    fn recover(&mut self, _incident: &Incident<'_>) -> Result<Option<Recovery>, StrategyError> {
        Ok(None)
    }
}

/// The first baseline: the show just goes on.
#[derive(Debug, Clone, Copy, Default)]
pub struct DoNothing;

impl Strategy for DoNothing {
    fn name(&self) -> &str {
        "do-nothing"
    }

    fn respond(&mut self, _incident: &Incident<'_>) -> Result<Response, StrategyError> {
        Ok(Response::default())
    }
}

/// Knobs of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalConfig {
    /// Simulator parameters.
    pub params: SimParams,
    /// Grid resolution (the time step must equal the show's).
    pub grid: GridSpec,
    /// The drone body.
    pub body: Body,
    /// Seconds simulated before the first onset.
    pub lead_in: f64,
    /// Seconds simulated after the last failed drone is down.
    pub tail: f64,
    /// Steps of telemetry history handed to the strategy.
    pub history: usize,
    /// Minimum time between a call and a refresh (a call because the strategy is
    /// [`stale`](Strategy::stale)), s; it also caps
    /// [`detection_interval`](Self::detection_interval), and it is the least time between
    /// two recoveries an answer's own recovery step asks for (the one at the incident's
    /// end excepted). 0 may call the strategy at every step.
    pub replan_interval: f64,
    /// Minimum time between a call and the next call for newly detected drones, s (at
    /// most [`replan_interval`](Self::replan_interval)); detections made meanwhile wait
    /// and are handed over together. 0: a detection is handed over at the step it is
    /// made, as the pipeline's event-driven stages do, unless an answer is still pending
    /// (the base station's pipeline answers one call at a time).
    pub detection_interval: f64,
    /// A hit that comes sooner than this after its hitter's detection, s, counts in
    /// [`Outcome::hits_within_reaction`] (see [`reaction_time`]).
    pub reaction_s: f64,
    /// How long after a call its answer takes effect, s (a fixed figure, so that runs stay
    /// deterministic: the base station's pipeline time, say its measured p99). The
    /// strategy plans from that step ([`Incident::plan_from`]), the fleet flies on as
    /// commanded meanwhile, and no call or recovery is made while an answer is pending.
    /// 0 applies each answer at the step it was asked for.
    pub latency_s: f64,
}

/// The time a drone at rest needs to move one contact distance (two body radii plus
/// the planning clearance) at the acceleration limit `max_accel`, s: a hit that comes
/// sooner than this after the hitter was detected could not have been avoided by any
/// strategy, unless the drone hit was already moving out of the way.
pub fn reaction_time(body: &Body, max_accel: f64) -> f64 {
    (2.0 * (2.0 * body.radius + body.clearance) / max_accel.max(1e-9)).sqrt()
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            params: SimParams::default(),
            grid: GridSpec::default(),
            body: Body::default(),
            lead_in: 3.0,
            tail: 5.0,
            history: 30,
            replan_interval: 1.0,
            detection_interval: 0.0,
            reaction_s: reaction_time(
                &Body::default(),
                showguard_shared::config::ShowLimits::default().max_accel,
            ),
            latency_s: 0.0,
        }
    }
}

/// What happened in one scenario.
///
/// JSON keys (stable): `strategy`, `drones`, `scheduled_failures`, `detected`,
/// `secondary_hits`, `hits_undetected`, `hits_on_planned`, `hits_within_reaction`, `hits_plan_late`, `cascade_failures`,
/// `active_conflicts`, `down`, `planned_drones`, `parked`, `plan_collision_free`, `plan_valid`, `compute_time_s`, `t_first_onset_s`,
/// `t_last_down_s`, `t_end_s`, `responses`, `response_ms`, `expected_hits`, `path_m`,
/// `vacancies`, `refilled`, `hidden`, `recovery_collision_free`, `recovery_s`,
/// `max_transit_s`, `hits`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// Strategy name.
    pub strategy: String,
    /// Drones in the show.
    pub drones: usize,
    /// Failures of the scenario.
    pub scheduled_failures: usize,
    /// Failures the base station detected.
    pub detected: usize,
    /// Contacts of a failed drone's body with an active drone's.
    pub secondary_hits: usize,
    /// Of those, the ones by a failed drone the base station had not detected yet (no
    /// strategy could have acted on it).
    #[serde(default)]
    pub hits_undetected: usize,
    /// Of those, the ones on a drone flying a plan of the strategy at that moment.
    #[serde(default)]
    pub hits_on_planned: usize,
    /// Of those, the ones that came within [`EvalConfig::reaction_s`] of the hitter's
    /// detection (out of reach of any strategy, unless the drone hit was already moving
    /// away).
    #[serde(default)]
    pub hits_within_reaction: usize,
    /// Of the hits on planned drones, those that came sooner than
    /// [`EvalConfig::reaction_s`] after the drone's first plan began: the plan came too
    /// late to move it away.
    #[serde(default)]
    pub hits_plan_late: usize,
    /// Active drones knocked out by such contacts.
    pub cascade_failures: usize,
    /// Contacts between two active drones.
    pub active_conflicts: usize,
    /// Drones on the ground (or gone) at the end.
    pub down: usize,
    /// Drones that received a plan.
    pub planned_drones: usize,
    /// Planned drones at their plan's final point (within 1 m, still active) when the plan
    /// ends (the incident's `t_end`).
    pub parked: usize,
    /// Whether every plan the strategy returned passed `check_collision_free` (`None`
    /// without plans).
    pub plan_collision_free: Option<bool>,
    /// Every plan valid when given: collision-free with the formation, every plan ending
    /// at rest (parked) and no drone that had to move left without a plan. (Whether the
    /// fleet then really parked them is `parked`.)
    pub plan_valid: Option<bool>,
    /// Time spent inside the strategy, s.
    pub compute_time_s: f64,
    /// First onset, s.
    pub t_first_onset_s: f64,
    /// Last ground contact of a failed drone, s.
    pub t_last_down_s: Option<f64>,
    /// End of the simulation, s.
    pub t_end_s: f64,
    /// Calls of the strategy.
    pub responses: usize,
    /// Wall-clock time of each call, ms.
    pub response_ms: Vec<f64>,
    /// Σ of the strategy's own hit-probability estimates of its planned drones (`None`
    /// when it gave none).
    pub expected_hits: Option<f64>,
    /// Length of each planned drone's commanded path (what it was told to fly from its
    /// first plan on, each plan up to the step a newer one replaced it), m.
    pub path_m: Vec<f64>,
    /// Vacant show slots after the incident (fallen and parked visible drones, or the
    /// strategy's own count when it recovers).
    pub vacancies: usize,
    /// Slots refilled: the assigned drone is active and on the slot's show position
    /// (within 1.5 m) at the end.
    pub refilled: usize,
    /// Hidden drones available to the recovery (0 without recovery).
    pub hidden: usize,
    /// Whether the recovery plan was collision-free with the whole formation (`None`
    /// without recovery).
    pub recovery_collision_free: Option<bool>,
    /// Time from the first recovery (at the incident's `t_end`, or earlier when the
    /// strategy recovers around the fallen drones still in the air) until the last
    /// refilled slot is back, s.
    pub recovery_s: Option<f64>,
    /// Longest transit of any recovery: from the recovery's step to the drone's
    /// rendezvous with its slot, s (`None` without an assignment).
    #[serde(default)]
    pub max_transit_s: Option<f64>,
    /// Every secondary hit.
    pub hits: Vec<Contact>,
}

/// Writes per-step positions as CSV: `step,t,drone,x,y,z,status`.
pub struct Trace<W: Write> {
    out: W,
}

impl<W: Write> Trace<W> {
    /// A trace writing to `out` (header included).
    pub fn new(mut out: W) -> std::io::Result<Self> {
        writeln!(out, "step,t,drone,x,y,z,status")?;
        Ok(Self { out })
    }

    fn record(&mut self, fleet: &Fleet) -> std::io::Result<()> {
        let t = fleet.time();
        for (i, (s, st)) in fleet.states().iter().zip(fleet.status()).enumerate() {
            let status = match st {
                Status::Active => "active",
                Status::Failed {
                    cause: FailureCause::Cascade,
                    ..
                } => "cascade",
                Status::Failed { .. } => "failed",
                Status::Down { .. } => "down",
            };
            writeln!(
                self.out,
                "{},{:.2},{},{:.3},{:.3},{:.3},{}",
                fleet.step_index(),
                t,
                i,
                s.p.x,
                s.p.y,
                s.p.z,
                status
            )?;
        }
        Ok(())
    }
}

/// The failure mode of a drone that hit another, for the log (`cascade` when it was
/// itself knocked down, `active` when it had not failed).
fn hitter_mode(status: &Status) -> &'static str {
    match status {
        Status::Failed {
            cause: FailureCause::Cascade,
            ..
        } => "cascade",
        Status::Failed { guidance, .. } => guidance.mode().class().name(),
        Status::Down { mode: Some(m), .. } => m.class().name(),
        Status::Down { mode: None, .. } | Status::Active => "active",
    }
}

/// The held answer, if it takes effect at step `now`.
fn take_due(queued: &mut Option<(u32, Response)>, now: u32) -> Option<Response> {
    queued.take_if(|(at, _)| now >= *at).map(|(_, r)| r)
}

/// Flies `scenario` with `strategy` and counts the outcome; `trace` receives every step.
pub fn evaluate<W: Write>(
    scenario: &Scenario,
    strategy: &mut dyn Strategy,
    cfg: &EvalConfig,
    mut trace: Option<&mut Trace<W>>,
) -> Result<Outcome, crate::SimError> {
    let show = &scenario.show;
    if (cfg.grid.dt - show.dt()).abs() > 1e-9 {
        return Err(crate::SimError::Scenario(format!(
            "grid step {} s differs from the show's {} s",
            cfg.grid.dt,
            show.dt()
        )));
    }
    let grid = show
        .grid(cfg.grid)
        .map_err(|e| crate::SimError::Scenario(e.to_string()))?;
    if !(cfg.latency_s.is_finite() && cfg.latency_s >= 0.0) {
        return Err(crate::SimError::Scenario(format!(
            "latency {} s: expected seconds ≥ 0",
            cfg.latency_s
        )));
    }
    let latency_steps = (cfg.latency_s / show.dt()).round() as u32;
    strategy.reset(scenario.seed);
    let params = cfg.params;
    let mut fleet = scenario.fleet(params, cfg.body.radius, cfg.lead_in);
    let mut telemetry = Telemetry::new(params.telemetry, show.drones().len(), show.dt(), scenario.seed);
    let mut frames: VecDeque<TelemetryFrame> = VecDeque::new();
    let mut out = Outcome {
        strategy: strategy.name().to_string(),
        drones: show.drones().len(),
        scheduled_failures: scenario.failures.len(),
        detected: 0,
        secondary_hits: 0,
        hits_undetected: 0,
        hits_on_planned: 0,
        hits_within_reaction: 0,
        hits_plan_late: 0,
        cascade_failures: 0,
        active_conflicts: 0,
        down: 0,
        planned_drones: 0,
        parked: 0,
        plan_collision_free: None,
        plan_valid: None,
        compute_time_s: 0.0,
        t_first_onset_s: scenario.first_onset(),
        t_last_down_s: None,
        t_end_s: 0.0,
        responses: 0,
        response_ms: Vec::new(),
        expected_hits: None,
        path_m: Vec::new(),
        vacancies: 0,
        refilled: 0,
        hidden: 0,
        recovery_collision_free: None,
        recovery_s: None,
        max_transit_s: None,
        hits: Vec::new(),
    };
    // When to ask for a recovery: at each answer's own recovery step (its movers at rest,
    // whatever later answers moved since), at most once per replan interval, and again at
    // the incident's end (the latest `t_end` answered, and never before the latest
    // recovery step).
    let mut recover_steps: std::collections::BTreeSet<u32> = std::collections::BTreeSet::new();
    let mut recover_at: Option<u32> = None;
    let recover_every = (cfg.replan_interval / show.dt()).round().max(1.0) as u32;
    let mut t_end_at: Option<u32> = None;
    let mut recovered_at: Option<u32> = None;
    let mut recoveries: Vec<Recovery> = Vec::new();
    let mut first_recovery: Option<u32> = None;
    // Per planned drone: the step its plan ends (parked by then) and whether it was.
    let mut parked_at: std::collections::BTreeMap<DroneId, (u32, bool)> = std::collections::BTreeMap::new();
    let mut planned: Vec<(DroneId, nalgebra::Point3<f64>)> = Vec::new();
    // Per planned drone: its current plan and the length already flown on earlier ones.
    let mut commanded: std::collections::BTreeMap<DroneId, (showguard_shared::Trajectory, f64)> =
        std::collections::BTreeMap::new();
    let mut hit_probability: std::collections::BTreeMap<DroneId, f64> = std::collections::BTreeMap::new();
    // When each planned drone's first plan began, s.
    let mut first_plan_at: std::collections::BTreeMap<DroneId, f64> = std::collections::BTreeMap::new();
    let mut detected: Vec<DroneId> = Vec::new();
    // When each failed drone was detected, s (for the reaction-time count and the log).
    let mut detected_at: std::collections::BTreeMap<DroneId, f64> = std::collections::BTreeMap::new();
    let mut pending: Vec<DroneId> = Vec::new();
    let mut last_call: Option<f64> = None;
    // An answer on its way: the step it takes effect and the answer.
    let mut queued: Option<(u32, Response)> = None;
    // The simulation runs at least until every plan has been flown to its end.
    let mut plans_until = 0u32;
    let last_step = show.n_steps() as u32 - 1;
    let mut quiet_since: Option<f64> = None;
    let mut off_path: std::collections::BTreeSet<usize> = std::collections::BTreeSet::new();
    while fleet.step_index() < last_step {
        let ev = fleet.advance();
        out.secondary_hits += ev.secondary_hits.len();
        out.active_conflicts += ev.active_conflicts.len();
        // What each drone flies ("show" or its plan's span), and how far it is from where
        // that trajectory puts it now (a drone knocked off its path, or one chasing a jump
        // in its reference, shows here).
        let state = |d: DroneId| {
            commanded.get(&d).map_or("show".to_string(), |(t, _)| {
                format!("plan {}..{}", t.start_step(), t.end_step())
            })
        };
        let off = |d: DroneId| {
            let traj = commanded
                .get(&d)
                .map(|(t, _)| t)
                .filter(|t| fleet.step_index() >= t.start_step())
                .unwrap_or(&show.drones()[d.0 as usize].trajectory);
            (fleet.states()[d.0 as usize].p - traj.at_clamped(fleet.step_index())).norm()
        };
        if tracing::enabled!(tracing::Level::TRACE) {
            for (i, st) in fleet.states().iter().enumerate() {
                let d = DroneId(i as u32);
                if !matches!(fleet.status()[i], Status::Active) || off_path.contains(&i) {
                    continue;
                }
                let off_m = off(d);
                if off_m <= 1.0 {
                    continue;
                }
                off_path.insert(i);
                tracing::trace!(
                    strategy = strategy.name(),
                    step = fleet.step_index(),
                    drone = i,
                    on = state(d),
                    off_m,
                    speed = st.v.norm(),
                    "active drone off its commanded path"
                );
            }
        }
        for c in &ev.active_conflicts {
            tracing::debug!(
                strategy = strategy.name(),
                step = fleet.step_index(),
                a = c.a.0,
                b = c.b.0,
                a_on = state(c.a),
                b_on = state(c.b),
                a_off_m = off(c.a),
                b_off_m = off(c.b),
                distance = c.distance,
                "active-active conflict"
            );
        }
        out.cascade_failures += ev
            .failed
            .iter()
            .filter(|(_, c)| *c == FailureCause::Cascade)
            .count();
        for h in &ev.secondary_hits {
            let seen = detected.binary_search(&h.a).is_ok();
            if detected_at
                .get(&h.a)
                .is_some_and(|t| fleet.time() - t < cfg.reaction_s)
            {
                out.hits_within_reaction += 1;
            }
            if !seen {
                out.hits_undetected += 1;
            } else if commanded.contains_key(&h.b) {
                out.hits_on_planned += 1;
                if first_plan_at
                    .get(&h.b)
                    .is_some_and(|t| fleet.time() - t < cfg.reaction_s)
                {
                    out.hits_plan_late += 1;
                }
            }
            tracing::debug!(
                strategy = strategy.name(),
                step = fleet.step_index(),
                failed = h.a.0,
                hit = h.b.0,
                detected = seen,
                since_detection_s = detected_at.get(&h.a).map(|t| fleet.time() - t),
                since_plan_s = commanded
                    .get(&h.b)
                    .map(|(t, _)| fleet.time() - f64::from(t.start_step()) * show.dt()),
                hit_on = commanded.get(&h.b).map_or("show".to_string(), |(t, _)| {
                    format!("plan {}..{}", t.start_step(), t.end_step())
                }),
                hitter_mode = hitter_mode(&fleet.status()[h.a.0 as usize]),
                "secondary hit"
            );
        }
        out.hits.extend(ev.secondary_hits);
        let (frame, newly) = telemetry.observe(&fleet);
        frames.push_back(frame);
        while frames.len() > cfg.history.max(1) {
            frames.pop_front();
        }
        out.detected += newly.len();
        detected_at.extend(newly.iter().map(|d| (*d, fleet.time())));
        detected.extend_from_slice(&newly);
        detected.sort();
        pending.extend_from_slice(&newly);
        let since = |interval: f64| last_call.is_none_or(|t| fleet.time() - t >= interval - 1e-9);
        let (due, due_detection) = (
            since(cfg.replan_interval),
            since(cfg.detection_interval.min(cfg.replan_interval)),
        );
        // The answer that takes effect now (the pipeline is free for the next call) …
        let mut landed: Vec<Response> = take_due(&mut queued, fleet.step_index()).into_iter().collect();
        let plan_from = fleet.step_index() + latency_steps;
        let incident = Incident {
            show,
            grid: &grid,
            step: fleet.step_index(),
            plan_from,
            telemetry: &frames,
            newly_detected: &pending,
            detected: &detected,
            truth: &fleet,
        };
        // (`due` implies `due_detection`: the detection interval is capped by the other.)
        let call = queued.is_none()
            && ((due_detection && !pending.is_empty())
                || (due && !detected.is_empty() && strategy.stale(&incident)));
        if call {
            last_call = Some(fleet.time());
            let started = Instant::now();
            let response = strategy.respond(&incident).map_err(|e| {
                crate::SimError::Strategy(format!("{} at step {}: {e}", strategy.name(), incident.step))
            })?;
            let elapsed = started.elapsed().as_secs_f64();
            pending.clear();
            out.compute_time_s += elapsed;
            out.responses += 1;
            out.response_ms.push(elapsed * 1e3);
            queued = Some((plan_from, response));
        }
        // … and the one of this call, without latency.
        landed.extend(take_due(&mut queued, fleet.step_index()));
        for response in landed {
            hit_probability.extend(response.hit_probability);
            if let Some(t) = response.t_end {
                t_end_at = Some(t_end_at.map_or(t, |r| r.max(t)));
            }
            if let Some(t) = response.recover_at.or(response.t_end) {
                recover_at = Some(recover_at.map_or(t, |r| r.max(t)));
                recover_steps.insert(t);
            }
            if let Some(plan) = response.plan {
                let movers = plan.plans.iter().map(|p| p.drone).collect();
                let check = with_formation(&plan, &fleet, &commanded, &detected)
                    .check_collision_free_for(&grid, &cfg.body, &movers);
                if let Err(c) = &check {
                    tracing::warn!(
                        strategy = strategy.name(),
                        step = fleet.step_index(),
                        "plan is not collision-free: {c}"
                    );
                }
                let ok = check.is_ok();
                plans_until = plan
                    .plans
                    .iter()
                    .map(|p| p.trajectory.end_step())
                    .fold(plans_until, u32::max);
                out.plan_collision_free = Some(out.plan_collision_free.unwrap_or(true) && ok);
                let at_rest = plan.plans.iter().all(|p| {
                    let pts = p.trajectory.points();
                    pts.len() < 2 || (pts[pts.len() - 1] - pts[pts.len() - 2]).norm() < 1e-6
                });
                let valid = ok && at_rest && response.unplaced == 0;
                out.plan_valid = Some(out.plan_valid.unwrap_or(true) && valid);
                for p in plan.plans {
                    let end = *p
                        .trajectory
                        .points()
                        .last()
                        .unwrap_or(&fleet.states()[p.drone.0 as usize].p);
                    planned.retain(|(d, _)| *d != p.drone);
                    planned.push((p.drone, end));
                    parked_at.insert(p.drone, (p.trajectory.end_step(), false));
                    let start = p.trajectory.start_step();
                    let flown = commanded.get(&p.drone).map_or(0.0, |(old, before)| {
                        before + path_length(old, old.start_step(), start)
                    });
                    first_plan_at
                        .entry(p.drone)
                        .or_insert(f64::from(start) * show.dt());
                    commanded.insert(p.drone, (p.trajectory.clone(), flown));
                    fleet.set_plan(p.drone, p.trajectory);
                }
            }
        }
        // Evacuees and detoured drones are judged parked where their plan ends.
        let now = fleet.step_index();
        for (d, end) in &planned {
            if let Some((at, ok)) = parked_at.get_mut(d)
                && *at == now
            {
                let i = d.0 as usize;
                *ok =
                    matches!(fleet.status()[i], Status::Active) && (fleet.states()[i].p - end).norm() <= 1.0;
            }
        }
        // An answer's recovery step comes once its movers are at rest; the strategy plans
        // around the drones later answers still have on their way.
        let reached = recover_steps.range(..=now).next_back().copied();
        let end = t_end_at.map(|t| recover_at.map_or(t, |r| t.max(r)));
        let targets = [reached, end];
        let after = |t: u32| now >= t && recovered_at.is_none_or(|r| r < t);
        let rested = recovered_at.is_none_or(|r| now - r >= recover_every);
        let due = reached.is_some_and(|t| after(t) && rested) || end.is_some_and(after);
        if pending.is_empty() && queued.is_none() && due {
            recovered_at = Some(now);
            first_recovery.get_or_insert(now);
            let incident = Incident {
                show,
                grid: &grid,
                step: now,
                plan_from: now,
                telemetry: &frames,
                newly_detected: &[],
                detected: &detected,
                truth: &fleet,
            };
            let rec = strategy.recover(&incident).map_err(|e| {
                crate::SimError::Strategy(format!("{} recovery at step {now}: {e}", strategy.name()))
            })?;
            if out.path_m.is_empty() {
                // Evacuation paths end where recovery begins.
                out.path_m = commanded
                    .values()
                    .map(|(t, before)| before + path_length(t, t.start_step(), now + 1))
                    .collect();
            }
            if let Some(rec) = rec {
                // Checked until the show ends, for the recovery's drones and every drone an
                // earlier plan or recovery commanded: a parked drone the recovery leaves
                // where it is hovers on while the show flies past.
                let mut movers: std::collections::HashSet<DroneId> =
                    rec.plan.plans.iter().map(|p| p.drone).collect();
                movers.extend(commanded.keys().copied().filter(|d| {
                    matches!(fleet.status()[d.0 as usize], Status::Active)
                        && detected.binary_search(d).is_err()
                }));
                let check = with_formation_until(&rec.plan, &fleet, &commanded, &detected, Some(last_step))
                    .check_collision_free_for(&grid, &cfg.body, &movers);
                if let Err(c) = &check {
                    // What each drone of the conflict flies: this recovery's plan (to a
                    // slot or idle), an earlier command, or its show.
                    let role = |d: DroneId| {
                        let slot = rec.assignments.iter().find(|a| a.1 == d).map(|a| a.0);
                        match (
                            rec.plan.plans.iter().find(|p| p.drone == d),
                            slot,
                            commanded.get(&d),
                        ) {
                            (Some(p), Some(s), _) => format!(
                                "to slot {s} ({}..{})",
                                p.trajectory.start_step(),
                                p.trajectory.end_step()
                            ),
                            (Some(p), None, _) => {
                                format!(
                                    "idle ({}..{})",
                                    p.trajectory.start_step(),
                                    p.trajectory.end_step()
                                )
                            }
                            (None, _, Some((t, _))) => {
                                format!("commanded ({}..{})", t.start_step(), t.end_step())
                            }
                            (None, _, None) => "show".to_string(),
                        }
                    };
                    let (a_on, b_on) = match c {
                        showguard_shared::plan::PlanConflict::Collision { a, b, .. } => (role(*a), role(*b)),
                        _ => (String::new(), String::new()),
                    };
                    tracing::warn!(
                        strategy = strategy.name(),
                        step = now,
                        a_on,
                        b_on,
                        "recovery is not collision-free: {c}"
                    );
                }
                tracing::debug!(
                    strategy = strategy.name(),
                    step = now,
                    assignments = ?rec.assignments.iter().map(|a| (a.0 .0, a.1 .0, a.2)).collect::<Vec<_>>(),
                    "recovery (slot, drone, rendezvous)"
                );
                out.recovery_collision_free =
                    Some(out.recovery_collision_free.unwrap_or(true) && check.is_ok());
                let back = rec.assignments.iter().map(|a| a.2).max().unwrap_or(now);
                if let Some(longest) = rec.assignments.iter().map(|a| a.2.saturating_sub(now)).max() {
                    let s = f64::from(longest) * show.dt();
                    out.max_transit_s = Some(out.max_transit_s.map_or(s, |m| m.max(s)));
                }
                plans_until = plans_until.max(back + (2.0 / show.dt()).ceil() as u32);
                for p in &rec.plan.plans {
                    // A parked drone the recovery takes before its evacuation plan ends
                    // (that plan had come to rest) is judged parked now.
                    if let Some((at, ok)) = parked_at.get_mut(&p.drone)
                        && *at > now
                    {
                        let i = p.drone.0 as usize;
                        let end = commanded
                            .get(&p.drone)
                            .and_then(|(t, _)| t.points().last().copied())
                            .unwrap_or(fleet.states()[i].p);
                        *at = now;
                        *ok = matches!(fleet.status()[i], Status::Active)
                            && (fleet.states()[i].p - end).norm() <= 1.0;
                    }
                    let flown = commanded.get(&p.drone).map_or(0.0, |(old, before)| {
                        before + path_length(old, old.start_step(), now)
                    });
                    commanded.insert(p.drone, (p.trajectory.clone(), flown));
                    fleet.set_plan(p.drone, p.trajectory.clone());
                }
                recoveries.push(rec);
            }
        }
        if let Some(tr) = trace.as_deref_mut() {
            tr.record(&fleet)
                .map_err(|e| crate::SimError::Io(format!("trace: {e}")))?;
        }
        // Flying on while an incident, a plan or a recovery that is due is not over.
        let recovery_due = recover_steps
            .iter()
            .copied()
            .chain(targets.into_iter().flatten())
            .any(|t| recovered_at.is_none_or(|r| r < t));
        if fleet.incident_in_progress()
            || fleet.step_index() < plans_until
            || recovery_due
            || queued.is_some()
        {
            quiet_since = None;
        } else {
            let t = fleet.time();
            let since = *quiet_since.get_or_insert(t);
            if t - since >= cfg.tail {
                break;
            }
        }
    }
    out.t_end_s = fleet.time();
    out.down = fleet
        .status()
        .iter()
        .filter(|s| matches!(s, Status::Down { .. }))
        .count();
    out.t_last_down_s = fleet
        .status()
        .iter()
        .filter_map(|s| {
            if let Status::Down { t, mode: Some(_) } = s {
                Some(*t)
            } else {
                None
            }
        })
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    // A planned drone that then failed on its own (a scheduled failure whose onset came
    // after its plan) is a failed drone, not a plan that did not park.
    planned.retain(|(d, _)| !scenario.failures.iter().any(|f| f.drone == *d));
    out.planned_drones = planned.len();
    let end_step = fleet.step_index();
    if !recoveries.is_empty() {
        // Every recovery of the scenario: the vacancies any of them saw, each filled when
        // a drone assigned to it (by any recovery) is on it at the end.
        let mut vacancies: Vec<DroneId> = recoveries
            .iter()
            .flat_map(|r| r.vacancies.iter().copied())
            .collect();
        vacancies.sort();
        vacancies.dedup();
        let on_slot = |slot: DroneId, d: DroneId| {
            let i = d.0 as usize;
            matches!(fleet.status()[i], Status::Active)
                && (fleet.states()[i].p - show.drones()[slot.0 as usize].trajectory.at_clamped(end_step))
                    .norm()
                    <= 1.5
        };
        let assignments: Vec<(DroneId, DroneId, u32)> = recoveries
            .iter()
            .flat_map(|r| r.assignments.iter().copied())
            .collect();
        out.vacancies = vacancies.len();
        out.refilled = vacancies
            .iter()
            .filter(|&&v| {
                assignments
                    .iter()
                    .any(|&(slot, d, _)| slot == v && on_slot(slot, d))
            })
            .count();
        // The hidden drones: those of each recovery plus the ones earlier recoveries had
        // already sent into slots.
        let mut sent: Vec<DroneId> = Vec::new();
        out.hidden = 0;
        for r in &recoveries {
            out.hidden = out.hidden.max(r.hidden + sent.len());
            sent.extend(r.assignments.iter().map(|a| a.1));
            sent.sort();
            sent.dedup();
        }
        for &(slot, d, at) in &assignments {
            if !on_slot(slot, d) {
                let i = d.0 as usize;
                tracing::debug!(strategy = strategy.name(), slot = slot.0, drone = d.0, rendezvous = at, end_step, status = ?fleet.status()[i], "slot not refilled");
            }
        }
        let from = first_recovery.unwrap_or(end_step);
        out.recovery_s = assignments
            .iter()
            .filter(|a| on_slot(a.0, a.1))
            .map(|a| f64::from(a.2.saturating_sub(from)) * show.dt())
            .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    } else {
        // No recovery: every fallen or moved visible drone leaves a hole.
        out.vacancies = show
            .drones()
            .iter()
            .filter(|d| {
                !d.hidden
                    && (!matches!(fleet.status()[d.id.0 as usize], Status::Active)
                        || commanded.contains_key(&d.id))
            })
            .count();
    }
    for (d, _) in &planned {
        if !parked_at.get(d).is_some_and(|(_, ok)| *ok) {
            tracing::debug!(
                strategy = strategy.name(),
                drone = d.0,
                "planned drone not parked when its plan ended"
            );
        }
    }
    out.parked = planned
        .iter()
        .filter(|(d, _)| parked_at.get(d).is_some_and(|(_, ok)| *ok))
        .count();
    if recovered_at.is_none() {
        out.path_m = commanded
            .values()
            .map(|(t, before)| before + path_length(t, t.start_step(), t.end_step() + 1))
            .collect();
    }
    out.expected_hits = (!hit_probability.is_empty()).then(|| hit_probability.values().sum());
    Ok(out)
}

/// The plan and every other active drone's current reference (an earlier plan, held at
/// its last point, or the show) from the plan's first step to its last: the formation the
/// plan has to be collision-free with.
fn with_formation(
    plan: &FormationPlan,
    fleet: &Fleet,
    commanded: &std::collections::BTreeMap<DroneId, (showguard_shared::Trajectory, f64)>,
    detected: &[DroneId],
) -> FormationPlan {
    with_formation_until(plan, fleet, commanded, detected, None)
}

/// [`with_formation`] to step `until` at least (when given), each plan held at its last
/// point after its end as the fleet holds it.
fn with_formation_until(
    plan: &FormationPlan,
    fleet: &Fleet,
    commanded: &std::collections::BTreeMap<DroneId, (showguard_shared::Trajectory, f64)>,
    detected: &[DroneId],
    until: Option<u32>,
) -> FormationPlan {
    let Some(from) = plan.plans.iter().map(|p| p.trajectory.start_step()).min() else {
        return plan.clone();
    };
    let to = plan
        .plans
        .iter()
        .map(|p| p.trajectory.end_step())
        .max()
        .unwrap_or(from)
        .max(until.unwrap_or(0));
    let mut all = plan.clone();
    if until.is_some() {
        for p in &mut all.plans {
            let t = &p.trajectory;
            if t.end_step() < to {
                let pts = (t.start_step()..=to).map(|s| t.at_clamped(s)).collect();
                if let Ok(held) = showguard_shared::Trajectory::new(t.start_step(), pts) {
                    p.trajectory = held;
                }
            }
        }
    }
    let show = fleet.show();
    for (i, st) in fleet.status().iter().enumerate() {
        let id = DroneId(i as u32);
        if !matches!(st, Status::Active)
            || detected.binary_search(&id).is_ok()
            || plan.plans.iter().any(|p| p.drone == id)
        {
            continue;
        }
        let traj = commanded
            .get(&id)
            .map_or(&show.drones()[i].trajectory, |(t, _)| t);
        let pts = (from..=to)
            .map(|s| {
                if s < traj.start_step() {
                    show.drones()[i].trajectory.at_clamped(s)
                } else {
                    traj.at_clamped(s)
                }
            })
            .collect();
        if let Ok(trajectory) = showguard_shared::Trajectory::new(from, pts) {
            all.plans.push(showguard_shared::plan::DronePlan {
                drone: id,
                trajectory,
            });
        }
    }
    all
}

/// Length of `traj` between steps `from` and `to` (exclusive; clamped to its samples), m.
fn path_length(traj: &showguard_shared::Trajectory, from: u32, to: u32) -> f64 {
    let pts = traj.points();
    let a = from.saturating_sub(traj.start_step()) as usize;
    let b = (to.saturating_sub(traj.start_step()) as usize).min(pts.len());
    if b <= a + 1 {
        return 0.0;
    }
    pts[a..b].windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}
