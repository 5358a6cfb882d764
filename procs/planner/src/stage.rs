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

use crate::MotionLimits;
use crate::commanded::{By, Commanded};
use crate::prioritized::RrtDagPlanner;
use crate::straight_line::StraightLine;
use showguard_fusion::{Fusion, ParkingSpace};
use showguard_shared::config::Config;
use showguard_shared::grid::{CellKey, Grid, TileKey};
use showguard_shared::ipc::{
    GridTag, MAX_FALLEN, OccupancyHeader, OccupancyItem, PlanHeader, PlanPoint, monotonic_ns,
    plan_point_count, plans_of, topic, write_plan_points,
};
use showguard_shared::occupancy::{Occupancy, Space};
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::DroneId;
use showguard_shared::showfile::pipeline_show;
use std::time::Duration;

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
        per_drone: Vec::new(),
        combined,
        hit_zone,
        parking: ParkingSpace::new(h.band_k_lo, h.band_k_hi, blocked),
    })
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("planner")?;
    let show = pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let grid = Grid::new(*show.stage(), cfg.grid).map_err(|e| rt.fail(e))?;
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
                        let transit_ns = h.transit_ns + monotonic_ns().saturating_sub(h.stamp_ns);
                        if h.grid != tag {
                            return Err(rt.fail(format!(
                                "incident {}: occupancy on another grid ({:?}, this stage has {:?})",
                                h.incident_id, h.grid, tag
                            )));
                        }
                        let fusion = fusion_of(&h, &items)
                            .map_err(|m| rt.fail(format!("incident {}: {m}", h.incident_id)))?;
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
                        tracing::info!(
                            incident = h.incident_id,
                            movers = outcome.movers.len(),
                            commanded = whole.plans.len(),
                            show_ms = built.as_secs_f64() * 1e3,
                            held = held_n,
                            held_ms = (held_at - built).as_secs_f64() * 1e3,
                            total_ms = started.elapsed().as_secs_f64() * 1e3,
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
}
