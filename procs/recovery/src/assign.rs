//! Assignment of hidden drones to vacancies on a cost table.
//!
//! Every (vacancy, hidden drone) pair has a cost: the earliest rendezvous step on the
//! slot's trajectory the drone can reach (see [`crate::transit`]) and the straight-line
//! distance to that rendezvous point, or no cost when the slot cannot be reached.
//!
//! * [`bottleneck`] fills as many vacancies as any assignment can, then minimises the
//!   latest rendezvous (the time until the whole picture is back), then the total travel:
//!   a threshold search over the sorted distinct rendezvous steps, each threshold checked
//!   by a maximum-cardinality matching, then one Kuhn–Munkres run (the `pathfinding`
//!   crate) on the pairs under the threshold with weight `BIG − travel` (forbidden pairs
//!   weigh 0, so filling one more vacancy always beats any saving of travel).
//! * [`greedy`] is the baseline: each vacancy in order takes the nearest free hidden drone
//!   that can reach it.

use pathfinding::kuhn_munkres::kuhn_munkres;
use pathfinding::matrix::Matrix;

/// The cost of one pair: rendezvous step and straight-line travel, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cost {
    /// Rendezvous step.
    pub step: u32,
    /// Distance from the drone to the rendezvous point, m.
    pub travel: f64,
}

/// Costs of every (vacancy, hidden) pair, row-major by vacancy; `None` = unreachable or
/// forbidden.
#[derive(Debug, Clone, PartialEq)]
pub struct CostTable {
    /// Vacancies (rows).
    pub rows: usize,
    /// Hidden drones (columns).
    pub cols: usize,
    /// `rows × cols` costs.
    pub cells: Vec<Option<Cost>>,
}

impl CostTable {
    /// The cost of vacancy `r` and hidden drone `c`.
    pub fn get(&self, r: usize, c: usize) -> Option<Cost> {
        self.cells.get(r * self.cols + c).copied().flatten()
    }

    /// Forbids a pair.
    pub fn forbid(&mut self, r: usize, c: usize) {
        if let Some(x) = self.cells.get_mut(r * self.cols + c) {
            *x = None;
        }
    }
}

/// Weight of an allowed pair before its travel is taken off: larger than the travel of
/// every pair together (travel counts in centimetres, capped at 10 km a pair).
const BIG: i64 = 1 << 40;
const MAX_TRAVEL_CM: i64 = 1_000_000;

/// Maximum-weight matching with `weight(r, c)` (≥ 0); pairs of weight 0 do not count.
/// Returns `(row, col)` pairs of positive weight.
fn matching(t: &CostTable, weight: impl Fn(usize, usize) -> i64) -> Vec<(usize, usize)> {
    if t.rows == 0 || t.cols == 0 {
        return Vec::new();
    }
    // Kuhn–Munkres needs no more rows than columns: transpose when there are more
    // vacancies than hidden drones.
    let transpose = t.rows > t.cols;
    let (n, m) = if transpose {
        (t.cols, t.rows)
    } else {
        (t.rows, t.cols)
    };
    let mut w = Matrix::new(n, m, 0i64);
    for i in 0..n {
        for j in 0..m {
            let (r, c) = if transpose { (j, i) } else { (i, j) };
            w[(i, j)] = weight(r, c);
        }
    }
    let (_, cols) = kuhn_munkres(&w);
    cols.into_iter()
        .enumerate()
        .filter(|&(i, j)| w[(i, j)] > 0)
        .map(|(i, j)| if transpose { (j, i) } else { (i, j) })
        .collect()
}

/// The largest number of vacancies any assignment fills among pairs with
/// `step ≤ threshold`.
fn fill_count(t: &CostTable, threshold: u32) -> usize {
    matching(t, |r, c| {
        i64::from(t.get(r, c).is_some_and(|x| x.step <= threshold))
    })
    .len()
}

/// The bottleneck assignment (see the module docs): `(vacancy row, hidden column)` pairs.
pub fn bottleneck(t: &CostTable) -> Vec<(usize, usize)> {
    let mut steps: Vec<u32> = t.cells.iter().flatten().map(|c| c.step).collect();
    steps.sort_unstable();
    steps.dedup();
    let Some(&max) = steps.last() else {
        return Vec::new();
    };
    let best = fill_count(t, max);
    if best == 0 {
        return Vec::new();
    }
    // Smallest threshold that still fills `best` vacancies (feasibility is monotone).
    let (mut lo, mut hi) = (0usize, steps.len() - 1);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if fill_count(t, steps[mid]) == best {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    let threshold = steps[lo];
    tracing::debug!(filled = best, threshold, "bottleneck threshold");
    matching(t, |r, c| match t.get(r, c) {
        Some(x) if x.step <= threshold => BIG - ((x.travel * 100.0).round() as i64).clamp(0, MAX_TRAVEL_CM),
        _ => 0,
    })
}

/// The greedy baseline: vacancies in row order, each takes the free hidden drone nearest
/// to it (`distance(r, c)`, the drone to the slot at the plan's start) among those that
/// can reach it.
pub fn greedy(t: &CostTable, distance: impl Fn(usize, usize) -> f64) -> Vec<(usize, usize)> {
    let mut free = vec![true; t.cols];
    let mut out = Vec::new();
    for r in 0..t.rows {
        let pick = (0..t.cols)
            .filter(|&c| free[c] && t.get(r, c).is_some())
            .min_by(|&a, &b| distance(r, a).total_cmp(&distance(r, b)));
        if let Some(c) = pick {
            free[c] = false;
            out.push((r, c));
        }
    }
    out
}

/// The latest rendezvous step of an assignment.
pub fn latest(t: &CostTable, pairs: &[(usize, usize)]) -> Option<u32> {
    pairs
        .iter()
        .filter_map(|&(r, c)| t.get(r, c))
        .map(|x| x.step)
        .max()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(rows: usize, cols: usize, f: impl Fn(usize, usize) -> Option<(u32, f64)>) -> CostTable {
        let mut cells = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                cells.push(f(r, c).map(|(step, travel)| Cost { step, travel }));
            }
        }
        CostTable { rows, cols, cells }
    }

    #[test]
    fn bottleneck_beats_greedy_on_the_classic_trap() {
        // Vacancy 0 is next to drone 0 and far from drone 1; vacancy 1 only reachable
        // by drone 0 quickly. Greedy gives drone 0 to vacancy 0 and leaves vacancy 1
        // a slow drone.
        let t = table(2, 2, |r, c| match (r, c) {
            (0, 0) => Some((10, 1.0)),
            (0, 1) => Some((20, 10.0)),
            (1, 0) => Some((12, 5.0)),
            (1, 1) => Some((90, 80.0)),
            _ => None,
        });
        let g = greedy(&t, |r, c| t.get(r, c).map_or(f64::INFINITY, |x| x.travel));
        let b = bottleneck(&t);
        assert_eq!(g, vec![(0, 0), (1, 1)]);
        assert_eq!(latest(&t, &g), Some(90));
        let mut b_sorted = b.clone();
        b_sorted.sort_unstable();
        assert_eq!(b_sorted, vec![(0, 1), (1, 0)]);
        assert_eq!(latest(&t, &b), Some(20));
    }

    #[test]
    fn ties_under_the_threshold_go_to_the_shorter_travel() {
        let t = table(1, 3, |_, c| Some((5, [9.0, 3.0, 4.0][c])));
        assert_eq!(bottleneck(&t), vec![(0, 1)]);
    }

    #[test]
    fn more_vacancies_than_drones_and_unreachable_pairs() {
        let t = table(3, 1, |r, _| (r != 0).then_some((r as u32 * 10, 1.0)));
        let b = bottleneck(&t);
        assert_eq!(b, vec![(1, 0)]);
        let none = table(2, 2, |_, _| None);
        assert!(bottleneck(&none).is_empty());
        assert!(greedy(&none, |_, _| 0.0).is_empty());
    }
}
