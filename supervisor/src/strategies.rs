//! The evacuation strategies scored by `showguard eval strategies`.
//!
//! Each strategy runs the whole pipeline in process on what the simulated base station
//! hears (telemetry, detections) and answers with a formation plan the simulated fleet
//! then flies ([`showguard_sim::evaluate`]):
//!
//! | name | occupancy | motion of the drones that must move |
//! |---|---|---|
//! | `do-nothing` | — | none: the show goes on ([`showguard_sim::evaluate::DoNothing`]) |
//! | `hover` | learned | brake at the acceleration limit and hover where they stop |
//! | `land` | learned | brake, then descend straight down and land |
//! | `straight-line` | learned | straight line to the nearest free parking cell (no probabilities) |
//! | `rrt-dag-cv` | constant velocity | RRT-DAG + prioritized merge |
//! | `rrt-dag-learned` | learned | RRT-DAG + prioritized merge (the product) |
//! | `rrt-dag-oracle` | ground truth | RRT-DAG + prioritized merge (the upper bound) |
//!
//! "Who must move" is the planner's [`who_moves`] on the strategy's own fusion: the
//! evacuation set (in the hit zone at `t0`) and the detour set (show path enters it).
//!
//! Across the calls of one scenario a strategy keeps the rollouts of every fallen drone
//! (predicted when it is first detected, and again whenever the telemetry shows the
//! prediction no longer holds: [`RolloutSet::is_stale`]) and the plans it already
//! gave; each call
//! fuses all fallen drones so far and plans against the formation **as commanded** (drones
//! already sent away are where their plans put them), so a drone parked safely by an
//! earlier call stays put unless a newer failure threatens it.

use nalgebra::Point3;
use showguard_fusion::{DroneRollouts, Fusion, FusionParams, fall_occupancy_with_margin, fuse_parts};
use showguard_planner::commanded::{By, Commanded};
use showguard_planner::prioritized::RrtDagPlanner;
use showguard_planner::risk::RiskField;
use showguard_planner::straight_line::StraightLine;
use showguard_planner::{MotionLimits, brake_trajectory, who_moves};
use showguard_predictor::baseline::ConstantVelocity;
use showguard_predictor::learned::Learned;
use showguard_predictor::{Predictor, RolloutSet, RolloutSpec, Staleness};
use showguard_shared::Trajectory;
use showguard_shared::config::Config;
use showguard_shared::footprint::Body;
use showguard_shared::ipc::{IncidentHeader, MAX_FALLEN};
use showguard_shared::occupancy::Occupancy;
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::tracking::ShowLag;
use showguard_sim::evaluate::{DoNothing, Incident, Recovery, Response, Strategy, StrategyError};
use std::collections::BTreeMap;

/// The strategy names of `eval strategies`, in report order.
pub const NAMES: [&str; 7] = [
    "do-nothing",
    "hover",
    "land",
    "straight-line",
    "rrt-dag-cv",
    "rrt-dag-learned",
    "rrt-dag-oracle",
];

/// Errors building a strategy.
#[derive(Debug, thiserror::Error)]
pub enum StrategyBuildError {
    /// A name that is not one of [`NAMES`].
    #[error("unknown strategy {0:?} (known: {known})", known = NAMES.join(", "))]
    Unknown(String),
    /// The learned predictor's weights cannot be loaded.
    #[error("learned predictor: {0}")]
    Model(#[from] showguard_predictor::weights::ModelError),
}

/// Where a strategy's occupancy comes from.
enum Source {
    /// A predictor's rollouts from the telemetry.
    Predicted(Box<dyn Predictor>),
    /// The ground truth: the future of each fallen drone, flown by a fork of the fleet.
    Oracle,
}

/// How the drones that must move, move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Motion {
    Hover,
    Land,
    StraightLine,
    RrtDag,
}

/// The knobs every pipeline strategy shares, from the configuration.
#[derive(Debug, Clone)]
pub struct StrategyParams {
    /// Rollouts per fallen drone.
    pub rollouts: usize,
    /// Rollout horizon, steps.
    pub horizon: usize,
    /// Radius within which neighbours enter a fallen drone's window, m.
    pub neighbour_radius: f64,
    /// Fusion thresholds and parking band.
    pub fusion: FusionParams,
    /// The RRT-DAG planner and its merge.
    pub rrt: RrtDagPlanner,
    /// The straight-line baseline.
    pub straight: StraightLine,
    /// The drone body.
    pub body: Body,
    /// Recovery after `t_end` (`[recovery]`).
    pub recovery: showguard_recovery::RecoveryParams,
    /// Limits of the recovery transits (the show's, slower horizontally).
    pub transit_limits: MotionLimits,
    /// The learned predictor's model manifest (`pipeline.model`; `None`: the shipped one).
    pub model: Option<std::path::PathBuf>,
    /// Scale of the learned predictor's sampling noise (`pipeline.sigma_scale`).
    pub sigma_scale: f64,
    /// The tracking model of the recovery transits (`[tracking]`).
    pub tracking: showguard_shared::config::TrackingConfig,
}

impl StrategyParams {
    /// The pipeline's settings (`[pipeline]`, `[planner]`, `[limits]`, `[drone]`).
    pub fn from_config(cfg: &Config) -> Self {
        let limits = MotionLimits::from(&cfg.limits);
        Self {
            rollouts: cfg.pipeline.rollouts,
            horizon: (cfg.pipeline.horizon_s / cfg.grid.dt).ceil() as usize,
            neighbour_radius: cfg.pipeline.neighbour_radius,
            fusion: showguard_fusion::stage::params_of(cfg),
            rrt: RrtDagPlanner::from_config(cfg),
            straight: StraightLine {
                limits,
                ..StraightLine::default()
            },
            body: cfg.drone,
            recovery: showguard_recovery::stage::params_of(cfg),
            transit_limits: showguard_recovery::stage::transit_limits(cfg),
            model: cfg.pipeline.model_path().map(Into::into),
            sigma_scale: cfg.pipeline.sigma_scale,
            tracking: cfg.tracking,
        }
    }
}

/// The strategy called `name` (one of [`NAMES`]).
pub fn build(name: &str, params: &StrategyParams) -> Result<Box<dyn Strategy>, StrategyBuildError> {
    let learned = || -> Result<Source, StrategyBuildError> {
        Ok(Source::Predicted(Box::new(
            Learned::load(params.model.as_deref())?.with_sigma_scale(params.sigma_scale),
        )))
    };
    let (motion, source) = match name {
        "do-nothing" => return Ok(Box::new(DoNothing)),
        "hover" => (Motion::Hover, learned()?),
        "land" => (Motion::Land, learned()?),
        "straight-line" => (Motion::StraightLine, learned()?),
        "rrt-dag-cv" => (
            Motion::RrtDag,
            Source::Predicted(Box::new(ConstantVelocity::default())),
        ),
        "rrt-dag-learned" => (Motion::RrtDag, learned()?),
        "rrt-dag-oracle" => (Motion::RrtDag, Source::Oracle),
        other => return Err(StrategyBuildError::Unknown(other.to_string())),
    };
    let name = NAMES.iter().find(|n| **n == name).copied().unwrap_or("?");
    Ok(Box::new(PipelineStrategy {
        name,
        motion,
        source,
        params: params.clone(),
        seed: 0,
        occupancy: BTreeMap::new(),
        rollouts: BTreeMap::new(),
        commanded: Commanded::new(),
        took_over: BTreeMap::new(),
        last: None,
        lag: None,
    }))
}

/// What one call of a pipeline strategy decided (the newest call is kept for reports).
#[derive(Debug, Clone)]
pub struct Decision {
    /// The fusion of every fallen drone so far.
    pub fusion: Fusion,
    /// The drones that had to move.
    pub movers: usize,
    /// The plan given.
    pub plan: FormationPlan,
}

/// A strategy made of an occupancy source and a motion rule (see the module table).
pub struct PipelineStrategy {
    name: &'static str,
    motion: Motion,
    source: Source,
    params: StrategyParams,
    seed: u64,
    /// `Pr_v` of every fallen drone so far (from its newest rollouts), by drone; a drone
    /// that has left the stage has an empty one.
    occupancy: BTreeMap<u32, Occupancy>,
    /// The rollouts behind each occupancy (to tell when they no longer hold).
    rollouts: BTreeMap<u32, RolloutSet>,
    /// Plans already given, by drone.
    commanded: Commanded,
    /// Slots taken over by the recoveries so far: hidden drone → slot.
    took_over: BTreeMap<DroneId, DroneId>,
    last: Option<Decision>,
    /// The show's lag traces in the newest wind reading (made at the first recovery of a
    /// flight, again when the reading moves).
    lag: Option<ShowLag>,
}

/// FNV-style mix of the scenario seed and the step.
fn mix(seed: u64, step: u32) -> u64 {
    let h = (0xcbf2_9ce4_8422_2325u64 ^ seed).wrapping_mul(0x100_0000_01b3) ^ u64::from(step);
    h.wrapping_mul(0x100_0000_01b3) ^ (h >> 29)
}

impl PipelineStrategy {
    /// The newest decision (for reports).
    pub fn last(&self) -> Option<&Decision> {
        self.last.as_ref()
    }

    /// The show's lag traces in the wind reading `wind` (made again when the reading has
    /// moved); `None` with `[tracking]` switched off.
    fn lag_in(&mut self, show: &Show, wind: [f64; 2]) -> Option<&ShowLag> {
        let p = &self.params;
        ShowLag::cached(
            &mut self.lag,
            show,
            &p.tracking,
            wind,
            p.body.radius,
            p.rrt.threads,
        )
    }

    /// The fallen drones whose rollouts no longer describe them, judged on the newest
    /// telemetry frame ([`RolloutSet::is_stale`]: in the air, off every rollout).
    fn stale_drones(&self, incident: &Incident<'_>) -> Vec<DroneId> {
        let Some(frame) = incident.telemetry.back() else {
            return Vec::new();
        };
        let step = showguard_telemetry::measured_step(frame, incident.show.dt());
        let rule = Staleness::default();
        self.rollouts
            .iter()
            .filter(|(d, set)| {
                frame
                    .poses
                    .get(**d as usize)
                    .is_some_and(|pose| set.is_stale(incident.grid.stage(), &pose.p, step, &rule))
            })
            .map(|(d, _)| DroneId(*d))
            .collect()
    }

    /// The fallen drones still in the air, as their rollouts from the newest frame's step
    /// on, each cut where it touches down or leaves the stage
    /// ([`showguard_fusion::hazard_len`]): the recovery's obstacles.
    fn airborne_rollouts(&self, incident: &Incident<'_>) -> Vec<(DroneId, Trajectory)> {
        let Some(frame) = incident.telemetry.back() else {
            return Vec::new();
        };
        let grid = incident.grid;
        let stage = grid.stage();
        let ground = stage.min().z + Staleness::default().ground_m;
        self.rollouts
            .iter()
            .filter(|(d, _)| {
                frame
                    .poses
                    .get(**d as usize)
                    .is_some_and(|pose| stage.contains(&pose.p) && pose.p.z > ground)
            })
            .flat_map(|(d, set)| {
                showguard_recovery::rollout_obstacles(
                    grid,
                    self.params.body.radius,
                    DroneId(*d),
                    set.start_step,
                    &set.paths,
                    incident.step,
                )
            })
            .collect()
    }

    /// Rollouts for the newly detected drones.
    fn predict(
        &mut self,
        incident: &Incident<'_>,
        new: &[DroneId],
    ) -> Result<Vec<RolloutSet>, StrategyError> {
        match &mut self.source {
            Source::Predicted(p) => {
                let mut sets = Vec::new();
                for chunk in new.chunks(MAX_FALLEN) {
                    let windows = showguard_telemetry::incident_windows(
                        incident.telemetry,
                        chunk,
                        self.params.neighbour_radius,
                        8,
                        incident.show.dt(),
                    );
                    let mut h = IncidentHeader {
                        n_fallen: chunk.len() as u32,
                        t0_step: incident.step,
                        wind: incident
                            .telemetry
                            .back()
                            .map_or([0.0; 2], |f| f.wind.map(|w| w as f32)),
                        ..IncidentHeader::default()
                    };
                    for (i, &d) in chunk.iter().enumerate() {
                        h.set_fallen(i, incident.show, d, showguard_shared::ipc::reason::SIM);
                    }
                    let inputs = showguard_predictor::stage::inputs_of(&h, &windows);
                    let spec = RolloutSpec {
                        n: self.params.rollouts,
                        horizon: self.params.horizon,
                        dt: incident.show.dt(),
                        seed: mix(self.seed, incident.step),
                    };
                    sets.extend(p.predict(&inputs, &spec)?);
                }
                Ok(sets)
            }
            Source::Oracle => {
                // Fly a fork of the fleet on: the fallen drones' true futures.
                let mut fork = incident.truth.clone();
                let start = fork.step_index();
                let mut paths: Vec<Vec<Point3<f64>>> =
                    new.iter().map(|d| vec![fork.states()[d.0 as usize].p]).collect();
                for _ in 0..self.params.horizon {
                    fork.advance();
                    for (path, d) in paths.iter_mut().zip(new) {
                        path.push(fork.states()[d.0 as usize].p);
                    }
                }
                Ok(new
                    .iter()
                    .zip(paths)
                    .map(|(d, path)| RolloutSet {
                        drone: d.0,
                        start_step: start,
                        paths: vec![path],
                    })
                    .collect())
            }
        }
    }
}

impl Strategy for PipelineStrategy {
    fn name(&self) -> &str {
        self.name
    }

    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.occupancy.clear();
        self.rollouts.clear();
        self.commanded.clear();
        self.took_over.clear();
        self.last = None;
        self.lag = None;
    }

    fn stale(&mut self, incident: &Incident<'_>) -> bool {
        !self.stale_drones(incident).is_empty()
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        // The newly detected drones, and the fallen ones whose rollouts no longer say
        // where they are going: predicted (again) from the telemetry now.
        let mut new: Vec<DroneId> = incident
            .detected
            .iter()
            .copied()
            .filter(|d| !self.occupancy.contains_key(&d.0))
            .collect();
        let stale = self.stale_drones(incident);
        if !stale.is_empty() && tracing::enabled!(tracing::Level::DEBUG) {
            // Why each is predicted again: where it is against its rollouts.
            // At the frame's step, as `stale_drones` decided.
            let frame = incident.telemetry.back();
            let step = frame.map(|f| showguard_telemetry::measured_step(f, incident.show.dt()));
            let why: Vec<String> = stale
                .iter()
                .filter_map(|d| {
                    let set = self.rollouts.get(&d.0)?;
                    let p = frame?.poses.get(d.0 as usize)?.p;
                    let k = step?.saturating_sub(set.start_step) as usize;
                    let len = set.paths.iter().map(Vec::len).max().unwrap_or(0);
                    let near = set
                        .paths
                        .iter()
                        .filter_map(|path| path.get(k.min(path.len().saturating_sub(1))))
                        .map(|q| (q - p).norm())
                        .fold(f64::INFINITY, f64::min);
                    Some(format!("#{} z {:.1} step {k}/{len} off {near:.1} m", d.0, p.z))
                })
                .collect();
            tracing::debug!(
                strategy = self.name,
                step = incident.step,
                ?why,
                "fallen drones off their rollouts"
            );
        }
        new.extend(stale);
        new.sort();
        new.dedup();
        let grid = incident.grid;
        // Plans start where the answer takes effect (the evaluation's latency after the
        // telemetry this call sees).
        let t0 = incident.plan_from;
        let started = std::time::Instant::now();
        let sets = if new.is_empty() {
            Vec::new()
        } else {
            self.predict(incident, &new)?
        };
        let body = &self.params.body;
        let predicted = started.elapsed();
        for mut set in sets {
            // Below the ground is on the ground (noisy telemetry of a landed drone); a
            // rollout that starts off the stage adds no risk to it.
            let floor = grid.stage().min().z;
            for path in &mut set.paths {
                path.iter_mut().for_each(|p| p.z = p.z.max(floor));
            }
            set.paths
                .retain(|path| path.first().is_some_and(|p| grid.stage().contains(p)));
            let occ = if set.paths.is_empty() {
                Occupancy::default()
            } else {
                let r = DroneRollouts {
                    drone: set.drone,
                    start_step: set.start_step,
                    paths: &set.paths,
                };
                fall_occupancy_with_margin(grid, body, self.params.fusion.rollout_margin, &r)?
            };
            self.occupancy.insert(set.drone, occ);
            self.rollouts.insert(set.drone, set);
        }
        // Tiles before t0 are history: no plan from t0 on can meet them. Drop them from the
        // kept occupancies (which shrinks the work of every later call).
        for occ in self.occupancy.values_mut() {
            occ.retain_from_step(grid, t0);
        }
        let fusion = fuse_parts(grid, t0, self.occupancy.values(), &self.params.fusion);
        let fused = started.elapsed();
        // A drone already commanded away is no longer flying its show: plan around the
        // formation as commanded.
        let show = self.commanded.show(incident.show)?;
        let failed = incident.detected;
        let seed = mix(self.seed, t0);
        let (plan, hit, movers, unplaced) = match self.motion {
            Motion::RrtDag | Motion::StraightLine => {
                let out = if self.motion == Motion::RrtDag {
                    let held = self.commanded.held_in_the_way(
                        &show,
                        grid,
                        body,
                        failed,
                        t0,
                        self.params.rrt.hold_until(&fusion, grid.spec().dt),
                    );
                    let out = self
                        .params
                        .rrt
                        .plan_with(&show, grid, body, &fusion, failed, &held, seed)?;
                    // Who moves again: parked drones in the way of the show, and drones a
                    // recovery had sent (into a slot, or out of the way).
                    let by = |b: By| {
                        out.movers
                            .iter()
                            .filter(|(d, _)| self.commanded.get(*d).is_some_and(|(cb, _)| cb == b))
                            .count()
                    };
                    tracing::debug!(
                        strategy = self.name,
                        t0,
                        held = held.len(),
                        planner_moved = by(By::Planner),
                        recovery_moved = by(By::Recovery),
                        "movers already commanded"
                    );
                    out
                } else {
                    self.params.straight.plan(&show, grid, body, &fusion, failed)?
                };
                if let Err(c) = &out.collision {
                    tracing::warn!(
                        strategy = self.name,
                        step = t0,
                        t_end = fusion.t_end,
                        "planner: not collision-free: {c}"
                    );
                }
                tracing::debug!(
                    strategy = self.name,
                    t0,
                    t_end = fusion.t_end,
                    plan_end = out.plan.plans.iter().map(|p| p.trajectory.end_step()).max(),
                    unplaced = out.unplaced.len(),
                    "planned"
                );
                let hit = out.psafe.iter().map(|&(d, p)| (d, 1.0 - p)).collect();
                (out.plan, hit, out.movers.len(), out.unplaced.len())
            }
            Motion::Hover | Motion::Land => {
                let movers = who_moves(&show, grid, body, &fusion, failed);
                let risk = RiskField::new(grid, body, &fusion.combined);
                let dt = incident.show.dt();
                let lim = &self.params.rrt.limits;
                let ground = incident.show.stage().min().z + body.radius;
                let mut plans = Vec::new();
                let mut hit = Vec::new();
                for &(id, _) in &movers {
                    let Some(d) = show.drone(id) else { continue };
                    let p = d.trajectory.at_clamped(t0);
                    let v = d.trajectory.velocity(t0, dt);
                    let land = (self.motion == Motion::Land).then_some(ground);
                    let traj = brake_trajectory(p, v, t0, fusion.t_end, dt, lim, land)?;
                    hit.push((id, 1.0 - (-risk.trajectory_cost(&traj, t0)).exp()));
                    plans.push(DronePlan {
                        drone: id,
                        trajectory: traj,
                    });
                }
                (FormationPlan { plans }, hit, movers.len(), 0)
            }
        };
        tracing::debug!(
            strategy = self.name,
            step = t0,
            new = new.len(),
            fallen = failed.len(),
            movers,
            predict_ms = predicted.as_secs_f64() * 1e3,
            fuse_ms = (fused - predicted).as_secs_f64() * 1e3,
            plan_ms = (started.elapsed() - fused).as_secs_f64() * 1e3,
            "strategy answered"
        );
        self.commanded.record(By::Planner, &plan);
        // A drone sent away from a slot it had taken over leaves the slot vacant again.
        for p in &plan.plans {
            self.took_over.remove(&p.drone);
        }
        self.last = Some(Decision {
            fusion,
            movers,
            plan: plan.clone(),
        });
        // The recovery may start once every mover has come to rest where it parks (and
        // never sooner than a mover needs to park), around the fallen drones still in the
        // air.
        // A call that moves nobody does not delay it.
        let min_steps = self.params.rrt.min_steps(incident.show.dt());
        let recover_at =
            showguard_recovery::earliest_start(plan.plans.iter().map(|p| &p.trajectory), t0, min_steps);
        tracing::debug!(
            strategy = self.name,
            step = t0,
            recover_at,
            plans = plan.plans.len(),
            "recovery from"
        );
        Ok(Response {
            plan: Some(plan),
            hit_probability: hit,
            t_end: Some(self.last.as_ref().map_or(t0, |d| d.fusion.t_end)),
            recover_at: Some(recover_at),
            unplaced,
        })
    }

    fn recover(&mut self, incident: &Incident<'_>) -> Result<Option<Recovery>, StrategyError> {
        let show = incident.show;
        let now = incident.step;
        let Some(frame) = incident.telemetry.back() else {
            return Ok(None);
        };
        let active = |d: DroneId| incident.detected.binary_search(&d).is_err() && !frame.failed[d.0 as usize];
        // Parked drones: every drone sent away that is still flying and holds no slot
        // (all dark now: sent by the planner, or moved out of the show's way by an
        // earlier recovery), where its plan has it (the reference, not the noisy
        // telemetry: transits start there). One still on its way there (a later call
        // sent it) goes on from where it is now.
        let mut parked: Vec<(DroneId, Point3<f64>)> = Vec::new();
        let mut on_the_way: Vec<(DroneId, Trajectory)> = Vec::new();
        for (d, by, t) in self.commanded.iter() {
            let holds_a_slot = by == By::Recovery && self.took_over.contains_key(&d);
            if holds_a_slot || !active(d) {
                continue;
            }
            parked.push((d, t.at_clamped(now)));
            if t.at_rest_from() > now {
                on_the_way.push((d, t.clone()));
            }
        }
        let mut input = showguard_recovery::RecoveryInput::from_incident(
            show,
            incident.grid,
            self.params.body,
            self.params.transit_limits,
            now,
            now,
            incident.detected,
            &parked,
        )?;
        // Drones an earlier recovery sent into a slot: they fly that plan, and a slot
        // taken over by a drone still flying is not vacant again; the own slot of a show
        // drone that flies another one is vacant.
        let holding: Vec<DroneId> = self
            .commanded
            .iter()
            .filter(|&(d, by, _)| by == By::Recovery && active(d))
            .filter_map(|(d, _, _)| self.took_over.get(&d).filter(|&&slot| slot != d).map(|_| d))
            .collect();
        input = input.with_vacancies(holding);
        for (d, by, t) in self.commanded.iter() {
            if let (By::Recovery, Some(&slot)) = (by, self.took_over.get(&d))
                && active(d)
            {
                input = input.with_commanded(d, t, Some(slot));
            }
        }
        for (d, t) in &on_the_way {
            input = input.with_parked_on_the_way(*d, t);
        }
        let mut input = input.with_obstacles(self.airborne_rollouts(incident));
        if let Some(lag) = self.lag_in(show, frame.wind) {
            input = input.with_lag(lag);
        }
        let plan = showguard_recovery::plan_recovery(&input, &self.params.recovery)?;
        if let Err(c) = &plan.collision {
            tracing::warn!(
                strategy = self.name,
                step = now,
                "recovery: not collision-free: {c}"
            );
        }
        tracing::debug!(
            strategy = self.name,
            step = now,
            vacancies = input.vacancies.len(),
            hidden = input.hidden.len(),
            parked = parked.len(),
            on_the_way = on_the_way.len(),
            assigned = plan.assignments.len(),
            idle_moves = plan.idle_moves.len(),
            "recovery planned"
        );
        let formation = plan.formation();
        self.commanded.record(By::Recovery, &formation);
        for m in &plan.idle_moves {
            self.took_over.remove(&m.drone);
        }
        for a in &plan.assignments {
            self.took_over.insert(a.hidden, a.slot);
        }
        Ok(Some(Recovery {
            plan: formation,
            vacancies: input.vacancies.clone(),
            hidden: input.hidden.len(),
            assignments: plan
                .assignments
                .iter()
                .map(|a| (a.slot, a.hidden, a.rendezvous_step))
                .collect(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_strategies_fuse_with_the_configured_hit_threshold_and_altitude_band() {
        let mut cfg = Config::default();
        cfg.limits.min_altitude = 35.0;
        cfg.limits.max_altitude = 80.0;
        cfg.fusion.hit_threshold = 0.02;
        cfg.fusion.rollout_margin = 0.5;
        cfg.pipeline.sigma_scale = 0.7;
        let p = StrategyParams::from_config(&cfg);
        assert_eq!(p.fusion.parking_band, [35.0, 80.0]);
        assert_eq!(p.fusion.hit_threshold, 0.02);
        assert_eq!((p.fusion.rollout_margin, p.sigma_scale), (0.5, 0.7));
    }

    #[test]
    fn the_learned_strategies_load_the_configured_model() {
        let mut cfg = Config::default();
        assert!(StrategyParams::from_config(&cfg).model.is_none());
        assert!(build("rrt-dag-learned", &StrategyParams::from_config(&cfg)).is_ok());
        let missing = std::env::temp_dir().join(format!("showguard-no-model-{}.toml", std::process::id()));
        cfg.pipeline.model = missing.display().to_string();
        let p = StrategyParams::from_config(&cfg);
        assert_eq!(p.model.as_deref(), Some(missing.as_path()));
        for name in ["rrt-dag-learned", "straight-line", "hover"] {
            match build(name, &p) {
                Err(StrategyBuildError::Model(e)) => {
                    assert!(e.to_string().contains("showguard-no-model"), "{name}: {e}")
                }
                Err(e) => panic!("{name}: {e}"),
                Ok(_) => panic!("{name} built without its model"),
            }
        }
        // The baselines that use no model do not care.
        assert!(build("rrt-dag-oracle", &p).is_ok() && build("rrt-dag-cv", &p).is_ok());
    }
}
