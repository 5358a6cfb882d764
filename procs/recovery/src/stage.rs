//! The recovery stage process: formation plan in, recovery plan out, **after `t_end`**.
//!
//! A formation plan is held until the fleet (topic `fleet`) reaches its `t_end` and every
//! drone it moves is at rest where it parks ([`crate::earliest_start`]); then a recovery
//! plan is made around any fallen drone still in the air (status `FAILED`): its newest
//! rollouts (topic `rollouts`) are the plan's obstacles ([`crate::rollout_obstacles`]).
//! The stage can also plan a first recovery before `t_end`, once every mover is parked
//! (`PlanHeader::early` = 1), as the closed-loop evaluation does; that pass is switched off
//! here ([`EARLY`]) until the planner copes with recovery drones flying in during a
//! cascade. Each recovery plan is made from the fleet as it
//! is (drones reported failed or down since are vacancies too and no longer hidden) and
//! starts `recovery.lead_s` wall-clock seconds
//! (or twice the last planning time, if longer) after that snapshot, from the hidden drones' references (spares on their
//! show trajectory, parked drones hovering where their plan ends), so a transit continues
//! what the drone flies without a jump. Without fleet snapshots for 2 s the plan is made
//! anyway, from `t_end`. A plan or rollouts of another run of the show (`episode`)
//! drop what the stage kept of the last one (parked drones, takeovers, rollouts).
//!
//! The plan goes out on `recovery` in the `plan` layout: per drone its transit and then
//! the slot's samples; the LEDs come on where the plan joins the slot (see
//! [`crate::lit_from`]). `n_unplaced` is the number of vacancies left unfilled,
//! `collision_free` the merged formation's check, `valid` both.

use crate::{Assigner, RecoveryInput, RecoveryParams, plan_recovery};
use nalgebra::Point3;
use showguard_planner::MotionLimits;
use showguard_shared::Trajectory;
use showguard_shared::config::Config;
use showguard_shared::grid::Grid;
use showguard_shared::ipc::{
    DroneSample, FleetHeader, MAX_FALLEN, PlanHeader, PlanPoint, RolloutHeader, RolloutPoint, monotonic_ns,
    plan_point_count, plans_of, status, topic, write_plan_points,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showfile::pipeline_show;
use showguard_shared::tracking::ShowLag;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// A formation plan waiting for its recoveries.
struct Pending {
    first: u64,
    header: PlanHeader,
    /// Every drone it moves is at rest from this step on.
    parked_from: u32,
    /// Whether the recovery before `t_end` (around the fallen drones still in the air) is
    /// done.
    early_done: bool,
    received: Instant,
    /// Transport time up to this stage's receipt of the plan, ns (the wait for `t_end`
    /// that follows is not transport).
    transit_ns: u64,
}

/// Whether the stage makes the early recovery (before `t_end`). Off: in the pipeline test a
/// cascade that continued while early recovery drones flew in left a mover with no
/// feasible first action; the closed-loop evaluation recovers early (see the README).
pub const EARLY: bool = false;

/// The newest rollouts of a fallen drone: the step of their first point, the paths.
type Rollouts = (u32, Vec<Vec<Point3<f64>>>);

/// What the stage knows of the fleet.
#[derive(Default)]
struct FleetView {
    step: Option<u32>,
    status: Vec<u8>,
    seen: Option<Instant>,
    /// The newest wind reading (east, north), m/s.
    wind: [f64; 2],
}

/// What the stage has sent drones to fly: parked drones (from the formation plans) and
/// drones that took over a slot (from its own recovery plans).
#[derive(Default)]
struct Flying {
    parked: BTreeMap<DroneId, Trajectory>,
    /// Hidden drone → (slot, its plan).
    took_over: BTreeMap<DroneId, (DroneId, Trajectory)>,
}

/// The recovery parameters of the config.
pub fn params_of(cfg: &Config) -> RecoveryParams {
    RecoveryParams {
        assigner: Assigner::from_name(&cfg.recovery.assigner).unwrap_or_default(),
        max_transit_s: cfg.recovery.max_transit_s,
        retime_s: cfg.recovery.retime_s,
        ..RecoveryParams::default()
    }
}

/// The limits of the transits: the show's, with the horizontal speed capped at
/// `recovery.transit_speed_xy`.
pub fn transit_limits(cfg: &Config) -> MotionLimits {
    let mut limits = MotionLimits::from(&cfg.limits);
    limits.max_speed_xy = limits.max_speed_xy.min(cfg.recovery.transit_speed_xy);
    limits
}

/// Builds the input of a recovery planned at `start` for an incident that ended at
/// `t_end`: `fallen` from the plan header, the fleet's statuses, the drones parked and
/// those that took over slots before.
#[allow(clippy::too_many_arguments)]
fn input_of<'a>(
    show: &'a Show,
    grid: &'a Grid,
    cfg: &Config,
    t_end: u32,
    start: u32,
    fallen: &[DroneId],
    fleet: &FleetView,
    flying: &Flying,
) -> Result<RecoveryInput<'a>, crate::RecoveryError> {
    let gone = |d: DroneId| {
        fallen.contains(&d)
            || fleet
                .status
                .get(d.0 as usize)
                .is_some_and(|&s| s == status::FAILED || s == status::DOWN)
    };
    let out_of_show: Vec<DroneId> = show.drones().iter().map(|d| d.id).filter(|&d| gone(d)).collect();
    let parked: Vec<(DroneId, nalgebra::Point3<f64>)> = flying
        .parked
        .iter()
        .filter(|(d, _)| !gone(**d))
        .map(|(d, plan)| (*d, plan.at_clamped(start)))
        .collect();
    let mut input = RecoveryInput::from_incident(
        show,
        grid,
        cfg.drone,
        transit_limits(cfg),
        t_end,
        start,
        &out_of_show,
        &parked,
    )?;
    // A drone that took a slot over flies that plan, and the slot is not vacant while it
    // does; a slot whose new drone is gone is vacant again (the drone is out of the show),
    // and so is the own slot of a show drone that took another one over.
    input = input.with_vacancies(
        flying
            .took_over
            .iter()
            .filter(|&(&h, (slot, _))| *slot != h && !gone(h))
            .map(|(&h, _)| h),
    );
    for (&h, (slot, plan)) in &flying.took_over {
        if !gone(h) {
            input = input.with_commanded(h, plan, Some(*slot));
        }
    }
    Ok(input)
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("recovery")?;
    let show = pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let grid = show.grid(cfg.grid).map_err(|e| rt.fail(e))?;
    let params = params_of(cfg);
    let plans_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::PLAN)?;
    let fleet_in = rt.bus().subscriber::<FleetHeader, DroneSample>(topic::FLEET)?;
    let rollouts_in = rt
        .bus()
        .subscriber::<RolloutHeader, RolloutPoint>(topic::ROLLOUTS)?;
    let planner = showguard_planner::prioritized::RrtDagPlanner::from_config(cfg);
    let cap = &cfg.pipeline.capacity;
    let output = rt
        .bus()
        .publisher::<PlanHeader, PlanPoint>(topic::RECOVERY, cap.max_drones * cap.max_steps * 4)?;
    let dt = show.dt();
    let speed = cfg.pipeline.speed.max(0.0);
    // Head start: the configured one, or twice the last planning time if longer.
    let mut last_plan_s = 0.0f64;
    let mut seq = 0u64;
    let mut pending: Option<Pending> = None;
    let mut fleet = FleetView::default();
    let mut flying = Flying::default();
    let mut rollouts: BTreeMap<DroneId, Rollouts> = BTreeMap::new();
    // The show's lag traces in the newest wind reading (see `tracking`).
    let mut lag: Option<ShowLag> = None;
    let (mut plan_episode, mut rollout_episode): (Option<u32>, Option<u32>) = (None, None);
    rt.run(
        &[plans_in.listener(), fleet_in.listener(), rollouts_in.listener()],
        Duration::from_millis(100),
        |rt, wake| {
            if let Wake::Tick = wake {
                output.refresh()?;
            }
            if matches!(wake, Wake::Input(1) | Wake::Tick) {
                // Copies: the newest snapshot wins, none stays borrowed.
                let snaps = fleet_in.take_all()?;
                if let Some((fh, last)) = snaps.last() {
                    let step = fh.step;
                    // A new episode of the simulated fleet: the old plans are gone.
                    if fleet.step.is_some_and(|s| step + 10 < s) {
                        flying = Flying::default();
                    }
                    fleet.step = Some(step);
                    fleet.status.clear();
                    fleet.status.extend(last.iter().map(|d| d.status));
                    fleet.seen = Some(Instant::now());
                    fleet.wind = fh.wind.map(f64::from);
                }
            }
            if matches!(wake, Wake::Input(2) | Wake::Tick) {
                for (h, items) in rollouts_in.take_all()? {
                    if rollout_episode.is_some_and(|e| e != h.episode) {
                        rollouts.clear();
                    }
                    rollout_episode = Some(h.episode);
                    let (nf, nr, ns) = (
                        (h.n_fallen as usize).min(MAX_FALLEN),
                        h.n_rollouts as usize,
                        h.n_steps as usize,
                    );
                    if items.len() != nf * nr * ns {
                        tracing::warn!(
                            incident = h.incident_id,
                            "rollouts ignored: {} points, expected {nf}×{nr}×{ns}",
                            items.len()
                        );
                        continue;
                    }
                    for f in 0..nf {
                        let paths = (0..nr)
                            .map(|r| {
                                items[(f * nr + r) * ns..(f * nr + r + 1) * ns]
                                    .iter()
                                    .map(|q| Point3::from(q.p.map(f64::from)))
                                    .collect()
                            })
                            .collect();
                        rollouts.insert(DroneId(h.fallen[f]), (h.start_steps[f], paths));
                    }
                }
            }
            // Answer only the newest pending incident; it covers the older ones.
            if let Some((first, h, items)) =
                rt.take_newest(&plans_in, |h| (h.incident_id, h.first_incident_id))?
            {
                // Another run of the show: the parked drones and takeovers of the last
                // one are gone.
                if plan_episode.is_some_and(|e| e != h.episode) {
                    flying = Flying::default();
                }
                plan_episode = Some(h.episode);
                let plans = plans_of(&items);
                let min_steps = planner.min_steps(dt);
                let parked_from = crate::earliest_start(plans.iter().map(|(_, t)| t), h.t0_step, min_steps);
                // A drone the planner sends away from a slot it had taken over is parked
                // again, and the slot vacant.
                for (d, t) in plans {
                    flying.took_over.remove(&DroneId(d));
                    flying.parked.insert(DroneId(d), t);
                }
                let first = pending.as_ref().map_or(first, |p| p.first.min(first));
                pending = Some(Pending {
                    first,
                    header: h,
                    parked_from,
                    early_done: false,
                    received: Instant::now(),
                    transit_ns: h.transit_ns + monotonic_ns().saturating_sub(h.stamp_ns),
                });
            }
            let Some(p) = pending.as_ref() else {
                return Ok(());
            };
            let h = p.header;
            // Early: every mover parked, some fallen drone maybe still in the air.
            let mut early = false;
            let now_step = match fleet.step {
                Some(s) if fleet.seen.is_some_and(|t| t.elapsed() < Duration::from_secs(2)) => {
                    // Never while a moved drone is still on its way.
                    if s < p.parked_from {
                        return Ok(());
                    }
                    let lead_s = cfg.recovery.lead_s.max(2.0 * last_plan_s);
                    let start = s + (lead_s * speed / dt).ceil() as u32 + 1;
                    if s < h.t_end_step {
                        // Early only when it would start before t_end (and when enabled);
                        // otherwise the plan at t_end comes soon enough.
                        if !EARLY || p.early_done || start >= h.t_end_step {
                            return Ok(());
                        }
                        early = true;
                    }
                    start
                }
                // No fleet: plan from t_end once the fleet should be there.
                _ => {
                    let wait =
                        f64::from(h.t_end_step.saturating_sub(h.t0_step)) * dt / cfg.pipeline.speed.max(1e-3);
                    if p.received.elapsed().as_secs_f64() < wait.max(2.0) {
                        return Ok(());
                    }
                    h.t_end_step
                }
            };
            let (first, transit_ns) = (p.first, p.transit_ns);
            if early {
                if let Some(p) = pending.as_mut() {
                    p.early_done = true;
                }
            } else {
                pending = None;
            }
            let nf = (h.n_fallen as usize).min(MAX_FALLEN);
            let fallen: Vec<DroneId> = h.fallen[..nf].iter().map(|&d| DroneId(d)).collect();
            let (t_end, start) = if early {
                (now_step, now_step)
            } else {
                (h.t_end_step, now_step.max(h.t_end_step))
            };
            // The fallen drones the fleet still reports in the air, as their rollouts.
            let airborne = |d: DroneId| {
                fleet
                    .status
                    .get(d.0 as usize)
                    .is_some_and(|&s| s == status::FAILED)
            };
            let obstacles = rollouts
                .iter()
                .filter(|(d, _)| airborne(**d))
                .flat_map(|(d, (first_step, paths))| {
                    crate::rollout_obstacles(&grid, cfg.drone.radius, *d, *first_step, paths, start)
                })
                .collect();
            let mut input = input_of(&show, &grid, cfg, t_end, start, &fallen, &fleet, &flying)
                .map_err(|e| rt.fail(e))?
                .with_obstacles(obstacles);
            if let Some(lag) = ShowLag::cached(
                &mut lag,
                &show,
                &cfg.tracking,
                fleet.wind,
                cfg.drone.radius,
                planner.threads,
            ) {
                input = input.with_lag(lag);
            }
            let clock = Instant::now();
            let plan = plan_recovery(&input, &params).map_err(|e| rt.fail(e))?;
            let plan_ms = clock.elapsed().as_secs_f64() * 1e3;
            last_plan_s = plan_ms / 1e3;
            for a in &plan.assignments {
                flying.parked.remove(&a.hidden);
                flying.took_over.insert(a.hidden, (a.slot, a.trajectory.clone()));
            }
            let formation = plan.formation();
            let n_points = plan_point_count(&formation);
            seq += 1;
            let collision_free = u8::from(plan.collision.is_ok());
            let mut out = PlanHeader {
                incident_id: h.incident_id,
                first_incident_id: first,
                seq,
                answers_seq: h.seq,
                t0_step: start,
                t_end_step: h.t_end_step,
                n_drones: formation.plans.len() as u32,
                n_points: n_points as u32,
                collision_free,
                valid: collision_free & u8::from(plan.unfilled.is_empty()),
                early: u8::from(early),
                n_unplaced: plan.unfilled.len() as u32,
                n_fallen: h.n_fallen,
                episode: h.episode,
                fallen: h.fallen,
                detected_ns: h.detected_ns,
                transit_ns,
                ..PlanHeader::default()
            };
            output.send_with(n_points, |items| {
                write_plan_points(&formation, items);
                out.stamp_ns = monotonic_ns();
                out
            })?;
            // The incident is answered by its recovery at t_end.
            if !early {
                rt.mark_answered(h.incident_id);
            }
            rt.count_out(out.stamp_ns.saturating_sub(h.stamp_ns));
            rt.set_counters([
                ("vacancies", plan.metrics.vacancies as u64),
                ("filled", plan.metrics.filled as u64),
                ("recovery_ms", (plan.metrics.recovery_s * 1e3).round() as u64),
                ("collision_free", u64::from(collision_free)),
                ("inherited_conflicts", plan.inherited.len() as u64),
                ("plan_ms", plan_ms.round() as u64),
            ]);
            tracing::info!(
                incident = h.incident_id,
                t_end = h.t_end_step,
                early,
                obstacles = input.obstacles.len(),
                start,
                vacancies = plan.metrics.vacancies,
                filled = plan.metrics.filled,
                unfilled = plan.unfilled.len(),
                recovery_s = plan.metrics.recovery_s,
                collision_free = plan.collision.is_ok(),
                plan_ms,
                "recovery plan published"
            );
            Ok(())
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_show_drone_on_another_slot_leaves_its_own_vacant_and_fills_the_one_it_took() {
        use showguard_shared::grid::GridSpec;
        use showguard_shared::showgen::{GenerateParams, generate};
        let show = generate(&GenerateParams {
            drones: 60,
            spares: Some(6),
            seed: 2,
            ..GenerateParams::default()
        })
        .unwrap();
        let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
        let start = (show.n_steps() / 2) as u32;
        let fleet = FleetView {
            step: Some(start),
            status: vec![status::ACTIVE; show.drones().len()],
            seen: None,
            wind: [0.0; 2],
        };
        let slot = &show.drone(DroneId(3)).unwrap().trajectory;
        let mut flying = Flying::default();
        // Drone 7 of the show took over fallen drone 3's slot in an earlier recovery.
        flying.took_over.insert(
            DroneId(7),
            (DroneId(3), slot.window(start, slot.end_step()).unwrap()),
        );
        let input = input_of(
            &show,
            &grid,
            &Config::default(),
            start,
            start,
            &[DroneId(3)],
            &fleet,
            &flying,
        )
        .unwrap();
        assert_eq!(input.vacancies, vec![DroneId(7)]);
        assert!(input.hidden.iter().all(|h| h.id != DroneId(7)));
        // Once it is gone too, both slots are vacant.
        let mut down = fleet;
        down.status[7] = status::DOWN;
        let input = input_of(
            &show,
            &grid,
            &Config::default(),
            start,
            start,
            &[DroneId(3)],
            &down,
            &flying,
        )
        .unwrap();
        assert_eq!(input.vacancies, vec![DroneId(3), DroneId(7)]);
    }

    #[test]
    fn transits_fly_below_the_show_speed_only_where_the_cap_is_lower() {
        let mut cfg = Config::default();
        cfg.limits.max_speed_xy = 8.0;
        cfg.recovery.transit_speed_xy = 5.0;
        let l = transit_limits(&cfg);
        assert_eq!(l.max_speed_xy, 5.0);
        assert_eq!(
            (l.max_speed_z, l.max_accel),
            (cfg.limits.max_speed_z, cfg.limits.max_accel)
        );
        cfg.limits.max_speed_xy = 4.0;
        assert_eq!(transit_limits(&cfg).max_speed_xy, 4.0);
    }
}
