//! Assignment of hidden drones to vacancies on a cost table.
//!
//! Every (vacancy, hidden drone) pair has a cost: the earliest rendezvous step on the
//! slot's trajectory the drone can reach (see [`crate::transit`]) and the straight-line
//! distance to that rendezvous point, or no cost when the slot cannot be reached.
//!
//! * [`bottleneck`] fills as many vacancies as any assignment can, then minimises the
//!   latest rendezvous (the time until the whole picture is back), then the total travel:
//!   a threshold search over the sorted distinct rendezvous steps, each threshold checked
//!   by a maximum-cardinality matching (augmenting paths), then one Kuhn–Munkres run (the
//!   `pathfinding` crate) on the pairs under the threshold with weight `BIG − travel`
//!   (forbidden pairs weigh 0, so filling one more vacancy always beats any saving of
//!   travel), on the rows and columns that still have a pair.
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
/// Returns `(row, col)` pairs of positive weight. Only the rows and columns with a pair
/// of positive weight go into the Kuhn–Munkres matrix (after a merge round most of the
/// table is taken or forbidden).
fn matching(t: &CostTable, weight: impl Fn(usize, usize) -> i64) -> Vec<(usize, usize)> {
    let mut w_all = vec![0i64; t.rows * t.cols];
    for r in 0..t.rows {
        for c in 0..t.cols {
            w_all[r * t.cols + c] = weight(r, c);
        }
    }
    let live_rows: Vec<usize> = (0..t.rows)
        .filter(|&r| w_all[r * t.cols..(r + 1) * t.cols].iter().any(|&x| x > 0))
        .collect();
    let live_cols: Vec<usize> = (0..t.cols)
        .filter(|&c| live_rows.iter().any(|&r| w_all[r * t.cols + c] > 0))
        .collect();
    if live_rows.is_empty() || live_cols.is_empty() {
        return Vec::new();
    }
    // Kuhn–Munkres needs no more rows than columns: transpose when there are more
    // vacancies than hidden drones.
    let transpose = live_rows.len() > live_cols.len();
    let (n, m) = if transpose {
        (live_cols.len(), live_rows.len())
    } else {
        (live_rows.len(), live_cols.len())
    };
    let mut w = Matrix::new(n, m, 0i64);
    for i in 0..n {
        for j in 0..m {
            let (r, c) = if transpose {
                (live_rows[j], live_cols[i])
            } else {
                (live_rows[i], live_cols[j])
            };
            w[(i, j)] = w_all[r * t.cols + c];
        }
    }
    let (_, cols) = kuhn_munkres(&w);
    cols.into_iter()
        .enumerate()
        .filter(|&(i, j)| w[(i, j)] > 0)
        .map(|(i, j)| {
            if transpose {
                (live_rows[j], live_cols[i])
            } else {
                (live_rows[i], live_cols[j])
            }
        })
        .collect()
}

/// Every vacancy's reachable hidden drones, sooner rendezvous first: the pairs with
/// `step ≤ threshold` are a prefix of each row.
fn by_step(t: &CostTable) -> Vec<Vec<(u32, usize)>> {
    (0..t.rows)
        .map(|r| {
            let mut row: Vec<(u32, usize)> = (0..t.cols)
                .filter_map(|c| t.get(r, c).map(|x| (x.step, c)))
                .collect();
            row.sort_unstable();
            row
        })
        .collect()
}

/// The largest number of vacancies any assignment fills among pairs with
/// `step ≤ threshold`: a maximum-cardinality bipartite matching by augmenting paths
/// (Kuhn 1955), O(rows · pairs), where a Kuhn–Munkres run on the 0/1 weights is
/// O(rows² · cols).
fn fill_count(rows: &[Vec<(u32, usize)>], cols: usize, threshold: u32) -> usize {
    let allowed = |r: usize| {
        let row = &rows[r];
        &row[..row.partition_point(|&(s, _)| s <= threshold)]
    };
    // Column → the row matched to it; per row, the root of the last search that visited it.
    let mut owner: Vec<Option<usize>> = vec![None; cols];
    let mut seen = vec![usize::MAX; rows.len()];
    let mut filled = 0;
    for root in 0..rows.len() {
        // Depth-first search for an augmenting path from `root`, on an explicit stack
        // of (row, next pair to try) so that no row count can overflow the thread's stack.
        let mut stack: Vec<(usize, usize)> = vec![(root, 0)];
        seen[root] = root;
        let mut found = false;
        while let Some(&mut (r, ref mut next)) = stack.last_mut() {
            let pairs = allowed(r);
            let Some(&(_, c)) = pairs.get(*next) else {
                stack.pop();
                continue;
            };
            *next += 1;
            match owner[c] {
                None => {
                    found = true;
                    break;
                }
                Some(o) if seen[o] != root => {
                    seen[o] = root;
                    stack.push((o, 0));
                }
                Some(_) => {}
            }
        }
        // Flip the path: every row on the stack takes the column it tried last (the top
        // row the free one, each row below the one its child held).
        if !found {
            continue;
        }
        for &(r, next) in &stack {
            owner[allowed(r)[next - 1].1] = Some(r);
        }
        filled += 1;
    }
    filled
}

/// The bottleneck assignment (see the module docs): `(vacancy row, hidden column)` pairs.
pub fn bottleneck(t: &CostTable) -> Vec<(usize, usize)> {
    let mut steps: Vec<u32> = t.cells.iter().flatten().map(|c| c.step).collect();
    steps.sort_unstable();
    steps.dedup();
    let Some(&max) = steps.last() else {
        return Vec::new();
    };
    let rows = by_step(t);
    let best = fill_count(&rows, t.cols, max);
    if best == 0 {
        return Vec::new();
    }
    // Smallest threshold that still fills `best` vacancies (feasibility is monotone).
    let (mut lo, mut hi) = (0usize, steps.len() - 1);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if fill_count(&rows, t.cols, steps[mid]) == best {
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

    proptest::proptest! {
        #[test]
        fn augmenting_paths_fill_as_many_as_kuhn_munkres(
            rows in 1usize..12,
            cols in 1usize..12,
            cells in proptest::collection::vec(proptest::option::weighted(0.4, 0u32..20), 144),
            threshold in 0u32..20,
        ) {
            let t = table(rows, cols, |r, c| cells[r * 12 + c].map(|s| (s, 1.0)));
            let by_kuhn_munkres = matching(&t, |r, c| {
                i64::from(t.get(r, c).is_some_and(|x| x.step <= threshold))
            })
            .len();
            proptest::prop_assert_eq!(fill_count(&by_step(&t), cols, threshold), by_kuhn_munkres);
            // The bottleneck fills as many as any assignment, all pairs its own.
            let b = bottleneck(&t);
            proptest::prop_assert_eq!(b.len(), fill_count(&by_step(&t), cols, u32::MAX));
            let mut seen_r = std::collections::HashSet::new();
            let mut seen_c = std::collections::HashSet::new();
            for &(r, c) in &b {
                proptest::prop_assert!(t.get(r, c).is_some() && seen_r.insert(r) && seen_c.insert(c));
            }
        }
    }
}
