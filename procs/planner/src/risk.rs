//! Edge weights of the planner: `W = −log Psafe` of the tiles a body sweeps.
//!
//! Built once per incident from the combined occupancy: each risky tile's
//! `−ln(1 − Pr)` in a hash map with a cheap integer hash, and per step the bounding box of
//! the risky tiles so that most segments (far from any fall zone) cost nothing to weigh.
//! A tile with `Pr = 1` weighs `+∞`: no plan enters it.

use nalgebra::Point3;
use showguard_shared::footprint::{Body, capsule_cells};
use showguard_shared::grid::{Grid, TileKey};
use showguard_shared::occupancy::Occupancy;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A multiplicative hasher for integer keys (tile keys are dense integers; SipHash's
/// resistance to adversarial keys buys nothing here and costs most of a lookup).
#[derive(Debug, Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (x ^ (x >> 29)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
    fn write_u32(&mut self, x: u32) {
        self.write_u64(u64::from(x));
    }
}

/// Hash map keyed by integers with [`KeyHasher`].
pub type KeyMap<K, V> = HashMap<K, V, BuildHasherDefault<KeyHasher>>;

/// The risk of the stage's tiles, ready for edge weights.
#[derive(Debug, Clone)]
pub struct RiskField {
    grid: Grid,
    radius: f64,
    /// `−ln(1 − Pr)` per risky tile (`+∞` for `Pr = 1`).
    cost: KeyMap<u64, f64>,
    /// Per step, the box of the risky tiles' cells.
    boxes: KeyMap<u32, (Point3<f64>, Point3<f64>)>,
}

impl RiskField {
    /// The field of `combined` for bodies of `body.radius`.
    pub fn new(grid: &Grid, body: &Body, combined: &Occupancy) -> Self {
        let mut cost = KeyMap::default();
        let mut boxes: KeyMap<u32, (Point3<f64>, Point3<f64>)> = KeyMap::default();
        cost.reserve(combined.len());
        for (t, p) in combined.iter() {
            if p <= 0.0 {
                continue;
            }
            let w = if p >= 1.0 { f64::INFINITY } else { -(-p).ln_1p() };
            cost.insert(t.0, w);
            let (c, s) = grid.split_tile_key(t);
            let (lo, hi) = grid.cell_box(grid.cell(c));
            boxes
                .entry(s)
                .and_modify(|(a, b)| {
                    *a = a.inf(&lo);
                    *b = b.sup(&hi);
                })
                .or_insert((lo, hi));
        }
        Self {
            grid: *grid,
            radius: body.radius,
            cost,
            boxes,
        }
    }

    /// `−ln(1 − Pr)` of one tile (0 when safe).
    pub fn tile_cost(&self, t: TileKey) -> f64 {
        self.cost.get(&t.0).copied().unwrap_or(0.0)
    }

    /// `−log Psafe` of the tiles a body sweeps from `a` to `b` during `step`; `buf` is
    /// scratch space.
    pub fn segment_cost(
        &self,
        step: u32,
        a: &Point3<f64>,
        b: &Point3<f64>,
        buf: &mut Vec<showguard_shared::grid::CellKey>,
    ) -> f64 {
        self.segment_cost_capped(step, a, b, buf, f64::INFINITY)
    }

    /// [`RiskField::segment_cost`] with each certain tile (`Pr = 1`) weighing `certain`
    /// instead of `+∞`: for a drone that cannot avoid such a tile any more, so that it
    /// still takes the path that meets the fewest.
    pub fn segment_cost_capped(
        &self,
        step: u32,
        a: &Point3<f64>,
        b: &Point3<f64>,
        buf: &mut Vec<showguard_shared::grid::CellKey>,
        certain: f64,
    ) -> f64 {
        let Some((lo, hi)) = self.boxes.get(&step) else {
            return 0.0;
        };
        let r = self.radius;
        let outside = (0..3).any(|ax| a[ax].min(b[ax]) - r > hi[ax] || a[ax].max(b[ax]) + r < lo[ax]);
        if outside {
            return 0.0;
        }
        buf.clear();
        capsule_cells(&self.grid, a, b, r, buf);
        buf.iter()
            .map(|&c| {
                let w = self.tile_cost(self.grid.tile_key_of(c, step));
                if w.is_infinite() { certain } else { w }
            })
            .sum()
    }

    /// `−log Psafe` of a whole trajectory from step `from` on (swept segments, then the
    /// sphere at its last sample).
    pub fn trajectory_cost(&self, traj: &showguard_shared::Trajectory, from: u32) -> f64 {
        let mut buf = Vec::new();
        (from.max(traj.start_step())..=traj.end_step())
            .map(|s| {
                let Some(a) = traj.at(s) else { return 0.0 };
                let b = traj.at(s + 1).unwrap_or(a);
                self.segment_cost(s, &a, &b, &mut buf)
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::footprint::Footprint;
    use showguard_shared::grid::{GridSpec, Stage};

    #[test]
    fn segment_cost_is_minus_log_psafe_of_its_tiles() {
        let grid = Grid::new(
            Stage::new([-10.0, -10.0, 0.0], [10.0, 10.0, 20.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap();
        let body = Body::default();
        let a = Point3::new(0.1, 0.2, 5.0);
        let b = Point3::new(0.6, 0.2, 5.1);
        let fp = Footprint::of_segment(&grid, &body, &a, &b, 7).unwrap();
        let mut occ = Occupancy::new();
        for (i, &t) in fp.tiles().iter().enumerate() {
            occ.set(t, 0.01 * (i % 5) as f64).unwrap();
        }
        let field = RiskField::new(&grid, &body, &occ);
        let mut buf = Vec::new();
        let w = field.segment_cost(7, &a, &b, &mut buf);
        let psafe = occ.psafe(fp.tiles().iter().copied());
        assert!((w - (-psafe.ln())).abs() < 1e-12, "{w} vs {}", -psafe.ln());
        assert_eq!(field.segment_cost(8, &a, &b, &mut buf), 0.0);
        occ.set(fp.tiles()[0], 1.0).unwrap();
        let field = RiskField::new(&grid, &body, &occ);
        assert!(field.segment_cost(7, &a, &b, &mut buf).is_infinite());
    }
}
