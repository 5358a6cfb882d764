//! The RRT-DAG planner of a whole incident, merged collision-free by prioritized planning.
//!
//! Merge strategy: **prioritized planning against a space-time reservation table**
//! (Silver 2005, "Cooperative Pathfinding"; the safe-interval view of Phillips & Likhachev
//! 2011, SIPP, is what the hover check does for parked drones). The table starts with the
//! show trajectories of every drone that keeps flying; movers are then fixed one by one in
//! priority order — riskiest first, by `α · (−log Psafe)` of the show path they would fly
//! if nothing were done — each planned so that its body never shares a tile with a body
//! already in the table, and parks keeping the parking spacing from those already parked.
//! The movers not planned yet are in the table too, for their first action only (where
//! they are when the plan starts and one action on, as commanded): a drone planned early
//! must not take the room a later one needs to start moving at all.
//!
//! Both cores plan in parallel (crossbeam scoped threads) in batches: the next `batch`
//! pending drones (`planner.batch`, 8 by default) are planned against the table as it
//! stands, each thread taking the next drone of the batch when it is done with one (DAG
//! times vary tenfold, so a batch of one drone per core leaves one core waiting for the
//! other about half the time); then, in priority order, a plan that does not meet the
//! plans accepted earlier in the batch is accepted, and the others are planned again
//! first in the next batch against the grown table. A batch always accepts its first
//! planned drone, so the merge ends; the batch is fixed, not the number of threads, so
//! the plans do not depend on the cores. A drone whose DAG reaches no parking vertex
//! because another mover boxes it in (most of its refused actions meet that one's body: a
//! mover still to be planned whose first action sweeps its spot, or a plan accepted earlier
//! through its spot just after its own first action) gives way, up to three times: that
//! mover is planned (again) first, against this drone held on its command, and this drone
//! in a later round.
//! Otherwise a drone whose DAG reaches no parking vertex is re-planned with a
//! doubled vertex budget and moved to the front of the order, at most `max_attempts` times.
//! On its last attempt, if no vertex can park in the parking space, it parks at the DAG's
//! rest vertex anywhere whose path and hover until the deadline cost least (free of the
//! table until the hold limit, keeping the spacing, no certain tile). Failing that, a drone
//! an earlier plan parked stays parked where it is ([`PlanOutcome::kept`]: the plan stays
//! valid, at that spot's risk), and any other brakes to rest where it is when the braking
//! path and the spot are free of the table and of certain tiles ([`Scene::brake_in_place`]).
//! Both fallbacks are listed in [`PlanOutcome::outside_parking`] (parked at that spot's
//! risk, which their `Psafe` carries). A drone left without any keeps flying its trajectory
//! as commanded, joins the table, any plan accepted earlier that meets that trajectory is
//! planned again, and it is reported unplaced (the plan is not valid).
//!
//! The deadline is `t_end`, but never fewer actions after `t0` than a drone at the speed
//! limit needs to brake to rest and park ([`RrtDagPlanner::min_actions`]); a refresh just
//! before the last fallen drone touches down would otherwise leave a fast mover no way to
//! come to rest.

use crate::reservation::Reservations;
use crate::risk::RiskField;
use crate::rrt_dag::{DronePath, RrtDagParams, Scene, Unreached, plan_drone};
use crate::{MotionLimits, PlanError, PlanOutcome, who_moves, who_moves_in};
use showguard_fusion::Fusion;
use showguard_shared::footprint::Body;
use showguard_shared::grid::Grid;
use showguard_shared::plan::{DronePlan, FormationPlan, PlanConflict};
use showguard_shared::show::{DroneId, Show};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The RRT-DAG planner with its prioritized merge.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RrtDagPlanner {
    /// Speed and acceleration limits, parking spacing.
    pub limits: MotionLimits,
    /// The per-drone DAG.
    pub dag: RrtDagParams,
    /// Attempts per drone (each doubles the vertex budget).
    pub max_attempts: u32,
    /// Worker threads.
    pub threads: usize,
    /// Drones planned side by side before their plans are merged (fixed, so that the
    /// result does not depend on the number of threads).
    pub batch: usize,
    /// Weight α of every drone in the score `Σ α Psafe`.
    pub alpha: f64,
    /// How long after the deadline a parking spot must stay clear of the drones that keep
    /// flying, s.
    pub hold_margin_s: f64,
    /// A mover whose DAG reaches no parking vertex on its last attempt parks at the DAG's
    /// least-risk rest spot outside the parking space, or else brakes to rest where it is
    /// ([`Scene::brake_in_place`]), when that spot is free, instead of flying on.
    pub rest_fallback: bool,
}

impl Default for RrtDagPlanner {
    fn default() -> Self {
        Self {
            limits: MotionLimits::default(),
            dag: RrtDagParams::default(),
            max_attempts: 3,
            threads: 2,
            batch: 8,
            alpha: 1.0,
            hold_margin_s: 5.0,
            rest_fallback: true,
        }
    }
}

/// The order of the merge's next rounds: the movers that box one in (`first`: taken back
/// from the accepted plans, or promoted from `rest`) first, then the re-planned ones
/// (`again`: they keep their priority, failures gain some), then the rest; the drones that
/// gave way (`deferred`) after the first round of `batch`, so that they are planned
/// against the plans they gave way to.
fn next_pending(
    rest: &[(DroneId, u32)],
    again: Vec<(DroneId, u32)>,
    first: &[DroneId],
    taken_back: Vec<(DroneId, u32)>,
    deferred: Vec<(DroneId, u32)>,
    batch: usize,
) -> Vec<(DroneId, u32)> {
    let mut next = taken_back;
    next.extend(rest.iter().copied().filter(|(p, _)| first.contains(p)));
    next.extend(again);
    next.extend(rest.iter().copied().filter(|(p, _)| !first.contains(p)));
    let at = batch.min(next.len());
    next.splice(at..at, deferred);
    next
}

/// How often one drone may give way to a mover boxing it in. Each time takes back at most
/// one accepted plan, so the merge still ends; more than once because the mover planned
/// around it can leave it boxed in by a third one.
const MAX_GIVE_WAYS: u32 = 3;

/// Counts one more time `id` gives way; false once it has given way [`MAX_GIVE_WAYS`]
/// times.
fn give_way(yielded: &mut std::collections::HashMap<DroneId, u32>, id: DroneId) -> bool {
    let n = yielded.entry(id).or_insert(0);
    if *n >= MAX_GIVE_WAYS {
        return false;
    }
    *n += 1;
    true
}

/// The table of the accepted plans (each parked at its goal) and of the unplaced movers
/// flying on as commanded.
fn refixed(
    base: &Reservations,
    accepted: &[DronePath],
    unplaced: &[DroneId],
    show: &Show,
    t0: u32,
    park_by: u32,
    hold_until: u32,
) -> Reservations {
    let mut fixed = base.empty_like();
    for p in accepted {
        fixed.reserve(p.drone, &p.trajectory, t0, park_by);
        fixed.park(p.goal);
    }
    for &u in unplaced {
        if let Some(du) = show.drone(u) {
            fixed.reserve(u, &du.trajectory, t0, hold_until);
        }
    }
    fixed.seal();
    fixed
}

/// FNV-style mix of the incident seed, the drone and the attempt: each drone's DAG has its
/// own random stream, so the result does not depend on thread scheduling.
fn drone_seed(seed: u64, drone: DroneId, attempt: u32) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed;
    for x in [u64::from(drone.0), u64::from(attempt)] {
        h = (h ^ x).wrapping_mul(0x100_0000_01b3);
        h ^= h >> 31;
    }
    h
}

impl RrtDagPlanner {
    /// The planner of the configuration: `[limits]` and `[planner]` (budget, action
    /// steps, attempts, threads, α).
    pub fn from_config(cfg: &showguard_shared::config::Config) -> Self {
        let pc = &cfg.planner;
        Self {
            limits: MotionLimits::from(&cfg.limits),
            dag: RrtDagParams {
                vertex_budget: pc.vertex_budget,
                stop_at_psafe: pc.stop_at_psafe,
                action_steps: pc.action_steps,
                ..RrtDagParams::default()
            },
            max_attempts: pc.max_attempts,
            threads: pc.threads,
            alpha: pc.alpha,
            hold_margin_s: pc.hold_margin_s,
            batch: pc.batch,
            ..Self::default()
        }
    }

    /// The step until which a parked drone must be free to hover: the incident's deadline
    /// (at least [`min_actions`](Self::min_actions) after `t0`) plus the hold margin. Drones parked by earlier
    /// plans are held to it too ([`crate::commanded::Commanded::held_in_the_way`]).
    pub fn hold_until(&self, fusion: &Fusion, dt: f64) -> u32 {
        self.park_by(fusion, dt) + (self.hold_margin_s.max(0.0) / dt).round() as u32
    }

    /// The step by which every mover is parked: the incident's deadline, and at least
    /// [`min_actions`](Self::min_actions) actions after `t0`.
    fn park_by(&self, fusion: &Fusion, dt: f64) -> u32 {
        fusion.t_end.max(fusion.t0 + self.min_steps(dt))
    }

    /// The fewest actions a plan may have: enough for a drone at the speed limit to brake
    /// to rest at the DAG's braking rate (90 % of the acceleration limit), and two more to
    /// reach a parking cell. With a shorter deadline (a refresh when the last fallen drone
    /// is nearly down) a fast mover could not come to rest at all.
    pub fn min_actions(&self, dt: f64) -> u32 {
        let t = f64::from(self.dag.action_steps.max(1)) * dt;
        let speed = self.limits.max_speed_xy.hypot(self.limits.max_speed_z);
        let brake = speed / (0.9 * self.limits.max_accel.max(1e-6) * t);
        brake.ceil() as u32 + 2
    }

    /// [`min_actions`](Self::min_actions) in steps: how long a mover needs to brake and
    /// park, the earliest a recovery may start after a plan's first step.
    pub fn min_steps(&self, dt: f64) -> u32 {
        self.min_actions(dt) * self.dag.action_steps.max(1)
    }

    /// Plans every mover of an incident; `seed` fixes the random DAGs.
    pub fn plan(
        &self,
        show: &Show,
        grid: &Grid,
        body: &Body,
        fusion: &Fusion,
        failed: &[DroneId],
        seed: u64,
    ) -> Result<PlanOutcome, PlanError> {
        self.plan_with(show, grid, body, fusion, failed, &[], seed)
    }

    /// [`plan`](Self::plan), with `also` moved as well (as detours) even if
    /// [`who_moves`] would leave them: e.g. drones parked by an earlier incident whose
    /// hover now meets a drone that keeps flying.
    #[allow(clippy::too_many_arguments)]
    pub fn plan_with(
        &self,
        show: &Show,
        grid: &Grid,
        body: &Body,
        fusion: &Fusion,
        failed: &[DroneId],
        also: &[DroneId],
        seed: u64,
    ) -> Result<PlanOutcome, PlanError> {
        let clock = std::time::Instant::now();
        let risk = RiskField::new_on(grid, body, &fusion.combined, self.threads);
        let t_risk = clock.elapsed();
        // The hit zone is usually every tile with Pr > 0: then the risk field's blocks
        // are the zone's.
        let every_risky_tile = fusion.hit_zone.as_slice().len() == fusion.combined.as_slice().len()
            && fusion
                .hit_zone
                .as_slice()
                .iter()
                .zip(fusion.combined.as_slice())
                .all(|(z, (t, _))| z == t);
        let mut movers = if every_risky_tile {
            who_moves_in(show, grid, body, fusion, failed, risk.blocks(), self.threads)
        } else {
            who_moves(show, grid, body, fusion, failed)
        };
        let t_who = clock.elapsed();
        for &d in also {
            if !failed.contains(&d) && show.drone(d).is_some() && !movers.iter().any(|(m, _)| *m == d) {
                movers.push((d, crate::MoveReason::Detour));
            }
        }
        let widened = fusion.ensure_parking(grid, body, movers.len(), self.limits.parking_spacing);
        let parking = widened.as_ref().unwrap_or(&fusion.parking);
        let t_parking = clock.elapsed();
        let m = self.dag.action_steps.max(1);
        let park_by = self.park_by(fusion, grid.spec().dt);
        let hold_until = self.hold_until(fusion, grid.spec().dt);
        // The drones that keep flying, over the whole planning window and the hold margin
        // after it.
        let mut base = Reservations::for_plans(grid, body);
        base.reserve_capacity(fusion.t0, hold_until, show.drones().len());
        let stays: Vec<(DroneId, &showguard_shared::Trajectory)> = show
            .drones()
            .iter()
            .filter(|d| !failed.contains(&d.id) && !movers.iter().any(|(id, _)| *id == d.id))
            .map(|d| (d.id, &d.trajectory))
            .collect();
        base.reserve_many(&stays, fusion.t0, hold_until, self.threads);
        for &(_, traj) in &stays {
            // A drone that hovers from the deadline on (parked by an earlier plan, or a
            // show drone holding still) gets the parking spacing like the new parkers: a
            // drone parked just outside its tiles would be a contact away from it.
            if let Some(at) = hovers(traj, park_by, hold_until) {
                base.park(at);
            }
        }
        base.seal_on(self.threads);
        let t_base = clock.elapsed();
        // Priority: the risk each mover runs if nothing is done.
        let dt = grid.spec().dt;
        let mut order: Vec<(DroneId, f64)> = movers
            .iter()
            .filter_map(|&(id, _)| {
                let d = show.drone(id)?;
                let w = d
                    .trajectory
                    .window(fusion.t0, fusion.t_end.min(d.trajectory.end_step()));
                let c = w.map_or(0.0, |w| risk.trajectory_cost(&w, fusion.t0));
                Some((id, self.alpha * c))
            })
            .collect();
        order.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut pending: Vec<(DroneId, u32)> = order.iter().map(|(id, _)| (*id, 0)).collect();
        let mut fixed = Reservations::for_plans(grid, body);
        fixed.seal();
        let mut accepted: Vec<DronePath> = Vec::new();
        // Movers left without a new plan (`unplaced`), and of those the ones that stay
        // parked where an earlier plan put them (`kept`, removed from `unplaced` at the end).
        let mut unplaced = Vec::new();
        let mut kept = Vec::new();
        let template = Scene {
            grid,
            body,
            risk: &risk,
            parking,
            limits: &self.limits,
            reserved: &[],
            t0: fusion.t0,
            park_by,
            hold_until,
        };
        let batch = self.batch.max(1);
        // Drones that gave way to a mover boxing them in, and how often.
        let mut yielded: std::collections::HashMap<DroneId, u32> = std::collections::HashMap::new();
        // Drones of the show moved because a mover was boxed in by them (`base` passes
        // over their show paths).
        let mut promoted_from_show: Vec<DroneId> = Vec::new();
        // Drones that braked in place over plans accepted before (those were made again).
        let mut braked_over: Vec<DroneId> = Vec::new();
        // Time in the parallel DAG rounds, and their number (for the debug log).
        let (mut t_round, mut rounds) = (std::time::Duration::ZERO, 0usize);
        while !pending.is_empty() {
            // Where the movers still to be planned are during their first action: a
            // drone planned earlier must leave them room to start (each one's own entry
            // is ignored when it is planned). One that gave way to another mover is held
            // on its command until it is planned, so that the one planned before it goes
            // around it.
            let mut starts = base.empty_like();
            for &(id, _) in &pending {
                if let Some(d) = show.drone(id) {
                    let until = if yielded.contains_key(&id) {
                        hold_until
                    } else {
                        fusion.t0 + m
                    };
                    starts.reserve(id, &d.trajectory, fusion.t0, until);
                }
            }
            starts.seal();
            let tables = [&base, &fixed, &starts];
            let scene = Scene {
                reserved: &tables,
                ..template
            };
            let take = batch.min(pending.len());
            let c1 = std::time::Instant::now();
            let results = self.plan_round(show, &scene, &pending[..take], dt, seed)?;
            t_round += c1.elapsed();
            rounds += 1;
            let mut again = Vec::new();
            let mut promoted: Vec<DroneId> = Vec::new();
            // Drones that gave way: planned in a later round than the one they gave way to.
            let mut deferred: Vec<(DroneId, u32)> = Vec::new();
            // Accepted plans taken back from those that boxed a drone in.
            let mut taken_back: Vec<(DroneId, u32)> = Vec::new();
            for ((id, attempt), path) in pending[..take].iter().copied().zip(results) {
                match path {
                    // Boxed in by another mover, at most `MAX_GIVE_WAYS` times per drone: by one still to be
                    // planned (its first action, which the table holds for it, sweeps
                    // where this one stands) or by a plan accepted earlier (through where
                    // this one stands, just after its first action, which is all the
                    // table held for it), that one is planned (again) first, around this
                    // one held where it is, and this one after it.
                    Err(Unreached::NoParkingVertex { refused, .. })
                        if refused.blocker.is_some_and(|(b, n)| {
                            2 * n >= refused.reserved
                                && b != id
                                && (pending.iter().any(|(p, _)| *p == b)
                                    || accepted.iter().any(|p| p.drone == b))
                        }) && give_way(&mut yielded, id) =>
                    {
                        let Some((b, _)) = refused.blocker else { continue };
                        if let Some(i) = accepted.iter().position(|p| p.drone == b) {
                            tracing::debug!(drone = %id, blocker = %b, "boxed in by an accepted plan: it is made again around this one first");
                            accepted.remove(i);
                            fixed =
                                refixed(&base, &accepted, &unplaced, show, fusion.t0, park_by, hold_until);
                            taken_back.push((b, 0));
                            deferred.push((id, attempt));
                        } else {
                            tracing::debug!(drone = %id, blocker = %b, "boxed in by a mover still to be planned: that one goes first");
                            if pending[take..].iter().any(|(p, _)| *p == b) && !promoted.contains(&b) {
                                promoted.push(b);
                            }
                            deferred.push((id, attempt));
                        }
                    }
                    Err(_) if attempt + 1 < self.max_attempts => again.push((id, attempt + 1)),
                    Err(why) => {
                        // Who blocks its first action (a conflict it starts in).
                        let blocker = show.drone(id).and_then(|d| {
                            let w = d
                                .trajectory
                                .window(fusion.t0, (fusion.t0 + m).min(d.trajectory.end_step()))?;
                            [&base, &fixed]
                                .iter()
                                .find_map(|t| t.trajectory_conflicts(id, &w, fusion.t0))
                        });
                        // A drone an earlier plan parked (at rest from the deadline on,
                        // inside the stage) stays where it is: still parked at the
                        // deadline, only at a higher risk. Any other keeps flying its show.
                        let parked = show
                            .drone(id)
                            .and_then(|d| hovers(&d.trajectory, park_by, hold_until))
                            .is_some_and(|at| grid.stage().contains(&at));
                        let reason = movers.iter().find(|(m, _)| *m == id).map(|(_, r)| *r);
                        // Where it brakes to rest from where it is, if that is free of
                        // `tables`.
                        let brake_against = |tables: &[&Reservations]| {
                            let d = show.drone(id)?;
                            Scene {
                                reserved: tables,
                                ..template
                            }
                            .brake_in_place(
                                id,
                                d.trajectory.at_clamped(fusion.t0),
                                d.trajectory.velocity(fusion.t0, dt),
                            )
                        };
                        // Not parked yet: it brakes to rest where it is, if that is free.
                        let brake = (!parked && self.rest_fallback)
                            .then(|| brake_against(&[&base, &fixed, &starts]))
                            .flatten();
                        if let Some(p) = brake {
                            accept(p, &mut fixed, &mut accepted, fusion.t0, park_by);
                            continue;
                        }
                        // Braking refused only by plans accepted before: it brakes anyway,
                        // and those plans are made again around it (once per drone, so this
                        // ends): movers have the whole stage to go around one drone at
                        // rest, the drone itself, boxed in, only its spot. The show paths
                        // of the drones left unplaced still refuse it (they fly them).
                        let forced = (!parked && self.rest_fallback && !braked_over.contains(&id))
                            .then(|| {
                                let flying_on =
                                    refixed(&base, &[], &unplaced, show, fusion.t0, park_by, hold_until);
                                brake_against(&[&base, &starts, &flying_on])
                            })
                            .flatten();
                        if let Some(p) = forced {
                            braked_over.push(id);
                            let mut mine = base.empty_like();
                            mine.reserve(id, &p.trajectory, fusion.t0, hold_until);
                            mine.park(p.goal);
                            mine.seal();
                            let back = take_back(&mut accepted, |q| {
                                mine.trajectory_conflicts(q.drone, &q.trajectory, fusion.t0)
                                    .is_some()
                                    || !mine.spacing_ok(&q.goal, self.limits.parking_spacing)
                            });
                            tracing::debug!(
                                drone = %id,
                                taken_back = back.len(),
                                "boxed in by accepted plans: it brakes in place and they are made again around it"
                            );
                            again.extend(back.iter().map(|q| (q.drone, 0)));
                            fixed =
                                refixed(&base, &accepted, &unplaced, show, fusion.t0, park_by, hold_until);
                            accept(p, &mut fixed, &mut accepted, fusion.t0, park_by);
                            continue;
                        }
                        // Boxed in by drones that keep flying the show right beside it
                        // (formation neighbours: every way out meets one): the one that
                        // refused most moves too, planned first, around this one held
                        // where it is, and this one is planned again. Bounded by the
                        // give-ways of this drone (so up to three of them move); a drone
                        // moved this way does not move others.
                        if let Unreached::NoParkingVertex { refused, .. } = &why
                            && let Some((b, _)) = refused.blocker
                            && b != id
                            && !promoted_from_show.contains(&id)
                            && !failed.contains(&b)
                            && !movers.iter().any(|(m, _)| *m == b)
                            && show.drone(b).is_some()
                            && give_way(&mut yielded, id)
                        {
                            tracing::debug!(drone = %id, blocker = %b, "boxed in by a drone that keeps flying: it moves too, first");
                            movers.push((b, crate::MoveReason::Detour));
                            promoted_from_show.push(b);
                            base.set_ignored(promoted_from_show.iter().copied());
                            taken_back.push((b, 0));
                            deferred.push((id, attempt));
                            continue;
                        }
                        let speed = show
                            .drone(id)
                            .map(|d| d.trajectory.velocity(fusion.t0, dt).norm());
                        let at = show.drone(id).map(|d| {
                            let p = d.trajectory.at_clamped(fusion.t0);
                            [p.x, p.y, p.z].map(|c| (c * 10.0).round() / 10.0)
                        });
                        tracing::warn!(
                            drone = %id,
                            ?reason,
                            ?speed,
                            ?at,
                            attempts = attempt + 1,
                            blocked_by = ?blocker,
                            stays_parked = parked,
                            "no parking path found: {why}"
                        );
                        if parked {
                            kept.push(id);
                        }
                        // It keeps flying its show: the others must avoid it, so the plans
                        // already accepted that meet its show path are taken back and
                        // planned again (each drone ends unplaced at most once, so this
                        // ends).
                        unplaced.push(id);
                        if let Some(d) = show.drone(id) {
                            let mut stays = base.empty_like();
                            stays.reserve(id, &d.trajectory, fusion.t0, park_by);
                            stays.seal();
                            let back = take_back(&mut accepted, |p| {
                                stays
                                    .trajectory_conflicts(p.drone, &p.trajectory, fusion.t0)
                                    .is_some()
                            });
                            again.extend(back.iter().map(|p| (p.drone, 0)));
                            fixed =
                                refixed(&base, &accepted, &unplaced, show, fusion.t0, park_by, hold_until);
                        }
                    }
                    Ok(p) => {
                        let clash = fixed.trajectory_conflicts(id, &p.trajectory, fusion.t0).is_some()
                            || !fixed.spacing_ok(&p.goal, self.limits.parking_spacing);
                        if clash {
                            again.push((id, attempt));
                        } else {
                            accept(p, &mut fixed, &mut accepted, fusion.t0, park_by);
                        }
                    }
                }
            }
            pending = next_pending(&pending[take..], again, &promoted, taken_back, deferred, batch);
        }
        unplaced.retain(|d| !kept.contains(d));
        // A drone moved off the show that found no plan flies its show after all (it never
        // had to move: not a failure); the plans were made around its show path.
        let stay_in_show: Vec<DroneId> = promoted_from_show
            .iter()
            .copied()
            .filter(|d| unplaced.contains(d))
            .collect();
        unplaced.retain(|d| !stay_in_show.contains(d));
        movers.retain(|(d, _)| !stay_in_show.contains(d));
        // The fallbacks: accepted paths that rest outside the parking space.
        let outside_parking = accepted
            .iter()
            .filter(|p| !p.in_parking)
            .map(|p| p.drone)
            .collect();
        let psafe: Vec<(DroneId, f64)> = accepted.iter().map(|p| (p.drone, p.psafe())).collect();
        let score = psafe.iter().map(|(_, p)| self.alpha * p).sum();
        let plan = FormationPlan {
            plans: accepted
                .into_iter()
                .map(|p| DronePlan {
                    drone: p.drone,
                    trajectory: p.trajectory,
                })
                .collect(),
        };
        let t_merge = clock.elapsed();
        // The check passes over the show paths of the drones moved off the show only.
        promoted_from_show.retain(|d| plan.plans.iter().any(|p| p.drone == *d));
        base.set_ignored(promoted_from_show.iter().copied());
        let collision = verify(&plan, &base, fusion.t0, self.threads);
        tracing::debug!(
            movers = movers.len(),
            risk_ms = t_risk.as_secs_f64() * 1e3,
            who_ms = (t_who - t_risk).as_secs_f64() * 1e3,
            parking_ms = (t_parking - t_who).as_secs_f64() * 1e3,
            base_ms = (t_base - t_parking).as_secs_f64() * 1e3,
            merge_ms = (t_merge - t_base).as_secs_f64() * 1e3,
            round_ms = t_round.as_secs_f64() * 1e3,
            rounds,
            verify_ms = (clock.elapsed() - t_merge).as_secs_f64() * 1e3,
            "rrt-dag phases"
        );
        Ok(PlanOutcome {
            plan,
            movers,
            unplaced,
            kept,
            outside_parking,
            collision,
            psafe,
            score,
            parking_fallback: parking.fallback().copied(),
        })
    }

    /// Plans the `pending` drones in parallel against the scene's tables.
    fn plan_round(
        &self,
        show: &Show,
        scene: &Scene<'_>,
        pending: &[(DroneId, u32)],
        dt: f64,
        seed: u64,
    ) -> Result<Vec<Result<DronePath, Unreached>>, PlanError> {
        let next = AtomicUsize::new(0);
        let work = |out: &mut Vec<(usize, Result<DronePath, Unreached>)>| loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(&(id, attempt)) = pending.get(i) else {
                break;
            };
            let c0 = std::time::Instant::now();
            let path = show.drone(id).map_or(Err(Unreached::Stuck), |d| {
                let p0 = d.trajectory.at_clamped(scene.t0);
                let v0 = d.trajectory.velocity(scene.t0, dt);
                let budget = self.dag.vertex_budget << attempt;
                plan_drone(
                    scene,
                    id,
                    p0,
                    v0,
                    &self.dag,
                    budget,
                    attempt > 0,
                    self.rest_fallback && attempt + 1 >= self.max_attempts,
                    drone_seed(seed, id, attempt),
                )
            });
            tracing::trace!(
                drone = %id,
                attempt,
                ms = c0.elapsed().as_secs_f64() * 1e3,
                vertices = path.as_ref().map_or(0, |p| p.vertices),
                edges = path.as_ref().map_or(0, |p| p.edges),
                psafe = path.as_ref().map_or(0.0, DronePath::psafe),
                parked = path.is_ok(),
                "dag of one drone"
            );
            out.push((i, path));
        };
        let threads = self.threads.clamp(1, pending.len().max(1));
        let mut parts: Vec<Vec<(usize, Result<DronePath, Unreached>)>> = crossbeam::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|_| {
                        let mut out = Vec::new();
                        work(&mut out);
                        out
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join())
                .collect::<Result<Vec<_>, _>>()
        })
        .map_err(|_| PlanError::Worker)?
        .map_err(|_| PlanError::Worker)?;
        let mut results: Vec<Result<DronePath, Unreached>> = vec![Err(Unreached::Stuck); pending.len()];
        for (i, p) in parts.drain(..).flatten() {
            results[i] = p;
        }
        Ok(results)
    }
}

/// Fixes `p` in the merge: its path until `park_by` and its parking spot join the table of
/// fixed plans; a rest spot outside the parking space (a fallback) is logged.
fn accept(p: DronePath, fixed: &mut Reservations, accepted: &mut Vec<DronePath>, t0: u32, park_by: u32) {
    fixed.reserve(p.drone, &p.trajectory, t0, park_by);
    fixed.park(p.goal);
    fixed.seal();
    if !p.in_parking {
        tracing::warn!(
            drone = %p.drone,
            psafe = p.psafe(),
            braked_in_place = p.vertices == 0,
            at = ?[p.goal.x, p.goal.y, p.goal.z].map(|c| (c * 10.0).round() / 10.0),
            "no parking vertex reached: it rests outside the parking space"
        );
    }
    accepted.push(p);
}

/// Removes the plans of `accepted` that `meets` and returns them (the others keep their
/// order).
fn take_back(accepted: &mut Vec<DronePath>, meets: impl Fn(&DronePath) -> bool) -> Vec<DronePath> {
    let (back, keep): (Vec<DronePath>, Vec<DronePath>) = accepted.drain(..).partition(|p| meets(p));
    *accepted = keep;
    back
}

/// Where `traj` hovers over `from..=to` (the same point at every step), if it does.
fn hovers(traj: &showguard_shared::Trajectory, from: u32, to: u32) -> Option<nalgebra::Point3<f64>> {
    let at = traj.at_clamped(from);
    (from..=to)
        .all(|s| (traj.at_clamped(s) - at).norm() < 1e-6)
        .then_some(at)
}

/// Checks a merged plan with the reservation table: every mover against the drones that
/// keep flying (`base`) and against every other mover; the plans are checked on
/// `threads` threads, and the conflict reported is the one of the first plan (in plan
/// order) that has one, whatever the number of threads.
pub fn verify(
    plan: &FormationPlan,
    base: &Reservations,
    from: u32,
    threads: usize,
) -> Result<(), PlanConflict> {
    let mut movers = base.empty_like();
    for p in &plan.plans {
        movers.reserve(p.drone, &p.trajectory, from, p.trajectory.end_step());
    }
    movers.seal();
    let first_conflict = |plans: &[DronePlan]| -> Option<(usize, u32, DroneId)> {
        plans.iter().enumerate().find_map(|(i, p)| {
            [base, &movers].into_iter().find_map(|table| {
                table
                    .trajectory_conflicts(p.drone, &p.trajectory, from)
                    .map(|(step, other)| (i, step, other))
            })
        })
    };
    let found = if threads <= 1 || plan.plans.len() < 16 {
        first_conflict(&plan.plans)
    } else {
        let per = plan.plans.len().div_ceil(threads);
        crate::par_map(plan.plans.chunks(per).enumerate(), |(c, chunk)| {
            first_conflict(chunk).map(|(i, st, o)| (c * per + i, st, o))
        })
        .into_iter()
        .find_map(|x| x)
    };
    let Some((i, step, other)) = found else {
        return Ok(());
    };
    let p = &plan.plans[i];
    let at = p.trajectory.at_clamped(step);
    Err(PlanConflict::Collision {
        a: other,
        b: p.drone,
        tile: showguard_shared::grid::Tile {
            cell: base
                .grid()
                .cell_of(&at)
                .map_err(|source| PlanConflict::OutOfStage {
                    drone: p.drone,
                    step,
                    source,
                })?,
            step,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(v: &[(DroneId, u32)]) -> Vec<u32> {
        v.iter().map(|(d, _)| d.0).collect()
    }

    /// The conflict `verify` reports is the first plan's (in plan order) on any number of
    /// threads, and a plan without one passes.
    #[test]
    fn verify_reports_the_first_conflicting_plan_on_any_number_of_threads() {
        use nalgebra::Point3;
        use showguard_shared::Trajectory;
        let grid = Grid::new(
            showguard_shared::grid::Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 30.0]).unwrap(),
            showguard_shared::grid::GridSpec::default(),
        )
        .unwrap();
        let body = Body::default();
        let line = |x: f64, y: f64, dx: f64| {
            Trajectory::new(
                0,
                (0..30)
                    .map(|k| Point3::new(x + dx * f64::from(k) / 29.0, y, 10.0))
                    .collect(),
            )
            .unwrap()
        };
        // 40 drones on parallel lines 2.4 m apart; drone 30 is then moved onto drone 5's.
        let mut plans: Vec<DronePlan> = (0..40)
            .map(|i| DronePlan {
                drone: DroneId(i),
                trajectory: line(-45.0, -48.0 + 2.4 * f64::from(i), 4.0),
            })
            .collect();
        let base = Reservations::for_plans(&grid, &body);
        let clean = FormationPlan { plans: plans.clone() };
        for threads in [1, 2, 3] {
            assert!(verify(&clean, &base, 0, threads).is_ok(), "{threads} threads");
        }
        plans[30].trajectory = line(-45.0, -48.0 + 2.4 * 5.0 + 0.3, 4.0);
        let bad = FormationPlan { plans };
        let answers: Vec<_> = [1, 2, 3].map(|t| verify(&bad, &base, 0, t)).into();
        match &answers[0] {
            Err(PlanConflict::Collision { a, b, .. }) => assert_eq!((*a, *b), (DroneId(30), DroneId(5))),
            other => panic!("expected the collision of drone 5, got {other:?}"),
        }
        assert!(answers.iter().all(|a| *a == answers[0]), "{answers:?}");
    }

    #[test]
    fn a_drone_gives_way_a_bounded_number_of_times() {
        let mut yielded = std::collections::HashMap::new();
        let (a, b) = (DroneId(7), DroneId(8));
        for _ in 0..MAX_GIVE_WAYS {
            assert!(give_way(&mut yielded, a));
        }
        assert!(
            !give_way(&mut yielded, a),
            "a drone gives way at most MAX_GIVE_WAYS times"
        );
        assert!(give_way(&mut yielded, b), "the count is per drone");
        assert_eq!(yielded[&a], MAX_GIVE_WAYS);
    }

    #[test]
    fn a_drone_that_gave_way_comes_after_the_round_of_the_one_it_gave_way_to() {
        let d = |i: u32| (DroneId(i), 0);
        // #5 boxed #1 in and was still to be planned; #2 is planned again.
        let next = next_pending(
            &[d(3), d(4), d(5), d(6)],
            vec![d(2)],
            &[DroneId(5)],
            vec![],
            vec![(DroneId(1), 2)],
            2,
        );
        assert_eq!(ids(&next), [5, 2, 1, 3, 4, 6]);
        // The attempt of the drone that gave way is kept.
        assert_eq!(next[2], (DroneId(1), 2));
        // #7's accepted plan boxed #1 in and was taken back: #7 goes first, before the
        // drones planned again, and #1 after that round.
        let next = next_pending(&[d(3)], vec![d(8), d(9)], &[], vec![d(7)], vec![d(1)], 2);
        assert_eq!(ids(&next), [7, 8, 1, 9, 3]);
        // Nothing moved: the order stands.
        let next = next_pending(&[d(3), d(4)], vec![d(2)], &[], vec![], vec![], 2);
        assert_eq!(ids(&next), [2, 3, 4]);
    }
}
