//! Property tests of the space-time grid: tile keys, footprints, collisions, occupancy.

#![allow(clippy::unwrap_used)]

use nalgebra::Point3;
use proptest::prelude::*;
use showguard_shared::footprint::{Body, Footprint};
use showguard_shared::grid::{Cell, Grid, GridSpec, Stage, Tile, TileKey};
use showguard_shared::occupancy::Occupancy;

fn grid() -> Grid {
    let stage = Stage::new([-30.0, -30.0, 0.0], [30.0, 30.0, 60.0]).unwrap();
    Grid::new(stage, GridSpec::default()).unwrap()
}

/// A point well inside the stage (so footprints are not clipped by its faces).
fn inner_point() -> impl Strategy<Value = Point3<f64>> {
    (-25.0..25.0f64, -25.0..25.0f64, 5.0..55.0f64).prop_map(|(x, y, z)| Point3::new(x, y, z))
}

fn radius() -> impl Strategy<Value = f64> {
    0.05..1.5f64
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn tile_key_round_trips(i in 0u32..120, j in 0u32..120, k in 0u32..120, step in 0u32..1_000_000) {
        let g = grid();
        let tile = Tile { cell: Cell { i, j, k }, step };
        let key = g.tile_key(tile).unwrap();
        prop_assert_eq!(g.tile(key), tile);
        let (ck, s) = g.split_tile_key(key);
        prop_assert_eq!(s, step);
        prop_assert_eq!(g.cell(ck), tile.cell);
        prop_assert_eq!(g.cell_key(tile.cell).unwrap(), ck);
    }

    #[test]
    fn out_of_grid_cells_have_no_key(i in 120u32..10_000, j in 0u32..120) {
        let g = grid();
        let tile = Tile { cell: Cell { i, j, k: 0 }, step: 0 };
        prop_assert!(g.tile_key(tile).is_err());
    }

    #[test]
    fn footprint_holds_the_centre_cell(p in inner_point(), r in radius(), step in 0u32..5000) {
        let g = grid();
        let f = Footprint::of_pose(&g, &Body::of_radius(r), &p, step).unwrap();
        let centre = g.tile_key(Tile { cell: g.cell_of(&p).unwrap(), step }).unwrap();
        prop_assert!(f.contains(centre));
    }

    #[test]
    fn far_apart_drones_never_collide(p in inner_point(), dir in (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64), r in radius(), extra in 1e-6..3.0f64) {
        let g = grid();
        let d = nalgebra::Vector3::new(dir.0, dir.1, dir.2);
        prop_assume!(d.norm() > 1e-3);
        let diag = g.spec().cell * 3f64.sqrt();
        let q = p + d.normalize() * (2.0 * r + diag + extra);
        prop_assume!(g.stage().contains(&q));
        let body = Body::of_radius(r);
        let a = Footprint::of_pose(&g, &body, &p, 9).unwrap();
        let b = Footprint::of_pose(&g, &body, &q, 9).unwrap();
        prop_assert!(!a.intersects(&b));
    }

    #[test]
    fn close_drones_always_collide(p in inner_point(), dir in (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64), r in radius(), frac in 0.0..0.999f64) {
        let g = grid();
        let d = nalgebra::Vector3::new(dir.0, dir.1, dir.2);
        prop_assume!(d.norm() > 1e-3);
        let q = p + d.normalize() * (2.0 * r * frac);
        let body = Body::of_radius(r);
        let a = Footprint::of_pose(&g, &body, &p, 4).unwrap();
        let b = Footprint::of_pose(&g, &body, &q, 4).unwrap();
        prop_assert!(a.intersects(&b));
    }

    #[test]
    fn swept_segment_contains_points_on_it(a in inner_point(), b in inner_point(), r in radius(), ts in proptest::collection::vec(0.0..=1.0f64, 1..8)) {
        let g = grid();
        // Keep segments to a realistic one-step length (≤ 3 m) so the test stays fast.
        let b = a + (b - a).cap_magnitude(3.0);
        let body = Body::of_radius(r);
        let seg = Footprint::of_segment(&g, &body, &a, &b, 2).unwrap();
        for t in ts {
            let p = a + (b - a) * t;
            let f = Footprint::of_pose(&g, &body, &p, 2).unwrap();
            prop_assert!(seg.contains_all(&f), "point at t = {} not covered", t);
        }
    }

    #[test]
    fn combine_matches_the_formula(ps in proptest::collection::vec(proptest::collection::vec(0.0..=1.0f64, 4), 1..6)) {
        // ps[v][t]: drone v's probability on tile t.
        let parts: Vec<Occupancy> = ps.iter().map(|row| {
            let mut o = Occupancy::new();
            for (t, &p) in row.iter().enumerate() {
                o.set(TileKey(t as u64), p).unwrap();
            }
            o
        }).collect();
        let c = Occupancy::combine(&parts);
        for t in 0..4 {
            let expected = 1.0 - ps.iter().map(|row| 1.0 - row[t]).product::<f64>();
            prop_assert!((c.get(TileKey(t as u64)) - expected).abs() < 1e-12, "tile {}: {} vs {}", t, c.get(TileKey(t as u64)), expected);
        }
        let psafe = c.psafe((0..4).map(TileKey));
        let expected: f64 = (0..4).map(|t| 1.0 - c.get(TileKey(t))).product();
        prop_assert!((psafe - expected).abs() < 1e-12);
    }

    #[test]
    fn psafe_counts_repeated_tiles(p in 0.0..0.9f64, n in 1usize..50) {
        let mut o = Occupancy::new();
        o.set(TileKey(5), p).unwrap();
        let expected = (1.0 - p).powi(n as i32);
        prop_assert!((o.psafe(std::iter::repeat_n(TileKey(5), n)) - expected).abs() < 1e-12);
    }
}

#[test]
fn psafe_of_many_risky_tiles_is_finite_in_log_space() {
    let mut o = Occupancy::new();
    let n = 100_000u64;
    for t in 0..n {
        o.set(TileKey(t), 0.01).unwrap();
    }
    let log = o.log_psafe((0..n).map(TileKey));
    let expected = n as f64 * (0.99f64).ln();
    assert!(log.is_finite());
    assert!(
        (log - expected).abs() < 1e-6 * expected.abs(),
        "{log} vs {expected}"
    );
    // The plain product underflows; the log does not.
    assert_eq!(o.psafe((0..n).map(TileKey)), 0.0);
}

#[test]
fn trajectory_footprint_covers_each_steps_sweep() {
    use showguard_shared::Trajectory;
    let g = grid();
    let body = Body::default();
    // 8 m/s at dt = 0.1: 0.8 m per step, more than a cell.
    let pts: Vec<Point3<f64>> = (0..20)
        .map(|s| Point3::new(-8.0 + 0.8 * f64::from(s), 0.3, 20.0))
        .collect();
    let traj = Trajectory::new(100, pts.clone()).unwrap();
    let fp = Footprint::of_trajectory(&g, &body, &traj).unwrap();
    for s in 0..19u32 {
        let seg = Footprint::of_segment(&g, &body, &pts[s as usize], &pts[s as usize + 1], 100 + s).unwrap();
        assert!(fp.contains_all(&seg));
        // The middle of the segment is covered at that step.
        let mid = nalgebra::center(&pts[s as usize], &pts[s as usize + 1]);
        assert!(fp.contains_all(&Footprint::of_pose(&g, &body, &mid, 100 + s).unwrap()));
    }
    assert!(fp.tiles().iter().all(|&t| (100..120).contains(&g.tile(t).step)));
}
