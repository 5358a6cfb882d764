//! Parking planning stage.
//!
//! Decides who moves and where: every active drone whose footprint at `t0` lies in the hit
//! zone is **evacuated**, every other active drone whose show trajectory enters the hit zone
//! before `t_end` is **detoured**; both are sent to parking cells and hover there until
//! `t_end`, everyone else keeps flying the show.
//!
//! Planners:
//!
//! * [`prioritized::RrtDagPlanner`] — the product: per mover an RRT random DAG in
//!   space-time weighted by `−log Psafe` ([`rrt_dag`], [`risk`]), merged collision-free by
//!   prioritized planning against a space-time reservation table ([`reservation`]);
//! * [`straight_line::StraightLine`] — the baseline: straight line to the nearest free
//!   parking cell, no probabilities, collisions only reported.
//!
//! Across the detections of one incident the planner plans against the formation as
//! commanded by its earlier plans ([`commanded`]).

pub mod commanded;
pub mod prioritized;
pub mod reservation;
pub mod risk;
pub mod rrt_dag;
pub mod stage;
pub mod straight_line;

use nalgebra::{Point3, Vector3};
use showguard_fusion::{Fusion, ParkingSpace};
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, capsule_cells_ijk, sphere_cells};
use showguard_shared::grid::{Cell, Grid};
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::{DroneId, Show};

/// Runs `f` on every job, each on a scoped thread of its own, and returns the results in
/// the jobs' order; a worker's panic goes on in the caller.
pub(crate) fn par_map<J: Send, R: Send>(
    jobs: impl IntoIterator<Item = J>,
    f: impl Fn(J) -> R + Sync,
) -> Vec<R> {
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = jobs.into_iter().map(|j| s.spawn(move || f(j))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    })
}

/// Why a drone has to move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MoveReason {
    /// Its footprint at `t0` is in the hit zone.
    Evacuate,
    /// Its show trajectory enters the hit zone before `t_end`.
    Detour,
}

/// The drones that must leave their show trajectory, with the reason.
///
/// Each drone's footprint from `t0` to `t_end` (its show window, swept segments, the last
/// sample's sphere) is tested against the hit zone step by step; a step whose swept box
/// misses the hit zone's box of that step costs no cell test. The drones are tested on
/// both cores (the base station's), in show order.
pub fn who_moves(
    show: &Show,
    grid: &Grid,
    body: &Body,
    fusion: &Fusion,
    failed: &[DroneId],
) -> Vec<(DroneId, MoveReason)> {
    who_moves_in(
        show,
        grid,
        body,
        fusion,
        failed,
        &risk::TileBlocks::of_zone(grid, &fusion.hit_zone),
        2,
    )
}

/// [`who_moves`] with the hit zone's tiles already in blocks (any value above 0 is in the
/// zone): a caller that holds the combined occupancy's blocks and whose hit zone is every
/// tile with `Pr > 0` passes those instead of building the zone's. The drones are split
/// over `threads` threads; the answer is the same for any number, in show order.
pub fn who_moves_in(
    show: &Show,
    grid: &Grid,
    body: &Body,
    fusion: &Fusion,
    failed: &[DroneId],
    hit: &risk::TileBlocks,
    threads: usize,
) -> Vec<(DroneId, MoveReason)> {
    let stage = grid.stage();
    let reason = |d: &showguard_shared::show::Drone| -> Option<MoveReason> {
        if failed.contains(&d.id) {
            return None;
        }
        let traj = &d.trajectory;
        let end = fusion.t_end.min(traj.end_step());
        let from = fusion.t0;
        if from < traj.start_step() || from > end {
            return None;
        }
        // As the footprint of the window: no footprint when a sample leaves the stage.
        if (from..=end).any(|s| traj.at(s).is_none_or(|p| !stage.contains(&p))) {
            return None;
        }
        let touches = |s: u32| -> bool {
            let Some(a) = traj.at(s) else { return false };
            let b = if s < end { traj.at(s + 1).unwrap_or(a) } else { a };
            if !hit.may_touch(s, &a, &b, body.radius) {
                return false;
            }
            let mut cache = risk::BlockCache::default();
            let mut any = false;
            capsule_cells_ijk(grid, &a, &b, body.radius, |i, j, k| {
                any = any || hit.get(s, i, j, k, &mut cache) > 0.0;
            });
            any
        };
        if touches(from) {
            Some(MoveReason::Evacuate)
        } else if (from + 1..=end).any(touches) {
            Some(MoveReason::Detour)
        } else {
            None
        }
    };
    let part = |drones: &[showguard_shared::show::Drone]| -> Vec<(DroneId, MoveReason)> {
        drones.iter().filter_map(|d| Some((d.id, reason(d)?))).collect()
    };
    let drones = show.drones();
    // A small show is not worth the threads.
    if threads <= 1 || drones.len() < 128 {
        return part(drones);
    }
    par_map(drones.chunks(drones.len().div_ceil(threads)), part)
        .into_iter()
        .flatten()
        .collect()
}

/// Speed and acceleration limits of planned motion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionLimits {
    /// Horizontal speed, m/s.
    pub max_speed_xy: f64,
    /// Vertical speed, m/s.
    pub max_speed_z: f64,
    /// Acceleration, m/s².
    pub max_accel: f64,
    /// Minimum distance between two parked drones, m.
    pub parking_spacing: f64,
}

impl From<&showguard_shared::config::ShowLimits> for MotionLimits {
    /// The show's limits: planned motion is held to what the show itself may do.
    fn from(l: &showguard_shared::config::ShowLimits) -> Self {
        Self {
            max_speed_xy: l.max_speed_xy,
            max_speed_z: l.max_speed_z,
            max_accel: l.max_accel,
            parking_spacing: l.min_spacing,
        }
    }
}

impl Default for MotionLimits {
    fn default() -> Self {
        Self {
            max_speed_xy: 8.0,
            max_speed_z: 2.0,
            max_accel: 4.0,
            parking_spacing: 2.0,
        }
    }
}

/// The whole formation from `t0` to `t_end`: the movers' plans and the show windows of
/// everyone else still flying (failed drones excluded), for the collision check.
pub fn formation_with_show(
    show: &Show,
    plan: &FormationPlan,
    t0: u32,
    t_end: u32,
    failed: &[DroneId],
) -> FormationPlan {
    let mut all = plan.plans.clone();
    for d in show.drones() {
        if failed.contains(&d.id) || plan.plans.iter().any(|p| p.drone == d.id) {
            continue;
        }
        let end = t_end.min(d.trajectory.end_step());
        if let Some(w) = d.trajectory.window(t0.min(end), end) {
            all.push(DronePlan {
                drone: d.id,
                trajectory: w,
            });
        }
    }
    FormationPlan { plans: all }
}

/// The result of a planner.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutcome {
    /// Plans of the drones that move, from `t0` to (at least) `t_end`.
    pub plan: FormationPlan,
    /// Who moves and why.
    pub movers: Vec<(DroneId, MoveReason)>,
    /// Movers for which no plan was found (they keep flying the show).
    pub unplaced: Vec<DroneId>,
    /// Movers for which no new plan was found that stay where an earlier plan parked
    /// them (at rest from the deadline on): still parked at `t_end`, at the risk of that
    /// spot. Not in `plan`, not unplaced.
    pub kept: Vec<DroneId>,
    /// Movers parked at a rest spot outside the parking space because their DAG reached
    /// no parking vertex (its least-risk rest vertex, or braking to rest in place): in
    /// `plan`, parked at `t_end`, at that spot's risk.
    pub outside_parking: Vec<DroneId>,
    /// Collision check of the whole formation (movers and the drones that keep flying).
    pub collision: Result<(), showguard_shared::plan::PlanConflict>,
    /// `Psafe` of each planned drone's path.
    pub psafe: Vec<(DroneId, f64)>,
    /// `Σ α Psafe` over the planned drones.
    pub score: f64,
    /// Set when the parking space could not hold the movers at the parking spacing and
    /// the least-risk blocked cells were admitted as parking
    /// ([`showguard_fusion::Fusion::ensure_parking`]).
    pub parking_fallback: Option<showguard_fusion::ParkingFallback>,
}

impl PlanOutcome {
    /// Collision-free, and every mover has a plan (so every mover is parked by `t_end`).
    pub fn valid(&self) -> bool {
        self.collision.is_ok() && self.unplaced.is_empty()
    }
}

/// The in-grid cells on the shell of Chebyshev radius `r` (in lattice steps of `stride`
/// cells) around `c`: the search order of the parking searches, nearest shells first.
pub fn shell_cells(grid: &Grid, c: Cell, r: i64, stride: i64) -> impl Iterator<Item = Cell> + '_ {
    let [nx, ny, nz] = grid.dims();
    (-r..=r).flat_map(move |dk| {
        (-r..=r).flat_map(move |dj| {
            (-r..=r).filter_map(move |di| {
                if di.abs().max(dj.abs()).max(dk.abs()) != r {
                    return None;
                }
                let (i, j, k) = (
                    i64::from(c.i) + di * stride,
                    i64::from(c.j) + dj * stride,
                    i64::from(c.k) + dk * stride,
                );
                let inside = (0..i64::from(nx)).contains(&i)
                    && (0..i64::from(ny)).contains(&j)
                    && (0..i64::from(nz)).contains(&k);
                inside.then_some(Cell {
                    i: i as u32,
                    j: j as u32,
                    k: k as u32,
                })
            })
        })
    })
}

/// The cells a body covers when it sits at a cell's centre, as offsets from that cell:
/// the parking searches test thousands of lattice cells, and [`parks_at`] would compute
/// the same sphere for each.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParkStencil {
    /// Offsets, the cell itself first (the cheapest rejection); `None` when the grid is
    /// too small to hold a whole stencil around a cell, and every test is [`parks_at`].
    offsets: Option<Vec<[i64; 3]>>,
}

impl ParkStencil {
    /// The stencil of `body` on `grid`, read off the sphere at the centre of the grid's
    /// middle cell (the cells' geometry is the same everywhere).
    pub fn new(grid: &Grid, body: &Body) -> Self {
        let dims = grid.dims();
        let reach = (body.radius / grid.spec().cell).ceil() as i64 + 1;
        let mid = dims.map(|d| i64::from(d / 2));
        if (0..3).any(|a| mid[a] < reach || mid[a] + reach >= i64::from(dims[a])) {
            return Self { offsets: None };
        }
        let c = Cell {
            i: mid[0] as u32,
            j: mid[1] as u32,
            k: mid[2] as u32,
        };
        let mut cells = Vec::new();
        sphere_cells(grid, &grid.cell_center(c), body.radius, &mut cells);
        let mut offsets: Vec<[i64; 3]> = cells
            .iter()
            .map(|&k| {
                let q = grid.cell(k);
                [
                    i64::from(q.i) - mid[0],
                    i64::from(q.j) - mid[1],
                    i64::from(q.k) - mid[2],
                ]
            })
            .collect();
        offsets.sort_by_key(|o| o.iter().map(|x| x.abs()).sum::<i64>());
        Self {
            offsets: Some(offsets),
        }
    }

    /// Whether a body at the centre of `c` lies wholly in the parking space: the same
    /// answer as [`parks_at`] there (cells outside the grid are skipped, as there).
    pub fn parks_at_cell(&self, grid: &Grid, body: &Body, parking: &ParkingSpace, c: Cell) -> bool {
        let Some(offsets) = &self.offsets else {
            return parks_at(grid, body, parking, &grid.cell_center(c));
        };
        let [nx, ny, nz] = grid.dims().map(i64::from);
        let mut any = false;
        for o in offsets {
            let (i, j, k) = (
                i64::from(c.i) + o[0],
                i64::from(c.j) + o[1],
                i64::from(c.k) + o[2],
            );
            if !((0..nx).contains(&i) && (0..ny).contains(&j) && (0..nz).contains(&k)) {
                continue;
            }
            any = true;
            let key = showguard_shared::grid::CellKey((i + nx * (j + ny * k)) as u32);
            if !parking.contains(grid, key) {
                return false;
            }
        }
        any
    }
}

/// Whether a body at `p` lies wholly in the parking space.
pub fn parks_at(grid: &Grid, body: &Body, parking: &ParkingSpace, p: &Point3<f64>) -> bool {
    if grid.cell_of(p).is_err() {
        return false;
    }
    let mut cells = Vec::new();
    sphere_cells(grid, p, body.radius, &mut cells);
    !cells.is_empty() && cells.iter().all(|&c| parking.contains(grid, c))
}

/// Errors of planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// A planning worker thread panicked.
    #[error("a planning worker thread failed")]
    Worker,
    /// A planned trajectory that is not valid (non-finite or too long).
    #[error("planned trajectory of drone {drone}: {source}")]
    Trajectory {
        /// The drone.
        drone: DroneId,
        /// What is wrong.
        source: showguard_shared::trajectory::TrajectoryError,
    },
}

/// A straight move from `a` to `b` starting at `start`, with a trapezoidal speed profile
/// within `lim`, then hovering at `b` until `until` (inclusive).
pub fn straight_move(
    drone: DroneId,
    a: Point3<f64>,
    b: Point3<f64>,
    start: u32,
    until: u32,
    dt: f64,
    lim: &MotionLimits,
) -> Result<Trajectory, PlanError> {
    let d = b - a;
    let (dxy, dz, dn) = (d.xy().norm(), d.z.abs(), d.norm());
    // Peak progress rate (1/s) and acceleration (1/s²) of σ ∈ [0, 1].
    let mut rate = f64::INFINITY;
    if dxy > 0.0 {
        rate = rate.min(0.95 * lim.max_speed_xy / dxy);
    }
    if dz > 0.0 {
        rate = rate.min(0.95 * lim.max_speed_z / dz);
    }
    let accel = if dn > 0.0 {
        0.9 * lim.max_accel / dn
    } else {
        f64::INFINITY
    };
    let (t_acc, duration, peak) = if !rate.is_finite() {
        (0.0, 0.0, 0.0)
    } else if rate * rate / accel >= 1.0 {
        let ta = (1.0 / accel).sqrt();
        (ta, 2.0 * ta, accel * ta)
    } else {
        (rate / accel, 1.0 / rate + rate / accel, rate)
    };
    let sigma = |t: f64| -> f64 {
        if duration == 0.0 {
            return 1.0;
        }
        let t = t.clamp(0.0, duration);
        let s = if t < t_acc {
            0.5 * accel * t * t
        } else if t <= duration - t_acc {
            0.5 * accel * t_acc * t_acc + peak * (t - t_acc)
        } else {
            let r = duration - t;
            1.0 - 0.5 * accel * r * r
        };
        s.clamp(0.0, 1.0)
    };
    let moving = (duration / dt).ceil() as u32;
    let last = until.max(start + moving);
    let pts = (start..=last)
        .map(|s| a + d * sigma(f64::from(s - start) * dt))
        .collect();
    Trajectory::new(start, pts).map_err(|source| PlanError::Trajectory { drone, source })
}

/// A drone at `p` with velocity `v` at step `t0` brakes at the acceleration limit; with
/// `land_z` it then descends straight down to that height (trapezoidal speed profile
/// within the vertical limits). The trajectory lasts until `until` (at least until it
/// is at rest). The hover and land baselines brake this way, and the RRT-DAG planner
/// when a mover finds no parking path.
pub fn brake_trajectory(
    p: Point3<f64>,
    v: Vector3<f64>,
    t0: u32,
    until: u32,
    dt: f64,
    lim: &MotionLimits,
    land_z: Option<f64>,
) -> Result<Trajectory, showguard_shared::trajectory::TrajectoryError> {
    let a = lim.max_accel.max(1e-6);
    let speed = v.norm();
    let tau = speed / a;
    let dir = if speed > 1e-9 { v / speed } else { Vector3::zeros() };
    let braked = |t: f64| {
        let t = t.min(tau);
        p + v * t - dir * (0.5 * a * t * t)
    };
    let stop = braked(tau);
    // Vertical descent after the stop: accelerate to the vertical limit, cruise, brake.
    let descent = land_z.map(|z| (stop.z - z).max(0.0));
    let vmax = lim.max_speed_z.max(1e-6);
    let down = |s: f64, d: f64| -> f64 {
        // Distance covered s seconds into a trapezoidal descent of length d.
        let ta = vmax / a;
        let (ta, vpk) = if a * ta * ta > d {
            ((d / a).sqrt(), (d * a).sqrt())
        } else {
            (ta, vmax)
        };
        let cruise = (d - a * ta * ta) / vpk;
        if s <= ta {
            0.5 * a * s * s
        } else if s <= ta + cruise {
            0.5 * a * ta * ta + vpk * (s - ta)
        } else {
            let r = (2.0 * ta + cruise - s).max(0.0);
            d - 0.5 * a * r * r
        }
    };
    let descent_time = descent.map_or(0.0, |d| {
        if d <= 0.0 {
            0.0
        } else {
            let ta = (vmax / a).min((d / a).sqrt());
            let vpk = (a * ta).min(vmax);
            2.0 * ta + (d - a * ta * ta).max(0.0) / vpk
        }
    });
    let total = tau + descent_time;
    let last = until.max(t0 + (total / dt).ceil() as u32 + 1);
    let pts = (t0..=last)
        .map(|s| {
            let t = f64::from(s - t0) * dt;
            let mut q = braked(t);
            if let Some(d) = descent
                && t > tau
            {
                q.z = stop.z - down(t - tau, d).min(d);
            }
            q
        })
        .collect();
    Trajectory::new(t0, pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// The stencil answers as the sphere test at every cell, borders included, for
        /// bodies from under a cell to several cells wide.
        #[test]
        fn the_park_stencil_agrees_with_the_sphere_test(
            radius in 0.05f64..1.6,
            seed in 0u64..1000,
            band in 0u32..4,
        ) {
            use rand::{RngExt, SeedableRng};
            let grid = Grid::new(
                showguard_shared::grid::Stage::new([-4.0, -3.0, 0.0], [4.0, 3.0, 5.0]).unwrap(),
                showguard_shared::grid::GridSpec { cell: 0.5, dt: 0.1 },
            )
            .unwrap();
            let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(seed);
            let n = grid.n_cells() as u32;
            let blocked: Vec<u32> = (0..n).filter(|_| rng.random::<f64>() < 0.08).collect();
            let nz = grid.dims()[2];
            let parking = ParkingSpace::new(
                band,
                nz - 1 - band,
                showguard_shared::occupancy::Space::from_unsorted(blocked),
            );
            let body = Body::of_radius(radius);
            let stencil = ParkStencil::new(&grid, &body);
            for key in 0..n {
                let c = grid.cell(showguard_shared::grid::CellKey(key));
                proptest::prop_assert_eq!(
                    stencil.parks_at_cell(&grid, &body, &parking, c),
                    parks_at(&grid, &body, &parking, &grid.cell_center(c)),
                    "cell {:?}",
                    c
                );
            }
        }
    }

    #[test]
    fn braking_stays_within_the_limits_and_comes_to_rest() {
        let lim = MotionLimits::default();
        let dt = 0.1;
        let v = Vector3::new(6.0, -3.0, 1.5);
        let t = brake_trajectory(Point3::new(0.0, 0.0, 50.0), v, 100, 120, dt, &lim, None).unwrap();
        let pts = t.points();
        let vel: Vec<Vector3<f64>> = pts.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        assert!((vel[0] - v).norm() < lim.max_accel * dt + 1e-9);
        for w in vel.windows(2) {
            assert!(((w[1] - w[0]) / dt).norm() <= lim.max_accel + 1e-6);
        }
        assert!(vel.last().unwrap().norm() < 1e-9, "at rest at the end");
        assert!(t.end_step() >= 120);
    }

    #[test]
    fn landing_descends_to_the_ground_within_the_vertical_limit() {
        let lim = MotionLimits::default();
        let dt = 0.1;
        let t = brake_trajectory(
            Point3::new(0.0, 0.0, 40.0),
            Vector3::new(2.0, 0.0, 0.0),
            0,
            10,
            dt,
            &lim,
            Some(0.3),
        )
        .unwrap();
        let last = *t.points().last().unwrap();
        assert!((last.z - 0.3).abs() < 1e-6, "landed at {}", last.z);
        for w in t.points().windows(2) {
            assert!(((w[1].z - w[0].z) / dt).abs() <= lim.max_speed_z + 1e-6);
        }
        // 39.7 m at ≤ 2 m/s takes at least 19.85 s.
        assert!(f64::from(t.end_step()) * dt >= 19.85);
    }
}
