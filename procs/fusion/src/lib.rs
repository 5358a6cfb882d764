//! Occupancy fusion stage.
//!
//! Turns the predictor's rollouts into the space-time occupancy of the stage:
//!
//! * per fallen drone `v`, `Pr_v(tile) = C / N`, where `C` counts the rollouts whose swept
//!   footprint covers the tile (a tile counts once per rollout) and `N` is the number of
//!   rollouts; this drone's tiles with `Pr_v > 0` are its **fall zone**;
//! * the combined `Pr = 1 − Π_v (1 − Pr_v)` (`showguard_shared::occupancy`);
//! * the **hit zone**: tiles with combined `Pr` above a threshold (default 0: any risk);
//! * **`t_end`**: the last step with `Pr > 0`;
//! * the **safe zone** is every other tile (kept implicit: it is the complement);
//! * the **parking space**: cells inside the stage and the altitude band that no hit-zone
//!   tile touches at any step from `t0` to `t_end`.
//!
//! A rollout that leaves the stage is cut where it leaves: the stage box bounds the risk
//! ShowGuard manages. A rollout that comes down is cut where it touches the ground: a
//! drone on the ground threatens no one, so `t_end` is when the last fallen drone is
//! predicted down or gone.
//!
//! Optional inputs and outputs (issue item 1): [`fuse_with`] takes each fallen drone's
//! assigned show path ([`AssignedPath`]), whose tiles from its incident window's first step
//! up to `t0` count at `Pr_v = 1`; [`Fusion::ensure_parking`] checks that the parking space
//! holds the movers at the required spacing and, when it does not, admits the least-risk
//! blocked cells and flags it ([`ParkingFallback`]).
//!
//! Cost: per drone and step the active rollouts' swept cells are counted from a sorted
//! delta of the rollouts that moved (rollouts at rest cost nothing), or afresh from every
//! rollout's cells when most of them moved (a fall: fewer keys to sort than the delta's
//! old and new cells); the drones' runs are merged per step, and a step that repeats the
//! one before is copied.

use nalgebra::Point3;
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, capsule_cells};
use showguard_shared::grid::{CellKey, Grid, TileKey};
use showguard_shared::occupancy::{Occupancy, Space, Zone, merge_pr};

pub mod stage;

/// Knobs of the fusion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionParams {
    /// Tiles with combined `Pr` above this belong to the hit zone.
    pub hit_threshold: f64,
    /// Altitude band of the parking space, metres.
    pub parking_band: [f64; 2],
    /// Added to the body radius of the rollouts' footprints, metres (the assigned path's
    /// footprint keeps the body's): see [`fall_occupancy_with_margin`].
    pub rollout_margin: f64,
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            hit_threshold: 0.0,
            parking_band: [20.0, 120.0],
            rollout_margin: 0.0,
        }
    }
}

/// One fallen drone's rollouts: `paths[r][k]` is the position at step `start_step + k`.
#[derive(Debug, Clone, Copy)]
pub struct DroneRollouts<'a> {
    /// The drone.
    pub drone: u32,
    /// Step of the first point.
    pub start_step: u32,
    /// The rollouts.
    pub paths: &'a [Vec<Point3<f64>>],
}

/// Errors of fusion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// A drone without rollouts.
    #[error("fallen drone {0} has no rollouts")]
    NoRollouts(u32),
    /// A worker thread panicked.
    #[error("a fusion worker thread failed")]
    Worker,
    /// More rollouts than the counts can hold.
    #[error("fallen drone {drone}: {rollouts} rollouts, at most 65535 are supported")]
    TooManyRollouts {
        /// The drone.
        drone: u32,
        /// Rollouts given.
        rollouts: usize,
    },
    /// A rollout whose steps run past the largest step number.
    #[error("fallen drone {drone}: rollout {rollout} runs past the last representable step")]
    StepOverflow {
        /// The drone.
        drone: u32,
        /// The rollout index.
        rollout: usize,
    },
}

/// The parking space: cells of the altitude band no hit-zone tile touches between `t0`
/// and `t_end`. Stored as the band plus the blocked cells, since the free cells are most of
/// the stage; a bitset over the blocked cells' key range answers [`ParkingSpace::contains`]
/// in constant time.
#[derive(Debug, Clone, PartialEq)]
pub struct ParkingSpace {
    k_lo: u32,
    k_hi: u32,
    blocked: Space,
    /// First key of the bitset.
    bits_lo: u32,
    /// One bit per key from `bits_lo`: blocked.
    bits: Vec<u64>,
    /// Set when the space was widened with least-risk cells ([`Fusion::ensure_parking`]).
    fallback: Option<ParkingFallback>,
}

/// The parking space could not hold the movers at the required spacing, so the blocked
/// cells of least risk were admitted as parking (issue item 1: "pick the least-risk cells
/// and say so in the output").
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ParkingFallback {
    /// Drones the parking space had to hold.
    pub needed: usize,
    /// Parking slots at the spacing before the fallback.
    pub capacity_before: usize,
    /// Parking slots at the spacing after it (counted up to `needed`).
    pub capacity_after: usize,
    /// Cells admitted.
    pub admitted_cells: usize,
    /// The largest `max Pr` (over `t0..=t_end`) of an admitted cell.
    pub max_admitted_pr: f64,
}

impl ParkingSpace {
    /// The parking space of cell layers `k_lo..=k_hi` minus the `blocked` cells.
    pub fn new(k_lo: u32, k_hi: u32, blocked: Space) -> Self {
        let cells = blocked.as_slice();
        let (bits_lo, bits) = match (cells.first(), cells.last()) {
            (Some(lo), Some(hi)) => {
                let mut bits = vec![0u64; ((hi.0 - lo.0) as usize + 1).div_ceil(64)];
                for c in cells {
                    let x = (c.0 - lo.0) as usize;
                    bits[x / 64] |= 1 << (x % 64);
                }
                (lo.0, bits)
            }
            _ => (0, Vec::new()),
        };
        Self {
            k_lo,
            k_hi,
            blocked,
            bits_lo,
            bits,
            fallback: None,
        }
    }

    /// Whether the space was widened with least-risk cells, and by how much.
    pub fn fallback(&self) -> Option<&ParkingFallback> {
        self.fallback.as_ref()
    }

    /// Parking slots at `spacing`: points of a cubic lattice of that pitch (in whole cells,
    /// at cell centres) where a body lies wholly in the space. A lower bound of how many
    /// drones can park keeping the spacing.
    pub fn capacity(&self, grid: &Grid, body: &Body, spacing: f64) -> usize {
        self.capacity_up_to(grid, body, spacing, usize::MAX)
    }

    /// [`ParkingSpace::capacity`], counting no further than `cap`.
    pub fn capacity_up_to(&self, grid: &Grid, body: &Body, spacing: f64, cap: usize) -> usize {
        let e = grid.spec().cell;
        let pitch = ((spacing / e).ceil() as u32).max(1);
        let [nx, ny, nz] = grid.dims();
        let mut cells = Vec::new();
        let mut n = 0;
        for k in (self.k_lo..=self.k_hi.min(nz.saturating_sub(1))).step_by(pitch as usize) {
            for j in (0..ny).step_by(pitch as usize) {
                for i in (0..nx).step_by(pitch as usize) {
                    let c = grid.cell_center(showguard_shared::grid::Cell { i, j, k });
                    if !grid.stage().contains(&c) {
                        continue;
                    }
                    cells.clear();
                    showguard_shared::footprint::sphere_cells(grid, &c, body.radius, &mut cells);
                    if !cells.is_empty() && cells.iter().all(|&x| self.contains(grid, x)) {
                        n += 1;
                        if n >= cap {
                            return n;
                        }
                    }
                }
            }
        }
        n
    }

    /// Whether `cell` is a parking cell.
    pub fn contains(&self, grid: &Grid, cell: CellKey) -> bool {
        let [nx, ny, _] = grid.dims();
        let k = cell.0 / (nx * ny);
        k >= self.k_lo && k <= self.k_hi && !self.is_blocked(cell)
    }

    /// Whether `cell` is one of the blocked cells.
    pub fn is_blocked(&self, cell: CellKey) -> bool {
        let Some(x) = cell.0.checked_sub(self.bits_lo) else {
            return false;
        };
        let x = x as usize;
        self.bits.get(x / 64).is_some_and(|w| w & (1 << (x % 64)) != 0)
    }

    /// The cells of the band that are not parking cells.
    pub fn blocked(&self) -> &Space {
        &self.blocked
    }

    /// Lowest and highest cell layer (k index) of the band.
    pub fn band(&self) -> (u32, u32) {
        (self.k_lo, self.k_hi)
    }
}

/// Everything fusion derives for one incident.
#[derive(Debug, Clone, PartialEq)]
pub struct Fusion {
    /// Step of the incident (the first rollout step).
    pub t0: u32,
    /// Last step with `Pr > 0` (`t0` when nothing is at risk).
    pub t_end: u32,
    /// Combined occupancy.
    pub combined: Occupancy,
    /// Tiles above the hit threshold.
    pub hit_zone: Zone,
    /// Where drones may park.
    pub parking: ParkingSpace,
}

impl Fusion {
    /// The parking space, widened when it cannot hold `needed` drones at `spacing`
    /// ([`ParkingSpace::capacity`]): the blocked cells of the band are admitted in order of
    /// their largest `Pr` over `t0..=t_end` (least risk first), in growing batches, until
    /// the capacity suffices or every blocked cell is admitted. `None` when the space
    /// suffices as it is; the widened space carries its [`ParkingFallback`].
    pub fn ensure_parking(
        &self,
        grid: &Grid,
        body: &Body,
        needed: usize,
        spacing: f64,
    ) -> Option<ParkingSpace> {
        let before = self.parking.capacity_up_to(grid, body, spacing, needed);
        if before >= needed {
            return None;
        }
        let n_cells = grid.n_cells();
        let [nx, ny, _] = grid.dims();
        let (k_lo, k_hi) = self.parking.band();
        let from = grid.tile_key_of(CellKey(0), self.t0);
        let to = grid.tile_key_of(CellKey(0), self.t_end.saturating_add(1));
        let mut max_pr: std::collections::HashMap<u32, f64> = std::collections::HashMap::new();
        for (t, p) in self.combined.iter() {
            if t < from || t >= to {
                continue;
            }
            let c = (t.0 % n_cells) as u32;
            let k = c / (nx * ny);
            if k < k_lo || k > k_hi {
                continue;
            }
            let m = max_pr.entry(c).or_insert(0.0);
            *m = m.max(p);
        }
        let mut order: Vec<(f64, u32)> = self
            .parking
            .blocked()
            .iter()
            .filter(|c| {
                let k = c.0 / (nx * ny);
                k >= k_lo && k <= k_hi
            })
            .map(|c| (max_pr.get(&c.0).copied().unwrap_or(0.0), c.0))
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let pitch = (spacing / grid.spec().cell).ceil().max(1.0) as usize;
        let mut take = ((needed - before) * pitch * pitch * pitch)
            .max(1)
            .min(order.len());
        loop {
            let mut admitted: Vec<u32> = order[..take].iter().map(|x| x.1).collect();
            admitted.sort_unstable();
            let blocked: Space = self
                .parking
                .blocked()
                .iter()
                .filter(|c| admitted.binary_search(&c.0).is_err())
                .collect();
            let mut space = ParkingSpace::new(k_lo, k_hi, blocked);
            let after = space.capacity_up_to(grid, body, spacing, needed);
            if after >= needed || take == order.len() {
                let max_admitted_pr = order[..take].iter().map(|x| x.0).fold(0.0, f64::max);
                tracing::warn!(
                    needed,
                    capacity = before,
                    admitted = take,
                    max_admitted_pr,
                    "parking space too small at the required spacing: least-risk cells admitted"
                );
                space.fallback = Some(ParkingFallback {
                    needed,
                    capacity_before: before,
                    capacity_after: after,
                    admitted_cells: take,
                    max_admitted_pr,
                });
                return Some(space);
            }
            take = (take * 2).min(order.len());
        }
    }
}

/// A fallen drone's assigned (show) trajectory, whose footprint from `from_step` up to
/// `t0` counts at `Pr_v = 1` in its occupancy: the drone was there (or about to be) when it
/// failed (issue item 1, "the tiles of its assigned trajectory up to t0 at Pr = 1").
/// `from_step` is the first step of the drone's incident window.
#[derive(Debug, Clone, Copy)]
pub struct AssignedPath<'a> {
    /// The fallen drone (as in [`DroneRollouts::drone`]).
    pub drone: u32,
    /// Its show trajectory.
    pub trajectory: &'a Trajectory,
    /// First step of its incident window.
    pub from_step: u32,
}

/// One fallen drone's counts: per step from `first_step` on, a run of `(cell, count)`
/// sorted by cell in `cells`. A step whose rollouts all sweep what they swept the step
/// before (at rest on the ground, typically most of the horizon) shares that step's run.
#[derive(Debug, Clone)]
struct DroneCounts {
    n: u32,
    first_step: u32,
    /// Per step: the range of `cells`.
    ranges: Vec<(u32, u32)>,
    cells: Vec<(u32, u16)>,
}

impl DroneCounts {
    /// The run of `step` (empty outside the drone's steps).
    fn at(&self, step: u32) -> (u32, u32) {
        step.checked_sub(self.first_step)
            .and_then(|i| self.ranges.get(i as usize).copied())
            .unwrap_or((0, 0))
    }

    fn run(&self, range: (u32, u32)) -> &[(u32, u16)] {
        &self.cells[range.0 as usize..range.1 as usize]
    }

    /// `Pr_v = C/N` of count `c`.
    fn table(&self) -> Vec<f64> {
        (0..=self.n).map(|c| f64::from(c) / f64::from(self.n)).collect()
    }

    /// `Pr_v = C/N` as an occupancy, in key order.
    fn occupancy(&self, grid: &Grid) -> Occupancy {
        let n_cells = grid.n_cells();
        let p = self.table();
        let total: usize = self.ranges.iter().map(|r| (r.1 - r.0) as usize).sum();
        let mut pr = Vec::with_capacity(total);
        for (s, &range) in self.ranges.iter().enumerate() {
            let base = n_cells * u64::from(self.first_step + s as u32);
            pr.extend(
                self.run(range)
                    .iter()
                    .map(|&(c, k)| (TileKey(base + u64::from(c)), p[k as usize])),
            );
        }
        Occupancy::from_sorted(pr).unwrap_or_default()
    }
}

/// The steps a rollout is a hazard for: inside the stage and in the air. It is cut where
/// it leaves the stage (0 when it starts outside, e.g. a drone flying home beyond the
/// stage box: it cannot hit anyone inside, and it still counts in `N`) and after the
/// point where it is down (its centre within `radius` of the stage floor: a drone on the
/// ground is above nobody). `None` when the steps overflow. The recovery's obstacles
/// (fallen drones still in the air) are cut by the same rule.
pub fn hazard_len(grid: &Grid, radius: f64, start: u32, path: &[Point3<f64>]) -> Option<usize> {
    let stage = grid.stage();
    let floor = stage.min().z + radius;
    let inside = path.iter().take_while(|p| stage.contains(p)).count();
    let inside = path[..inside]
        .iter()
        .position(|p| p.z <= floor)
        .map_or(inside, |down| down + 1);
    let fits = u32::try_from(inside)
        .ok()
        .and_then(|n| start.checked_add(n))
        .is_some();
    fits.then_some(inside)
}

/// The footprint segment of step `k` of a path of `len` points: to the next point, or the
/// last point's sphere.
fn segment(path: &[Point3<f64>], len: usize, k: usize) -> (Point3<f64>, Point3<f64>) {
    let a = path[k];
    (a, if k + 1 < len { path[k + 1] } else { a })
}

/// The hit counts of one fallen drone: per step, every active rollout's swept cells (a
/// rollout sweeps one segment per step, so a tile counts once per rollout) sorted and
/// counted; the assigned path's cells up to `t0` count `N`.
fn drone_counts(
    grid: &Grid,
    body: &Body,
    margin: f64,
    r: &DroneRollouts<'_>,
    assigned: Option<&AssignedPath<'_>>,
    t0: u32,
) -> Result<DroneCounts, FusionError> {
    if r.paths.is_empty() {
        return Err(FusionError::NoRollouts(r.drone));
    }
    let n = u32::try_from(r.paths.len())
        .ok()
        .filter(|&n| n <= u32::from(u16::MAX))
        .ok_or(FusionError::TooManyRollouts {
            drone: r.drone,
            rollouts: r.paths.len(),
        })?;
    let lens = r
        .paths
        .iter()
        .enumerate()
        .map(|(i, p)| {
            hazard_len(grid, body.radius, r.start_step, p).ok_or(FusionError::StepOverflow {
                drone: r.drone,
                rollout: i,
            })
        })
        .collect::<Result<Vec<usize>, _>>()?;
    // The assigned path's steps, from its window's first step to t0, inside the stage.
    let certain: Vec<(u32, Point3<f64>, Point3<f64>)> = assigned
        .map(|a| {
            let from = a.from_step.max(a.trajectory.start_step());
            let to = t0.min(a.trajectory.end_step());
            (from..=to)
                .filter_map(|s| {
                    let p = a.trajectory.at(s)?;
                    let q = a.trajectory.at(s.saturating_add(1)).unwrap_or(p);
                    (grid.stage().contains(&p) && grid.stage().contains(&q)).then_some((s, p, q))
                })
                .collect()
        })
        .unwrap_or_default();
    let max_len = lens.iter().copied().max().unwrap_or(0) as u32;
    let first_step = certain.first().map_or(r.start_step, |c| c.0.min(r.start_step));
    let last_step = match (max_len, certain.last()) {
        // Every rollout outside the stage and nothing certain: no tile at all.
        (0, None) => {
            return Ok(DroneCounts {
                n,
                first_step,
                ranges: Vec::new(),
                cells: Vec::new(),
            });
        }
        (0, Some(c)) => c.0,
        (m, c) => (r.start_step + m - 1).max(c.map_or(0, |c| c.0)),
    };
    let rad = body.radius;
    let mut out = DroneCounts {
        n,
        first_step,
        ranges: Vec::with_capacity((last_step - first_step + 1) as usize),
        cells: Vec::new(),
    };
    // Each rollout's last segment and its cells: a rollout at rest sweeps the same cells
    // step after step. The counts of a step are those of the step before, minus the old
    // cells of the rollouts that moved, plus their new cells (a sorted delta merged in).
    let mut last: Vec<Option<(Point3<f64>, Point3<f64>)>> = vec![None; r.paths.len()];
    let mut cached: Vec<Vec<CellKey>> = vec![Vec::new(); r.paths.len()];
    let mut fresh: Vec<CellKey> = Vec::new();
    // `cell << 1 | added` of the rollouts that changed (removed: 0, added: 1).
    let mut delta: Vec<u64> = Vec::new();
    let mut current: Vec<(u32, u32)> = Vec::new();
    let mut next: Vec<(u32, u32)> = Vec::new();
    let mut certain_at = certain.iter().peekable();
    let mut tmp = Vec::new();
    // Cells of every rollout's cached segment (for a recount, when most rollouts moved).
    let mut active_cells = 0usize;
    let mut every: Vec<u32> = Vec::new();
    for s in first_step..=last_step {
        delta.clear();
        let k_now = s.checked_sub(r.start_step).map(|k| k as usize);
        for (ri, (path, &len)) in r.paths.iter().zip(&lens).enumerate() {
            let seg = k_now.filter(|&k| k < len).map(|k| segment(path, len, k));
            if seg != last[ri] {
                last[ri] = seg;
                fresh.clear();
                if let Some((a, b)) = seg {
                    capsule_cells(grid, &a, &b, rad + margin, &mut fresh);
                }
                delta.extend(cached[ri].iter().map(|c| u64::from(c.0) << 1));
                delta.extend(fresh.iter().map(|c| (u64::from(c.0) << 1) | 1));
                active_cells = active_cells + fresh.len() - cached[ri].len();
                std::mem::swap(&mut cached[ri], &mut fresh);
            }
        }
        let mut certain_cells: Vec<u32> = Vec::new();
        while let Some(&(_, a, b)) = certain_at.next_if(|c| c.0 == s) {
            tmp.clear();
            capsule_cells(grid, &a, &b, rad, &mut tmp);
            certain_cells.extend(tmp.iter().map(|c| c.0));
        }
        let had_certain = certain.iter().any(|c| c.0 + 1 == s);
        if delta.is_empty()
            && certain_cells.is_empty()
            && !had_certain
            && let Some(&prev) = out.ranges.last()
        {
            out.ranges.push(prev);
            continue;
        }
        if delta.len() > active_cells {
            // Most rollouts moved (a fall): counting every rollout's cells afresh sorts
            // fewer keys than the delta of old and new ones.
            every.clear();
            every.extend(cached.iter().flatten().map(|c| c.0));
            every.sort_unstable();
            current.clear();
            current.extend(
                every
                    .chunk_by(|a, b| a == b)
                    .map(|run| (run[0], run.len() as u32)),
            );
        } else if !delta.is_empty() {
            delta.sort_unstable();
            next.clear();
            let mut i = 0;
            for run in delta.chunk_by(|a, b| a >> 1 == b >> 1) {
                let cell = (run[0] >> 1) as u32;
                let added = run.iter().filter(|&&x| x & 1 == 1).count() as i32;
                let d = 2 * added - run.len() as i32;
                while i < current.len() && current[i].0 < cell {
                    next.push(current[i]);
                    i += 1;
                }
                let old = if i < current.len() && current[i].0 == cell {
                    i += 1;
                    current[i - 1].1 as i32
                } else {
                    0
                };
                let c = old + d;
                if c > 0 {
                    next.push((cell, c as u32));
                }
            }
            next.extend_from_slice(&current[i..]);
            std::mem::swap(&mut current, &mut next);
        }
        let start = out.cells.len() as u32;
        if certain_cells.is_empty() {
            // At most one per rollout, so at most n.
            out.cells.extend(current.iter().map(|&(c, k)| (c, k as u16)));
        } else {
            certain_cells.sort_unstable();
            certain_cells.dedup();
            let full = n as u16;
            let (mut i, mut j) = (0, 0);
            while i < current.len() || j < certain_cells.len() {
                let ci = current.get(i).map_or(u32::MAX, |x| x.0);
                let cj = certain_cells.get(j).copied().unwrap_or(u32::MAX);
                if ci < cj {
                    out.cells.push((ci, current[i].1 as u16));
                    i += 1;
                } else {
                    out.cells.push((cj, full));
                    j += 1;
                    if ci == cj {
                        i += 1;
                    }
                }
            }
        }
        out.ranges.push((start, out.cells.len() as u32));
    }
    Ok(out)
}

/// `Pr_v = C/N` of one fallen drone.
///
/// Per step, the cells every rollout sweeps (a tile counts once per rollout: a rollout
/// sweeps one segment per step) are sorted and counted; rollouts at rest are swept once.
pub fn fall_occupancy(grid: &Grid, body: &Body, r: &DroneRollouts<'_>) -> Result<Occupancy, FusionError> {
    fall_occupancy_with_margin(grid, body, 0.0, r)
}

/// [`fall_occupancy`] with each rollout's footprint `margin` metres wider than the body
/// (`fusion.rollout_margin`). The rollouts are samples of where the drone may go: a true
/// path that runs between two of them lies in neither footprint, and the planner takes its
/// tiles for safe. A margin counts a rollout for the tiles within `radius + margin` of it
/// (a uniform kernel around each sample), so `Pr_v` stays a share of the `N` rollouts.
/// Where a rollout is down or off the stage is decided on the body itself.
pub fn fall_occupancy_with_margin(
    grid: &Grid,
    body: &Body,
    margin: f64,
    r: &DroneRollouts<'_>,
) -> Result<Occupancy, FusionError> {
    Ok(drone_counts(grid, body, margin, r, None, r.start_step)?.occupancy(grid))
}

/// The combined occupancy of steps `steps`, in key order, and the cells of its tiles above
/// `threshold` from `t0` on. A step at which every drone's run is the one of the step
/// before repeats that step.
fn combine_steps(
    grid: &Grid,
    drones: &[DroneCounts],
    steps: std::ops::Range<u32>,
    threshold: f64,
    t0: u32,
) -> (Vec<(TileKey, f64)>, Vec<u32>) {
    let n_cells = grid.n_cells();
    let tables: Vec<Vec<f64>> = drones.iter().map(DroneCounts::table).collect();
    let mut out: Vec<(TileKey, f64)> = Vec::new();
    let mut hit_cells: Vec<u32> = Vec::new();
    let mut acc: Vec<(u32, f64)> = Vec::new();
    let mut part: Vec<(u32, f64)> = Vec::new();
    let mut merged: Vec<(u32, f64)> = Vec::new();
    // The step before: its number, every drone's run, its range of `out`.
    type Prev = (u32, Vec<(u32, u32)>, usize, usize);
    let mut prev: Option<Prev> = None;
    for step in steps {
        let base = n_cells * u64::from(step);
        let ranges: Vec<(u32, u32)> = drones.iter().map(|d| d.at(step)).collect();
        if let Some((ps, pr, a, b)) = &prev
            && *ps + 1 == step
            && *pr == ranges
        {
            let (a, b) = (*a, *b);
            let start = out.len();
            out.extend_from_within(a..b);
            for t in &mut out[start..] {
                t.0 = TileKey(t.0.0 + n_cells);
            }
            if step == t0 {
                hit_cells.extend(
                    out[start..]
                        .iter()
                        .filter(|t| t.1 > threshold)
                        .map(|t| (t.0.0 - base) as u32),
                );
            }
            prev = Some((step, ranges, start, out.len()));
            continue;
        }
        acc.clear();
        for ((d, &range), table) in drones.iter().zip(&ranges).zip(&tables) {
            if range.0 == range.1 {
                continue;
            }
            part.clear();
            part.extend(d.run(range).iter().map(|&(c, k)| (c, table[k as usize])));
            if acc.is_empty() {
                std::mem::swap(&mut acc, &mut part);
            } else {
                merge_pr(&acc, &part, &mut merged);
                std::mem::swap(&mut acc, &mut merged);
            }
        }
        let start = out.len();
        out.extend(
            acc.iter()
                .filter(|&&(_, p)| p > 0.0)
                .map(|&(c, p)| (TileKey(base + u64::from(c)), p)),
        );
        if step >= t0 {
            hit_cells.extend(acc.iter().filter(|&&(_, p)| p > threshold).map(|&(c, _)| c));
        }
        prev = Some((step, ranges, start, out.len()));
    }
    (out, hit_cells)
}

/// Fuses the rollouts of every fallen drone of an incident at step `t0`.
pub fn fuse(
    grid: &Grid,
    body: &Body,
    t0: u32,
    rollouts: &[DroneRollouts<'_>],
    params: &FusionParams,
) -> Result<Fusion, FusionError> {
    fuse_with(grid, body, t0, rollouts, &[], params)
}

/// [`fuse`], with the fallen drones' assigned paths: each drone's show trajectory from its
/// incident window's first step up to `t0` counts at `Pr_v = 1` ([`AssignedPath`]). An
/// assigned path of a drone without rollouts is ignored (with a warning).
pub fn fuse_with(
    grid: &Grid,
    body: &Body,
    t0: u32,
    rollouts: &[DroneRollouts<'_>],
    assigned: &[AssignedPath<'_>],
    params: &FusionParams,
) -> Result<Fusion, FusionError> {
    for a in assigned {
        if !rollouts.iter().any(|r| r.drone == a.drone) {
            tracing::warn!(
                drone = a.drone,
                "assigned path of a drone without rollouts ignored"
            );
        }
    }
    let drones = all_counts(grid, body, t0, rollouts, assigned, params.rollout_margin)?;
    let first = drones.iter().map(|d| d.first_step).min().unwrap_or(t0);
    let end = drones
        .iter()
        .map(|d| d.first_step + d.ranges.len() as u32)
        .max()
        .unwrap_or(t0);
    let mid = balanced_split(&drones, first, end);
    let th = params.hit_threshold;
    // The combined occupancy, in two halves of the steps side by side.
    type Half = (Vec<(TileKey, f64)>, Vec<u32>);
    let ((mut combined, mut hit_cells), (comb_b, hit_b)): (Half, Half) = crossbeam::thread::scope(|s| {
        let hb = s.spawn(|_| combine_steps(grid, &drones, mid..end, th, t0.max(mid)));
        let comb = combine_steps(grid, &drones, first..mid, th, t0);
        (comb, hb.join())
    })
    .map_err(|_| FusionError::Worker)
    .and_then(|(a, b)| Ok((a, b.map_err(|_| FusionError::Worker)?)))?;
    combined.extend(comb_b);
    hit_cells.extend(hit_b);
    let combined = Occupancy::from_sorted(combined).map_err(|_| FusionError::Worker)?;
    let hit_zone = combined.zone_above(th);
    let t_end = combined.last_step(grid).unwrap_or(t0).max(t0);
    let (k_lo, k_hi) = parking_band(grid, params);
    let blocked = Space::from_unsorted(hit_cells);
    Ok(Fusion {
        t0,
        t_end,
        combined,
        hit_zone,
        parking: ParkingSpace::new(k_lo, k_hi, blocked),
    })
}

/// Every drone's counts, in the order of `rollouts`. The drones are independent, so the
/// base station's two cores share them: each thread takes the next drone not taken yet,
/// the drones with the most rollout points first (longest job first), so neither thread
/// is left with a long fall while the other idles.
fn all_counts(
    grid: &Grid,
    body: &Body,
    t0: u32,
    rollouts: &[DroneRollouts<'_>],
    assigned: &[AssignedPath<'_>],
    margin: f64,
) -> Result<Vec<DroneCounts>, FusionError> {
    let mut order: Vec<usize> = (0..rollouts.len()).collect();
    let points = |i: usize| -> usize { rollouts[i].paths.iter().map(Vec::len).sum() };
    order.sort_by_key(|&i| std::cmp::Reverse(points(i)));
    let (counts, ()) = showguard_shared::par::map_on_two(
        order.len(),
        |k| {
            let r = &rollouts[order[k]];
            let a = assigned.iter().find(|a| a.drone == r.drone);
            drone_counts(grid, body, margin, r, a, t0)
        },
        || (),
    )
    .map_err(|_| FusionError::Worker)?;
    // Back in the order of `rollouts`.
    let mut slots: Vec<Option<DroneCounts>> = (0..rollouts.len()).map(|_| None).collect();
    for (&i, c) in order.iter().zip(counts) {
        slots[i] = Some(c?);
    }
    slots.into_iter().map(|c| c.ok_or(FusionError::Worker)).collect()
}

/// The step that splits `first..end` into two halves of about the same combining work
/// (the cells of every drone's run, a step that repeats the step before costing
/// nothing): the first half goes to one thread, the second to the other. The steps of
/// a fall, when every rollout moves, cost far more than those after the landing.
fn balanced_split(drones: &[DroneCounts], first: u32, end: u32) -> u32 {
    let mut prev: Option<Vec<(u32, u32)>> = None;
    let cost: Vec<u64> = (first..end)
        .map(|step| {
            let ranges: Vec<(u32, u32)> = drones.iter().map(|d| d.at(step)).collect();
            let c = if prev.as_ref() == Some(&ranges) {
                0
            } else {
                ranges.iter().map(|r| u64::from(r.1 - r.0)).sum()
            };
            prev = Some(ranges);
            c
        })
        .collect();
    let total: u64 = cost.iter().sum();
    let mut acc = 0;
    for (i, c) in cost.iter().enumerate() {
        acc += c;
        if 2 * acc >= total {
            return first + i as u32 + 1;
        }
    }
    first + (end - first) / 2
}

/// The fusion of fallen drones whose occupancies `Pr_v` ([`fall_occupancy`]) are already
/// known — a caller that keeps them across incidents (the fusion stage, the closed-loop
/// strategies) only computes the new drones'. Same zones and parking space as [`fuse`].
pub fn fuse_parts<'a>(
    grid: &Grid,
    t0: u32,
    per_drone: impl IntoIterator<Item = &'a Occupancy>,
    params: &FusionParams,
) -> Fusion {
    let combined = Occupancy::combine(per_drone);
    let hit_zone = combined.zone_above(params.hit_threshold);
    let t_end = combined.last_step(grid).unwrap_or(t0).max(t0);
    let (k_lo, k_hi) = parking_band(grid, params);
    let blocked = hit_zone.cells(grid);
    Fusion {
        t0,
        t_end,
        combined,
        hit_zone,
        parking: ParkingSpace::new(k_lo, k_hi, blocked),
    }
}

/// The cell layers (k indices) of the parking band: cells lying entirely within it.
fn parking_band(grid: &Grid, params: &FusionParams) -> (u32, u32) {
    let z0 = grid.stage().min().z;
    let e = grid.spec().cell;
    let nz = grid.dims()[2];
    let layer = |z: f64| (((z - z0) / e).floor().max(0.0) as u32).min(nz - 1);
    let k_lo = (((params.parking_band[0] - z0) / e).ceil().max(0.0) as u32).min(nz - 1);
    (k_lo, layer(params.parking_band[1] - e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::grid::{GridSpec, Stage};

    fn grid() -> Grid {
        Grid::new(
            Stage::new([-20.0, -20.0, 0.0], [20.0, 20.0, 60.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap()
    }

    fn column(x: f64, z0: f64, steps: usize) -> Vec<Point3<f64>> {
        (0..steps)
            .map(|k| Point3::new(x, 0.0, (z0 - k as f64).max(0.0)))
            .collect()
    }

    #[test]
    fn pr_is_the_share_of_rollouts_covering_a_tile() {
        let g = grid();
        // Three rollouts fall at x = 0, one at x = 10: tiles near x = 0 get 3/4.
        let paths = vec![
            column(0.0, 40.0, 30),
            column(0.0, 40.0, 30),
            column(0.0, 40.0, 30),
            column(10.0, 40.0, 30),
        ];
        let r = DroneRollouts {
            drone: 1,
            start_step: 50,
            paths: &paths,
        };
        let occ = fall_occupancy(&g, &Body::default(), &r).unwrap();
        let tile = g.tile_key_of(
            g.cell_key(g.cell_of(&Point3::new(0.0, 0.0, 35.0)).unwrap())
                .unwrap(),
            55,
        );
        assert_eq!(occ.get(tile), 0.75);
        let tile = g.tile_key_of(
            g.cell_key(g.cell_of(&Point3::new(10.0, 0.0, 35.0)).unwrap())
                .unwrap(),
            55,
        );
        assert_eq!(occ.get(tile), 0.25);
    }

    #[test]
    fn a_rollout_margin_counts_a_rollout_for_the_tiles_near_it_and_keeps_pr_a_share() {
        let g = grid();
        // Two rollouts 2 m apart: the tile half-way between them is in neither footprint
        // (body radius 0.3 m), within a 1 m margin of both.
        let paths = vec![column(-1.0, 40.0, 30), column(1.0, 40.0, 30)];
        let r = DroneRollouts {
            drone: 1,
            start_step: 50,
            paths: &paths,
        };
        let key = |x: f64| {
            g.tile_key_of(
                g.cell_key(g.cell_of(&Point3::new(x, 0.1, 35.2)).unwrap())
                    .unwrap(),
                55,
            )
        };
        let body = Body::default();
        let plain = fall_occupancy(&g, &body, &r).unwrap();
        assert_eq!(plain.get(key(0.1)), 0.0);
        assert_eq!(plain.get(key(-0.9)), 0.5);
        assert_eq!(fall_occupancy_with_margin(&g, &body, 0.0, &r).unwrap(), plain);
        let wide = fall_occupancy_with_margin(&g, &body, 1.0, &r).unwrap();
        assert_eq!(wide.get(key(0.1)), 1.0);
        assert_eq!(wide.get(key(-1.9)), 0.5);
        assert_eq!(wide.get(key(-3.1)), 0.0);
        // Every tile of the plain footprint is in the wide one, and no Pr exceeds 1.
        assert!(plain.iter().all(|(t, _)| wide.get(t) > 0.0));
        assert!(wide.iter().all(|(_, p)| p > 0.0 && p <= 1.0));
        // The same margin through `fuse` (the parameters' `rollout_margin`).
        let params = FusionParams {
            rollout_margin: 1.0,
            ..FusionParams::default()
        };
        let f = fuse(&g, &body, 50, &[r], &params).unwrap();
        assert_eq!(f.combined.get(key(0.1)), 1.0);
    }

    #[test]
    fn fusion_combines_and_blocks_parking() {
        let g = grid();
        let a = vec![column(0.0, 40.0, 45), column(0.5, 40.0, 45)];
        let b = vec![column(0.0, 30.0, 35)];
        let rs = [
            DroneRollouts {
                drone: 1,
                start_step: 10,
                paths: &a,
            },
            DroneRollouts {
                drone: 2,
                start_step: 10,
                paths: &b,
            },
        ];
        let f = fuse(&g, &Body::default(), 10, &rs, &FusionParams::default()).unwrap();
        // Last step with risk: the longest rollout touches the ground at step 40 (the
        // steps it then rests there threaten no one).
        assert_eq!(f.t_end, 10 + 40);
        let tile = g.tile_key_of(
            g.cell_key(g.cell_of(&Point3::new(0.1, 0.0, 25.2)).unwrap())
                .unwrap(),
            25,
        );
        let body = Body::default();
        let pa = fall_occupancy(&g, &body, &rs[0]).unwrap().get(tile);
        let pb = fall_occupancy(&g, &body, &rs[1]).unwrap().get(tile);
        assert!((f.combined.get(tile) - (1.0 - (1.0 - pa) * (1.0 - pb))).abs() < 1e-12);
        let under = g
            .cell_key(g.cell_of(&Point3::new(0.0, 0.0, 25.0)).unwrap())
            .unwrap();
        let aside = g
            .cell_key(g.cell_of(&Point3::new(8.0, 5.0, 25.0)).unwrap())
            .unwrap();
        let low = g
            .cell_key(g.cell_of(&Point3::new(8.0, 5.0, 5.0)).unwrap())
            .unwrap();
        assert!(!f.parking.contains(&g, under));
        assert!(f.parking.contains(&g, aside));
        assert!(!f.parking.contains(&g, low), "below the altitude band");
        assert!(f.hit_zone.iter().all(|t| f.combined.get(t) > 0.0));
    }

    /// The reference: every rollout's footprint as a tile set, counted in a hash map.
    fn reference_occupancy(g: &Grid, body: &Body, r: &DroneRollouts<'_>) -> Occupancy {
        let mut counts = std::collections::HashMap::new();
        for path in r.paths {
            // In the stage, up to the point where it is down.
            let n = path.iter().take_while(|p| g.stage().contains(p)).count();
            let n = path[..n]
                .iter()
                .position(|p| p.z <= g.stage().min().z + body.radius)
                .map_or(n, |down| down + 1);
            let traj = Trajectory::new(r.start_step, path[..n].to_vec()).unwrap();
            let fp = showguard_shared::footprint::Footprint::of_trajectory(g, body, &traj).unwrap();
            for &t in fp.tiles() {
                *counts.entry(t).or_insert(0u32) += 1;
            }
        }
        Occupancy::from_counts(&counts, r.paths.len() as u32).unwrap()
    }

    /// Rollouts that fall from around `(x, y, z)` with random drift, some leaving the stage.
    fn random_rollouts(seed: u64, x: f64, y: f64, z: f64, n: usize) -> Vec<Vec<Point3<f64>>> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n)
            .map(|_| {
                let (vx, vy) = (next() * 30.0, next() * 30.0);
                (0..60)
                    .map(|k| {
                        let t = f64::from(k) * 0.1;
                        let fall = (z - 4.9 * t * t).max(0.0);
                        Point3::new(x + vx * t, y + vy * t, fall)
                    })
                    .collect()
            })
            .collect()
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 12, ..Default::default() })]

        /// The dense per-step counts give exactly the tile sets' C/N, and the combined
        /// occupancy is `1 − Π (1 − Pr_v)` of them.
        #[test]
        fn dense_fusion_matches_the_tile_set_reference(
            seed in 0u64..1_000, x in -15.0f64..8.0, y in -15.0f64..15.0, gap in 0.0f64..10.0,
        ) {
            let g = grid();
            let body = Body::default();
            let a = random_rollouts(seed, x, y, 30.0, 9);
            let b = random_rollouts(seed + 1, x + gap, y, 20.0, 5);
            let rs = [
                DroneRollouts { drone: 1, start_step: 40, paths: &a },
                DroneRollouts { drone: 2, start_step: 42, paths: &b },
            ];
            let refs: Vec<Occupancy> = rs.iter().map(|r| reference_occupancy(&g, &body, r)).collect();
            for (r, reference) in rs.iter().zip(&refs) {
                let dense = fall_occupancy(&g, &body, r).unwrap();
                let first_diff = dense.iter().zip(reference.iter()).position(|(a, b)| a != b);
                proptest::prop_assert_eq!(first_diff, None);
                proptest::prop_assert_eq!(dense.len(), reference.len());
            }
            let f = fuse(&g, &body, 40, &rs, &FusionParams::default()).unwrap();
            let expected = Occupancy::combine(&refs);
            proptest::prop_assert_eq!(f.combined.len(), expected.len());
            for ((t, p), (u, q)) in f.combined.iter().zip(expected.iter()) {
                proptest::prop_assert_eq!(t, u);
                proptest::prop_assert!((p - q).abs() < 1e-12, "{:?}: {} vs {}", t, p, q);
            }
            proptest::prop_assert!(f.hit_zone == expected.zone_above(0.0));
            proptest::prop_assert!(f.parking.blocked() == &expected.zone_above(0.0).cells(&g));
        }
    }

    #[test]
    fn assigned_path_up_to_t0_is_certain() {
        let g = grid();
        let body = Body::default();
        let paths = vec![column(-10.0, 40.0, 30), column(-10.5, 40.0, 30)];
        let rs = [DroneRollouts {
            drone: 3,
            start_step: 50,
            paths: &paths,
        }];
        // The show path: 1 m per step along x, at x = 3 at step 45 and x = 8 at t0 = 50.
        let show = Trajectory::new(
            0,
            (0..100)
                .map(|s| Point3::new((f64::from(s) - 42.0).clamp(-19.0, 19.0), 10.0, 40.0))
                .collect(),
        )
        .unwrap();
        let assigned = [AssignedPath {
            drone: 3,
            trajectory: &show,
            from_step: 45,
        }];
        let params = FusionParams::default();
        let with = fuse_with(&g, &body, 50, &rs, &assigned, &params).unwrap();
        let without = fuse(&g, &body, 50, &rs, &params).unwrap();
        let key = |x: f64| {
            g.cell_key(g.cell_of(&Point3::new(x, 10.0, 40.0)).unwrap())
                .unwrap()
        };
        let (early, at_t0) = (key(3.0), key(8.0));
        // Every tile of the show path's footprint from step 45 to t0 has Pr_v = 1.
        let fp =
            showguard_shared::footprint::Footprint::of_trajectory(&g, &body, &show.window(45, 51).unwrap())
                .unwrap();
        for &t in fp.tiles().iter().filter(|&&t| g.split_tile_key(t).1 <= 50) {
            assert_eq!(with.combined.get(t), 1.0, "{:?}", g.tile(t));
        }
        assert_eq!(with.combined.get(g.tile_key_of(early, 45)), 1.0);
        assert_eq!(with.combined.get(g.tile_key_of(early, 46)), 0.0);
        assert_eq!(without.combined.get(g.tile_key_of(early, 45)), 0.0);
        // Only the steps from t0 on block parking.
        assert!(with.parking.contains(&g, early));
        assert!(!with.parking.contains(&g, at_t0));
        assert!(without.parking.contains(&g, at_t0));
        assert_eq!(with.t_end, without.t_end);
    }

    #[test]
    fn short_parking_admits_the_least_risk_cells_and_says_so() {
        let g = Grid::new(
            Stage::new([0.0, 0.0, 0.0], [10.0, 10.0, 30.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap();
        let body = Body::default();
        let [nx, ny, _] = g.dims();
        let (k_lo, k_hi) = (40, 49);
        // Every band cell is at risk at t0, the more the further east.
        let mut pr = Vec::new();
        let mut blocked = Space::new();
        for k in k_lo..=k_hi {
            for j in 0..ny {
                for i in 0..nx {
                    let c = g.cell_key(showguard_shared::grid::Cell { i, j, k }).unwrap();
                    pr.push((g.tile_key_of(c, 10), 0.01 + 0.9 * f64::from(i) / f64::from(nx)));
                    blocked.insert(c);
                }
            }
        }
        pr.sort_by_key(|x| x.0);
        let combined = Occupancy::from_sorted(pr).unwrap();
        let fusion = Fusion {
            t0: 10,
            t_end: 10,
            hit_zone: combined.zone_above(0.0),
            combined,
            parking: ParkingSpace::new(k_lo, k_hi, blocked),
        };
        assert_eq!(fusion.parking.capacity(&g, &body, 2.0), 0);
        assert!(fusion.ensure_parking(&g, &body, 0, 2.0).is_none());
        let wide = fusion
            .ensure_parking(&g, &body, 3, 2.0)
            .expect("too small: widened");
        let fb = wide.fallback().copied().expect("flagged");
        assert_eq!((fb.needed, fb.capacity_before), (3, 0));
        assert!(fb.capacity_after >= 3 && wide.capacity(&g, &body, 2.0) >= 3);
        assert!(fb.admitted_cells > 0 && fb.admitted_cells < wide.blocked().len() + fb.admitted_cells);
        // The admitted cells are the west ones (least risk); the east stays blocked.
        let cell = |i, k| g.cell_key(showguard_shared::grid::Cell { i, j: 5, k }).unwrap();
        assert!(wide.contains(&g, cell(1, 42)));
        assert!(!wide.contains(&g, cell(nx - 1, 42)));
        assert!(fb.max_admitted_pr < 0.01 + 0.9 * f64::from(nx - 1) / f64::from(nx));
        assert!(fusion.parking.fallback().is_none());
    }

    #[test]
    fn the_steps_are_split_where_half_the_combining_work_is_done() {
        // A fall (many cells a step) followed by a long rest (the same run repeated).
        let fall = DroneCounts {
            n: 4,
            first_step: 10,
            ranges: vec![
                (0, 400),
                (400, 800),
                (800, 810),
                (800, 810),
                (800, 810),
                (800, 810),
            ],
            cells: Vec::new(),
        };
        // 400 + 400 + 10 of work: half is done after the second step.
        assert_eq!(balanced_split(std::slice::from_ref(&fall), 10, 16), 12);
        // Another drone resting from its start adds little.
        let rest = DroneCounts {
            n: 4,
            first_step: 10,
            ranges: vec![(0, 10); 6],
            cells: Vec::new(),
        };
        assert_eq!(balanced_split(&[fall, rest.clone()], 10, 16), 12);
        // No steps: the first; even work: the middle.
        assert_eq!(balanced_split(&[rest], 10, 10), 10);
        let even = DroneCounts {
            n: 4,
            first_step: 0,
            ranges: (0..8).map(|i| (i * 10, i * 10 + 10)).collect(),
            cells: Vec::new(),
        };
        assert_eq!(balanced_split(&[even], 0, 8), 4);
    }

    #[test]
    fn counts_on_two_threads_keep_the_drones_order() {
        let g = grid();
        let body = Body::default();
        let paths: Vec<Vec<Vec<Point3<f64>>>> = (0..5)
            .map(|i| {
                random_rollouts(
                    i,
                    10.0 + 8.0 * i as f64,
                    20.0,
                    30.0 + 5.0 * i as f64,
                    3 + i as usize,
                )
            })
            .collect();
        let rollouts: Vec<DroneRollouts<'_>> = paths
            .iter()
            .enumerate()
            .map(|(i, p)| DroneRollouts {
                drone: i as u32,
                start_step: 2,
                paths: p,
            })
            .collect();
        let all = all_counts(&g, &body, 2, &rollouts, &[], 0.0).unwrap();
        assert_eq!(all.len(), rollouts.len());
        for (c, r) in all.iter().zip(&rollouts) {
            let one = drone_counts(&g, &body, 0.0, r, None, 2).unwrap();
            assert_eq!(
                (c.n, c.first_step, &c.ranges, &c.cells),
                (one.n, one.first_step, &one.ranges, &one.cells)
            );
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let g = grid();
        let none: Vec<Vec<Point3<f64>>> = vec![];
        assert_eq!(
            fall_occupancy(
                &g,
                &Body::default(),
                &DroneRollouts {
                    drone: 4,
                    start_step: 0,
                    paths: &none
                }
            ),
            Err(FusionError::NoRollouts(4))
        );
        // A drone outside the stage (flying home beyond it) occupies no tile.
        let outside = vec![vec![Point3::new(100.0, 0.0, 10.0), Point3::new(101.0, 0.0, 10.0)]];
        let occ = fall_occupancy(
            &g,
            &Body::default(),
            &DroneRollouts {
                drone: 5,
                start_step: 0,
                paths: &outside,
            },
        )
        .unwrap();
        assert!(occ.is_empty());
    }
}
