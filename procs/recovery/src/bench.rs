//! `showguard bench recovery`: recovery planning of a synthetic incident on a generated
//! show, bottleneck assignment against the greedy baseline.
//!
//! The incident ([`synthetic_incident`]): at `t_end` (mid-show) the `fallen` visible
//! drones nearest to a seeded point have fallen, the next `parked` nearest are parked in
//! a row behind the spares' layer; vacancies = fallen + parked, hidden = spares + parked.
//! Each method plans the same input `repeats` times; the rows give the latency
//! percentiles (wall clock of [`plan_recovery`], cost table and merge included) and the
//! plan's figures.

use crate::{Assigner, RecoveryError, RecoveryInput, RecoveryParams, plan_recovery};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use showguard_planner::MotionLimits;
use showguard_shared::footprint::Body;
use showguard_shared::grid::{Grid, GridSpec};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showgen::{GenerateParams, generate};
use std::time::Instant;

/// What to bench.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BenchParams {
    /// Visible drones of the generated show.
    pub drones: usize,
    /// Hidden spares of the show.
    pub spares: usize,
    /// Fallen drones (vacancies).
    pub fallen: usize,
    /// Parked drones (vacancies and hidden drones).
    pub parked: usize,
    /// Seed of the show and of the incident.
    pub seed: u64,
    /// Plans per method.
    pub repeats: usize,
    /// Limits of the transits (the config's: [`transit_limits`](crate::stage::transit_limits)).
    pub limits: MotionLimits,
}

impl Default for BenchParams {
    /// 50 vacancies × 150 hidden drones: 25 fallen + 25 parked of 500, 125 spares.
    fn default() -> Self {
        Self {
            drones: 500,
            spares: 125,
            fallen: 25,
            parked: 25,
            seed: 1,
            repeats: 20,
            limits: crate::stage::transit_limits(&showguard_shared::Config::default()),
        }
    }
}

/// One method's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchRow {
    /// `bottleneck` or `greedy`.
    pub method: String,
    /// Vacancies.
    pub vacancies: usize,
    /// Hidden drones.
    pub hidden: usize,
    /// Plans timed.
    pub repeats: usize,
    /// Median planning time, ms.
    pub p50_ms: f64,
    /// 99th percentile planning time, ms.
    pub p99_ms: f64,
    /// Median CPU time of the process per plan (both threads), ms: an upper bound of the
    /// wall time on two idle cores, useful when the machine is shared.
    pub cpu_p50_ms: f64,
    /// Vacancies filled.
    pub filled: usize,
    /// Time from `t_end` until the last filled slot is back, s.
    pub bottleneck_s: f64,
    /// The same before the merge (what the assignment optimised), s.
    pub assigned_bottleneck_s: f64,
    /// Longest transit, s.
    pub max_transit_s: f64,
    /// Sum of the transits' lengths, m.
    pub total_travel_m: f64,
    /// Whether the recovery formation is collision-free.
    pub collision_free: bool,
    /// `bottleneck_s` over the greedy row's (1 for greedy; `null` when greedy's is 0).
    pub ratio_vs_greedy: Option<f64>,
}

/// The bench's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// The parameters.
    pub params: BenchParams,
    /// `t_end`, s of show time.
    pub t_end_s: f64,
    /// Bottleneck first, then greedy.
    pub rows: Vec<BenchRow>,
}

/// Deterministic 64-bit mix (SplitMix64) for the incident's seeded choices.
fn mix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Parked drones keep at least this far apart, m.
pub const PARKED_APART: f64 = 3.0;

/// A synthetic incident at `t_end`: the `fallen` visible drones nearest to a seeded
/// visible drone, and the next `parked` nearest, parked [`PARKED_APART`] apart in a row 6 m
/// behind every drone of the show at `t_end` (inside the stage), each at its own altitude,
/// rows stacked above one another when the stage is too narrow for one. A spot that
/// comes closer than [`PARKED_APART`] to one taken before it (columns squeezed against
/// the side of the stage, or two rows' altitudes meeting) moves to the nearest spot of
/// the same lattice in the vertical plane of the row that keeps clear of them (up to 12
/// lattice steps away along each axis; past that it stays). Returns `(fallen, parked)`.
pub fn synthetic_incident(
    show: &Show,
    t_end: u32,
    fallen: usize,
    parked: usize,
    seed: u64,
) -> (Vec<DroneId>, Vec<(DroneId, Point3<f64>)>) {
    let visible: Vec<(DroneId, Point3<f64>)> = show
        .drones()
        .iter()
        .filter(|d| !d.hidden)
        .map(|d| (d.id, d.trajectory.at_clamped(t_end)))
        .collect();
    if visible.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let centre = visible[(mix(seed) % visible.len() as u64) as usize].1;
    let mut by_distance = visible.clone();
    by_distance.sort_by(|a, b| {
        (a.1 - centre)
            .norm()
            .total_cmp(&(b.1 - centre).norm())
            .then(a.0.cmp(&b.0))
    });
    let fallen_ids: Vec<DroneId> = by_distance.iter().take(fallen).map(|x| x.0).collect();
    let y_back = show
        .drones()
        .iter()
        .map(|d| d.trajectory.at_clamped(t_end).y)
        .fold(f64::NEG_INFINITY, f64::max)
        + 6.0;
    let stage = show.stage();
    let (lo, hi) = (stage.min(), stage.max());
    let y = y_back.min(hi.y - 1.0);
    let per_row = (((hi.x - lo.x - 2.0) / PARKED_APART).floor().max(1.0)) as usize;
    let inside = |q: &Point3<f64>| {
        (lo.x + 1.0..=hi.x - 1.0).contains(&q.x) && (lo.z + 1.0..=hi.z - 1.0).contains(&q.z)
    };
    // Lattice steps (x, z) from a spot, nearest first.
    let mut steps: Vec<(i32, i32)> = (-12..=12).flat_map(|i| (-12..=12).map(move |j| (i, j))).collect();
    steps.sort_by_key(|&(i, j)| (i * i + j * j, -j, i));
    let mut parked_ids: Vec<(DroneId, Point3<f64>)> = Vec::with_capacity(parked);
    for (k, &(id, p)) in by_distance.iter().skip(fallen).take(parked).enumerate() {
        let (col, row) = (k % per_row, k / per_row);
        let x = (centre.x + (col as f64 - (parked.min(per_row) as f64 - 1.0) / 2.0) * PARKED_APART)
            .clamp(lo.x + 1.0, hi.x - 1.0);
        let z = (p.z + PARKED_APART * row as f64).clamp(lo.z + 1.0, hi.z - 1.0);
        let spot = Point3::new(x, y, z);
        let clear = |q: &Point3<f64>| {
            parked_ids
                .iter()
                .all(|(_, t)| (t - q).norm() >= PARKED_APART - 1e-9)
        };
        let spot = steps
            .iter()
            .map(|&(i, j)| spot + nalgebra::Vector3::new(f64::from(i), 0.0, f64::from(j)) * PARKED_APART)
            .find(|q| inside(q) && clear(q))
            .unwrap_or(spot);
        parked_ids.push((id, spot));
    }
    (fallen_ids, parked_ids)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The bench's workload: the generated show, its grid, the incident's `t_end` (mid-show),
/// and the synthetic incident's fallen and parked drones.
pub struct Workload {
    /// The generated show.
    pub show: Show,
    /// Its grid (default cell and step).
    pub grid: Grid,
    /// The incident's end and the recovery's start.
    pub t_end: u32,
    /// The fallen drones.
    pub fallen: Vec<DroneId>,
    /// The parked drones and where they hover.
    pub parked: Vec<(DroneId, Point3<f64>)>,
}

impl Workload {
    /// The workload of `params`.
    pub fn new(params: &BenchParams) -> Result<Self, RecoveryError> {
        let show = generate(&GenerateParams {
            drones: params.drones,
            spares: Some(params.spares),
            seed: params.seed,
            ..GenerateParams::default()
        })
        .map_err(|e| RecoveryError::Setup(e.to_string()))?;
        let grid =
            Grid::new(*show.stage(), GridSpec::default()).map_err(|e| RecoveryError::Setup(e.to_string()))?;
        let t_end = (show.n_steps() / 2) as u32;
        let (fallen, parked) = synthetic_incident(&show, t_end, params.fallen, params.parked, params.seed);
        Ok(Self {
            show,
            grid,
            t_end,
            fallen,
            parked,
        })
    }

    /// The recovery input of the workload (default body, `params`' limits).
    pub fn input(&self, params: &BenchParams) -> Result<RecoveryInput<'_>, RecoveryError> {
        RecoveryInput::from_incident(
            &self.show,
            &self.grid,
            Body::default(),
            params.limits,
            self.t_end,
            self.t_end,
            &self.fallen,
            &self.parked,
        )
    }
}

/// Runs the bench: the generated show, the synthetic incident, each method `repeats`
/// times.
pub fn bench(params: &BenchParams) -> Result<BenchReport, RecoveryError> {
    let work = Workload::new(params)?;
    let input = work.input(params)?;
    let mut rows = Vec::new();
    for assigner in [Assigner::Bottleneck, Assigner::Greedy] {
        let rp = RecoveryParams {
            assigner,
            ..RecoveryParams::default()
        };
        let mut ms = Vec::with_capacity(params.repeats.max(1));
        let mut cpu = Vec::with_capacity(params.repeats.max(1));
        let mut last = None;
        for _ in 0..params.repeats.max(1) {
            let c = showguard_shared::ipc::process_cpu_ms();
            let t = Instant::now();
            let plan = plan_recovery(&input, &rp)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            if let (Some(a), Some(b)) = (c, showguard_shared::ipc::process_cpu_ms()) {
                cpu.push(b - a);
            }
            last = Some(plan);
        }
        ms.sort_by(f64::total_cmp);
        cpu.sort_by(f64::total_cmp);
        let Some(plan) = last else { continue };
        rows.push(BenchRow {
            method: assigner.name().into(),
            vacancies: input.vacancies.len(),
            hidden: input.hidden.len(),
            repeats: ms.len(),
            p50_ms: percentile(&ms, 0.5),
            p99_ms: percentile(&ms, 0.99),
            cpu_p50_ms: percentile(&cpu, 0.5),
            filled: plan.metrics.filled,
            bottleneck_s: plan.metrics.recovery_s,
            assigned_bottleneck_s: plan.metrics.assigned_recovery_s,
            max_transit_s: plan.metrics.max_transit_s,
            total_travel_m: plan.metrics.total_travel_m,
            collision_free: plan.collision.is_ok(),
            ratio_vs_greedy: None,
        });
    }
    let greedy = rows.iter().find(|r| r.method == "greedy").map(|r| r.bottleneck_s);
    for r in &mut rows {
        r.ratio_vs_greedy = greedy.filter(|g| *g > 0.0).map(|g| r.bottleneck_s / g);
    }
    Ok(BenchReport {
        params: *params,
        t_end_s: f64::from(work.t_end) * work.show.dt(),
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// More parked drones than a row holds, on small shows: their spots keep
    /// [`PARKED_APART`] from one another and stay inside the stage, where the rows laid
    /// out at the drones' own altitudes alone come closer (checked below).
    #[test]
    fn parked_drones_keep_apart_inside_the_stage() {
        let mut squeezed = 0;
        for seed in 1..=4 {
            let show = generate(&GenerateParams {
                drones: 120,
                spares: Some(6),
                seed,
                ..GenerateParams::default()
            })
            .unwrap();
            let t_end = (show.n_steps() / 2) as u32;
            let (fallen, parked) = synthetic_incident(&show, t_end, 10, 70, seed);
            assert_eq!((fallen.len(), parked.len()), (10, 70));
            let (lo, hi) = (show.stage().min(), show.stage().max());
            for (i, (id, p)) in parked.iter().enumerate() {
                assert!(!fallen.contains(id));
                assert!(
                    (lo.x..=hi.x).contains(&p.x)
                        && (lo.y..=hi.y).contains(&p.y)
                        && (lo.z..=hi.z).contains(&p.z)
                );
                for (_, q) in &parked[..i] {
                    assert!((p - q).norm() >= PARKED_APART - 1e-9, "seed {seed}: {p} and {q}");
                }
            }
            // The spots of the rows at the drones' own altitudes, before any moves apart.
            let spots: Vec<Point3<f64>> = parked
                .iter()
                .enumerate()
                .map(|(k, (id, p))| {
                    let own = show.drone(*id).unwrap().trajectory.at_clamped(t_end).z;
                    let per_row = (((hi.x - lo.x - 2.0) / PARKED_APART).floor().max(1.0)) as usize;
                    Point3::new(
                        p.x,
                        p.y,
                        (own + PARKED_APART * (k / per_row) as f64).clamp(lo.z + 1.0, hi.z - 1.0),
                    )
                })
                .collect();
            squeezed += spots
                .iter()
                .enumerate()
                .filter(|(i, p)| spots[..*i].iter().any(|q| (*p - q).norm() < PARKED_APART - 1e-9))
                .count();
        }
        assert!(
            squeezed > 0,
            "no row came closer than {PARKED_APART} m on its own"
        );
    }
}
