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
//! instead each step keeps its segments sorted by the coarse bucket of their midpoint, a
//! query looks at the neighbouring buckets only, one run of segments per row of buckets
//! along x (two lookups in a directory of every bucket of the step's box, or a binary
//! search of a sorted key array when the step's segments are spread thin), and only
//! pairs at a distance between `2r` (surely sharing a cell) and `2r` + a cell diagonal
//! (surely not) are decided on their cells.
//!
//! [`FormationPlan::check_collision_free`]: showguard_shared::plan::FormationPlan::check_collision_free

use crate::risk::{KeyHasher, KeyMap};
use nalgebra::{Point3, Vector3};
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, capsules_share_cell};
use showguard_shared::grid::Grid;
use showguard_shared::show::DroneId;
use std::collections::HashSet;
use std::hash::BuildHasherDefault;

/// One reserved swept body: the segment a drone covers during a step.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    a: Point3<f64>,
    b: Point3<f64>,
    owner: DroneId,
}

/// What the segments reserved under one role index stand for (see
/// [`Reservations::set_roles`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Role {
    /// The drone they are.
    pub drone: DroneId,
    /// The first step they are there.
    pub from: u32,
}

/// How much larger than the body the bodies of [`Reservations::for_plans`] are, m:
/// `f32` rounding of a coordinate below 1 km moves it by less than 0.07 mm.
pub const WIRE_MARGIN: f64 = 1e-3;

/// Segments whose half-length exceeds this, m, are kept apart ([`StepIndex::long`]): no
/// drone flies 10 m in one step, so only a body that jumped (a bad report) has one.
const LONG_HALF: f64 = 5.0;

/// Steps with at most this many segments are scanned without a bucket index.
const LINEAR: usize = 24;

/// Steps [`Reservations::reserve_many`] fills at a time (8 and 16 were as fast, 32
/// slower).
const FILL_BLOCK: usize = 16;

/// Tables with fewer new segments than this are sealed on one thread.
const PAR_MIN_SEGMENTS: usize = 20_000;

/// The segments of one step and, once sealed, their bucket index.
#[derive(Debug, Clone, Default)]
struct StepIndex {
    /// The step's segments: once indexed, `segs[..tail]` sorted by the key of their
    /// midpoint's bucket (in the order reserved within a bucket), the rest as reserved.
    segs: Vec<Segment>,
    /// How `segs[..tail]` are found by bucket.
    index: BucketIndex,
    /// Segments from this index on are not in the index (scanned one by one): a few
    /// reserved after the last rebuild, so that fixing one plan after another does not
    /// re-sort every step each time. 0 while the step is not indexed (at most [`LINEAR`]
    /// segments).
    tail: usize,
    sealed: bool,
    /// Segments longer than [`LONG_HALF`] twice (a body reported far from where it was a
    /// step before): checked one by one by every query, outside the index, the bounding
    /// box and [`Reservations::half_max`], so that one of them does not widen every
    /// query's reach.
    long: Vec<Segment>,
    /// Bounding box of every indexed or tail segment of the step (a query outside it
    /// meets none of them).
    lo: [f64; 3],
    hi: [f64; 3],
}

/// How a step's indexed segments (sorted by bucket key: `z`, then `y`, then `x`) are
/// found by the buckets of their midpoints.
#[derive(Debug, Clone, Default)]
enum BucketIndex {
    /// Not indexed (at most [`LINEAR`] segments, scanned one by one).
    #[default]
    None,
    /// The bucket key of each indexed segment: the buckets a query meets along x are one
    /// run of this array (keys of buckets side by side along x are consecutive), found by
    /// binary search. For steps whose segments are spread over far more buckets than
    /// there are segments.
    Keys(Vec<u64>),
    /// Every bucket of the box `lo ..= lo + n - 1` (bucket indices) that holds every
    /// indexed midpoint, `x` fastest, then `y`, then `z` (the keys' order): the segments
    /// of bucket `c` are `segs[starts[c]..starts[c + 1]]`, so a query's run of buckets
    /// along x is two lookups. For steps with at most [`DENSE_CELLS`] buckets per
    /// segment in that box (a formation: drones metres apart).
    Dense {
        lo: [i64; 3],
        n: [usize; 3],
        starts: Vec<u32>,
    },
}

/// A step's index is [`BucketIndex::Dense`] when the box of its midpoints' buckets has at
/// most this many buckets per segment (plus [`DENSE_EXTRA`]): its directory (4 bytes a
/// bucket) then takes at most twice what a key array (8 bytes a segment) would.
const DENSE_CELLS: usize = 4;
/// Buckets a step's directory may have beyond [`DENSE_CELLS`] per segment (a step of few
/// segments in a box of a few buckets).
const DENSE_EXTRA: usize = 64;

impl StepIndex {
    /// Adds `seg`; its half-length if it widens the queries' reach (0 for a long one).
    fn push(&mut self, seg: Segment) -> f64 {
        let half = 0.5 * (seg.b - seg.a).norm();
        if half > LONG_HALF || half.is_nan() {
            self.long.push(seg);
            return 0.0;
        }
        if self.segs.is_empty() {
            self.lo = [f64::INFINITY; 3];
            self.hi = [f64::NEG_INFINITY; 3];
        }
        for ax in 0..3 {
            self.lo[ax] = self.lo[ax].min(seg.a[ax].min(seg.b[ax]));
            self.hi[ax] = self.hi[ax].max(seg.a[ax].max(seg.b[ax]));
        }
        self.segs.push(seg);
        self.sealed = false;
        half
    }
}

/// The reservation table.
#[derive(Debug, Clone)]
pub struct Reservations {
    grid: Grid,
    radius: f64,
    /// Buckets per metre (the inverse of a bucket's width).
    per_bucket: f64,
    first_step: u32,
    steps: Vec<StepIndex>,
    /// Largest half-length of a reserved segment up to [`LONG_HALF`] (widens a query's
    /// bucket range).
    half_max: f64,
    /// Where the parked drones wait, by bucket (the segments' buckets), for
    /// [`Reservations::spacing_ok`].
    parked_at: KeyMap<u64, Vec<Point3<f64>>>,
    /// How many spots `parked_at` holds.
    parked: usize,
    /// Owners whose bodies the queries pass over ([`Reservations::set_ignored`]).
    ignored: HashSet<DroneId, BuildHasherDefault<KeyHasher>>,
    /// With roles ([`Reservations::set_roles`]), each segment's owner is a role index.
    roles: Vec<Role>,
    /// Whether steps may be indexed [`BucketIndex::Dense`] (off only in the tests that
    /// compare both indexes).
    dense: bool,
}

impl Reservations {
    /// An empty table for bodies of `body.radius` on `grid`.
    pub fn new(grid: &Grid, body: &Body) -> Self {
        // Segments are indexed by their midpoint. Two bodies can share a cell only when
        // their segments come within `near` = 2r + a cell diagonal, so their midpoints are
        // within `near` plus both half-lengths: with buckets twice that wide (for segments
        // up to a metre), a query looks at two buckets per axis.
        let near = 2.0 * body.radius + 3f64.sqrt() * grid.spec().cell;
        let bucket = (2.0 * (near + 1.0)).max(1.0);
        Self {
            grid: *grid,
            radius: body.radius,
            per_bucket: 1.0 / bucket,
            first_step: 0,
            steps: Vec::new(),
            half_max: 0.0,
            parked_at: KeyMap::default(),
            parked: 0,
            ignored: HashSet::default(),
            roles: Vec::new(),
            dense: true,
        }
    }

    /// The table the planners fix plans in: bodies of the
    /// [planning radius](Body::planning_radius) (the body plus half the clearance, so
    /// that plans it accepts keep the clearance between bodies and a drone's tracking
    /// error in flight does not make them touch) plus [`WIRE_MARGIN`]. A
    /// [`PlanPoint`](showguard_shared::ipc::PlanPoint) carries `f32` positions, and
    /// rounding moves a point by far less than the margin on any stage, so a plan this
    /// table finds collision-free stays collision-free for
    /// [`FormationPlan::check_collision_free`] after the trip (a capsule moved by `δ`
    /// lies inside the one of radius `r + δ` around the original).
    ///
    /// [`FormationPlan::check_collision_free`]: showguard_shared::plan::FormationPlan::check_collision_free
    pub fn for_plans(grid: &Grid, body: &Body) -> Self {
        Self::new(grid, &Body::of_radius(body.planning_radius() + WIRE_MARGIN))
    }

    fn bucket_of(&self, p: &Point3<f64>) -> [i64; 3] {
        bucket_index(&self.grid, self.per_bucket, p)
    }

    fn key([i, j, k]: [i64; 3]) -> u64 {
        // Bucket indices are clamped to 21 bits per axis ([`bucket_index`]; the offset
        // keeps them non-negative), so keys along x never wrap.
        let f = |x: i64| (x + BUCKET_OFFSET) as u64;
        f(i) | (f(j) << 21) | (f(k) << 42)
    }

    fn slot(&mut self, step: u32) -> &mut StepIndex {
        if self.steps.is_empty() {
            self.first_step = step;
        } else if step < self.first_step {
            let extra = (self.first_step - step) as usize;
            self.steps
                .splice(0..0, std::iter::repeat_with(StepIndex::default).take(extra));
            self.first_step = step;
        }
        let i = (step - self.first_step) as usize;
        if self.steps.len() <= i {
            self.steps.resize_with(i + 1, StepIndex::default);
        }
        &mut self.steps[i]
    }

    /// Reserves `traj` for `owner` over its steps `from..=to` (clamped to the trajectory).
    pub fn reserve(&mut self, owner: DroneId, traj: &Trajectory, from: u32, to: u32) {
        let from = from.max(traj.start_step());
        let to = to.min(traj.end_step());
        for s in from..=to {
            let Some(a) = traj.at(s) else { continue };
            let b = traj.at(s + 1).unwrap_or(a);
            let half = self.slot(s).push(Segment { a, b, owner });
            self.half_max = self.half_max.max(half);
        }
    }

    /// [`reserve`](Self::reserve) of every `(owner, trajectory)` of `items` over steps
    /// `from..=to`, the steps split over `threads` threads. Each step holds its segments in
    /// the order of `items`, as reserving them one after the other would, and makes room
    /// for them all at once.
    pub fn reserve_many(&mut self, items: &[(DroneId, &Trajectory)], from: u32, to: u32, threads: usize) {
        let (Some(start), Some(end)) = (
            items.iter().map(|(_, t)| t.start_step()).min(),
            items.iter().map(|(_, t)| t.end_step()).max(),
        ) else {
            return;
        };
        let (from, to) = (from.max(start), to.min(end));
        if from > to {
            return;
        }
        // A block of steps at a time, trajectory by trajectory within it: each trajectory
        // is read in order and each step written in order, with only a block's worth of
        // steps' buffers and points in use at once (every step of one trajectory after
        // the other, or step by step over every trajectory, touches hundreds of pages in
        // turn: seed 3's 450 × 458 table of `showguard bench recovery` filled in about
        // 1.5 ms less). Each step takes the items' segments in their order.
        let fill = |chunk: &mut [StepIndex], first: u32| -> f64 {
            let mut half = 0.0f64;
            for idx in chunk.iter_mut() {
                idx.segs.reserve(items.len());
            }
            for (b, block) in chunk.chunks_mut(FILL_BLOCK).enumerate() {
                let first = first + (b * FILL_BLOCK) as u32;
                let last = first + (block.len() as u32 - 1);
                for &(owner, traj) in items {
                    let (lo, hi) = (first.max(traj.start_step()), last.min(traj.end_step()));
                    if lo > hi {
                        continue;
                    }
                    let points = traj.points();
                    let i0 = (lo - traj.start_step()) as usize;
                    for (k, idx) in block[(lo - first) as usize..=(hi - first) as usize]
                        .iter_mut()
                        .enumerate()
                    {
                        let a = points[i0 + k];
                        let b = points.get(i0 + k + 1).copied().unwrap_or(a);
                        half = half.max(idx.push(Segment { a, b, owner }));
                    }
                }
            }
            half
        };
        let steps = self.span_mut(from, to);
        let half = if threads <= 1 || items.len() * steps.len() < PAR_MIN_SEGMENTS {
            fill(steps, from)
        } else {
            let per = steps.len().div_ceil(threads);
            crate::par_map(
                steps.chunks_mut(per).zip((from..).step_by(per)),
                |(chunk, first)| fill(chunk, first),
            )
            .into_iter()
            .fold(0.0, f64::max)
        };
        self.half_max = self.half_max.max(half);
    }

    /// Records that a drone parks at `p` (for [`Reservations::spacing_ok`]; the spacing
    /// holds from every parked drone, whoever it is, so only the spot is kept).
    pub fn park(&mut self, p: Point3<f64>) {
        let key = Self::key(self.bucket_of(&p));
        self.parked_at.entry(key).or_default().push(p);
        self.parked += 1;
    }

    /// Whether a drone parking at `p` keeps `spacing` from every parked drone. A spot
    /// closer than `spacing` lies in the box `p ± spacing`, so only the buckets that box
    /// meets are looked at (all of them when the box spans more buckets than there are
    /// parked drones, or the spacing is not a positive number).
    pub fn spacing_ok(&self, p: &Point3<f64>, spacing: f64) -> bool {
        let far = |q: &Point3<f64>| (q - p).norm() >= spacing;
        let span = Vector3::repeat(spacing);
        let (b0, b1) = (self.bucket_of(&(p - span)), self.bucket_of(&(p + span)));
        let buckets: i64 = (0..3).map(|a| (b1[a] - b0[a] + 1).max(0)).product();
        if self.parked <= LINEAR || !(spacing > 0.0 && spacing.is_finite()) || buckets > self.parked as i64 {
            return self.parked_at.values().flatten().all(far);
        }
        (b0[2]..=b1[2]).all(|bk| {
            (b0[1]..=b1[1]).all(|bj| {
                (b0[0]..=b1[0]).all(|bi| {
                    self.parked_at
                        .get(&Self::key([bi, bj, bk]))
                        .is_none_or(|qs| qs.iter().all(far))
                })
            })
        })
    }

    /// Makes room for `n` more segments at each step of `from..=to` (a table about to
    /// take `n` trajectories over those steps grows each step once, not by doubling).
    pub fn reserve_capacity(&mut self, from: u32, to: u32, n: usize) {
        if from > to {
            return;
        }
        for idx in self.span_mut(from, to) {
            idx.segs.reserve(n);
        }
    }

    /// The steps `from..=to` (`from <= to`), made first where the table does not have
    /// them yet.
    fn span_mut(&mut self, from: u32, to: u32) -> &mut [StepIndex] {
        self.slot(from);
        self.slot(to);
        let lo = (from - self.first_step) as usize;
        let hi = (to - self.first_step) as usize;
        &mut self.steps[lo..=hi]
    }

    /// Indexes the steps reserved since the last call; call after reserving and before
    /// querying.
    pub fn seal(&mut self) {
        self.seal_on(1);
    }

    /// [`seal`](Self::seal) on up to `threads` threads (the steps are indexed
    /// independently; a table with few new segments is indexed on this one).
    pub fn seal_on(&mut self, threads: usize) {
        self.seal_parts(threads, PAR_MIN_SEGMENTS);
    }

    /// [`seal_on`](Self::seal_on) with its threshold: on one thread below `min_new` new
    /// segments.
    fn seal_parts(&mut self, threads: usize, min_new: usize) {
        let grid = self.grid;
        let per_bucket = self.per_bucket;
        let dense = self.dense;
        // `prev`: the order the last step indexed by keys took its segments in (their
        // positions as reserved), the one to start sorting this step from.
        let seal_step = move |idx: &mut StepIndex, prev: &mut Vec<u32>| {
            if idx.sealed {
                return;
            }
            idx.sealed = true;
            let loose = idx.segs.len() - idx.tail;
            if idx.segs.len() <= LINEAR || (idx.tail > 0 && loose <= LINEAR) {
                return;
            }
            let buckets: Vec<[i64; 3]> = idx
                .segs
                .iter()
                .map(|s| bucket_index(&grid, per_bucket, &nalgebra::center(&s.a, &s.b)))
                .collect();
            let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
            for b in &buckets {
                for ax in 0..3 {
                    lo[ax] = lo[ax].min(b[ax]);
                    hi[ax] = hi[ax].max(b[ax]);
                }
            }
            let n = [0, 1, 2].map(|ax| (hi[ax] - lo[ax]) as usize + 1);
            let cells = n[0].saturating_mul(n[1]).saturating_mul(n[2]);
            if dense && cells <= DENSE_CELLS * idx.segs.len() + DENSE_EXTRA {
                // A counting sort by bucket, stable: within a bucket the order the segments
                // were reserved in (the sorted prefix already is, and the tail comes after
                // it), as the keys' sort below.
                let cell = |b: &[i64; 3]| {
                    ((b[2] - lo[2]) as usize * n[1] + (b[1] - lo[1]) as usize) * n[0]
                        + (b[0] - lo[0]) as usize
                };
                let mut starts = vec![0u32; cells + 1];
                for b in &buckets {
                    starts[cell(b) + 1] += 1;
                }
                for c in 0..cells {
                    starts[c + 1] += starts[c];
                }
                let mut next = starts[..cells].to_vec();
                // Where each segment goes, then the segments gathered in that order (no
                // copy of the segments to scatter into).
                let mut order = vec![0u32; idx.segs.len()];
                for (i, b) in buckets.iter().enumerate() {
                    let c = cell(b);
                    order[next[c] as usize] = i as u32;
                    next[c] += 1;
                }
                idx.segs = order.iter().map(|&i| idx.segs[i as usize]).collect();
                idx.index = BucketIndex::Dense { lo, n, starts };
            } else {
                // (key, position): within a bucket the order the segments were reserved in.
                // The pairs are distinct, so their sorted order is the same whatever order
                // they start in; they start in the previous step's order when it has as
                // many segments: drones that hover or fly slowly keep their buckets from
                // step to step, and the sort (adaptive) then only merges a few runs.
                let mut keyed: Vec<(u64, u32)> = if prev.len() == buckets.len() {
                    prev.iter()
                        .map(|&i| (Self::key(buckets[i as usize]), i))
                        .collect()
                } else {
                    (0u32..).zip(&buckets).map(|(i, &b)| (Self::key(b), i)).collect()
                };
                keyed.sort();
                prev.clear();
                prev.extend(keyed.iter().map(|&(_, i)| i));
                idx.segs = keyed.iter().map(|&(_, i)| idx.segs[i as usize]).collect();
                idx.index = BucketIndex::Keys(keyed.iter().map(|&(k, _)| k).collect());
            }
            idx.tail = idx.segs.len();
        };
        // One thread (every seal after a plan is fixed) counts nothing.
        let few = || {
            let new: usize = self
                .steps
                .iter()
                .filter(|s| !s.sealed)
                .map(|s| s.segs.len() - s.tail)
                .sum();
            new < min_new
        };
        let seal_steps = |steps: &mut [StepIndex]| {
            let mut prev = Vec::new();
            for idx in steps {
                seal_step(idx, &mut prev);
            }
        };
        if threads <= 1 || few() {
            seal_steps(&mut self.steps);
            return;
        }
        let per = self.steps.len().div_ceil(threads);
        crate::par_map(self.steps.chunks_mut(per.max(1)), seal_steps);
    }

    /// The grid of the table.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// From now on the queries pass over the bodies of `owners` as if they were not
    /// reserved (replacing the set given before; an empty one restores every body). A
    /// table that holds everyone who may be absent is built once and asked with the
    /// absent ones ignored, instead of being rebuilt without them.
    pub fn set_ignored(&mut self, owners: impl IntoIterator<Item = DroneId>) {
        self.ignored.clear();
        self.ignored.extend(owners);
    }

    /// From now on the segments reserved under `DroneId(i)` stand for role `roles[i]`:
    /// during a step before the role's [`Role::from`] they are not there, and otherwise
    /// they are the role's drone's (asked, passed over and reported as that drone);
    /// segments of an index with no role are not there. A table of trajectories whose
    /// owners and starts change between queries (the vacant slots, flown from their
    /// rendezvous on by whichever drone takes them) is built once this way. An empty list
    /// restores the owners as reserved.
    pub fn set_roles(&mut self, roles: Vec<Role>) {
        self.roles = roles;
    }

    /// An empty table on the same grid and body.
    pub fn empty_like(&self) -> Self {
        Self {
            grid: self.grid,
            radius: self.radius,
            per_bucket: self.per_bucket,
            first_step: 0,
            steps: Vec::new(),
            half_max: 0.0,
            parked_at: KeyMap::default(),
            parked: 0,
            ignored: HashSet::default(),
            roles: Vec::new(),
            dense: self.dense,
        }
    }

    /// Whether a body sweeping `a → b` during `step` shares a tile with a reserved one (of
    /// another owner than `me`): the first such owner found. The table must be sealed.
    ///
    /// Pairs further apart than `2r` + a cell diagonal cannot share a cell; pairs closer
    /// than `2r` share the cell of the midpoint of their closest points (when it is in the
    /// grid); the pairs in between are decided on the cells of the query's capsule.
    pub fn conflicts(&self, me: DroneId, step: u32, a: &Point3<f64>, b: &Point3<f64>) -> Option<DroneId> {
        if self.roles.is_empty() {
            self.conflicts_as(me, step, a, b, |seg| Some(seg.owner))
        } else {
            // The drone a segment stands for during `step`, if it is there.
            self.conflicts_as(me, step, a, b, |seg| {
                let role = self.roles.get(seg.owner.0 as usize)?;
                (step >= role.from).then_some(role.drone)
            })
        }
    }

    /// [`conflicts`](Self::conflicts) with `owner` naming the drone a segment stands for
    /// during the step (`None`: it is not there); made once for tables without roles and
    /// once for tables with them, so that the former pay nothing for the latter.
    #[inline(always)]
    fn conflicts_as(
        &self,
        me: DroneId,
        step: u32,
        a: &Point3<f64>,
        b: &Point3<f64>,
        owner: impl Fn(&Segment) -> Option<DroneId>,
    ) -> Option<DroneId> {
        let idx = self.steps.get(step.checked_sub(self.first_step)? as usize)?;
        if idx.segs.is_empty() && idx.long.is_empty() {
            return None;
        }
        debug_assert!(idx.sealed, "query on an unsealed reservation table");
        let near = 2.0 * self.radius + 3f64.sqrt() * self.grid.spec().cell;
        let lo = a.inf(b) - Vector3::repeat(near);
        let hi = a.sup(b) + Vector3::repeat(near);
        let check = |seg: &Segment| -> Option<DroneId> {
            let owner = owner(seg)?;
            if owner == me {
                return None;
            }
            let (slo, shi) = (seg.a.inf(&seg.b), seg.a.sup(&seg.b));
            if (0..3).any(|ax| slo[ax] > hi[ax] || shi[ax] < lo[ax]) {
                return None;
            }
            if !self.ignored.is_empty() && self.ignored.contains(&owner) {
                return None;
            }
            let (d, p, q) = closest_points(a, b, &seg.a, &seg.b);
            if d > near + 1e-9 {
                return None;
            }
            if d <= 2.0 * self.radius - 1e-6 {
                let x = nalgebra::center(&p, &q);
                if self.grid.stage().contains(&x) {
                    return Some(owner);
                }
            }
            capsules_share_cell(&self.grid, (a, b), (&seg.a, &seg.b), self.radius).then_some(owner)
        };
        if let found @ Some(_) = idx.long.iter().find_map(check) {
            return found;
        }
        if idx.segs.is_empty() || (0..3).any(|ax| idx.lo[ax] > hi[ax] || idx.hi[ax] < lo[ax]) {
            return None;
        }
        if let found @ Some(_) = idx.segs[idx.tail.min(idx.segs.len())..].iter().find_map(check) {
            return found;
        }
        if matches!(idx.index, BucketIndex::None) {
            return None;
        }
        // The buckets of midpoints within reach. Both indexes visit the segments within
        // reach in key order, so the owner found is the first conflicting one in that
        // order whichever index the step has.
        let mid = nalgebra::center(a, b);
        let reach = near + self.half_max + 0.5 * (b - a).norm();
        let b0 = self.bucket_of(&(mid - Vector3::repeat(reach)));
        let b1 = self.bucket_of(&(mid + Vector3::repeat(reach)));
        match &idx.index {
            BucketIndex::None => None,
            BucketIndex::Dense { lo, n, starts } => {
                let span = |ax: usize| (b0[ax].max(lo[ax]), b1[ax].min(lo[ax] + n[ax] as i64 - 1));
                let ((i0, i1), (j0, j1), (k0, k1)) = (span(0), span(1), span(2));
                if i0 > i1 {
                    return None;
                }
                let (x0, x1) = ((i0 - lo[0]) as usize, (i1 - lo[0]) as usize);
                for bk in k0..=k1 {
                    for bj in j0..=j1 {
                        let row = ((bk - lo[2]) as usize * n[1] + (bj - lo[1]) as usize) * n[0];
                        let run = starts[row + x0] as usize..starts[row + x1 + 1] as usize;
                        if let found @ Some(_) = idx.segs[run].iter().find_map(check) {
                            return found;
                        }
                    }
                }
                None
            }
            BucketIndex::Keys(keys) => {
                // More rows of buckets than indexed segments (a query segment far longer
                // than a step's flight): scanning the segments is the cheaper exact
                // answer. So no query visits more rows than the step has segments.
                let rows = (b1[1] - b0[1] + 1)
                    .max(0)
                    .saturating_mul((b1[2] - b0[2] + 1).max(0));
                if rows > keys.len() as i64 {
                    return idx.segs[..keys.len()].iter().find_map(check);
                }
                for bk in b0[2]..=b1[2] {
                    for bj in b0[1]..=b1[1] {
                        let (first, last) = (Self::key([b0[0], bj, bk]), Self::key([b1[0], bj, bk]));
                        let start = keys.partition_point(|&k| k < first);
                        for (&k, seg) in keys[start..].iter().zip(&idx.segs[start..]) {
                            if k > last {
                                break;
                            }
                            if let found @ Some(_) = check(seg) {
                                return found;
                            }
                        }
                    }
                }
                None
            }
        }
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

/// Offset of bucket indices in a key (21 bits per axis).
const BUCKET_OFFSET: i64 = 1 << 20;

/// The bucket of `p` on `grid` for buckets `1 / per_metre` metres wide, each index clamped to the
/// 21 bits of a key: every point further than about a million buckets from the stage
/// shares the edge bucket, which only makes the exact checks look at more segments.
///
/// `per_metre` is the inverse of the bucket's width: a product, not a quotient, as every
/// query finds two buckets. The buckets stay ordered as the points are (the floor of a
/// product with a positive constant is monotone), which is all the index needs.
fn bucket_index(grid: &Grid, per_metre: f64, p: &Point3<f64>) -> [i64; 3] {
    let m = grid.stage().min();
    let index = |x: f64, o: f64| floor_i64((x - o) * per_metre).clamp(-BUCKET_OFFSET, BUCKET_OFFSET - 1);
    [index(p.x, m.x), index(p.y, m.y), index(p.z, m.z)]
}

/// `x.floor() as i64` without the libm call (`floor` is not an instruction on baseline
/// x86-64); saturates like the cast for values beyond `i64`.
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// Distance between segments `p0 p1` and `q0 q1` (closest points, clamped; Ericson,
/// *Real-Time Collision Detection*, 5.1.9).
pub fn segment_distance(p0: &Point3<f64>, p1: &Point3<f64>, q0: &Point3<f64>, q1: &Point3<f64>) -> f64 {
    closest_points(p0, p1, q0, q1).0
}

/// [`segment_distance`] with the closest points on either segment.
fn closest_points(
    p0: &Point3<f64>,
    p1: &Point3<f64>,
    q0: &Point3<f64>,
    q1: &Point3<f64>,
) -> (f64, Point3<f64>, Point3<f64>) {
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
    let (p, q) = (p0 + d1 * s, q0 + d2 * t);
    ((p - q).norm(), p, q)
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

    /// The start `(ax, ay, az)` and sideways move `(dx, dy)` of a [`short_line`].
    fn line_end() -> impl proptest::strategy::Strategy<Value = (f64, f64, f64, f64, f64)> {
        (
            -8.0f64..8.0,
            -8.0f64..8.0,
            6.0f64..14.0,
            -2.0f64..2.0,
            -2.0f64..2.0,
        )
    }

    /// A 10-step line from `(ax, ay, az)` moving `(dx, dy, 0.5)`: the proptests' drones.
    /// What `table` answers drone 1 flying `mine`, step by step over steps 0–10.
    fn answers(table: &Reservations, mine: &Trajectory) -> Vec<Option<DroneId>> {
        (0..=10)
            .map(|s| {
                let a = mine.at(s).unwrap();
                let b = mine.at(s + 1).unwrap_or(a);
                table.conflicts(DroneId(1), s, &a, &b)
            })
            .collect()
    }

    fn short_line(&(ax, ay, az, dx, dy): &(f64, f64, f64, f64, f64)) -> Trajectory {
        line(
            Point3::new(ax, ay, az),
            Point3::new(ax + dx, ay + dy, az + 0.5),
            10,
        )
    }

    /// Reserves `trajs` (drone `10 + i` each, steps 0–10) and seals, the last `late` of
    /// them after the first seal: a bucket index and a tail reserved after it.
    fn reserve_with_a_late_tail(table: &mut Reservations, trajs: &[Trajectory], late: usize) {
        let split = trajs.len() - late.min(trajs.len());
        for (i, t) in trajs[..split].iter().enumerate() {
            table.reserve(DroneId(i as u32 + 10), t, 0, 10);
        }
        table.seal();
        for (i, t) in trajs.iter().enumerate().skip(split) {
            table.reserve(DroneId(i as u32 + 10), t, 0, 10);
        }
        table.seal();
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
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 8, ..Default::default() })]
        /// Reserving many trajectories at once, on any number of threads, fills the table
        /// exactly as reserving them one after the other does (big enough to be split).
        #[test]
        fn reserve_many_fills_the_table_as_one_by_one(
            starts in proptest::collection::vec((0u32..40, 20u32..120, -15.0f64..15.0, -15.0f64..15.0), 220..260),
            from in 0u32..30,
            len in 100u32..160,
        ) {
            let g = grid();
            let trajs: Vec<(DroneId, Trajectory)> = starts
                .iter()
                .enumerate()
                .map(|(i, &(s0, n, x, y))| {
                    let pts = (0..n)
                        .map(|k| Point3::new(x + 0.05 * f64::from(k), y, 5.0 + 0.1 * f64::from(k % 50)))
                        .collect();
                    (DroneId(i as u32), Trajectory::new(s0, pts).unwrap())
                })
                .collect();
            let items: Vec<(DroneId, &Trajectory)> = trajs.iter().map(|(d, t)| (*d, t)).collect();
            let mut one = Reservations::for_plans(&g, &Body::default());
            for &(d, t) in &items {
                one.reserve(d, t, from, from + len);
            }
            for threads in [1, 2, 3] {
                let mut many = Reservations::for_plans(&g, &Body::default());
                many.reserve_many(&items, from, from + len, threads);
                proptest::prop_assert_eq!(many.first_step, one.first_step);
                proptest::prop_assert_eq!(many.half_max, one.half_max);
                proptest::prop_assert_eq!(many.steps.len(), one.steps.len());
                for (a, b) in many.steps.iter().zip(&one.steps) {
                    proptest::prop_assert_eq!(&a.segs, &b.segs);
                }
            }
        }
    }

    proptest::proptest! {
        /// The bucketed spacing check answers what a scan of every parked spot does,
        /// whatever the spacing (also beyond a bucket, zero or negative).
        #[test]
        fn spacing_ok_agrees_with_a_scan_of_every_parked_spot(
            spots in proptest::collection::vec((-19.0f64..19.0, -19.0f64..19.0, 0.5f64..29.5), 0..120),
            queries in proptest::collection::vec((-21.0f64..21.0, -21.0f64..21.0, -1.0f64..31.0), 1..40),
            spacing in proptest::prop_oneof![0.1f64..3.0, 3.0f64..14.0, -1.0f64..0.0],
        ) {
            let mut r = Reservations::for_plans(&grid(), &Body::default());
            for &(x, y, z) in &spots {
                r.park(Point3::new(x, y, z));
            }
            for &(x, y, z) in &queries {
                let p = Point3::new(x, y, z);
                let scan = spots.iter().all(|&(a, b, c)| (Point3::new(a, b, c) - p).norm() >= spacing);
                proptest::prop_assert_eq!(r.spacing_ok(&p, spacing), scan, "at {:?}", p);
            }
        }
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

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 32, ..Default::default() })]

        /// With more segments per step than are scanned one by one (the bucket index, and
        /// a tail reserved after it was built), the table still answers what the pairwise
        /// collision check says.
        #[test]
        fn bucketed_conflicts_agree_with_the_collision_check(
            ends in proptest::collection::vec(line_end(), 30..60),
            late in 1usize..6,
            q in line_end(),
        ) {
            let g = grid();
            let body = Body::default();
            let trajs: Vec<Trajectory> = ends.iter().map(short_line).collect();
            let mut r = Reservations::new(&g, &body);
            reserve_with_a_late_tail(&mut r, &trajs, late);
            let mine = short_line(&q);
            let table = r.trajectory_conflicts(DroneId(1), &mine, 0).is_some();
            let check = trajs.iter().enumerate().any(|(i, t)| {
                FormationPlan {
                    plans: vec![
                        DronePlan { drone: DroneId(i as u32 + 10), trajectory: t.clone() },
                        DronePlan { drone: DroneId(1), trajectory: mine.clone() },
                    ],
                }
                .check_collision_free(&g, &body)
                .is_err()
            });
            proptest::prop_assert_eq!(table, check);
        }

        /// The dense bucket directory and the sorted keys name the same owner for every
        /// query (both visit the segments within reach in key order), with a tail of
        /// segments reserved after the index was built as well.
        #[test]
        fn the_dense_directory_finds_the_owner_the_sorted_keys_find(
            ends in proptest::collection::vec(line_end(), 30..90),
            late in 0usize..30,
            queries in proptest::collection::vec(line_end(), 1..12),
        ) {
            let g = grid();
            let body = Body::default();
            let trajs: Vec<Trajectory> = ends.iter().map(short_line).collect();
            let (mut dense, mut keys) = (Reservations::new(&g, &body), Reservations::new(&g, &body));
            keys.dense = false;
            for table in [&mut dense, &mut keys] {
                reserve_with_a_late_tail(table, &trajs, late);
            }
            let is_dense = |s: &StepIndex| matches!(s.index, BucketIndex::Dense { .. });
            proptest::prop_assert!(dense.steps.iter().any(is_dense), "no step of the dense table is dense");
            proptest::prop_assert!(!keys.steps.iter().any(is_dense), "a step of the keys' table is dense");
            for q in &queries {
                let mine = short_line(q);
                for (s, (d, k)) in (0u32..).zip(answers(&dense, &mine).into_iter().zip(answers(&keys, &mine))) {
                    proptest::prop_assert_eq!(d, k, "step {}", s);
                }
            }
        }

        /// A table grown window by window (the steps after the last window added, then
        /// sealed), and one sealed on two threads, answer every query as the table built
        /// over the whole window at once.
        #[test]
        fn a_table_grown_by_windows_answers_as_one_built_at_once(
            ends in proptest::collection::vec(line_end(), 30..60),
            cut in 0u32..10,
            q in line_end(),
        ) {
            let g = grid();
            let body = Body::default();
            let trajs: Vec<Trajectory> = ends.iter().map(short_line).collect();
            let (mut whole, mut grown) = (Reservations::new(&g, &body), Reservations::new(&g, &body));
            // The whole table once more, room made first and sealed on two threads.
            let mut par = Reservations::new(&g, &body);
            par.reserve_capacity(0, 10, trajs.len());
            for (i, t) in trajs.iter().enumerate() {
                whole.reserve(DroneId(i as u32 + 10), t, 0, 10);
                grown.reserve(DroneId(i as u32 + 10), t, 0, cut);
                par.reserve(DroneId(i as u32 + 10), t, 0, 10);
            }
            whole.seal();
            grown.seal();
            par.seal_parts(2, 0);
            for (i, t) in trajs.iter().enumerate() {
                grown.reserve(DroneId(i as u32 + 10), t, cut + 1, 10);
            }
            grown.seal();
            let mine = short_line(&q);
            let want = answers(&whole, &mine);
            proptest::prop_assert_eq!(answers(&grown, &mine), want.clone());
            proptest::prop_assert_eq!(answers(&par, &mine), want, "two threads");
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// A table of trajectories reserved under role indices answers as one built
        /// with each role's drone from the role's first step (none for a trajectory
        /// without a role or with the asking drone's role), with the same owner found.
        #[test]
        fn a_table_with_roles_answers_as_one_built_with_their_drones_from_their_steps(
            ends in proptest::collection::vec((line_end(), 0u32..13, 0u32..4), 20..50),
            q in line_end(),
        ) {
            let g = grid();
            let body = Body::default();
            let (mut roled, mut plain) = (Reservations::new(&g, &body), Reservations::new(&g, &body));
            let mut roles = Vec::new();
            for (i, (end, from, who)) in ends.iter().enumerate() {
                let t = short_line(end);
                roled.reserve(DroneId(i as u32), &t, 0, 10);
                // The last trajectory has no role.
                if i + 1 == ends.len() {
                    break;
                }
                // Drone 1 asks; drones 2 and 3 hold several roles; a `from` past the
                // last step (11, 12) is a role that is never there.
                let drone = DroneId(*who);
                roles.push(Role { drone, from: *from });
                if *from <= 10 {
                    plain.reserve(drone, &t, *from, 10);
                }
            }
            roled.set_roles(roles.clone());
            roled.seal();
            plain.seal();
            let mine = short_line(&q);
            for (s, (got, want)) in (0u32..).zip(answers(&roled, &mine).into_iter().zip(answers(&plain, &mine))) {
                proptest::prop_assert_eq!(got.is_some(), want.is_some(), "step {}", s);
                if let Some(o) = got {
                    proptest::prop_assert!(o != DroneId(1), "step {}: its own role", s);
                    proptest::prop_assert!(
                        roles.iter().any(|r| r.drone == o && r.from <= s),
                        "step {}: {} holds no role there", s, o
                    );
                }
            }
            // Passing over a drone passes over every role it holds.
            roled.set_ignored([DroneId(2)]);
            plain.set_ignored([DroneId(2)]);
            for (s, (got, want)) in (0u32..).zip(answers(&roled, &mine).into_iter().zip(answers(&plain, &mine))) {
                proptest::prop_assert_eq!(got.is_some(), want.is_some(), "step {} (2 passed over)", s);
                proptest::prop_assert!(got != Some(DroneId(2)), "step {}: 2 passed over", s);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        #[test]
        fn a_table_with_owners_ignored_answers_as_one_built_without_them(
            ends in proptest::collection::vec((line_end(), proptest::bool::ANY), 30..60),
            q in line_end(),
        ) {
            let g = grid();
            let body = Body::default();
            let (mut all, mut without) = (Reservations::new(&g, &body), Reservations::new(&g, &body));
            let mut ignored = Vec::new();
            for (i, (end, gone)) in ends.iter().enumerate() {
                let (id, t) = (DroneId(i as u32 + 10), short_line(end));
                all.reserve(id, &t, 0, 10);
                if *gone {
                    ignored.push(id);
                } else {
                    without.reserve(id, &t, 0, 10);
                }
            }
            all.seal();
            without.seal();
            all.set_ignored(ignored.iter().copied());
            let mine = short_line(&q);
            for (s, (got, want)) in (0u32..).zip(answers(&all, &mine).into_iter().zip(answers(&without, &mine))) {
                // Which owner is found first depends on the index layout; whether one is does not.
                proptest::prop_assert_eq!(got.is_some(), want.is_some(), "step {}", s);
                proptest::prop_assert!(got.is_none_or(|o| !ignored.contains(&o)), "step {}: an ignored owner", s);
            }
            all.set_ignored([]);
            let mut fresh = Reservations::new(&g, &body);
            for (i, (end, _)) in ends.iter().enumerate() {
                fresh.reserve(DroneId(i as u32 + 10), &short_line(end), 0, 10);
            }
            fresh.seal();
            proptest::prop_assert_eq!(answers(&all, &mine), answers(&fresh, &mine), "restored");
        }
    }

    /// Bodies reported far beyond the stage (a segment a million kilometres long, one
    /// across the stage's diagonal, a point far away) and a query as long: the queries
    /// answer at once and still find the bodies that are there.
    #[test]
    fn far_and_huge_segments_neither_stall_the_queries_nor_hide_a_contact() {
        let g = grid();
        let mut r = Reservations::new(&g, &Body::default());
        // Enough short lines for the step to be indexed, at y = -15 and -13.
        for i in 0..40u32 {
            let x = -15.0 + f64::from(i % 20) * 1.5;
            let y = -15.0 + f64::from(i / 20) * 2.0;
            r.reserve(
                DroneId(100 + i),
                &line(Point3::new(x, y, 10.0), Point3::new(x, y, 10.5), 1),
                0,
                1,
            );
        }
        let jump =
            |a: [f64; 3], b: [f64; 3]| Trajectory::new(0, vec![Point3::from(a), Point3::from(b)]).unwrap();
        r.reserve(DroneId(7), &jump([-1e9, 3.0, 10.0], [1e9, 3.0, 10.0]), 0, 0);
        r.reserve(DroneId(8), &jump([1e9, 1e9, 1e9], [-1e9, -1e9, -1e9]), 0, 0);
        r.reserve(DroneId(9), &jump([5e11, 5e11, 5e11], [5e11, 5e11, 5e11]), 0, 0);
        r.seal();
        let q = |a: [f64; 3], b: [f64; 3]| r.conflicts(DroneId(1), 0, &Point3::from(a), &Point3::from(b));
        assert_eq!(q([0.0, 3.2, 10.0], [0.1, 3.2, 10.0]), Some(DroneId(7)));
        assert_eq!(q([10.0, 10.2, 10.0], [10.1, 10.2, 10.0]), Some(DroneId(8)));
        assert_eq!(q([0.0, 8.0, 10.0], [0.1, 8.0, 10.0]), None);
        assert_eq!(q([-15.0, -15.0, 10.2], [-15.0, -15.0, 10.3]), Some(DroneId(100)));
        // A query as long as the far segments, along the first row of short lines.
        let long = q([-1e9, -15.0, 10.2], [1e9, -15.0, 10.2]);
        assert!(long.is_some_and(|o| (100..120).contains(&o.0)), "{long:?}");
        assert_eq!(q([-1e9, 0.0, 25.0], [1e9, 0.0, 25.0]), None);
    }

    #[test]
    fn own_reservations_and_spacing() {
        let g = grid();
        let mut r = Reservations::new(&g, &Body::default());
        let t = line(Point3::new(0.0, 0.0, 10.0), Point3::new(1.0, 0.0, 10.0), 5);
        r.reserve(DroneId(1), &t, 0, 5);
        r.park(Point3::new(1.0, 0.0, 10.0));
        r.seal();
        assert!(r.trajectory_conflicts(DroneId(1), &t, 0).is_none());
        assert_eq!(r.trajectory_conflicts(DroneId(2), &t, 0), Some((0, DroneId(1))));
        assert!(!r.spacing_ok(&Point3::new(2.0, 0.0, 10.0), 2.0));
        assert!(r.spacing_ok(&Point3::new(3.5, 0.0, 10.0), 2.0));
    }
}
