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
use strength_reduce::StrengthReducedU32;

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

/// Sorted tiles with values, stored block-sparse: per step, dense blocks of 4×4×2 cells
/// found through an index of block rows over that step's bounding box of cells (per row of
/// blocks along x, the span of its stored blocks). A lookup is a few array reads (no
/// hashing); building it reads the sorted tiles four times (box, row spans, block numbers,
/// values), without a division per tile, on one thread per part of the steps, and a step
/// that repeats the step before (fallen drones at rest) shares its blocks.
#[derive(Debug, Clone)]
pub struct TileBlocks {
    grid: Grid,
    /// `BLOCK` values per block, 0 where no tile is stored.
    values: Vec<f64>,
    first_step: u32,
    /// Per step from `first_step`: the step (from `first_step`) whose blocks it uses.
    rep: Vec<u32>,
    /// Per step from `first_step`: the cells' box, `None` when the step holds nothing.
    boxes: Vec<Option<Bounds>>,
    /// Per step from `first_step`: where its block rows start in `rows`, its box's first
    /// block and the box's extent in blocks along y and z.
    index_at: Vec<Layout>,
    /// Per step, one row per (y, z) block of its box: the first x block of the row's
    /// stored span, the span's length and where its entries start in `index`.
    rows: Vec<(u32, u32, u32)>,
    /// Block indices into `values`; `u32::MAX` where no tile of the block is stored.
    index: Vec<u32>,
}

/// Division by the grid's row length and plane height, strength-reduced to multiplies
/// ([`strength_reduce`]): a step's sorted keys change row every few cells, and a hardware
/// division per row change was most of the time spent putting tiles in blocks.
#[derive(Clone, Copy)]
struct CellDiv {
    nx: u32,
    by_nx: StrengthReducedU32,
    by_ny: StrengthReducedU32,
}

impl CellDiv {
    fn of(grid: &Grid) -> Self {
        let [nx, ny, _] = grid.dims();
        Self {
            nx,
            by_nx: StrengthReducedU32::new(nx),
            by_ny: StrengthReducedU32::new(ny),
        }
    }
}

/// The (i, j, k) of each cell of one step's sorted keys, without a division per key.
fn step_cells<T>(
    items: &[T],
    key: &impl Fn(&T) -> u64,
    base: u64,
    div: CellDiv,
    mut f: impl FnMut(&T, u32, u32, u32),
) {
    let nx = div.nx;
    let mut row = u32::MAX;
    let (mut rj, mut rk) = (0u32, 0u32);
    for it in items {
        let c = (key(it) - base) as u32;
        if row == u32::MAX || c < row || c - row >= nx {
            let (jk, i) = StrengthReducedU32::div_rem(c, div.by_nx);
            (rk, rj) = StrengthReducedU32::div_rem(jk, div.by_ny);
            row = c - i;
        }
        f(it, c - row, rj, rk);
    }
}

/// A step's box of stored cells: lowest and highest (i, j, k).
type Bounds = ([u32; 3], [u32; 3]);

/// Where a step's block rows start in `rows`, its box's first block and the box's extent
/// in blocks along y and z.
type Layout = (usize, [u32; 3], [u32; 2]);

/// The row, within its step, of the blocks holding the cells at `(j, k)`.
fn row_of(b_lo: [u32; 3], ext: [u32; 2], j: u32, k: u32) -> usize {
    (j / BY - b_lo[1]) as usize + ext[0] as usize * (k / BZ - b_lo[2]) as usize
}

/// `v` cut at the ascending indices `at`: one slice before the first, one between each two,
/// one after the last.
fn split_at_all<'v, X>(v: &'v mut [X], at: &[usize]) -> Vec<&'v mut [X]> {
    let mut out = Vec::with_capacity(at.len() + 1);
    let (mut rest, mut done) = (v, 0usize);
    for &i in at {
        let (a, b) = rest.split_at_mut(i - done);
        out.push(a);
        rest = b;
        done = i;
    }
    out.push(rest);
    out
}

/// Occupancies with fewer tiles than this are put in blocks on one thread.
const PAR_MIN_TILES: usize = 100_000;

/// The blocks of a contiguous range of steps, built on one thread: block rows, their
/// entries and block numbers local to the part (offset when the parts are joined).
#[derive(Debug, Default)]
struct Part {
    rows: Vec<(u32, u32, u32)>,
    index: Vec<u32>,
    blocks: u32,
}

/// The sorted tiles [`TileBlocks::build`] reads: items with their tile keys and values.
struct Tiles<'a, T, K, V> {
    grid: &'a Grid,
    items: &'a [T],
    key: K,
    val: V,
}

impl<T, K: Fn(&T) -> u64, V: Fn(&T) -> f64> Tiles<'_, T, K, V> {
    /// Whether the step run `b` holds the cells and values of `a`, one step on.
    fn repeats(&self, (sa, a0, a1): (u32, usize, usize), (sb, b0, b1): (u32, usize, usize)) -> bool {
        let (key, val, n_cells) = (&self.key, &self.val, self.grid.n_cells());
        sa + 1 == sb
            && a1 - a0 == b1 - b0
            && self.items[a0..a1]
                .iter()
                .zip(&self.items[b0..b1])
                .all(|(x, y)| key(x) + n_cells == key(y) && val(x).to_bits() == val(y).to_bits())
    }

    /// Lays out the blocks of `runs` (their steps' arrays from step index `base` on):
    /// repeated steps, boxes, block rows and block numbers, without values.
    fn lay_out(
        &self,
        runs: &[(u32, usize, usize)],
        base_si: usize,
        rep: &mut [u32],
        boxes: &mut [Option<Bounds>],
        index_at: &mut [Layout],
    ) -> Part {
        let (items, key, val) = (self.items, &self.key, &self.val);
        let div = CellDiv::of(self.grid);
        let n_cells = self.grid.n_cells();
        let mut part = Part::default();
        let mut prev: Option<(u32, usize, usize)> = None;
        for &(step, a, b) in runs {
            let si = (step - runs[0].0) as usize;
            // The same cells and values as the step before: share its blocks.
            if prev.is_some_and(|p| self.repeats(p, (step, a, b))) {
                rep[si] = rep[si - 1];
                boxes[si] = boxes[si - 1];
                prev = Some((step, a, b));
                continue;
            }
            prev = Some((step, a, b));
            rep[si] = (base_si + si) as u32;
            let base = n_cells * u64::from(step);
            let run = &items[a..b];
            // First pass: the box of the step's stored cells.
            let mut bbox: Option<Bounds> = None;
            step_cells(run, key, base, div, |it, i, j, k| {
                if val(it) == 0.0 {
                    return;
                }
                match &mut bbox {
                    Some((lo, hi)) => {
                        for (ax, x) in [i, j, k].into_iter().enumerate() {
                            lo[ax] = lo[ax].min(x);
                            hi[ax] = hi[ax].max(x);
                        }
                    }
                    None => bbox = Some(([i, j, k], [i, j, k])),
                }
            });
            boxes[si] = bbox;
            let Some((lo, hi)) = bbox else { continue };
            // Second pass: each block row's span of x blocks; third pass: block numbers.
            let b_lo = [lo[0] / BX, lo[1] / BY, lo[2] / BZ];
            let ext = [hi[1] / BY - b_lo[1] + 1, hi[2] / BZ - b_lo[2] + 1];
            let first_row = part.rows.len();
            part.rows
                .resize(first_row + ext[0] as usize * ext[1] as usize, (u32::MAX, 0, 0));
            let rows = &mut part.rows[first_row..];
            step_cells(run, key, base, div, |it, i, j, k| {
                if val(it) == 0.0 {
                    return;
                }
                let r = &mut rows[row_of(b_lo, ext, j, k)];
                let x = i / BX;
                if r.0 == u32::MAX {
                    *r = (x, 1, 0);
                } else {
                    let end = (r.0 + r.1).max(x + 1);
                    r.0 = r.0.min(x);
                    r.1 = end - r.0;
                }
            });
            for r in rows.iter_mut() {
                if r.0 != u32::MAX {
                    r.2 = part.index.len() as u32;
                    part.index.resize(part.index.len() + r.1 as usize, u32::MAX);
                }
            }
            index_at[si] = (first_row, b_lo, ext);
            let (index, blocks) = (&mut part.index, &mut part.blocks);
            step_cells(run, key, base, div, |it, i, j, k| {
                if val(it) == 0.0 {
                    return;
                }
                let r = rows[row_of(b_lo, ext, j, k)];
                let slot = (r.2 + (i / BX - r.0)) as usize;
                if index[slot] == u32::MAX {
                    index[slot] = *blocks;
                    *blocks += 1;
                }
            });
        }
        part
    }

    /// Writes the values of `runs` into `values`, the blocks [`lay_out`](Self::lay_out)
    /// numbered for `part`.
    fn fill(
        &self,
        runs: &[(u32, usize, usize)],
        first: u32,
        rep: &[u32],
        index_at: &[Layout],
        part: &Part,
        values: &mut [f64],
    ) {
        let (items, key, val) = (self.items, &self.key, &self.val);
        let div = CellDiv::of(self.grid);
        let n_cells = self.grid.n_cells();
        for &(step, a, b) in runs {
            let si = (step - first) as usize;
            if rep[si] as usize != si {
                continue;
            }
            let (first_row, b_lo, ext) = index_at[si];
            let rows = &part.rows[first_row..];
            step_cells(
                &items[a..b],
                key,
                n_cells * u64::from(step),
                div,
                |it, i, j, k| {
                    let v = val(it);
                    if v == 0.0 {
                        return;
                    }
                    let r = rows[row_of(b_lo, ext, j, k)];
                    let idx = part.index[(r.2 + (i / BX - r.0)) as usize] as usize;
                    values[idx * BLOCK + TileBlocks::offset(i, j, k)] = v;
                },
            );
        }
    }
}

impl TileBlocks {
    /// The tiles of an occupancy (sorted by key) with their probabilities.
    pub fn of_occupancy(grid: &Grid, occ: &Occupancy) -> Self {
        Self::of_occupancy_on(grid, occ, 1)
    }

    /// [`of_occupancy`](Self::of_occupancy) on up to `threads` threads (large occupancies
    /// only; the result is the same).
    pub fn of_occupancy_on(grid: &Grid, occ: &Occupancy, threads: usize) -> Self {
        let items = occ.as_slice();
        let parts = if items.len() < PAR_MIN_TILES { 1 } else { threads };
        Self::build(grid, items, |x| x.0.0, |x| x.1, parts)
    }

    /// The tiles of a zone, each with value 1.
    pub fn of_zone(grid: &Grid, zone: &showguard_shared::occupancy::Zone) -> Self {
        Self::build(grid, zone.as_slice(), |x| x.0, |_| 1.0, 1)
    }

    /// Puts sorted tiles in blocks: the steps are cut into `parts` contiguous parts of
    /// about as many tiles each, each on its own thread; each part lays out its block rows
    /// and numbers its blocks, the values are allocated once for all of them (zeroed, no
    /// growth), and each part writes its values into its own slice. Blocks are numbered in tile order as on
    /// one thread, so the result does not depend on `parts`.
    fn build<T: Sync>(
        grid: &Grid,
        items: &[T],
        key: impl Fn(&T) -> u64 + Sync,
        val: impl Fn(&T) -> f64 + Sync,
        parts: usize,
    ) -> Self {
        let n_cells = grid.n_cells();
        let mut out = Self {
            grid: *grid,
            values: Vec::new(),
            first_step: 0,
            rep: Vec::new(),
            boxes: Vec::new(),
            index_at: Vec::new(),
            rows: Vec::new(),
            index: Vec::new(),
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
        let (Some(&(first, _, _)), Some(&(last, _, _))) = (runs.first(), runs.last()) else {
            return out;
        };
        out.first_step = first;
        let span = (last - first) as usize + 1;
        out.rep = (0..span as u32).collect();
        out.boxes = vec![None; span];
        out.index_at = vec![(0, [0; 3], [0; 2]); span];
        let tiles = Tiles {
            grid,
            items,
            key,
            val,
        };
        let n_parts = parts.clamp(1, runs.len());
        // The parts: runs cut where the tiles before reach the next share. A part never
        // starts at a step that repeats the one before (which shares that step's blocks),
        // so the parts lay out what one thread would.
        let mut cuts = vec![0usize];
        for (r, &(_, a, _)) in runs.iter().enumerate().skip(1) {
            if cuts.len() < n_parts
                && a * n_parts >= items.len() * cuts.len()
                && !tiles.repeats(runs[r - 1], runs[r])
            {
                cuts.push(r);
            }
        }
        cuts.push(runs.len());
        let part_runs: Vec<&[(u32, usize, usize)]> = cuts.windows(2).map(|w| &runs[w[0]..w[1]]).collect();
        // Each part's share of the per-step arrays, from its first step to the next part's.
        let firsts: Vec<usize> = part_runs
            .iter()
            .skip(1)
            .map(|r| (r[0].0 - first) as usize)
            .collect();
        let layout = |runs: &[(u32, usize, usize)],
                      rep: &mut [u32],
                      boxes: &mut [Option<Bounds>],
                      at: &mut [Layout]| {
            let base = (runs[0].0 - first) as usize;
            tiles.lay_out(runs, base, rep, boxes, at)
        };
        let parts: Vec<Part> = {
            let (reps, boxes, ats) = (
                split_at_all(&mut out.rep, &firsts),
                split_at_all(&mut out.boxes, &firsts),
                split_at_all(&mut out.index_at, &firsts),
            );
            let jobs = part_runs.iter().zip(reps).zip(boxes).zip(ats);
            if part_runs.len() == 1 {
                jobs.map(|(((r, rep), bx), at)| layout(r, rep, bx, at)).collect()
            } else {
                crate::par_map(jobs, |(((r, rep), bx), at)| layout(r, rep, bx, at))
            }
        };
        // One allocation for every value; each part fills its own blocks.
        let total: usize = parts.iter().map(|p| p.blocks as usize).sum();
        out.values = vec![0.0; total * BLOCK];
        {
            let mut slices = Vec::with_capacity(parts.len());
            let mut rest = out.values.as_mut_slice();
            for p in &parts {
                let (mine, tail) = rest.split_at_mut(p.blocks as usize * BLOCK);
                slices.push(mine);
                rest = tail;
            }
            let (rep, index_at) = (&out.rep, &out.index_at);
            let fill = |runs: &[(u32, usize, usize)], part: &Part, values: &mut [f64]| {
                tiles.fill(runs, first, rep, index_at, part, values);
            };
            let jobs = part_runs.iter().zip(&parts).zip(slices);
            if part_runs.len() == 1 {
                jobs.for_each(|((r, p), v)| fill(r, p, v));
            } else {
                crate::par_map(jobs, |((r, p), v)| fill(r, p, v));
            }
        }
        // Join the parts: their rows, entries and block numbers follow the parts before.
        let (mut row_off, mut index_off, mut block_off) = (0usize, 0u32, 0u32);
        for (r, p) in part_runs.iter().zip(parts) {
            let lo = (r[0].0 - first) as usize;
            let hi = (r[r.len() - 1].0 - first) as usize;
            for si in lo..=hi {
                if out.rep[si] as usize == si && out.boxes[si].is_some() {
                    out.index_at[si].0 += row_off;
                }
            }
            out.rows.extend(p.rows.iter().map(|&(x, len, off)| {
                if x == u32::MAX {
                    (x, len, off)
                } else {
                    (x, len, off + index_off)
                }
            }));
            out.index.extend(
                p.index
                    .iter()
                    .map(|&b| if b == u32::MAX { b } else { b + block_off }),
            );
            row_off += p.rows.len();
            index_off += p.index.len() as u32;
            block_off += p.blocks;
        }
        out
    }

    /// Index of the block holding cell `(i, j, k)` at `step` in `values`, if stored.
    fn block_of(&self, step: u32, i: u32, j: u32, k: u32) -> Option<u32> {
        let si = step.checked_sub(self.first_step)? as usize;
        let rs = *self.rep.get(si)? as usize;
        self.boxes[rs]?;
        // Checked by block, not by cell: a block cached for one cell serves all of its cells.
        let (first_row, b_lo, ext) = self.index_at[rs];
        let (y, z) = ((j / BY).checked_sub(b_lo[1])?, (k / BZ).checked_sub(b_lo[2])?);
        if y >= ext[0] || z >= ext[1] {
            return None;
        }
        let (x0, len, off) = self.rows[first_row + y as usize + ext[0] as usize * z as usize];
        let x = (i / BX).checked_sub(x0)?;
        if x0 == u32::MAX || x >= len {
            return None;
        }
        let idx = self.index[(off + x) as usize];
        (idx != u32::MAX).then_some(idx)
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
        let key = (u64::from(step) << 40)
            | (u64::from(i / BX) << 26)
            | (u64::from(j / BY) << 12)
            | u64::from(k / BZ);
        if cache.key != key {
            cache.key = key;
            cache.idx = self.block_of(step, i, j, k);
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
        Self::new_on(grid, body, combined, 1)
    }

    /// [`new`](Self::new), its blocks built on up to `threads` threads.
    pub fn new_on(grid: &Grid, body: &Body, combined: &Occupancy, threads: usize) -> Self {
        Self {
            grid: *grid,
            radius: body.radius,
            pr: TileBlocks::of_occupancy_on(grid, combined, threads),
        }
    }

    /// The field's `Pr` per tile, in blocks.
    pub fn blocks(&self) -> &TileBlocks {
        &self.pr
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

    proptest::proptest! {
        /// Every cell of every step reads back what the occupancy holds, whatever the
        /// order of the lookups through one shared cache (steps that repeat the step before
        /// share blocks; blocks straddle the boxes' edges), and the steps cut into parts
        /// built on threads of their own make the same blocks.
        #[test]
        fn blocks_read_back_the_occupancy(
            tiles in proptest::collection::vec((0u32..9, 0u32..10, 0u32..6, 0u32..4, 1u32..=4), 0..80),
            repeat in 0u32..3,
            order in proptest::collection::vec(0usize..10_000, 200),
        ) {
            let grid = Grid::new(
                Stage::new([0.0, 0.0, 0.0], [9.0, 10.0, 6.0]).unwrap(),
                GridSpec::default(),
            )
            .unwrap();
            let mut occ = Occupancy::new();
            for &(i, j, k, step, q) in &tiles {
                let cell = grid.cell_key(showguard_shared::grid::Cell { i, j, k }).unwrap();
                let p = f64::from(q) / 4.0;
                occ.set(grid.tile_key_of(cell, step), p).unwrap();
                // The same cell at later steps with the same value: a repeated step.
                for r in 1..=repeat {
                    occ.set(grid.tile_key_of(cell, 4 + r), p).unwrap();
                }
            }
            let blocks = TileBlocks::of_occupancy(&grid, &occ);
            // Cut into parts built on threads of their own: the same blocks.
            for parts in [2, 3] {
                let split = TileBlocks::build(&grid, occ.as_slice(), |x| x.0.0, |x| x.1, parts);
                proptest::prop_assert_eq!(&split.values, &blocks.values, "{} parts", parts);
                proptest::prop_assert_eq!(&split.index, &blocks.index);
                proptest::prop_assert_eq!(&split.rows, &blocks.rows);
                proptest::prop_assert_eq!(&split.rep, &blocks.rep);
                proptest::prop_assert_eq!(&split.boxes, &blocks.boxes);
                proptest::prop_assert_eq!(&split.index_at, &blocks.index_at);
            }
            let [nx, ny, nz] = grid.dims();
            let all: Vec<(u32, u32, u32, u32)> = (0..8)
                .flat_map(|s| (0..nz).flat_map(move |k| (0..ny).flat_map(move |j| (0..nx).map(move |i| (s, i, j, k)))))
                .collect();
            let mut cache = BlockCache::default();
            let check = |(s, i, j, k): (u32, u32, u32, u32), cache: &mut BlockCache| {
                let t = grid.tile_key_of(grid.cell_key(showguard_shared::grid::Cell { i, j, k }).unwrap(), s);
                (blocks.get(s, i, j, k, cache), occ.get(t))
            };
            for &(s, i, j, k) in &all {
                let (got, want) = check((s, i, j, k), &mut cache);
                proptest::prop_assert_eq!(got, want, "step {} cell ({}, {}, {})", s, i, j, k);
            }
            for &x in &order {
                let (got, want) = check(all[x % all.len()], &mut cache);
                proptest::prop_assert_eq!(got, want);
            }
        }
    }
}
