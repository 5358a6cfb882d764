//! The telemetry stage process: flies the simulated fleet in real time, publishes fleet
//! snapshots and incidents, and hands the plans it receives to the fleet.
//!
//! **Formation error.** Every tick the stage compares the picture the audience sees with
//! the show's ([`crate::formation`]) and reports it in its status counters:
//! `formation_slots`, `formation_missing`, `formation_off`, `formation_rms_mm`,
//! `formation_max_mm`, `recovery_lit`, `formation_step`.

use crate::formation::FormationWatch;
use crate::incident_windows;
use showguard_shared::config::Config;
use showguard_shared::ipc::{
    DroneSample, FleetHeader, IncidentHeader, MAX_FALLEN, PlanHeader, PlanPoint, WindowSample, monotonic_ns,
    plans_of, reason, status, topic,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showfile::pipeline_show;
use showguard_sim::fleet::{FailureCause, Fleet, Status};
use showguard_sim::params::SimParams;
use showguard_sim::scenario::{Layout, Scenario, ScenarioParams};
use showguard_sim::telemetry::{Telemetry, TelemetryFrame};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

/// Neighbours sent with each fallen drone's window.
const MAX_NEIGHBOURS: usize = 8;
/// Seconds of quiet after an incident before the next one starts (with `repeat`).
const QUIET_S: f64 = 10.0;

/// The simulator's ground truth of the current episode, in the stage status counters
/// (`sim_secondary_hits`, `sim_cascades`, `sim_active_conflicts`, `sim_episode`): what
/// `showguard demo --source sim` scores ShowGuard by.
#[derive(Debug, Clone, Copy, Default)]
struct Truth {
    episode_seed: u64,
    secondary_hits: u64,
    cascades: u64,
    active_conflicts: u64,
}

impl Truth {
    fn counters(&self) -> [(&'static str, u64); 4] {
        [
            ("sim_secondary_hits", self.secondary_hits),
            ("sim_cascades", self.cascades),
            ("sim_active_conflicts", self.active_conflicts),
            ("sim_episode", self.episode_seed),
        ]
    }
}

/// One simulated incident in flight.
struct Episode {
    fleet: Fleet,
    telemetry: Telemetry,
    frames: VecDeque<TelemetryFrame>,
    quiet_since: Option<f64>,
    truth: Truth,
}

/// The simulated fleet of the stage's episode `seed` (the incident of `pipeline.fallen`
/// clustered or uniform failures), `pipeline.lead_in_s` before its first onset: what the
/// stage flies, e.g. for flying the same incident without ShowGuard.
pub fn episode_fleet(show: &Arc<Show>, cfg: &Config, seed: u64) -> Result<Fleet, String> {
    let p = &cfg.pipeline;
    let params = ScenarioParams {
        fallen: p.fallen.min(show.drones().len()),
        layout: if p.clustered {
            Layout::Clustered
        } else {
            Layout::Uniform
        },
        ..ScenarioParams::default()
    };
    let scenario = Scenario::random(show.clone(), &params, seed).map_err(|e| e.to_string())?;
    let fleet = scenario.fleet(SimParams::default(), cfg.drone.radius, p.lead_in_s);
    tracing::info!(
        seed,
        onset = scenario.first_onset(),
        fallen = params.fallen,
        "new simulated incident"
    );
    Ok(fleet)
}

fn episode(show: &Arc<Show>, cfg: &Config, seed: u64) -> Result<Episode, String> {
    let fleet = episode_fleet(show, cfg, seed)?;
    let telemetry = Telemetry::new(
        SimParams::default().telemetry,
        show.drones().len(),
        show.dt(),
        seed,
    );
    Ok(Episode {
        fleet,
        telemetry,
        frames: VecDeque::new(),
        quiet_since: None,
        truth: Truth {
            episode_seed: seed,
            ..Truth::default()
        },
    })
}

/// Runs the stage until SIGTERM: the simulated fleet, or the MAVLink intake with
/// `pipeline.source = "mavlink"` ([`crate::mavlink_stage`]).
pub fn run(cfg: &Config) -> Result<(), StageError> {
    if cfg.pipeline.source == "mavlink" {
        return crate::mavlink_stage::run(cfg);
    }
    let mut rt = Runtime::new("telemetry")?;
    let show = Arc::new(pipeline_show(cfg).map_err(|e| rt.fail(e))?);
    let p = &cfg.pipeline;
    let cap = &p.capacity;
    let fleet_out = rt
        .bus()
        .publisher::<FleetHeader, DroneSample>(topic::FLEET, cap.max_drones)?;
    let incident_out = rt.bus().publisher::<IncidentHeader, WindowSample>(
        topic::INCIDENT,
        cap.max_fallen * (1 + MAX_NEIGHBOURS) * p.window_steps,
    )?;
    let plans_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::PLAN)?;
    let recovery_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY)?;
    let mut seed = p.scenario_seed;
    let mut ep = episode(&show, cfg, seed).map_err(|m| rt.fail(m))?;
    // Incident ids are unique across restarts: the start time in seconds, then a counter.
    let epoch = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut counter = 0u64;
    let (mut fleet_seq, mut incident_seq) = (0u64, 0u64);
    let tick = Duration::from_secs_f64(show.dt() / p.speed);
    let hidden: Vec<u8> = show.drones().iter().map(|d| u8::from(d.hidden)).collect();
    let mut watch = FormationWatch::new(show.clone());
    rt.run(
        &[plans_in.listener(), recovery_in.listener()],
        tick,
        |rt, wake| {
            match wake {
                Wake::Input(i) => {
                    let sub = if i == 0 { &plans_in } else { &recovery_in };
                    for (_h, items) in sub.take_all()? {
                        rt.count_in(1);
                        for (d, traj) in plans_of(&items) {
                            watch.on_plan(DroneId(d), &traj, i == 1);
                            ep.fleet.set_plan(DroneId(d), traj);
                        }
                    }
                }
                Wake::Tick => {
                    if ep.fleet.step_index() as usize + 1 >= show.n_steps() {
                        seed += 1;
                        ep = episode(&show, cfg, seed).map_err(|m| rt.fail(m))?;
                        watch.reset();
                    }
                    let events = ep.fleet.advance();
                    ep.truth.secondary_hits += events.secondary_hits.len() as u64;
                    ep.truth.active_conflicts += events.active_conflicts.len() as u64;
                    ep.truth.cascades += events
                        .failed
                        .iter()
                        .filter(|(_, c)| *c == FailureCause::Cascade)
                        .count() as u64;
                    rt.set_counters(watch.error(&ep.fleet).counters());
                    rt.set_counters(ep.truth.counters());
                    let (frame, newly) = ep.telemetry.observe(&ep.fleet);
                    ep.frames.push_back(frame);
                    while ep.frames.len() > p.window_steps {
                        ep.frames.pop_front();
                    }
                    let Some(last) = ep.frames.back() else {
                        return Ok(());
                    };
                    let items: Vec<DroneSample> = last
                        .poses
                        .iter()
                        .enumerate()
                        .map(|(i, q)| DroneSample {
                            p: [q.p.x as f32, q.p.y as f32, q.p.z as f32],
                            v: [q.v.x as f32, q.v.y as f32, q.v.z as f32],
                            status: match ep.fleet.status()[i] {
                                Status::Down { .. } => status::DOWN,
                                _ if last.failed[i] => status::FAILED,
                                _ if watch.planned(i) => status::PLANNED,
                                _ => status::ACTIVE,
                            },
                            hidden: hidden[i],
                            _pad: [0; 2],
                        })
                        .collect();
                    fleet_seq += 1;
                    let header = FleetHeader {
                        seq: fleet_seq,
                        step: last.step,
                        drones: items.len() as u32,
                        stamp_ns: monotonic_ns(),
                        wind: last.wind.map(|w| w as f32),
                    };
                    fleet_out.send(&header, &items)?;
                    if !newly.is_empty() {
                        let detected_ns = monotonic_ns();
                        counter += 1;
                        incident_seq += 1;
                        // The incident holds every failed drone still in the air, so that
                        // its plan accounts for all of them (it supersedes the previous one).
                        let airborne =
                            |i: usize| last.failed[i] && !matches!(ep.fleet.status()[i], Status::Down { .. });
                        let fallen: Vec<DroneId> = (0..last.failed.len())
                            .filter(|&i| airborne(i))
                            .map(|i| DroneId(i as u32))
                            .take(MAX_FALLEN)
                            .collect();
                        let windows = incident_windows(
                            &ep.frames,
                            &fallen,
                            p.neighbour_radius,
                            MAX_NEIGHBOURS,
                            show.dt(),
                        );
                        let mut h = IncidentHeader {
                            incident_id: (epoch << 20) | counter,
                            seq: incident_seq,
                            answers_seq: fleet_seq,
                            t0_step: last.step,
                            n_fallen: fallen.len() as u32,
                            window: p.window_steps as u32,
                            episode: seed as u32,
                            detected_ns,
                            wind: last.wind.map(|w| w as f32),
                            ..IncidentHeader::default()
                        };
                        for (i, &f) in fallen.iter().enumerate() {
                            h.set_fallen(i, &show, f, reason::SIM);
                        }
                        h.stamp_ns = monotonic_ns();
                        incident_out.send(&h, &windows)?;
                        rt.count_out(h.stamp_ns.saturating_sub(detected_ns));
                        tracing::info!(
                            incident = h.incident_id,
                            fallen = fallen.len(),
                            step = last.step,
                            "incident published"
                        );
                    }
                    if p.repeat {
                        if ep.fleet.incident_in_progress() {
                            ep.quiet_since = None;
                        } else {
                            let t = ep.fleet.time();
                            if t - *ep.quiet_since.get_or_insert(t) >= QUIET_S {
                                seed += 1;
                                ep = episode(&show, cfg, seed).map_err(|m| rt.fail(m))?;
                                watch.reset();
                            }
                        }
                    }
                    fleet_out.refresh()?;
                    incident_out.refresh()?;
                }
            }
            Ok(())
        },
    )
}
