//! Occupancy: the probability that a tile is occupied by a falling drone, and the zones and
//! spaces cut from it.
//!
//! * `Pr_v(tile)` is one fallen drone's occupancy (in fusion: C/N over N rollouts).
//! * [`Occupancy::combine`] merges drones: `Pr = 1 − Π_v (1 − Pr_v)`.
//! * [`Occupancy::log_psafe`] of a set of tiles is `Σ ln(1 − Pr)`: the log of the
//!   probability that none of them is hit. It is kept in log space so that a plan over 10⁵
//!   risky tiles stays finite; a tile with `Pr = 1` gives `−∞`.
//!
//! A [`Zone`] is a set of *tiles* (space-time: fall zone, hit zone, safe zone); a [`Space`]
//! is a set of *cells* (space only: parking space). The two have different key types and
//! cannot be mixed up.

use crate::grid::{CellKey, Grid, TileKey};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// A probability outside `[0, 1]` (or NaN).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("occupancy probability {value} for tile {tile:?} is not in [0, 1]")]
pub struct BadProbability {
    /// The tile.
    pub tile: TileKey,
    /// The value given.
    pub value: f64,
}

/// Sparse map tile → probability of occupancy; absent tiles have probability 0.
///
/// Stored as a vector sorted by tile key (by step, then cell): built in one pass by fusion,
/// compact, and read by binary search. [`Occupancy::set`] in increasing key order appends;
/// out of order it inserts (linear in the size).
///
/// Invariant: keys strictly increasing, stored probabilities in `(0, 1]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Occupancy {
    pr: Vec<(TileKey, f64)>,
}

/// Entries given to [`Occupancy::from_sorted`] that break its invariant.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OccupancyError {
    /// A probability outside `(0, 1]`.
    #[error(transparent)]
    Probability(#[from] BadProbability),
    /// Keys not strictly increasing.
    #[error("occupancy tiles are not strictly increasing at tile {0:?}")]
    Unsorted(TileKey),
}

impl Occupancy {
    /// An empty occupancy (every tile safe).
    pub fn new() -> Self {
        Self::default()
    }

    /// An occupancy from entries sorted by strictly increasing key, each in `(0, 1]`
    /// (checked, in one pass).
    pub fn from_sorted(pr: Vec<(TileKey, f64)>) -> Result<Self, OccupancyError> {
        for (i, &(t, p)) in pr.iter().enumerate() {
            if !(p > 0.0 && p <= 1.0) {
                return Err(BadProbability { tile: t, value: p }.into());
            }
            if i > 0 && pr[i - 1].0 >= t {
                return Err(OccupancyError::Unsorted(t));
            }
        }
        Ok(Self { pr })
    }

    /// Sets the probability of a tile; 0 removes it.
    pub fn set(&mut self, tile: TileKey, p: f64) -> Result<(), BadProbability> {
        if !(0.0..=1.0).contains(&p) {
            return Err(BadProbability { tile, value: p });
        }
        if self.pr.last().is_none_or(|&(t, _)| t < tile) {
            if p > 0.0 {
                self.pr.push((tile, p));
            }
            return Ok(());
        }
        match self.pr.binary_search_by_key(&tile, |&(t, _)| t) {
            Ok(i) if p == 0.0 => {
                self.pr.remove(i);
            }
            Ok(i) => self.pr[i].1 = p,
            Err(_) if p == 0.0 => {}
            Err(i) => self.pr.insert(i, (tile, p)),
        }
        Ok(())
    }

    /// Occupancy from hit counts: `Pr(tile) = count / n` (the C/N estimator over `n`
    /// rollouts). Counts above `n` are an error.
    pub fn from_counts(counts: &HashMap<TileKey, u32>, n: u32) -> Result<Self, BadProbability> {
        let mut pr = Vec::with_capacity(counts.len());
        for (&tile, &c) in counts {
            let p = if n == 0 {
                f64::NAN
            } else {
                f64::from(c) / f64::from(n)
            };
            if !(0.0..=1.0).contains(&p) {
                return Err(BadProbability { tile, value: p });
            }
            if p > 0.0 {
                pr.push((tile, p));
            }
        }
        pr.sort_unstable_by_key(|&(t, _)| t);
        Ok(Self { pr })
    }

    /// Probability that `tile` is occupied.
    pub fn get(&self, tile: TileKey) -> f64 {
        self.pr
            .binary_search_by_key(&tile, |&(t, _)| t)
            .map_or(0.0, |i| self.pr[i].1)
    }

    /// Number of tiles with a positive probability.
    pub fn len(&self) -> usize {
        self.pr.len()
    }

    /// Whether every tile is safe.
    pub fn is_empty(&self) -> bool {
        self.pr.is_empty()
    }

    /// The tiles with a positive probability, in key order (by step, then cell).
    pub fn iter(&self) -> impl ExactSizeIterator<Item = (TileKey, f64)> + '_ {
        self.pr.iter().copied()
    }

    /// The entries, sorted by key.
    pub fn as_slice(&self) -> &[(TileKey, f64)] {
        &self.pr
    }

    /// Drops the tiles before `step` (history: no plan from `step` on can meet them).
    pub fn retain_from_step(&mut self, grid: &Grid, step: u32) {
        // Keys are `step · n_cells + cell`: the earlier steps are a prefix.
        let cut = self.pr.partition_point(|(t, _)| grid.split_tile_key(*t).1 < step);
        self.pr.drain(..cut);
    }

    /// Combines independent occupancies: `Pr = 1 − Π (1 − Pr_v)`.
    ///
    /// The sorted runs are merged pairwise (a tree of merges, about `log2 V` passes over
    /// the tiles for `V` parts), each common tile as `1 − (1 − a)(1 − b)`, straight from the
    /// parts (no copy of them first). A certain tile stays certain (`1 − 0·x = 1`), and the
    /// probabilities a fusion stores (`C/N` of at most 65 535 rollouts) lose nothing worth
    /// a log-space sum.
    pub fn combine<'a>(parts: impl IntoIterator<Item = &'a Occupancy>) -> Occupancy {
        let parts: Vec<&[(TileKey, f64)]> = parts
            .into_iter()
            .map(|o| o.pr.as_slice())
            .filter(|p| !p.is_empty())
            .collect();
        // First level: from the parts themselves.
        let merged = |a: &[(TileKey, f64)], b: &[(TileKey, f64)]| {
            let mut out = Vec::new();
            merge_pr(a, b, &mut out);
            out
        };
        let mut runs: Vec<Vec<(TileKey, f64)>> = parts
            .chunks(2)
            .map(|pair| match pair {
                [a, b] => merged(a, b),
                _ => pair[0].to_vec(),
            })
            .collect();
        while runs.len() > 1 {
            let mut next = Vec::with_capacity(runs.len().div_ceil(2));
            let mut it = runs.into_iter();
            while let Some(a) = it.next() {
                match it.next() {
                    Some(b) => next.push(merged(&a, &b)),
                    None => next.push(a),
                }
            }
            runs = next;
        }
        Occupancy {
            pr: runs.pop().unwrap_or_default(),
        }
    }

    /// `ln Psafe(tiles) = Σ ln(1 − Pr(tile))`; tiles are counted as often as given.
    pub fn log_psafe(&self, tiles: impl IntoIterator<Item = TileKey>) -> f64 {
        tiles.into_iter().map(|t| (-self.get(t)).ln_1p()).sum()
    }

    /// `Psafe(tiles) = Π (1 − Pr(tile))`; underflows to 0 for very risky sets, where
    /// [`Occupancy::log_psafe`] is still exact.
    pub fn psafe(&self, tiles: impl IntoIterator<Item = TileKey>) -> f64 {
        self.log_psafe(tiles).exp()
    }

    /// The zone of tiles whose probability exceeds `threshold`.
    pub fn zone_above(&self, threshold: f64) -> Zone {
        Zone {
            tiles: self
                .pr
                .iter()
                .filter(|&&(_, p)| p > threshold)
                .map(|&(t, _)| t)
                .collect(),
        }
    }

    /// The last step with a positive probability, if any.
    pub fn last_step(&self, grid: &Grid) -> Option<u32> {
        self.pr.last().map(|&(t, _)| grid.split_tile_key(t).1)
    }
}

/// Merges two key-sorted runs of `(key, Pr)` of independent drones into `out` (cleared
/// first): `1 − (1 − a)(1 − b)` on common keys, as `a + b (1 − a)` (positive when `a` is,
/// however small) and exactly 1 when either is certain. Keys are tiles, or the cells of
/// one step.
pub fn merge_pr<K: Ord + Copy>(a: &[(K, f64)], b: &[(K, f64)], out: &mut Vec<(K, f64)>) {
    out.clear();
    out.reserve(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].0.cmp(&b[j].0) {
            std::cmp::Ordering::Less => {
                out.push(a[i]);
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                out.push(b[j]);
                j += 1;
            }
            std::cmp::Ordering::Equal => {
                let (p, q) = (a[i].1, b[j].1);
                let pr = if p >= 1.0 || q >= 1.0 {
                    1.0
                } else {
                    (p + q * (1.0 - p)).min(1.0)
                };
                out.push((a[i].0, pr));
                i += 1;
                j += 1;
            }
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
}

/// Sorts and deduplicates, skipping the sort when already strictly increasing.
fn sorted_set<T: Ord + Copy>(mut v: Vec<T>) -> Vec<T> {
    if !v.windows(2).all(|w| w[0] < w[1]) {
        v.sort_unstable();
        v.dedup();
    }
    v
}

/// Inserts into a sorted set (appends when larger than every element); true if new.
fn sorted_insert<T: Ord + Copy>(v: &mut Vec<T>, x: T) -> bool {
    if v.last().is_none_or(|&l| l < x) {
        v.push(x);
        return true;
    }
    match v.binary_search(&x) {
        Ok(_) => false,
        Err(i) => {
            v.insert(i, x);
            true
        }
    }
}

/// A set of tiles: a region of space-time (fall zone, hit zone, safe zone).
///
/// Stored as a sorted vector (binary search; appends in key order are O(1)).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Zone {
    tiles: Vec<TileKey>,
}

impl FromIterator<TileKey> for Zone {
    fn from_iter<I: IntoIterator<Item = TileKey>>(iter: I) -> Self {
        Self {
            tiles: sorted_set(iter.into_iter().collect()),
        }
    }
}

impl Zone {
    /// An empty zone.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a tile; true if it was new.
    pub fn insert(&mut self, tile: TileKey) -> bool {
        sorted_insert(&mut self.tiles, tile)
    }

    /// Whether the zone holds `tile`.
    pub fn contains(&self, tile: TileKey) -> bool {
        self.tiles.binary_search(&tile).is_ok()
    }

    /// Number of tiles.
    pub fn len(&self) -> usize {
        self.tiles.len()
    }

    /// Whether the zone is empty.
    pub fn is_empty(&self) -> bool {
        self.tiles.is_empty()
    }

    /// The tiles in key order (by step, then cell).
    pub fn iter(&self) -> impl ExactSizeIterator<Item = TileKey> + '_ {
        self.tiles.iter().copied()
    }

    /// The tiles, sorted.
    pub fn as_slice(&self) -> &[TileKey] {
        &self.tiles
    }

    /// Adds every tile of `other`.
    pub fn union_with(&mut self, other: &Zone) {
        let mut all = std::mem::take(&mut self.tiles);
        all.extend_from_slice(&other.tiles);
        self.tiles = sorted_set(all);
    }

    /// The cells the zone touches at any step (its projection onto space).
    pub fn cells(&self, grid: &Grid) -> Space {
        Space::from_unsorted(self.tiles.iter().map(|&t| grid.split_tile_key(t).0.0).collect())
    }

    /// The cells of the zone at one step.
    pub fn cells_at(&self, grid: &Grid, step: u32) -> Space {
        let lo = grid.tile_key_of(CellKey(0), step);
        let a = self.tiles.partition_point(|&t| t < lo);
        let b = if step == u32::MAX {
            self.tiles.len()
        } else {
            let hi = grid.tile_key_of(CellKey(0), step + 1);
            self.tiles.partition_point(|&t| t < hi)
        };
        // Keys of one step are sorted by cell.
        Space {
            cells: self.tiles[a..b]
                .iter()
                .map(|&t| grid.split_tile_key(t).0)
                .collect(),
        }
    }
}

/// A set of cells: a region of space, valid at all times it is used for (parking space).
///
/// Stored as a sorted vector (binary search; appends in key order are O(1)).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Space {
    cells: Vec<CellKey>,
}

impl FromIterator<CellKey> for Space {
    fn from_iter<I: IntoIterator<Item = CellKey>>(iter: I) -> Self {
        Self {
            cells: sorted_set(iter.into_iter().collect()),
        }
    }
}

impl Space {
    /// An empty space.
    pub fn new() -> Self {
        Self::default()
    }

    /// The set of `cells` (keys with repeats, in any order): through a bitset over the
    /// keys' range when it is small enough (no sort), else a sort.
    pub fn from_unsorted(cells: Vec<u32>) -> Self {
        let (Some(&lo), Some(&hi)) = (cells.iter().min(), cells.iter().max()) else {
            return Space::new();
        };
        let span = (hi - lo) as usize + 1;
        if span > 1 << 28 {
            return Space::from_iter(cells.into_iter().map(CellKey));
        }
        let mut bits = vec![0u64; span.div_ceil(64)];
        for &c in &cells {
            let x = (c - lo) as usize;
            bits[x / 64] |= 1 << (x % 64);
        }
        let mut out = Vec::new();
        for (w, &word) in bits.iter().enumerate() {
            let mut m = word;
            while m != 0 {
                let b = m.trailing_zeros() as usize;
                out.push(CellKey(lo + (w * 64 + b) as u32));
                m &= m - 1;
            }
        }
        // Increasing by construction.
        Space { cells: out }
    }

    /// Adds a cell; true if it was new.
    pub fn insert(&mut self, cell: CellKey) -> bool {
        sorted_insert(&mut self.cells, cell)
    }

    /// Removes a cell; true if it was there.
    pub fn remove(&mut self, cell: CellKey) -> bool {
        match self.cells.binary_search(&cell) {
            Ok(i) => {
                self.cells.remove(i);
                true
            }
            Err(_) => false,
        }
    }

    /// Whether the space holds `cell`.
    pub fn contains(&self, cell: CellKey) -> bool {
        self.cells.binary_search(&cell).is_ok()
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether the space is empty.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The cells in key order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = CellKey> + '_ {
        self.cells.iter().copied()
    }

    /// The cells, sorted.
    pub fn as_slice(&self) -> &[CellKey] {
        &self.cells
    }

    /// The zone made of these cells at every step in `steps`.
    pub fn over_steps(&self, grid: &Grid, steps: std::ops::RangeInclusive<u32>) -> Zone {
        // Step-major, and each step's cells in key order: already sorted.
        Zone {
            tiles: steps
                .flat_map(|s| self.cells.iter().map(move |&c| grid.tile_key_of(c, s)))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        /// The bitset path and the sorting path give the same set as a plain sort.
        #[test]
        fn from_unsorted_is_the_set_of_its_keys(
            keys in proptest::collection::vec(0u32..5_000, 0..300),
            far in proptest::option::of(1u32 << 29..u32::MAX),
        ) {
            let mut keys = keys;
            keys.extend(far);
            let mut want: Vec<u32> = keys.clone();
            want.sort_unstable();
            want.dedup();
            let got: Vec<u32> = Space::from_unsorted(keys).iter().map(|c| c.0).collect();
            proptest::prop_assert_eq!(got, want);
        }
    }

    #[test]
    fn bad_probability_is_rejected() {
        let mut o = Occupancy::new();
        assert!(o.set(TileKey(1), 1.5).is_err());
        assert!(o.set(TileKey(1), f64::NAN).is_err());
        o.set(TileKey(1), 0.5).unwrap();
        o.set(TileKey(1), 0.0).unwrap();
        assert!(o.is_empty());
    }

    #[test]
    fn certain_tile_makes_psafe_zero() {
        let mut o = Occupancy::new();
        o.set(TileKey(7), 1.0).unwrap();
        assert_eq!(o.log_psafe([TileKey(7)]), f64::NEG_INFINITY);
        assert_eq!(o.psafe([TileKey(7), TileKey(8)]), 0.0);
        let c = Occupancy::combine([&o, &Occupancy::new()]);
        assert_eq!(c.get(TileKey(7)), 1.0);
    }

    /// Combining keeps a tiny probability positive and a certain tile exactly certain.
    #[test]
    fn combine_keeps_tiny_probabilities_and_certainty() {
        let of = |tiles: &[(u64, f64)]| {
            let mut o = Occupancy::new();
            for &(t, p) in tiles {
                o.set(TileKey(t), p).unwrap();
            }
            o
        };
        let a = of(&[(1, 1e-300), (2, 1.0), (3, 0.3)]);
        let b = of(&[(1, 1e-300), (2, 0.7), (3, 1.0), (4, 0.25)]);
        let c = Occupancy::combine([&a, &b, &Occupancy::new()]);
        assert!(c.get(TileKey(1)) > 0.0);
        assert_eq!(c.get(TileKey(2)), 1.0);
        assert_eq!(c.get(TileKey(3)), 1.0);
        assert_eq!(c.get(TileKey(4)), 0.25);
        assert_eq!(c.len(), 4);
        assert!(Occupancy::combine([]).is_empty());
    }

    /// Many large parts of very different sizes (one empty), overlapping: every tile as
    /// the formula over the parts holding it, the keys sorted, certain tiles certain.
    #[test]
    fn combine_of_large_parts_matches_the_formula() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let parts: Vec<Occupancy> = [30_000usize, 0, 9_000, 1, 50_000, 4_097, 12_345]
            .iter()
            .map(|&n| {
                let mut keys: Vec<u64> = (0..n).map(|_| rng.random_range(0..200_000u64)).collect();
                keys.sort_unstable();
                keys.dedup();
                let pr = keys
                    .into_iter()
                    .map(|k| {
                        (
                            TileKey(k),
                            if k % 97 == 0 {
                                1.0
                            } else {
                                rng.random_range(0.001..1.0)
                            },
                        )
                    })
                    .collect();
                Occupancy::from_sorted(pr).unwrap()
            })
            .collect();
        let c = Occupancy::combine(&parts);
        let mut want: std::collections::BTreeMap<u64, f64> = std::collections::BTreeMap::new();
        for part in &parts {
            for (t, p) in part.iter() {
                let q = want.entry(t.0).or_insert(0.0);
                *q = 1.0 - (1.0 - *q) * (1.0 - p);
            }
        }
        assert_eq!(c.len(), want.len());
        for ((t, p), (k, q)) in c.iter().zip(&want) {
            assert_eq!(t.0, *k);
            assert!((p - q).abs() < 1e-12, "tile {k}: {p} against {q}");
            if k % 97 == 0 {
                assert_eq!(p, 1.0);
            }
        }
    }

    #[test]
    fn set_out_of_order_keeps_the_set_sorted() {
        let mut o = Occupancy::new();
        for (t, p) in [(5, 0.5), (2, 0.25), (9, 1.0), (2, 0.0), (7, 0.125)] {
            o.set(TileKey(t), p).unwrap();
        }
        let keys: Vec<u64> = o.iter().map(|(t, _)| t.0).collect();
        assert_eq!(keys, [5, 7, 9]);
        assert_eq!(o.get(TileKey(7)), 0.125);
        assert_eq!(o.get(TileKey(2)), 0.0);
        assert!(Occupancy::from_sorted(vec![(TileKey(3), 0.5), (TileKey(3), 0.5)]).is_err());
        assert!(Occupancy::from_sorted(vec![(TileKey(3), 0.0)]).is_err());
        let mut z: Zone = [TileKey(4), TileKey(1), TileKey(4)].into_iter().collect();
        assert_eq!(z.len(), 2);
        assert!(z.insert(TileKey(2)) && !z.insert(TileKey(2)));
        assert_eq!(z.iter().map(|t| t.0).collect::<Vec<_>>(), [1, 2, 4]);
        let mut s: Space = [CellKey(8), CellKey(3)].into_iter().collect();
        assert!(s.remove(CellKey(8)) && !s.contains(CellKey(8)) && s.contains(CellKey(3)));
    }

    #[test]
    fn counts_become_c_over_n() {
        let counts = HashMap::from([(TileKey(3), 16u32), (TileKey(4), 64)]);
        let o = Occupancy::from_counts(&counts, 64).unwrap();
        assert_eq!(o.get(TileKey(3)), 0.25);
        assert_eq!(o.get(TileKey(4)), 1.0);
        assert!(Occupancy::from_counts(&counts, 10).is_err());
        assert!(Occupancy::from_counts(&counts, 0).is_err());
    }
}
