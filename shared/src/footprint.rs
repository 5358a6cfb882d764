//! Footprints: the tiles a drone's body covers.
//!
//! A drone's body is a sphere of radius [`Body::radius`]. Its footprint at one step is every
//! cell whose box lies within that radius of the centre. The footprint of a trajectory is,
//! for each step `s`, every cell within the radius of the *segment* from the position at `s`
//! to the position at `s + 1` (a capsule), so a fast drone cannot tunnel through a cell
//! between two samples; the last step contributes its sphere. Because a step stands for the
//! interval `[s·dt, (s+1)·dt)`, tile `(c, s)` is covered when the body touches `c` at some
//! moment of that interval (with straight-line motion between samples).
//!
//! Cells outside the grid are clipped; a centre outside the stage is an error.

use crate::grid::{CellKey, Grid, GridError, TileKey};
use crate::trajectory::Trajectory;
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// The physical extent of a drone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Body {
    /// Radius of the sphere that holds the drone, propellers included, metres.
    pub radius: f64,
    /// Gap that planned motion keeps between two bodies beyond touching, metres: a real
    /// drone flies its reference within a few centimetres (wind, controller lag), so two
    /// plans whose bodies merely do not touch can touch in flight. Footprints and the
    /// collision check use [`radius`](Self::radius); the planners' reservation tables use
    /// [`planning_radius`](Self::planning_radius).
    pub clearance: f64,
}

impl Default for Body {
    fn default() -> Self {
        Self {
            radius: 0.3,
            clearance: 0.2,
        }
    }
}

impl Body {
    /// A body of `radius` with the default clearance.
    pub fn of_radius(radius: f64) -> Self {
        Self {
            radius,
            ..Self::default()
        }
    }

    /// The radius planned bodies are kept apart with: two bodies of this radius that do
    /// not touch are at least [`clearance`](Self::clearance) apart.
    pub fn planning_radius(&self) -> f64 {
        self.radius + 0.5 * self.clearance
    }
}

/// Squared distance from `p` to the box `[lo, hi]`.
fn dist2_point_box(p: &Point3<f64>, lo: &Point3<f64>, hi: &Point3<f64>) -> f64 {
    (0..3)
        .map(|a| {
            let d = (lo[a] - p[a]).max(0.0).max(p[a] - hi[a]);
            d * d
        })
        .sum()
}

/// Squared distance from the segment `a + t·d, t ∈ [0, 1]` to the box `[lo, hi]`, exact
/// (the reference of [`dist2_segment_box_fast`]).
#[cfg(test)]
///
/// The squared distance is a convex piecewise quadratic in `t` whose pieces change where a
/// coordinate crosses a face plane; each piece is minimised in closed form.
fn dist2_segment_box(a: &Point3<f64>, d: &Vector3<f64>, lo: &Point3<f64>, hi: &Point3<f64>) -> f64 {
    let mut breaks = [0.0f64; 8];
    let mut n = 0;
    breaks[n] = 0.0;
    n += 1;
    for ax in 0..3 {
        if d[ax] != 0.0 {
            for plane in [lo[ax], hi[ax]] {
                let t = (plane - a[ax]) / d[ax];
                if t > 0.0 && t < 1.0 {
                    breaks[n] = t;
                    n += 1;
                }
            }
        }
    }
    breaks[n] = 1.0;
    n += 1;
    let breaks = &mut breaks[..n];
    breaks.sort_by(f64::total_cmp);
    let f = |t: f64| dist2_point_box(&(a + d * t), lo, hi);
    let mut best = f(0.0).min(f(1.0));
    for w in breaks.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        // On this piece every axis is either inside its slab (contributes 0) or on a fixed
        // side of it, contributing (a + t·d − plane)².
        let mid = a + d * (0.5 * (t0 + t1));
        let (mut qa, mut qb) = (0.0, 0.0);
        for ax in 0..3 {
            let plane = if mid[ax] < lo[ax] {
                lo[ax]
            } else if mid[ax] > hi[ax] {
                hi[ax]
            } else {
                continue;
            };
            let off = a[ax] - plane;
            qa += d[ax] * d[ax];
            qb += 2.0 * d[ax] * off;
        }
        let t = if qa > 0.0 {
            (-qb / (2.0 * qa)).clamp(t0, t1)
        } else {
            t0
        };
        best = best.min(f(t));
    }
    best
}

/// [`dist2_segment_box`] by bracketing the root of the derivative: the squared distance is
/// convex with a piecewise linear derivative, so the minimiser lies between the last
/// breakpoint where the derivative is negative and the first where it is positive, and
/// the derivative is linear in between.
fn dist2_segment_box_fast(a: &Point3<f64>, d: &Vector3<f64>, lo: &Point3<f64>, hi: &Point3<f64>) -> f64 {
    let excess = |t: f64| -> Vector3<f64> {
        let x = a + d * t;
        Vector3::new(
            x.x - x.x.clamp(lo.x, hi.x),
            x.y - x.y.clamp(lo.y, hi.y),
            x.z - x.z.clamp(lo.z, hi.z),
        )
    };
    let slope = |t: f64| excess(t).dot(d);
    let (s0, s1) = (slope(0.0), slope(1.0));
    if s0 >= 0.0 {
        return excess(0.0).norm_squared();
    }
    if s1 <= 0.0 {
        return excess(1.0).norm_squared();
    }
    let (mut tl, mut sl, mut tr, mut sr) = (0.0, s0, 1.0, s1);
    for ax in 0..3 {
        if d[ax] == 0.0 {
            continue;
        }
        for plane in [lo[ax], hi[ax]] {
            let t = (plane - a[ax]) / d[ax];
            if t > tl && t < tr {
                let st = slope(t);
                if st < 0.0 {
                    (tl, sl) = (t, st);
                } else if st > 0.0 {
                    (tr, sr) = (t, st);
                } else {
                    return excess(t).norm_squared();
                }
            }
        }
    }
    let t = (tl + (tr - tl) * (-sl / (sr - sl))).clamp(tl, tr);
    excess(t).norm_squared()
}

/// Index range of the cells along axis `ax` that overlap `[lo, hi]`, clipped to the grid.
fn axis_range(grid: &Grid, ax: usize, lo: f64, hi: f64) -> Option<(u32, u32)> {
    let origin = grid.stage().min()[ax];
    let e = grid.spec().cell;
    let n = grid.dims()[ax];
    let a = ((lo - origin) / e).floor();
    let b = ((hi - origin) / e).floor();
    if b < 0.0 || a >= f64::from(n) {
        return None;
    }
    Some((a.max(0.0) as u32, (b as u32).min(n - 1)))
}

/// The in-grid cell index ranges (inclusive, per axis) of the box around the capsule of
/// `radius` about the segment `a → b`: every cell [`capsule_cells_ijk`] reports lies in
/// it. `None` when the box misses the grid.
pub fn capsule_range(grid: &Grid, a: &Point3<f64>, b: &Point3<f64>, radius: f64) -> Option<[(u32, u32); 3]> {
    let mut range = [(0u32, 0u32); 3];
    for (ax, r) in range.iter_mut().enumerate() {
        let lo = a[ax].min(b[ax]) - radius;
        let hi = a[ax].max(b[ax]) + radius;
        *r = axis_range(grid, ax, lo, hi)?;
    }
    Some(range)
}

/// Whether the cell with min corner `lo` and edge `e` is within `sqrt(r2)` of the segment
/// `a + t·d`: by the centre's distance when it decides, else exactly.
#[allow(clippy::too_many_arguments)]
#[inline]
fn covers(
    a: &Point3<f64>,
    d: &Vector3<f64>,
    dd: f64,
    sphere: bool,
    lo: &Point3<f64>,
    e: f64,
    r2: f64,
    inner2: f64,
    outer2: f64,
    half: &Vector3<f64>,
) -> bool {
    let c = lo + half;
    let ac = c - a;
    let t = if dd > 0.0 {
        (ac.dot(d) / dd).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let dc2 = (ac - d * t).norm_squared();
    if dc2 <= inner2 {
        return true;
    }
    if dc2 > outer2 {
        return false;
    }
    let hi = lo + Vector3::repeat(e);
    // The segment's point nearest the centre: within reach means the box is.
    if dist2_point_box(&(a + d * t), lo, &hi) <= r2 {
        return true;
    }
    if sphere {
        return false;
    }
    dist2_segment_box_fast(a, d, lo, &hi) <= r2
}

/// The cell test of one capsule ([`covers`] with its segment's figures worked out once).
struct CapsuleTest {
    a: Point3<f64>,
    d: Vector3<f64>,
    dd: f64,
    e: f64,
    r2: f64,
    outer2: f64,
    half: Vector3<f64>,
}

impl CapsuleTest {
    fn new(grid: &Grid, a: &Point3<f64>, b: &Point3<f64>, radius: f64) -> Self {
        let d = b - a;
        let e = grid.spec().cell;
        // Centre-distance bounds (squared): surely in within the radius, surely out beyond
        // it plus half the cell diagonal (with a margin for rounding).
        let outer = radius + 0.5 * 3f64.sqrt() * e + 1e-9;
        Self {
            a: *a,
            d,
            dd: d.norm_squared(),
            e,
            r2: radius * radius,
            outer2: outer * outer,
            half: Vector3::repeat(0.5 * e),
        }
    }

    /// Whether the capsule covers the cell with min corner `lo`.
    #[inline]
    fn covers(&self, lo: &Point3<f64>) -> bool {
        covers(
            &self.a,
            &self.d,
            self.dd,
            self.dd == 0.0,
            lo,
            self.e,
            self.r2,
            self.r2,
            self.outer2,
            &self.half,
        )
    }
}

/// Calls `f(i, j, k, min corner)` for the cells of `range` in grid key order (k, then j,
/// then i) until it returns true; whether it did.
#[inline]
fn any_cell(
    grid: &Grid,
    range: &[(u32, u32); 3],
    mut f: impl FnMut(u32, u32, u32, &Point3<f64>) -> bool,
) -> bool {
    let e = grid.spec().cell;
    let origin = grid.stage().min();
    for k in range[2].0..=range[2].1 {
        let z = origin.z + f64::from(k) * e;
        for j in range[1].0..=range[1].1 {
            let y = origin.y + f64::from(j) * e;
            for i in range[0].0..=range[0].1 {
                if f(i, j, k, &Point3::new(origin.x + f64::from(i) * e, y, z)) {
                    return true;
                }
            }
        }
    }
    false
}

/// Calls `f(i, j, k)` for every in-grid cell within `radius` of the segment from `a` to
/// `b` (a sphere when `a == b`), in grid key order (k, then j, then i).
///
/// Most cells are decided by the distance of their centre to the segment: a centre within
/// `radius` means the box is (the box holds its centre, and its nearest point is at least
/// half an edge closer), a centre beyond `radius` plus half the cell diagonal means it is
/// not; only the cells in between get the exact segment-to-box distance. The result is the
/// same as testing every cell exactly.
pub fn capsule_cells_ijk(
    grid: &Grid,
    a: &Point3<f64>,
    b: &Point3<f64>,
    radius: f64,
    mut f: impl FnMut(u32, u32, u32),
) {
    let Some(range) = capsule_range(grid, a, b, radius) else {
        return;
    };
    let test = CapsuleTest::new(grid, a, b, radius);
    any_cell(grid, &range, |i, j, k, lo| {
        if test.covers(lo) {
            f(i, j, k);
        }
        false
    });
}

/// Whether the capsules of `radius` about the segments `a1 → b1` and `a2 → b2` share an
/// in-grid cell: some cell [`capsule_cells_ijk`] reports for both. Only the cells of the
/// overlap of their two [`capsule_range`]s are tested (every shared cell lies in both),
/// each with the same test, so the answer is the one of comparing the two cell sets.
pub fn capsules_share_cell(
    grid: &Grid,
    (a1, b1): (&Point3<f64>, &Point3<f64>),
    (a2, b2): (&Point3<f64>, &Point3<f64>),
    radius: f64,
) -> bool {
    let (Some(r1), Some(r2)) = (
        capsule_range(grid, a1, b1, radius),
        capsule_range(grid, a2, b2, radius),
    ) else {
        return false;
    };
    let range: [(u32, u32); 3] = std::array::from_fn(|ax| (r1[ax].0.max(r2[ax].0), r1[ax].1.min(r2[ax].1)));
    if range.iter().any(|(lo, hi)| lo > hi) {
        return false;
    }
    let (t1, t2) = (
        CapsuleTest::new(grid, a1, b1, radius),
        CapsuleTest::new(grid, a2, b2, radius),
    );
    any_cell(grid, &range, |_, _, _, lo| t1.covers(lo) && t2.covers(lo))
}

/// Appends to `out` the keys of the cells within `radius` of the segment from `a` to `b`
/// (a sphere when `a == b`). Cells outside the grid are skipped. Keys are in grid order
/// (increasing), so each call's output is sorted.
pub fn capsule_cells(grid: &Grid, a: &Point3<f64>, b: &Point3<f64>, radius: f64, out: &mut Vec<CellKey>) {
    let [nx, ny, _] = grid.dims();
    capsule_cells_ijk(grid, a, b, radius, |i, j, k| {
        out.push(CellKey(i + nx * (j + ny * k)))
    });
}

/// Appends the cells of a sphere of `radius` around `center` (see [`capsule_cells`]).
pub fn sphere_cells(grid: &Grid, center: &Point3<f64>, radius: f64, out: &mut Vec<CellKey>) {
    capsule_cells(grid, center, center, radius, out);
}

/// Appends the cells a trajectory covers during `step` (the swept segment to the next
/// sample, or the sphere at the last sample); nothing when the step is not covered.
pub fn step_cells(
    grid: &Grid,
    body: &Body,
    traj: &Trajectory,
    step: u32,
    out: &mut Vec<CellKey>,
) -> Result<(), GridError> {
    let Some(p) = traj.at(step) else { return Ok(()) };
    grid.cell_of(&p)?;
    match traj.at(step.saturating_add(1)) {
        Some(q) => {
            grid.cell_of(&q)?;
            capsule_cells(grid, &p, &q, body.radius, out);
        }
        None => sphere_cells(grid, &p, body.radius, out),
    }
    Ok(())
}

/// A set of tiles covered by a body, sorted and without duplicates.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Footprint {
    tiles: Vec<TileKey>,
}

impl Footprint {
    /// Footprint of a body at `center` during `step`.
    pub fn of_pose(grid: &Grid, body: &Body, center: &Point3<f64>, step: u32) -> Result<Self, GridError> {
        grid.cell_of(center)?;
        let mut cells = Vec::new();
        sphere_cells(grid, center, body.radius, &mut cells);
        Ok(Self {
            tiles: cells.into_iter().map(|c| grid.tile_key_of(c, step)).collect(),
        })
    }

    /// Footprint of a body moving from `a` (at `step`) to `b` (at `step + 1`), counted in
    /// `step`.
    pub fn of_segment(
        grid: &Grid,
        body: &Body,
        a: &Point3<f64>,
        b: &Point3<f64>,
        step: u32,
    ) -> Result<Self, GridError> {
        grid.cell_of(a)?;
        grid.cell_of(b)?;
        let mut cells = Vec::new();
        capsule_cells(grid, a, b, body.radius, &mut cells);
        Ok(Self {
            tiles: cells.into_iter().map(|c| grid.tile_key_of(c, step)).collect(),
        })
    }

    /// Footprint of a whole trajectory, swept segments included.
    pub fn of_trajectory(grid: &Grid, body: &Body, traj: &Trajectory) -> Result<Self, GridError> {
        let mut tiles = Vec::new();
        let mut cells = Vec::new();
        for step in traj.start_step()..=traj.end_step() {
            cells.clear();
            step_cells(grid, body, traj, step, &mut cells)?;
            tiles.extend(cells.iter().map(|&c| grid.tile_key_of(c, step)));
        }
        // Steps are increasing and each step's cells are sorted, so tiles are sorted.
        debug_assert!(tiles.windows(2).all(|w| w[0] < w[1]));
        Ok(Self { tiles })
    }

    /// A footprint from any tiles (sorted and deduplicated here).
    pub fn from_tiles(mut tiles: Vec<TileKey>) -> Self {
        tiles.sort_unstable();
        tiles.dedup();
        Self { tiles }
    }

    /// The tiles, sorted.
    pub fn tiles(&self) -> &[TileKey] {
        &self.tiles
    }

    /// Number of tiles.
    pub fn len(&self) -> usize {
        self.tiles.len()
    }

    /// Whether no tile is covered.
    pub fn is_empty(&self) -> bool {
        self.tiles.is_empty()
    }

    /// Whether the footprint covers `tile`.
    pub fn contains(&self, tile: TileKey) -> bool {
        self.tiles.binary_search(&tile).is_ok()
    }

    /// Whether every tile of `other` is covered by `self`.
    pub fn contains_all(&self, other: &Footprint) -> bool {
        other.tiles.iter().all(|&t| self.contains(t))
    }

    /// The first (smallest-key, i.e. earliest) tile both footprints cover.
    pub fn first_common(&self, other: &Footprint) -> Option<TileKey> {
        let (mut i, mut j) = (0, 0);
        while i < self.tiles.len() && j < other.tiles.len() {
            match self.tiles[i].cmp(&other.tiles[j]) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => return Some(self.tiles[i]),
            }
        }
        None
    }

    /// Whether the two footprints share a tile (a collision).
    pub fn intersects(&self, other: &Footprint) -> bool {
        self.first_common(other).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        crate::grid::test_grid()
    }

    #[test]
    fn segment_distance_matches_dense_sampling() {
        let lo = Point3::new(0.0, 0.0, 0.0);
        let hi = Point3::new(0.5, 0.5, 0.5);
        let cases = [
            (Point3::new(-1.0, -1.0, 0.2), Vector3::new(3.0, 0.4, 0.1)),
            (Point3::new(2.0, 0.25, 3.0), Vector3::new(-4.0, 0.0, -5.0)),
            (Point3::new(0.1, 0.1, 0.1), Vector3::new(0.2, 0.2, 0.2)),
            (Point3::new(1.0, 1.0, 1.0), Vector3::new(0.5, 0.7, 0.1)),
        ];
        for (a, d) in cases {
            let exact = dist2_segment_box(&a, &d, &lo, &hi);
            let sampled = (0..=10_000)
                .map(|i| dist2_point_box(&(a + d * (f64::from(i) / 10_000.0)), &lo, &hi))
                .fold(f64::INFINITY, f64::min);
            assert!(exact <= sampled + 1e-12, "exact {exact} > sampled {sampled}");
            assert!(
                sampled - exact < 1e-3,
                "exact {exact} too far below sampled {sampled}"
            );
        }
    }

    /// The exact test of every cell of the capsule's box, as the reference.
    fn capsule_cells_exhaustive(grid: &Grid, a: &Point3<f64>, b: &Point3<f64>, radius: f64) -> Vec<CellKey> {
        let d = b - a;
        let mut range = [(0u32, 0u32); 3];
        for (ax, r) in range.iter_mut().enumerate() {
            let lo = a[ax].min(b[ax]) - radius;
            let hi = a[ax].max(b[ax]) + radius;
            match axis_range(grid, ax, lo, hi) {
                Some(x) => *r = x,
                None => return Vec::new(),
            }
        }
        let mut out = Vec::new();
        for k in range[2].0..=range[2].1 {
            for j in range[1].0..=range[1].1 {
                for i in range[0].0..=range[0].1 {
                    let c = crate::grid::Cell { i, j, k };
                    let (lo, hi) = grid.cell_box(c);
                    let d2 = if d.norm_squared() == 0.0 {
                        dist2_point_box(a, &lo, &hi)
                    } else {
                        dist2_segment_box(a, &d, &lo, &hi)
                    };
                    if d2 <= radius * radius {
                        out.push(grid.cell_key(c).unwrap());
                    }
                }
            }
        }
        out
    }

    proptest::proptest! {
        /// The bracketing distance equals the piecewise minimisation.
        #[test]
        fn fast_segment_box_distance_matches_the_reference(
            ax in -2.0f64..2.0, ay in -2.0f64..2.0, az in -2.0f64..2.0,
            dx in -3.0f64..3.0, dy in -3.0f64..3.0, dz in -3.0f64..3.0,
        ) {
            let lo = Point3::new(0.0, 0.0, 0.0);
            let hi = Point3::new(0.5, 0.5, 0.5);
            let (a, d) = (Point3::new(ax, ay, az), Vector3::new(dx, dy, dz));
            let (f, r) = (dist2_segment_box_fast(&a, &d, &lo, &hi), dist2_segment_box(&a, &d, &lo, &hi));
            proptest::prop_assert!((f - r).abs() < 1e-9, "{} vs {}", f, r);
        }

        /// The centre-distance shortcut decides every cell as the exact test does.
        #[test]
        fn capsule_cells_match_the_exhaustive_test(
            ax in -19.0f64..19.0, ay in -19.0f64..19.0, az in 0.0f64..39.0,
            dx in -3.0f64..3.0, dy in -3.0f64..3.0, dz in -3.0f64..3.0,
            r in 0.05f64..1.5, still in proptest::bool::ANY,
        ) {
            let g = grid();
            let a = Point3::new(ax, ay, az);
            let b = if still { a } else { a + Vector3::new(dx, dy, dz) };
            let mut fast = Vec::new();
            capsule_cells(&g, &a, &b, r, &mut fast);
            proptest::prop_assert_eq!(fast, capsule_cells_exhaustive(&g, &a, &b, r));
        }

        /// Two capsules share a cell exactly when their cell sets meet.
        #[test]
        fn capsules_share_a_cell_when_their_cell_sets_meet(
            ax in -19.0f64..19.0, ay in -19.0f64..19.0, az in 0.0f64..39.0,
            dx in -2.0f64..2.0, dy in -2.0f64..2.0, dz in -2.0f64..2.0,
            ox in -2.5f64..2.5, oy in -2.5f64..2.5, oz in -2.5f64..2.5,
            ex in -2.0f64..2.0, ey in -2.0f64..2.0, ez in -2.0f64..2.0,
            r in 0.05f64..1.0, still in 0u8..3,
        ) {
            let g = grid();
            let a1 = Point3::new(ax, ay, az);
            let b1 = if still == 1 { a1 } else { a1 + Vector3::new(dx, dy, dz) };
            let a2 = a1 + Vector3::new(ox, oy, oz);
            let b2 = if still == 2 { a2 } else { a2 + Vector3::new(ex, ey, ez) };
            let (mut c1, mut c2) = (Vec::new(), Vec::new());
            capsule_cells(&g, &a1, &b1, r, &mut c1);
            capsule_cells(&g, &a2, &b2, r, &mut c2);
            let meet = c1.iter().any(|c| c2.binary_search(c).is_ok());
            proptest::prop_assert_eq!(capsules_share_cell(&g, (&a1, &b1), (&a2, &b2), r), meet);
        }
    }

    #[test]
    fn sphere_footprint_has_expected_size() {
        let g = grid();
        // From a cell centre a 0.3 m sphere reaches the six face neighbours (0.25 m away)
        // but not the edge neighbours (0.354 m away).
        let c = g.cell_center(g.cell_of(&Point3::new(1.1, 1.1, 10.1)).unwrap());
        let f = Footprint::of_pose(&g, &Body::default(), &c, 3).unwrap();
        assert_eq!(f.len(), 7);
        assert!(f.tiles().iter().all(|&t| g.tile(t).step == 3));
    }

    #[test]
    fn fast_drone_does_not_tunnel() {
        let g = grid();
        let body = Body::default();
        let a = Point3::new(-5.0, 0.1, 10.1);
        let b = Point3::new(5.0, 0.1, 10.1);
        let seg = Footprint::of_segment(&g, &body, &a, &b, 0).unwrap();
        let mid = Footprint::of_pose(&g, &body, &Point3::new(0.0, 0.1, 10.1), 0).unwrap();
        assert!(seg.contains_all(&mid));
    }
}
