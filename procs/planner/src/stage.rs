//! The planner stage process: occupancy in, formation plan out (`planner.planner`: the
//! RRT-DAG with its prioritized merge, or the straight-line baseline).
//!
//! The stage plans against the formation as commanded ([`crate::commanded`]): the plans it
//! published before and the recovery plans (topic `recovery`) it hears, forgotten when the
//! incidents' `episode` changes (the simulated show started again). Each plan it publishes is
//! the whole formation plan: every drone it commanded that has not failed, the drones it
//! moved now with their new plans, the others with their earlier plans held at their last
//! point until the new `t_end`. `collision_free` and `valid` are those of the new plans
//! against everything else as commanded.
//!
//! A plan does not start at the incident's `t0` (the step of the detection, gone by the
//! time the plan is out) but where the fleet will be once it is: [`start_step`] counts the
//! steps since the detection on the shared monotonic clock and adds a head start
//! ([`LeadTime`]: `planner.lead_s`, or 1.25 × the slowest recent call if longer). The
//! drones fly what they were commanded until then and take the plan over from its first
//! step without a jump; the header's `t0_step` is that start. A plan that is out later
//! than its start anyway is logged (`ahead_ms` < 0).

use crate::MotionLimits;
use crate::commanded::{By, Commanded};
use crate::prioritized::RrtDagPlanner;
use crate::straight_line::StraightLine;
use showguard_fusion::{Fusion, ParkingSpace};
use showguard_shared::config::Config;
use showguard_shared::grid::{CellKey, TileKey};
use showguard_shared::ipc::{
    GridTag, MAX_FALLEN, OccupancyHeader, OccupancyItem, PlanHeader, PlanPoint, monotonic_ns,
    plan_point_count, plans_of, topic, write_plan_points,
};
use showguard_shared::occupancy::{Occupancy, Space};
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::DroneId;
use showguard_shared::showfile::pipeline_show;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// When the fleet was at an incident's `t0_step`: its detection time `detected_ns` (on the
/// monotonic clock every stage of the base station shares), or `now_ns` when the incident
/// does not carry one (0).
pub fn at_t0_ns(detected_ns: u64, now_ns: u64) -> u64 {
    if detected_ns == 0 { now_ns } else { detected_ns }
}

/// The step a plan made now starts at: where the fleet, which was at `t0_step` at
/// `at_t0_ns` ([`at_t0_ns`]), will be `lead_s` wall-clock seconds after `now_ns`, flying
/// `speed` × real time in steps of `dt` seconds.
pub fn start_step(t0_step: u32, at_t0_ns: u64, now_ns: u64, dt: f64, speed: f64, lead_s: f64) -> u32 {
    let since_s = now_ns.saturating_sub(at_t0_ns) as f64 * 1e-9;
    let steps = ((since_s + lead_s.max(0.0)) * speed.max(0.0) / dt.max(1e-9)).ceil();
    t0_step.saturating_add(steps.clamp(0.0, f64::from(u32::MAX)) as u32)
}

/// When the fleet, at `t0_step` at `at_t0_ns`, reaches `step` (ns on the same clock; the
/// inverse of [`start_step`]).
pub fn reach_ns(t0_step: u32, at_t0_ns: u64, step: u32, dt: f64, speed: f64) -> f64 {
    at_t0_ns as f64 + f64::from(step.saturating_sub(t0_step)) * dt / speed.max(1e-9) * 1e9
}

/// The head start of the next plan: the configured minimum, or 1.25 × the slowest of the
/// last [`LeadTime::CALLS`] calls (from the occupancy's arrival to the plan's publication)
/// if longer, capped at a minute.
#[derive(Debug, Clone, Default)]
pub struct LeadTime {
    recent: VecDeque<f64>,
}

impl LeadTime {
    /// Calls remembered.
    pub const CALLS: usize = 4;

    /// Records the duration of a call, s.
    pub fn record(&mut self, secs: f64) {
        if !secs.is_finite() {
            return;
        }
        if self.recent.len() == Self::CALLS {
            self.recent.pop_front();
        }
        self.recent.push_back(secs.max(0.0));
    }

    /// The head start, s, at least `min_s`.
    pub fn lead_s(&self, min_s: f64) -> f64 {
        let slowest = self.recent.iter().copied().fold(0.0, f64::max);
        (1.25 * slowest).max(min_s).min(60.0)
    }
}

/// Rebuilds the fusion result from an occupancy message; the hit zone is every tile with
/// `Pr` above the message's `hit_threshold` (the one the fusion stage drew the parking
/// space with).
pub fn fusion_of(h: &OccupancyHeader, items: &[OccupancyItem]) -> Result<Fusion, String> {
    let hit_threshold = h.hit_threshold;
    if !(hit_threshold.is_finite() && (0.0..1.0).contains(&hit_threshold)) {
        return Err(format!("hit_threshold {hit_threshold} is not in [0, 1)"));
    }
    let mut combined = Occupancy::new();
    let mut blocked = Space::new();
    for it in items {
        match it.kind {
            OccupancyItem::TILE => combined
                .set(TileKey(it.key), f64::from(it.pr).clamp(0.0, 1.0))
                .map_err(|e| e.to_string())?,
            OccupancyItem::BLOCKED => {
                let key = u32::try_from(it.key).map_err(|_| format!("cell key {} out of range", it.key))?;
                blocked.insert(CellKey(key));
            }
            k => return Err(format!("unknown occupancy item kind {k}")),
        }
    }
    let hit_zone = combined.zone_above(hit_threshold);
    Ok(Fusion {
        t0: h.t0_step,
        t_end: h.t_end_step,
        combined,
        hit_zone,
        parking: ParkingSpace::new(h.band_k_lo, h.band_k_hi, blocked),
    })
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("planner")?;
    let show = pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let grid = show.grid(cfg.grid).map_err(|e| rt.fail(e))?;
    let tag = GridTag::of(&grid);
    let limits = MotionLimits::from(&cfg.limits);
    let pc = &cfg.planner;
    let straight = (pc.planner == "straight-line").then(|| StraightLine {
        limits,
        ..StraightLine::default()
    });
    let rrt = RrtDagPlanner::from_config(cfg);
    tracing::info!(planner = %pc.planner, "planner ready");
    let input = rt
        .bus()
        .subscriber::<OccupancyHeader, OccupancyItem>(topic::OCCUPANCY)?;
    let cap = &cfg.pipeline.capacity;
    let output = rt
        .bus()
        .publisher::<PlanHeader, PlanPoint>(topic::PLAN, cap.max_drones * cap.max_steps)?;
    let recovery_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY)?;
    let mut seq = 0u64;
    let mut commanded = Commanded::new();
    let mut episode: Option<u32> = None;
    let mut gone: Vec<DroneId> = Vec::new();
    let mut lead = LeadTime::default();
    let (dt, speed) = (show.dt(), cfg.pipeline.speed);
    rt.run(
        &[input.listener(), recovery_in.listener()],
        Duration::from_millis(200),
        |rt, wake| {
            match wake {
                Wake::Tick => output.refresh()?,
                Wake::Input(1) => {
                    for (_, items) in recovery_in.take_all()? {
                        let plan = FormationPlan {
                            plans: plans_of(&items)
                                .into_iter()
                                .map(|(d, trajectory)| DronePlan {
                                    drone: DroneId(d),
                                    trajectory,
                                })
                                .collect(),
                        };
                        commanded.record(By::Recovery, &plan);
                    }
                }
                Wake::Input(_) => {
                    // Answer only the newest pending incident; it covers the older ones.
                    if let Some((first, h, items)) =
                        rt.take_newest(&input, |h| (h.incident_id, h.first_incident_id))?
                    {
                        let (received, received_ns) = (Instant::now(), monotonic_ns());
                        let transit_ns = h.transit_ns + received_ns.saturating_sub(h.stamp_ns);
                        if h.grid != tag {
                            return Err(rt.fail(format!(
                                "incident {}: occupancy on another grid ({:?}, this stage has {:?})",
                                h.incident_id, h.grid, tag
                            )));
                        }
                        let mut fusion = fusion_of(&h, &items)
                            .map_err(|m| rt.fail(format!("incident {}: {m}", h.incident_id)))?;
                        // Start where the fleet will be once the plan is out.
                        let lead_s = lead.lead_s(pc.lead_s);
                        let origin_ns = at_t0_ns(h.detected_ns, received_ns);
                        let start =
                            start_step(h.t0_step, origin_ns, received_ns, dt, speed, lead_s).max(fusion.t0);
                        fusion.t0 = start;
                        fusion.t_end = fusion.t_end.max(start);
                        let nf = (h.n_fallen as usize).min(MAX_FALLEN);
                        let failed: Vec<DroneId> = h.fallen[..nf].iter().map(|&d| DroneId(d)).collect();
                        if episode.is_some_and(|e| e != h.episode) {
                            commanded.clear();
                            gone.clear();
                        }
                        episode = Some(h.episode);
                        // An incident lists the failed drones still in the air; those that
                        // failed earlier are on the ground (or gone) and no obstacle either.
                        for d in &failed {
                            if !gone.contains(d) {
                                gone.push(*d);
                            }
                        }
                        let failed = gone.clone();
                        let started = std::time::Instant::now();
                        let now = commanded.show(&show).map_err(|e| rt.fail(e))?;
                        let built = started.elapsed();
                        let (mut held_n, mut held_at) = (0, built);
                        let outcome = match &straight {
                            Some(p) => p.plan(&now, &grid, &cfg.drone, &fusion, &failed),
                            None => {
                                let held = commanded.held_in_the_way(
                                    &now,
                                    &grid,
                                    &cfg.drone,
                                    &failed,
                                    fusion.t0,
                                    rrt.hold_until(&fusion, grid.spec().dt),
                                );
                                held_n = held.len();
                                held_at = started.elapsed();
                                rrt.plan_with(&now, &grid, &cfg.drone, &fusion, &failed, &held, h.incident_id)
                            }
                        }
                        .map_err(|e| rt.fail(e))?;
                        commanded.record(By::Planner, &outcome.plan);
                        let whole = commanded
                            .planner_formation(&failed, fusion.t_end)
                            .map_err(|e| rt.fail(e))?;
                        let n_points = plan_point_count(&whole);
                        seq += 1;
                        let ok = outcome.collision.is_ok();
                        let mut out = PlanHeader {
                            incident_id: h.incident_id,
                            first_incident_id: first,
                            seq,
                            answers_seq: h.seq,
                            t0_step: fusion.t0,
                            t_end_step: fusion.t_end,
                            n_drones: whole.plans.len() as u32,
                            n_points: n_points as u32,
                            collision_free: u8::from(ok),
                            valid: u8::from(outcome.valid()),
                            n_unplaced: outcome.unplaced.len() as u32,
                            n_fallen: nf as u32,
                            episode: h.episode,
                            fallen: h.fallen,
                            detected_ns: h.detected_ns,
                            transit_ns,
                            ..PlanHeader::default()
                        };
                        if let Err(c) = &outcome.collision {
                            tracing::warn!(
                                incident = h.incident_id,
                                "{} plan is not collision-free: {c}",
                                pc.planner
                            );
                        }
                        output.send_with(n_points, |items| {
                            write_plan_points(&whole, items);
                            out.stamp_ns = monotonic_ns();
                            out
                        })?;
                        rt.mark_answered(h.incident_id);
                        rt.count_out(out.stamp_ns.saturating_sub(h.stamp_ns));
                        lead.record(received.elapsed().as_secs_f64());
                        // How long before the fleet reaches the plan's start it was out.
                        let reach = reach_ns(h.t0_step, origin_ns, start, dt, speed);
                        let ahead_ms = (reach - out.stamp_ns as f64) * 1e-6;
                        if ahead_ms < 0.0 {
                            tracing::warn!(
                                incident = h.incident_id,
                                ahead_ms,
                                lead_s,
                                "plan out after its start: its drones jump to it"
                            );
                        }
                        tracing::info!(
                            incident = h.incident_id,
                            movers = outcome.movers.len(),
                            commanded = whole.plans.len(),
                            show_ms = built.as_secs_f64() * 1e3,
                            held = held_n,
                            held_ms = (held_at - built).as_secs_f64() * 1e3,
                            total_ms = started.elapsed().as_secs_f64() * 1e3,
                            t0 = h.t0_step,
                            start,
                            lead_s,
                            ahead_ms,
                            "plan published"
                        );
                    }
                }
            }
            Ok(())
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(key: u64, pr: f32) -> OccupancyItem {
        OccupancyItem {
            key,
            pr,
            kind: OccupancyItem::TILE,
        }
    }

    /// The hit zone comes from the message's threshold, and a threshold out of range is
    /// refused by name.
    #[test]
    fn the_hit_zone_is_drawn_with_the_threshold_the_message_carries() {
        let items = [tile(10, 0.01), tile(11, 0.3), tile(12, 0.9)];
        let at = |th: f64| OccupancyHeader {
            hit_threshold: th,
            ..OccupancyHeader::default()
        };
        let zone = |th: f64| -> Vec<u64> {
            fusion_of(&at(th), &items)
                .unwrap()
                .hit_zone
                .as_slice()
                .iter()
                .map(|t| t.0)
                .collect()
        };
        assert_eq!(zone(0.0), vec![10, 11, 12]);
        assert_eq!(zone(0.05), vec![11, 12]);
        assert_eq!(zone(0.5), vec![12]);
        for bad in [1.0, -0.1, f64::NAN] {
            let e = fusion_of(&at(bad), &items).unwrap_err();
            assert!(e.contains("hit_threshold"), "{e}");
        }
    }

    /// A plan starts where the fleet will be after the time since the detection and the
    /// head start, at the fleet's speed; an unknown detection time counts from now; the
    /// fleet reaches that step when the step count says.
    #[test]
    fn a_plan_starts_where_the_fleet_will_be_when_it_is_out() {
        let s = 1_000_000_000u64;
        // Detected 0.35 s ago, head start 0.2 s, steps of 0.1 s: 5.5 steps, rounded up.
        assert_eq!(start_step(100, 10 * s, 10 * s + 350_000_000, 0.1, 1.0, 0.2), 106);
        // Twice real time: twice the steps.
        assert_eq!(start_step(100, 10 * s, 10 * s + 350_000_000, 0.1, 2.0, 0.2), 111);
        // Unknown detection time: from now, the head start alone.
        assert_eq!(at_t0_ns(0, 10 * s), 10 * s);
        assert_eq!(at_t0_ns(7 * s, 10 * s), 7 * s);
        assert_eq!(start_step(100, at_t0_ns(0, 10 * s), 10 * s, 0.1, 1.0, 0.2), 102);
        // A clock that went backwards counts as no time.
        assert_eq!(start_step(100, 10 * s, 9 * s, 0.1, 1.0, 0.0), 100);
        // The fleet reaches the start step when the step count says.
        let at = reach_ns(100, 10 * s, 106, 0.1, 1.0);
        assert!((at - (10.6e9)).abs() < 1.0, "{at}");
        assert!((reach_ns(100, 10 * s, 111, 0.1, 2.0) - 10.55e9).abs() < 1.0);
    }

    /// The head start follows the slowest of the recent calls, never below the minimum,
    /// and forgets calls beyond the window.
    #[test]
    fn the_head_start_follows_the_slowest_recent_call() {
        let mut l = LeadTime::default();
        assert_eq!(l.lead_s(0.2), 0.2);
        l.record(0.4);
        assert!((l.lead_s(0.2) - 0.5).abs() < 1e-12);
        l.record(f64::NAN);
        for _ in 0..LeadTime::CALLS - 1 {
            l.record(0.1);
        }
        assert!(
            (l.lead_s(0.2) - 0.5).abs() < 1e-12,
            "0.4 s is still in the window"
        );
        l.record(0.1);
        assert_eq!(l.lead_s(0.2), 0.2, "0.4 s has left the window");
        l.record(1e9);
        assert_eq!(l.lead_s(0.2), 60.0);
    }
}
