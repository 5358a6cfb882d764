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
//! ShowGuard manages.

use nalgebra::Point3;
use showguard_shared::Trajectory;
use showguard_shared::footprint::{Body, Footprint};
use showguard_shared::grid::{CellKey, Grid, TileKey};
use showguard_shared::occupancy::{Occupancy, Space, Zone};
use std::collections::HashMap;

pub mod stage;

/// Knobs of the fusion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionParams {
    /// Tiles with combined `Pr` above this belong to the hit zone.
    pub hit_threshold: f64,
    /// Altitude band of the parking space, metres.
    pub parking_band: [f64; 2],
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            hit_threshold: 0.0,
            parking_band: [20.0, 120.0],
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
    /// A rollout that starts outside the stage.
    #[error("fallen drone {drone}: rollout {rollout} starts outside the stage")]
    StartsOutside {
        /// The drone.
        drone: u32,
        /// The rollout index.
        rollout: usize,
    },
}

/// The parking space: cells of the altitude band no hit-zone tile touches between `t0`
/// and `t_end`. Stored as the band plus the blocked cells, since the free cells are most of
/// the stage.
#[derive(Debug, Clone, PartialEq)]
pub struct ParkingSpace {
    k_lo: u32,
    k_hi: u32,
    blocked: Space,
}

impl ParkingSpace {
    /// The parking space of cell layers `k_lo..=k_hi` minus the `blocked` cells.
    pub fn new(k_lo: u32, k_hi: u32, blocked: Space) -> Self {
        Self { k_lo, k_hi, blocked }
    }

    /// Whether `cell` is a parking cell.
    pub fn contains(&self, grid: &Grid, cell: CellKey) -> bool {
        let k = grid.cell(cell).k;
        k >= self.k_lo && k <= self.k_hi && !self.blocked.contains(cell)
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
    /// Each fallen drone's occupancy `Pr_v` (its fall zone is where it is positive).
    pub per_drone: Vec<(u32, Occupancy)>,
    /// Combined occupancy.
    pub combined: Occupancy,
    /// Tiles above the hit threshold.
    pub hit_zone: Zone,
    /// Where drones may park.
    pub parking: ParkingSpace,
}

/// A rollout as a trajectory, cut where it leaves the stage.
fn rollout_trajectory(grid: &Grid, start: u32, path: &[Point3<f64>]) -> Option<Trajectory> {
    let inside = path.iter().take_while(|p| grid.stage().contains(p)).count();
    if inside == 0 {
        return None;
    }
    Trajectory::new(start, path[..inside].to_vec()).ok()
}

/// `Pr_v = C/N` of one fallen drone.
///
/// Each rollout's footprint is a sorted set of tile keys (a tile counts once per rollout);
/// the counts come from sorting the concatenation and measuring runs, which is several
/// times faster than a hash map for the hundreds of thousands of tiles of an incident.
pub fn fall_occupancy(grid: &Grid, body: &Body, r: &DroneRollouts<'_>) -> Result<Occupancy, FusionError> {
    if r.paths.is_empty() {
        return Err(FusionError::NoRollouts(r.drone));
    }
    let mut all: Vec<TileKey> = Vec::new();
    for (i, path) in r.paths.iter().enumerate() {
        let traj = rollout_trajectory(grid, r.start_step, path).ok_or(FusionError::StartsOutside {
            drone: r.drone,
            rollout: i,
        })?;
        // Inside the stage by construction, so the footprint cannot fail.
        let fp = Footprint::of_trajectory(grid, body, &traj).map_err(|_| FusionError::StartsOutside {
            drone: r.drone,
            rollout: i,
        })?;
        all.extend_from_slice(fp.tiles());
    }
    all.sort_unstable();
    let mut counts: HashMap<TileKey, u32> = HashMap::with_capacity(all.len() / 4);
    for run in all.chunk_by(|a, b| a == b) {
        counts.insert(run[0], run.len() as u32);
    }
    // Counts never exceed the number of rollouts: each rollout adds a tile once.
    Occupancy::from_counts(&counts, r.paths.len() as u32).map_err(|_| FusionError::NoRollouts(r.drone))
}

/// Fuses the rollouts of every fallen drone of an incident at step `t0`.
pub fn fuse(
    grid: &Grid,
    body: &Body,
    t0: u32,
    rollouts: &[DroneRollouts<'_>],
    params: &FusionParams,
) -> Result<Fusion, FusionError> {
    // The drones are independent: split them over two threads (the base station's cores).
    let half = rollouts.len().div_ceil(2);
    let occ = |part: &[DroneRollouts<'_>]| -> Result<Vec<(u32, Occupancy)>, FusionError> {
        part.iter()
            .map(|r| Ok((r.drone, fall_occupancy(grid, body, r)?)))
            .collect()
    };
    let (a, b) = rollouts.split_at(half.min(rollouts.len()));
    let (ra, rb) = crossbeam::thread::scope(|s| {
        let hb = s.spawn(|_| occ(b));
        let ra = occ(a);
        (ra, hb.join())
    })
    .map_err(|_| FusionError::Worker)?;
    let mut per_drone = ra?;
    per_drone.extend(rb.map_err(|_| FusionError::Worker)??);
    Ok(fuse_parts(grid, t0, per_drone, params))
}

/// The fusion of fallen drones whose occupancies `Pr_v` ([`fall_occupancy`]) are already
/// known — a caller that keeps them across incidents only computes the new drones'.
pub fn fuse_parts(grid: &Grid, t0: u32, per_drone: Vec<(u32, Occupancy)>, params: &FusionParams) -> Fusion {
    let combined = Occupancy::combine(per_drone.iter().map(|(_, o)| o));
    let hit_zone = combined.zone_above(params.hit_threshold);
    let t_end = combined.last_step(grid).unwrap_or(t0).max(t0);
    let z0 = grid.stage().min().z;
    let e = grid.spec().cell;
    let nz = grid.dims()[2];
    let layer = |z: f64| (((z - z0) / e).floor().max(0.0) as u32).min(nz - 1);
    // A cell is in the band when it lies entirely within it.
    let k_lo = (((params.parking_band[0] - z0) / e).ceil().max(0.0) as u32).min(nz - 1);
    let k_hi = layer(params.parking_band[1] - e);
    let blocked = hit_zone.cells(grid);
    Fusion {
        t0,
        t_end,
        per_drone,
        combined,
        hit_zone,
        parking: ParkingSpace { k_lo, k_hi, blocked },
    }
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
        // Last step with risk: the longest rollout's last point (stays on the ground).
        assert_eq!(f.t_end, 10 + 44);
        let tile = g.tile_key_of(
            g.cell_key(g.cell_of(&Point3::new(0.1, 0.0, 25.2)).unwrap())
                .unwrap(),
            25,
        );
        let pa = f.per_drone[0].1.get(tile);
        let pb = f.per_drone[1].1.get(tile);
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
        let outside = vec![vec![Point3::new(100.0, 0.0, 10.0)]];
        assert!(matches!(
            fall_occupancy(
                &g,
                &Body::default(),
                &DroneRollouts {
                    drone: 5,
                    start_step: 0,
                    paths: &outside
                }
            ),
            Err(FusionError::StartsOutside { drone: 5, .. })
        ));
    }
}
