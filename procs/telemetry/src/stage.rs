//! The telemetry stage process: flies the simulated fleet in real time, publishes fleet
//! snapshots and incidents, and hands the plans it receives to the fleet.
//!
//! **Formation error.** Every tick the stage compares the picture the audience sees with
//! the show's: each visible slot is shown by its own drone while that drone flies the show
//! (not failed, no ShowGuard plan), or by the drone a recovery plan sent to it once that
//! drone's LEDs are on; a slot shown by nobody is *missing*. A recovery plan lights a
//! drone from the first step from which its plan coincides with a visible slot's show
//! trajectory to the plan's end (the recovery topic's LED convention, see
//! `showguard_recovery::lit_from`). The counters in the stage status: `formation_slots`,
//! `formation_missing`, `formation_off` (shown more than [`OFF_M`] from the picture),
//! `formation_rms_mm` and `formation_max_mm` (true position of the showing drone to the
//! slot's picture point, over the shown slots), `recovery_lit`, `formation_step`.

use crate::incident_windows;
use showguard_shared::config::Config;
use showguard_shared::ipc::{
    DroneSample, FleetHeader, IncidentHeader, MAX_FALLEN, PlanHeader, PlanPoint, WindowSample, monotonic_ns,
    plans_of, reason, status, topic,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showfile::pipeline_show;
use showguard_sim::fleet::{Fleet, Status};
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
/// A shown slot further than this from its picture point counts in `formation_off`, m.
pub const OFF_M: f64 = 1.0;
/// Tolerance of the recovery topic's LED convention (positions went through `f32`), m.
const LIT_TOL_M: f64 = 1e-3;

/// The step from which `plan` flies a visible slot of `show` sample for sample to its end,
/// with the slot: where a recovery drone lights up and which slot it shows.
fn lit_slot(show: &Show, plan: &showguard_shared::Trajectory) -> Option<(DroneId, u32)> {
    let end = plan.end_step();
    let last = plan.at(end)?;
    let slot = show.drones().iter().filter(|d| !d.hidden).find(|d| {
        d.trajectory
            .at(end)
            .is_some_and(|q| (q - last).norm() <= LIT_TOL_M)
    })?;
    let same = |s: u32| match (plan.at(s), slot.trajectory.at(s)) {
        (Some(a), Some(b)) => (a - b).norm() <= LIT_TOL_M,
        _ => false,
    };
    let mut s = end;
    while s > plan.start_step() && same(s - 1) {
        s -= 1;
    }
    Some((slot.id, s))
}

/// The formation error of the fleet at its current step (see the module docs).
fn formation_counters(
    show: &Show,
    fleet: &Fleet,
    planned: &[bool],
    lit: &std::collections::BTreeMap<DroneId, (DroneId, u32)>,
) -> [(&'static str, u64); 7] {
    let step = fleet.step_index();
    let mut shown_by: Vec<Option<usize>> = vec![None; show.drones().len()];
    let mut n_lit = 0u64;
    for (&hidden, &(slot, from)) in lit {
        if step >= from
            && matches!(fleet.status().get(hidden.0 as usize), Some(Status::Active))
            && let Some(x) = shown_by.get_mut(slot.0 as usize)
        {
            *x = Some(hidden.0 as usize);
            n_lit += 1;
        }
    }
    let (mut slots, mut missing, mut off, mut sum2, mut max) = (0u64, 0u64, 0u64, 0.0f64, 0.0f64);
    for d in show.drones().iter().filter(|d| !d.hidden) {
        let i = d.id.0 as usize;
        slots += 1;
        let own = matches!(fleet.status()[i], Status::Active) && !planned[i];
        let Some(by) = shown_by[i].or(own.then_some(i)) else {
            missing += 1;
            continue;
        };
        let e = (fleet.states()[by].p - d.trajectory.at_clamped(step)).norm();
        if e > OFF_M {
            off += 1;
        }
        sum2 += e * e;
        max = max.max(e);
    }
    let shown = slots - missing;
    let rms = if shown > 0 {
        (sum2 / shown as f64).sqrt()
    } else {
        0.0
    };
    [
        ("formation_slots", slots),
        ("formation_missing", missing),
        ("formation_off", off),
        ("formation_rms_mm", (rms * 1e3).round() as u64),
        ("formation_max_mm", (max * 1e3).round() as u64),
        ("recovery_lit", n_lit),
        ("formation_step", u64::from(step)),
    ]
}

/// One simulated incident in flight.
struct Episode {
    fleet: Fleet,
    telemetry: Telemetry,
    frames: VecDeque<TelemetryFrame>,
    quiet_since: Option<f64>,
}

fn episode(show: &Arc<Show>, cfg: &Config, seed: u64) -> Result<Episode, String> {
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
    let sim = SimParams {
        wind: scenario.wind,
        ..SimParams::default()
    };
    let t0 = (scenario.first_onset() - p.lead_in_s).max(0.0);
    let fleet = Fleet::new(
        show.clone(),
        sim,
        cfg.drone.radius,
        scenario.failures.clone(),
        t0,
        seed,
    );
    let telemetry = Telemetry::new(sim.telemetry, show.drones().len(), show.dt(), seed);
    tracing::info!(
        seed,
        onset = scenario.first_onset(),
        fallen = params.fallen,
        "new simulated incident"
    );
    Ok(Episode {
        fleet,
        telemetry,
        frames: VecDeque::new(),
        quiet_since: None,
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
    let mut planned = vec![false; show.drones().len()];
    // Recovery drones: hidden drone → (slot it shows, step its LEDs come on).
    let mut lit: std::collections::BTreeMap<DroneId, (DroneId, u32)> = std::collections::BTreeMap::new();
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
                            if let Some(slot) = planned.get_mut(d as usize) {
                                *slot = true;
                            }
                            if i == 1 {
                                match lit_slot(&show, &traj) {
                                    Some(x) => {
                                        lit.insert(DroneId(d), x);
                                    }
                                    None => {
                                        lit.remove(&DroneId(d));
                                    }
                                }
                            } else {
                                lit.remove(&DroneId(d));
                            }
                            ep.fleet.set_plan(DroneId(d), traj);
                        }
                    }
                }
                Wake::Tick => {
                    if ep.fleet.step_index() as usize + 1 >= show.n_steps() {
                        seed += 1;
                        ep = episode(&show, cfg, seed).map_err(|m| rt.fail(m))?;
                        planned.iter_mut().for_each(|x| *x = false);
                        lit.clear();
                    }
                    ep.fleet.advance();
                    let counters = formation_counters(&show, &ep.fleet, &planned, &lit);
                    rt.set_counters(counters);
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
                                _ if planned[i] => status::PLANNED,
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
                        let windows =
                            incident_windows(&ep.frames, &fallen, p.neighbour_radius, MAX_NEIGHBOURS);
                        let mut h = IncidentHeader {
                            incident_id: (epoch << 20) | counter,
                            seq: incident_seq,
                            answers_seq: fleet_seq,
                            t0_step: last.step,
                            n_fallen: fallen.len() as u32,
                            window: p.window_steps as u32,
                            detected_ns,
                            ..IncidentHeader::default()
                        };
                        for (i, f) in fallen.iter().enumerate() {
                            h.fallen[i] = f.0;
                            h.reasons[i] = reason::SIM;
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
                                planned.iter_mut().for_each(|x| *x = false);
                                lit.clear();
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
