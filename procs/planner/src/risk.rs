//! Edge weights of the planner: `W = −log Psafe` of the tiles a body sweeps.
//!
//! Built once per incident from the combined occupancy: the risky tiles' `Pr` in dense
//! blocks of cells found through a hash map with a cheap integer hash ([`TileBlocks`]), and
//! per step the bounding box of the risky tiles so that most segments (far from any fall
//! zone) cost nothing to weigh.
//! A tile with `Pr = 1` weighs `+∞`: no plan enters it.

use nalgebra::Point3;
use showguard_shared::footprint::{Body, capsule_cells_ijk, capsule_range};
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

/// Cells per block along x, y and z.
const BX: u32 = 4;
const BY: u32 = 4;
const BZ: u32 = 2;
const BLOCK: usize = (BX * BY * BZ) as usize;

/// Sorted tiles with values, stored block-sparse: per step, dense blocks of 4×4×2 cells in
/// a hash map keyed by (step, block), plus each step's bounding box of cells. A lookup is
/// one hash probe per block (usually cached) and an array read; building it reads the
/// sorted tiles once, without a division per tile, and a step that repeats the step
/// before (fallen drones at rest) shares its blocks.
#[derive(Debug, Clone)]
pub struct TileBlocks {
    grid: Grid,
    nb: [u32; 3],
    /// (step, block) → index of the block in `values`.
    map: KeyMap<u64, u32>,
    /// `BLOCK` values per block, 0 where no tile is stored.
    values: Vec<f64>,
    first_step: u32,
    /// Per step from `first_step`: the step whose blocks it uses.
    rep: Vec<u32>,
    /// Per step from `first_step`: the cells' box, `None` when the step holds nothing.
    boxes: Vec<Option<([u32; 3], [u32; 3])>>,
}

impl TileBlocks {
    /// The tiles of an occupancy (sorted by key) with their probabilities.
    pub fn of_occupancy(grid: &Grid, occ: &Occupancy) -> Self {
        Self::build(grid, occ.as_slice(), |x| x.0.0, |x| x.1)
    }

    /// The tiles of a zone, each with value 1.
    pub fn of_zone(grid: &Grid, zone: &showguard_shared::occupancy::Zone) -> Self {
        Self::build(grid, zone.as_slice(), |x| x.0, |_| 1.0)
    }

    fn build<T>(grid: &Grid, items: &[T], key: impl Fn(&T) -> u64, val: impl Fn(&T) -> f64) -> Self {
        let [nx, ny, _] = grid.dims();
        let nb = [0, 1, 2].map(|a| grid.dims()[a].div_ceil([BX, BY, BZ][a]));
        let n_cells = grid.n_cells();
        let mut out = Self {
            grid: *grid,
            nb,
            map: KeyMap::default(),
            values: Vec::new(),
            first_step: 0,
            rep: Vec::new(),
            boxes: Vec::new(),
        };
        // Step runs: (step, start, end) of `items`, keys strictly increasing.
        let mut runs: Vec<(u32, usize, usize)> = Vec::new();
        let mut i = 0;
        while i < items.len() {
            let k0 = key(&items[i]);
            let step = (k0 / n_cells) as u32;
            let next = n_cells * (u64::from(step) + 1);
            let mut j = i + 1;
            while j < items.len() && key(&items[j]) < next && key(&items[j]) > key(&items[j - 1]) {
                j += 1;
            }
            if runs.last().is_some_and(|r| r.0 >= step) {
                // Not sorted: keep what is consistent, drop the rest.
                i = j;
                continue;
            }
            runs.push((step, i, j));
            i = j;
        }
        let Some(&(first, _, _)) = runs.first() else {
            return out;
        };
        out.first_step = first;
        let span = (runs[runs.len() - 1].0 - first) as usize + 1;
        out.rep = (first..first + span as u32).collect();
        out.boxes = vec![None; span];
        let mut prev: Option<(u32, usize, usize)> = None;
        for &(step, a, b) in &runs {
            let si = (step - first) as usize;
            // The same cells and values as the step before: share its blocks.
            if let Some((ps, pa, pb)) = prev
                && ps + 1 == step
                && pb - pa == b - a
                && items[pa..pb]
                    .iter()
                    .zip(&items[a..b])
                    .all(|(x, y)| key(x) + n_cells == key(y) && val(x).to_bits() == val(y).to_bits())
            {
                let psi = si - 1;
                out.rep[si] = out.rep[psi];
                out.boxes[si] = out.boxes[psi];
                prev = Some((step, a, b));
                continue;
            }
            prev = Some((step, a, b));
            let base = n_cells * u64::from(step);
            let mut row = u32::MAX;
            let (mut rj, mut rk) = (0u32, 0u32);
            let mut last_block = (u64::MAX, 0u32);
            let mut bbox: Option<([u32; 3], [u32; 3])> = None;
            for it in &items[a..b] {
                let v = val(it);
                if v == 0.0 {
                    continue;
                }
                let c = (key(it) - base) as u32;
                if row == u32::MAX || c < row || c - row >= nx {
                    rj = (c / nx) % ny;
                    rk = c / (nx * ny);
                    row = c - c % nx;
                }
                let (i, j, k) = (c - row, rj, rk);
                match &mut bbox {
                    Some((lo, hi)) => {
                        for (ax, x) in [i, j, k].into_iter().enumerate() {
                            lo[ax] = lo[ax].min(x);
                            hi[ax] = hi[ax].max(x);
                        }
                    }
                    None => bbox = Some(([i, j, k], [i, j, k])),
                }
                let bkey = out.block_key_raw(step, i, j, k);
                let idx = if last_block.0 == bkey {
                    last_block.1
                } else {
                    let next = (out.values.len() / BLOCK) as u32;
                    let idx = *out.map.entry(bkey).or_insert(next);
                    if idx == next {
                        out.values.resize(out.values.len() + BLOCK, 0.0);
                    }
                    last_block = (bkey, idx);
                    idx
                };
                out.values[idx as usize * BLOCK + Self::offset(i, j, k)] = v;
            }
            out.boxes[si] = bbox;
        }
        out
    }

    fn block_key(&self, step: u32, i: u32, j: u32, k: u32) -> u64 {
        let rep = step
            .checked_sub(self.first_step)
            .and_then(|s| self.rep.get(s as usize).copied())
            .unwrap_or(step);
        self.block_key_raw(rep, i, j, k)
    }

    fn block_key_raw(&self, step: u32, i: u32, j: u32, k: u32) -> u64 {
        let [bx, by, bz] = self.nb;
        let b = u64::from(i / BX) + u64::from(bx) * (u64::from(j / BY) + u64::from(by) * u64::from(k / BZ));
        b + u64::from(step) * u64::from(bx) * u64::from(by) * u64::from(bz)
    }

    fn offset(i: u32, j: u32, k: u32) -> usize {
        ((i % BX) + BX * ((j % BY) + BY * (k % BZ))) as usize
    }

    /// The box of the cells stored at `step`, if any.
    pub fn step_box(&self, step: u32) -> Option<([u32; 3], [u32; 3])> {
        let si = step.checked_sub(self.first_step)? as usize;
        self.boxes.get(si).copied().flatten()
    }

    /// The value of cell `(i, j, k)` at `step` (0 when absent); `cache` holds the last
    /// block looked up (start with [`BlockCache::default`]).
    pub fn get(&self, step: u32, i: u32, j: u32, k: u32, cache: &mut BlockCache) -> f64 {
        let key = self.block_key(step, i, j, k);
        if cache.key != key {
            cache.key = key;
            cache.idx = self.map.get(&key).copied();
        }
        cache
            .idx
            .map_or(0.0, |b| self.values[b as usize * BLOCK + Self::offset(i, j, k)])
    }

    /// The value of a tile (0 when absent).
    pub fn get_tile(&self, t: TileKey) -> f64 {
        let (c, step) = self.grid.split_tile_key(t);
        let c = self.grid.cell(c);
        self.get(step, c.i, c.j, c.k, &mut BlockCache::default())
    }

    /// Whether a body of `radius` sweeping `a → b` during `step` can touch a stored tile
    /// (its box meets the step's box).
    pub fn may_touch(&self, step: u32, a: &Point3<f64>, b: &Point3<f64>, radius: f64) -> bool {
        let Some((lo, hi)) = self.step_box(step) else {
            return false;
        };
        let Some(r) = capsule_range(&self.grid, a, b, radius) else {
            return false;
        };
        (0..3).all(|ax| r[ax].0 <= hi[ax] && lo[ax] <= r[ax].1)
    }
}

/// The last block a [`TileBlocks`] lookup went to.
#[derive(Debug, Clone, Copy)]
pub struct BlockCache {
    key: u64,
    idx: Option<u32>,
}

impl Default for BlockCache {
    fn default() -> Self {
        Self {
            key: u64::MAX,
            idx: None,
        }
    }
}

/// The risk of the stage's tiles, ready for edge weights.
#[derive(Debug, Clone)]
pub struct RiskField {
    grid: Grid,
    radius: f64,
    /// `Pr` per risky tile; its weight `−ln(1 − Pr)` (`+∞` for `Pr = 1`) is taken when read.
    pr: TileBlocks,
}

impl RiskField {
    /// The field of `combined` for bodies of `body.radius`.
    pub fn new(grid: &Grid, body: &Body, combined: &Occupancy) -> Self {
        Self {
            grid: *grid,
            radius: body.radius,
            pr: TileBlocks::of_occupancy(grid, combined),
        }
    }

    fn weight(p: f64) -> f64 {
        if p >= 1.0 {
            f64::INFINITY
        } else if p > 0.0 {
            -(-p).ln_1p()
        } else {
            0.0
        }
    }

    /// `−ln(1 − Pr)` of one tile (0 when safe).
    pub fn tile_cost(&self, t: TileKey) -> f64 {
        Self::weight(self.pr.get_tile(t))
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
        _buf: &mut Vec<showguard_shared::grid::CellKey>,
        certain: f64,
    ) -> f64 {
        if !self.pr.may_touch(step, a, b, self.radius) {
            return 0.0;
        }
        let mut cache = BlockCache::default();
        let mut w = 0.0;
        capsule_cells_ijk(&self.grid, a, b, self.radius, |i, j, k| {
            let p = self.pr.get(step, i, j, k, &mut cache);
            if p > 0.0 {
                w += if p >= 1.0 { certain } else { -(-p).ln_1p() };
            }
        });
        w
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
