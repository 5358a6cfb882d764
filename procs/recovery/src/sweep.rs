//! Long-horizon checks of a few trajectories against many: the idle plans of parked
//! drones against every show trajectory still flown, to the show's end.
//!
//! The reservation table is built for the short transit window; a table of every drone to
//! the show's end would cost far more than the rest of recovery planning. Here each of
//! the many trajectories gets one bounding box per chunk of steps; a pair is compared step
//! by step only in the chunks where its boxes come close, with the same semantics as the
//! reservation table and `FormationPlan::check_collision_free` (the swept capsules of a
//! step share a cell).

use nalgebra::Point3;
use showguard_planner::reservation::segment_distance;
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, capsule_cells};
use showguard_shared::grid::{CellKey, Grid};
use showguard_shared::show::DroneId;
use std::borrow::Cow;

/// Steps per chunk.
const CHUNK: u32 = 32;

/// Axis-aligned box.
#[derive(Debug, Clone, Copy)]
struct Aabb {
    lo: Point3<f64>,
    hi: Point3<f64>,
}

impl Aabb {
    fn of(points: impl Iterator<Item = Point3<f64>>) -> Option<Self> {
        let mut b: Option<Self> = None;
        for p in points {
            let x = b.get_or_insert(Self { lo: p, hi: p });
            x.lo = x.lo.inf(&p);
            x.hi = x.hi.sup(&p);
        }
        b
    }

    fn near(&self, o: &Self, d: f64) -> bool {
        (0..3).all(|a| self.lo[a] - d <= o.hi[a] && o.lo[a] - d <= self.hi[a])
    }
}

/// Chunked bounding boxes of many trajectories.
pub struct SweepIndex<'a> {
    from: u32,
    to: u32,
    items: Vec<(DroneId, Cow<'a, Trajectory>, Vec<Option<Aabb>>)>,
    grid: Grid,
    body: Body,
}

impl<'a> SweepIndex<'a> {
    /// Indexes `items` over steps `from..=to` (each step's box covers the segment to the
    /// next sample).
    pub fn new(
        grid: &Grid,
        body: &Body,
        items: impl IntoIterator<Item = (DroneId, &'a Trajectory)>,
        from: u32,
        to: u32,
    ) -> Self {
        let mut index = Self {
            from,
            to,
            items: Vec::new(),
            grid: *grid,
            body: *body,
        };
        for (id, t) in items {
            index.push(id, Cow::Borrowed(t));
        }
        index
    }

    /// Adds one trajectory (borrowed or owned).
    pub fn push(&mut self, id: DroneId, t: Cow<'a, Trajectory>) {
        let pts = t.points();
        let boxes = (0..self.n_chunks())
            .map(|c| {
                let (a, b) = self.chunk(c);
                // The samples a..=b the trajectory has, straight from its slice.
                let lo = a.max(t.start_step());
                let hi = b.min(t.end_step());
                if lo > hi {
                    return None;
                }
                let i = (lo - t.start_step()) as usize;
                let j = (hi - t.start_step()) as usize;
                Aabb::of(pts[i..=j].iter().copied())
            })
            .collect();
        self.items.push((id, t, boxes));
    }

    /// The first step and drone (other than `me`) whose swept body shares a cell with
    /// `traj`'s during a step of `from..=to`.
    pub fn first_conflict(&self, me: DroneId, traj: &Trajectory) -> Option<(u32, DroneId)> {
        let near = self.near();
        let mut scratch = Scratch::default();
        let mut best: Option<(u32, DroneId)> = None;
        for c in 0..self.n_chunks() {
            let (a, b) = self.chunk(c);
            let Some(bx) = Aabb::of((a..=b).filter_map(|s| traj.at(s))) else {
                continue;
            };
            for (id, t, boxes) in &self.items {
                if *id == me || !boxes[c].is_some_and(|o| o.near(&bx, near)) {
                    continue;
                }
                for s in a..b.min(self.to + 1) {
                    if best.is_some_and(|(bs, _)| bs <= s) {
                        break;
                    }
                    if self.meet_at(traj, t, s, &mut scratch) {
                        best = Some((s, *id));
                        break;
                    }
                }
            }
            if best.is_some() {
                return best;
            }
        }
        best
    }

    /// Every drone (other than `me`) whose swept body shares a cell with `traj`'s during
    /// step `s`, in index order.
    pub fn conflicts_at(&self, me: DroneId, traj: &Trajectory, s: u32) -> Vec<DroneId> {
        let Some(p0) = traj.at(s) else {
            return Vec::new();
        };
        if s < self.from || s > self.to {
            return Vec::new();
        }
        let c = ((s - self.from) / CHUNK) as usize;
        let bx = Aabb::of([p0, traj.at(s + 1).unwrap_or(p0)].into_iter());
        let near = self.near();
        let mut scratch = Scratch::default();
        self.items
            .iter()
            .filter(|(id, _, boxes)| {
                *id != me && bx.is_some_and(|bx| boxes[c].is_some_and(|o| o.near(&bx, near)))
            })
            .filter(|(_, t, _)| self.meet_at(traj, t, s, &mut scratch))
            .map(|(id, _, _)| *id)
            .collect()
    }

    /// Every drone (other than `me`) whose swept body shares a cell with `traj`'s during a
    /// step of `from..=to`, each with the first such step, in index order; `None` as soon
    /// as one of them is not `allowed`.
    pub fn all_conflicts(
        &self,
        me: DroneId,
        traj: &Trajectory,
        allowed: impl Fn(DroneId) -> bool,
    ) -> Option<Vec<(u32, DroneId)>> {
        let near = self.near();
        let boxes: Vec<Option<Aabb>> = (0..self.n_chunks())
            .map(|c| {
                let (a, b) = self.chunk(c);
                Aabb::of((a..=b).filter_map(|s| traj.at(s)))
            })
            .collect();
        let mut scratch = Scratch::default();
        let mut found = Vec::new();
        for (id, t, theirs) in &self.items {
            if *id == me {
                continue;
            }
            let near_chunks = boxes
                .iter()
                .enumerate()
                .filter(|(c, bx)| bx.is_some_and(|bx| theirs[*c].is_some_and(|o| o.near(&bx, near))));
            let met = near_chunks
                .flat_map(|(c, _)| {
                    let (a, b) = self.chunk(c);
                    a..b.min(self.to + 1)
                })
                .find(|&s| self.meet_at(traj, t, s, &mut scratch));
            if let Some(s) = met {
                if !allowed(*id) {
                    return None;
                }
                found.push((s, *id));
            }
        }
        Some(found)
    }

    /// Two swept bodies share a cell only within this distance of their segments.
    fn near(&self) -> f64 {
        2.0 * self.body.radius + 3f64.sqrt() * self.grid.spec().cell
    }

    fn n_chunks(&self) -> usize {
        ((self.to.saturating_sub(self.from)) / CHUNK + 1) as usize
    }

    /// Chunk `c`'s first step and the step after its last (its box covers both).
    fn chunk(&self, c: usize) -> (u32, u32) {
        let a = self.from + c as u32 * CHUNK;
        (a, (a + CHUNK).min(self.to.saturating_add(1)))
    }

    /// Whether the swept bodies of `traj` and `t` share a cell during step `s`.
    fn meet_at(&self, traj: &Trajectory, t: &Trajectory, s: u32, scratch: &mut Scratch) -> bool {
        let (Some(p0), Some(q0)) = (traj.at(s), t.at(s)) else {
            return false;
        };
        let p1 = traj.at(s + 1).unwrap_or(p0);
        let q1 = t.at(s + 1).unwrap_or(q0);
        if segment_distance(&p0, &p1, &q0, &q1) > self.near() {
            return false;
        }
        let Scratch { mine, theirs } = scratch;
        mine.clear();
        theirs.clear();
        capsule_cells(&self.grid, &p0, &p1, self.body.radius, mine);
        capsule_cells(&self.grid, &q0, &q1, self.body.radius, theirs);
        intersect(mine, theirs)
    }
}

/// Cell buffers of [`SweepIndex::meet_at`], reused across its calls.
#[derive(Default)]
struct Scratch {
    mine: Vec<CellKey>,
    theirs: Vec<CellKey>,
}

fn intersect(a: &[CellKey], b: &[CellKey]) -> bool {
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

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::grid::{GridSpec, Stage};

    #[test]
    fn finds_the_crossing_far_in_the_future_and_nothing_else() {
        let g = Grid::new(
            Stage::new([-20.0, -20.0, 0.0], [20.0, 20.0, 30.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap();
        // A drone that flies through the hover point at step 300.
        let pts = (0..=400)
            .map(|s| Point3::new(-15.0 + 0.1 * f64::from(s) * 0.5, 0.0, 10.0))
            .collect();
        let mover = Trajectory::new(0, pts).unwrap();
        let hover = Trajectory::hover(0, Point3::new(0.0, 0.0, 10.0), 401).unwrap();
        let far = Trajectory::hover(0, Point3::new(0.0, 5.0, 10.0), 401).unwrap();
        let idx = SweepIndex::new(&g, &Body::default(), [(DroneId(1), &mover)], 0, 400);
        let (s, who) = idx.first_conflict(DroneId(2), &hover).unwrap();
        assert_eq!(who, DroneId(1));
        assert!((260..=300).contains(&s), "{s}");
        assert_eq!(idx.first_conflict(DroneId(3), &far), None);
        assert_eq!(idx.first_conflict(DroneId(1), &mover), None);
        // Every drone met, with its first step: the crossing one only.
        let both = SweepIndex::new(
            &g,
            &Body::default(),
            [(DroneId(1), &mover), (DroneId(4), &far)],
            0,
            400,
        );
        let any = |_| true;
        assert_eq!(
            both.all_conflicts(DroneId(2), &hover, any),
            Some(vec![(s, DroneId(1))])
        );
        assert_eq!(both.all_conflicts(DroneId(2), &hover, |d| d != DroneId(1)), None);
        // Beside the far hover from the start, and crossed by the mover later.
        let beside = Trajectory::hover(0, Point3::new(0.0, 4.6, 10.0), 401).unwrap();
        assert_eq!(
            both.all_conflicts(DroneId(2), &beside, any),
            Some(vec![(0, DroneId(4))])
        );
        let between = Trajectory::hover(0, Point3::new(0.0, 0.4, 10.0), 401).unwrap();
        let met = both.all_conflicts(DroneId(2), &between, any).unwrap();
        assert_eq!(met.len(), 1, "{met:?}");
        assert_eq!(met[0].1, DroneId(1));
        assert_eq!(both.all_conflicts(DroneId(1), &mover, any), Some(vec![]));
        // Step by step: everyone met during that step, each once.
        assert_eq!(both.conflicts_at(DroneId(2), &beside, 0), vec![DroneId(4)]);
        assert_eq!(both.conflicts_at(DroneId(2), &hover, 0), vec![]);
        assert_eq!(both.conflicts_at(DroneId(2), &hover, s), vec![DroneId(1)]);
        assert_eq!(both.conflicts_at(DroneId(2), &hover, s - 1), vec![]);
        let stuck = SweepIndex::new(
            &g,
            &Body::default(),
            [(DroneId(1), &mover), (DroneId(4), &far), (DroneId(5), &hover)],
            0,
            400,
        );
        let mut met = stuck.conflicts_at(DroneId(2), &hover, s);
        met.sort();
        assert_eq!(met, vec![DroneId(1), DroneId(5)]);
        assert_eq!(stuck.conflicts_at(DroneId(2), &hover, 401), vec![]);
    }
}
