//! The space-time reservation table of prioritized planning.
//!
//! Holds, step by step, the swept bodies of every trajectory already fixed (the show
//! trajectories of the drones that keep flying, then the plans accepted so far) and answers
//! "does this body, during this step, share a tile with a reserved one?" with the same
//! semantics as [`FormationPlan::check_collision_free`]: during step `s` a trajectory
//! covers the cells within the body radius of its segment from `s` to `s + 1`, or of its
//! last sample.
//!
//! A table of every tile would cost millions of hash inserts per incident at 1,000 drones;
//! instead each step keeps its segments sorted by a coarse bucket of their start point, a
//! query looks at the neighbouring buckets only, and pairs closer than the distance at
//! which cells could be shared are decided exactly on their cells.
//!
//! [`FormationPlan::check_collision_free`]: showguard_shared::plan::FormationPlan::check_collision_free

use nalgebra::{Point3, Vector3};
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, capsule_cells};
use showguard_shared::grid::{CellKey, Grid};
use showguard_shared::show::DroneId;
use std::collections::HashMap;

/// One reserved swept body: the segment a drone covers during a step.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    a: Point3<f64>,
    b: Point3<f64>,
    owner: DroneId,
}

/// The segments of one step, sorted by bucket.
#[derive(Debug, Clone, Default)]
struct StepIndex {
    /// `(bucket, segment)`, sorted by bucket once [`Reservations::seal`] ran.
    items: Vec<(u64, Segment)>,
    sorted: bool,
}

/// The reservation table.
#[derive(Debug, Clone)]
pub struct Reservations {
    grid: Grid,
    radius: f64,
    bucket: f64,
    steps: HashMap<u32, StepIndex>,
    /// Where each parked drone waits (for the parking spacing).
    parked: Vec<(DroneId, Point3<f64>)>,
}

/// Spacing of the points under which a segment is indexed, m: every point of a segment is
/// within half of it from one of them.
const INDEX_SPACING: f64 = 1.0;

/// Points along `a → b` no further than [`INDEX_SPACING`] apart, `a` and `b` included.
fn index_points(a: &Point3<f64>, b: &Point3<f64>) -> impl Iterator<Item = Point3<f64>> + use<> {
    let (a, d) = (*a, b - a);
    let n = (d.norm() / INDEX_SPACING).ceil().max(1.0) as u32;
    (0..=n).map(move |i| a + d * (f64::from(i) / f64::from(n)))
}

impl Reservations {
    /// An empty table for bodies of `body.radius` on `grid`.
    pub fn new(grid: &Grid, body: &Body) -> Self {
        // Two bodies can share a cell only when their segments come within 2r + a cell
        // diagonal; segments are indexed under points INDEX_SPACING apart, so such a pair
        // has index points within `near + INDEX_SPACING`, i.e. in adjacent buckets.
        let reach = 2.0 * body.radius + 3f64.sqrt() * grid.spec().cell + INDEX_SPACING;
        Self {
            grid: *grid,
            radius: body.radius,
            bucket: reach.max(1.0),
            steps: HashMap::new(),
            parked: Vec::new(),
        }
    }

    fn bucket_of(&self, p: &Point3<f64>) -> (i64, i64, i64) {
        let m = self.grid.stage().min();
        (
            ((p.x - m.x) / self.bucket).floor() as i64,
            ((p.y - m.y) / self.bucket).floor() as i64,
            ((p.z - m.z) / self.bucket).floor() as i64,
        )
    }

    fn key((i, j, k): (i64, i64, i64)) -> u64 {
        // Buckets of a stage fit in 21 bits per axis (offset keeps them non-negative).
        let f = |x: i64| ((x + (1 << 20)) as u64) & ((1 << 21) - 1);
        f(i) | (f(j) << 21) | (f(k) << 42)
    }

    /// Reserves `traj` for `owner` over its steps `from..=to` (clamped to the trajectory).
    pub fn reserve(&mut self, owner: DroneId, traj: &Trajectory, from: u32, to: u32) {
        let from = from.max(traj.start_step());
        let to = to.min(traj.end_step());
        for s in from..=to {
            let Some(a) = traj.at(s) else { continue };
            let b = traj.at(s + 1).unwrap_or(a);
            let mut keys: Vec<u64> = index_points(&a, &b)
                .map(|p| Self::key(self.bucket_of(&p)))
                .collect();
            keys.sort_unstable();
            keys.dedup();
            let idx = self.steps.entry(s).or_default();
            idx.items
                .extend(keys.into_iter().map(|key| (key, Segment { a, b, owner })));
            idx.sorted = false;
        }
    }

    /// Records that `owner` parks at `p` (for [`Reservations::spacing_ok`]).
    pub fn park(&mut self, owner: DroneId, p: Point3<f64>) {
        self.parked.push((owner, p));
    }

    /// Whether a drone parking at `p` keeps `spacing` from every parked drone.
    pub fn spacing_ok(&self, p: &Point3<f64>, spacing: f64) -> bool {
        self.parked.iter().all(|(_, q)| (q - p).norm() >= spacing)
    }

    /// Sorts the steps' buckets; call after reserving and before querying.
    pub fn seal(&mut self) {
        for idx in self.steps.values_mut() {
            if !idx.sorted {
                idx.items.sort_by_key(|(k, _)| *k);
                idx.sorted = true;
            }
        }
    }

    /// The grid of the table.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// An empty table on the same grid and body.
    pub fn empty_like(&self) -> Self {
        Self {
            grid: self.grid,
            radius: self.radius,
            bucket: self.bucket,
            steps: HashMap::new(),
            parked: Vec::new(),
        }
    }

    /// Whether a body sweeping `a → b` during `step` shares a tile with a reserved one (of
    /// another owner than `me`): the first such owner. The table must be sealed.
    pub fn conflicts(&self, me: DroneId, step: u32, a: &Point3<f64>, b: &Point3<f64>) -> Option<DroneId> {
        let idx = self.steps.get(&step)?;
        debug_assert!(idx.sorted, "query on an unsealed reservation table");
        let near = 2.0 * self.radius + 3f64.sqrt() * self.grid.spec().cell;
        let mut buckets: Vec<u64> = Vec::with_capacity(27);
        for q in index_points(a, b) {
            let (bi, bj, bk) = self.bucket_of(&q);
            for di in -1..=1 {
                for dj in -1..=1 {
                    for dk in -1..=1 {
                        buckets.push(Self::key((bi + di, bj + dj, bk + dk)));
                    }
                }
            }
        }
        buckets.sort_unstable();
        buckets.dedup();
        let mut mine: Option<Vec<CellKey>> = None;
        let mut theirs = Vec::new();
        for key in buckets {
            let lo = idx.items.partition_point(|(k, _)| *k < key);
            for (_, seg) in idx.items[lo..].iter().take_while(|(k, _)| *k == key) {
                if seg.owner == me || segment_distance(a, b, &seg.a, &seg.b) > near {
                    continue;
                }
                let cells = mine.get_or_insert_with(|| {
                    let mut v = Vec::new();
                    capsule_cells(&self.grid, a, b, self.radius, &mut v);
                    v
                });
                theirs.clear();
                capsule_cells(&self.grid, &seg.a, &seg.b, self.radius, &mut theirs);
                if sorted_intersect(cells, &theirs) {
                    return Some(seg.owner);
                }
            }
        }
        None
    }

    /// The first step of `traj` from `from` on that conflicts, with the other drone (see
    /// [`Reservations::conflicts`]).
    pub fn trajectory_conflicts(&self, me: DroneId, traj: &Trajectory, from: u32) -> Option<(u32, DroneId)> {
        (from.max(traj.start_step())..=traj.end_step()).find_map(|s| {
            let a = traj.at(s)?;
            let b = traj.at(s + 1).unwrap_or(a);
            self.conflicts(me, s, &a, &b).map(|o| (s, o))
        })
    }
}

fn sorted_intersect(a: &[CellKey], b: &[CellKey]) -> bool {
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => return true,
        }
    }
    false
}

/// Distance between segments `p0 p1` and `q0 q1` (closest points, clamped; Ericson,
/// *Real-Time Collision Detection*, 5.1.9).
pub fn segment_distance(p0: &Point3<f64>, p1: &Point3<f64>, q0: &Point3<f64>, q1: &Point3<f64>) -> f64 {
    let d1: Vector3<f64> = p1 - p0;
    let d2: Vector3<f64> = q1 - q0;
    let r = p0 - q0;
    let a = d1.norm_squared();
    let e = d2.norm_squared();
    let f = d2.dot(&r);
    let eps = 1e-12;
    let (s, t) = if a <= eps && e <= eps {
        (0.0, 0.0)
    } else if a <= eps {
        (0.0, (f / e).clamp(0.0, 1.0))
    } else {
        let c = d1.dot(&r);
        if e <= eps {
            ((-c / a).clamp(0.0, 1.0), 0.0)
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s = if denom > eps {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut t = (b * s + f) / e;
            if t < 0.0 {
                t = 0.0;
                s = (-c / a).clamp(0.0, 1.0);
            } else if t > 1.0 {
                t = 1.0;
                s = ((b - c) / a).clamp(0.0, 1.0);
            }
            (s, t)
        }
    };
    ((p0 + d1 * s) - (q0 + d2 * t)).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::grid::{GridSpec, Stage};
    use showguard_shared::plan::{DronePlan, FormationPlan};

    fn grid() -> Grid {
        Grid::new(
            Stage::new([-20.0, -20.0, 0.0], [20.0, 20.0, 30.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap()
    }

    fn line(from: Point3<f64>, to: Point3<f64>, steps: u32) -> Trajectory {
        let pts = (0..=steps)
            .map(|s| from + (to - from) * (f64::from(s) / f64::from(steps)))
            .collect();
        Trajectory::new(0, pts).unwrap()
    }

    #[test]
    fn segment_distance_of_crossing_and_parallel_segments() {
        let o = Point3::origin();
        let d = segment_distance(
            &o,
            &Point3::new(2.0, 0.0, 0.0),
            &Point3::new(1.0, -1.0, 1.0),
            &Point3::new(1.0, 1.0, 1.0),
        );
        assert!((d - 1.0).abs() < 1e-12);
        let d = segment_distance(
            &o,
            &Point3::new(1.0, 0.0, 0.0),
            &Point3::new(3.0, 0.0, 0.0),
            &Point3::new(4.0, 0.0, 0.0),
        );
        assert!((d - 2.0).abs() < 1e-12);
    }

    proptest::proptest! {
        /// The table answers exactly what the formation collision check says.
        #[test]
        fn conflicts_agree_with_the_collision_check(
            ax in -5.0f64..5.0, ay in -5.0f64..5.0, bx in -5.0f64..5.0, by in -5.0f64..5.0,
            cx in -5.0f64..5.0, cy in -5.0f64..5.0, dx in -5.0f64..5.0, dy in -5.0f64..5.0,
        ) {
            let g = grid();
            let body = Body::default();
            let t1 = line(Point3::new(ax, ay, 10.0), Point3::new(bx, by, 10.0), 10);
            let t2 = line(Point3::new(cx, cy, 10.3), Point3::new(dx, dy, 10.0), 10);
            let mut r = Reservations::new(&g, &body);
            r.reserve(DroneId(1), &t1, 0, 10);
            r.seal();
            let table = r.trajectory_conflicts(DroneId(2), &t2, 0).is_some();
            let check = FormationPlan {
                plans: vec![
                    DronePlan { drone: DroneId(1), trajectory: t1 },
                    DronePlan { drone: DroneId(2), trajectory: t2 },
                ],
            }
            .check_collision_free(&g, &body)
            .is_err();
            proptest::prop_assert_eq!(table, check);
        }
    }

    #[test]
    fn own_reservations_and_spacing() {
        let g = grid();
        let mut r = Reservations::new(&g, &Body::default());
        let t = line(Point3::new(0.0, 0.0, 10.0), Point3::new(1.0, 0.0, 10.0), 5);
        r.reserve(DroneId(1), &t, 0, 5);
        r.park(DroneId(1), Point3::new(1.0, 0.0, 10.0));
        r.seal();
        assert!(r.trajectory_conflicts(DroneId(1), &t, 0).is_none());
        assert_eq!(r.trajectory_conflicts(DroneId(2), &t, 0), Some((0, DroneId(1))));
        assert!(!r.spacing_ok(&Point3::new(2.0, 0.0, 10.0), 2.0));
        assert!(r.spacing_ok(&Point3::new(3.5, 0.0, 10.0), 2.0));
    }
}
