//! Property tests of the planner on incidents with certain tiles: a plan never enters a
//! tile with `Pr = 1` when the mover can avoid it, every mover parks in the parking space
//! (or is reported resting outside it), and `Psafe = e^(−C*)` of each path.
#![allow(clippy::unwrap_used)]

use nalgebra::Vector3;
use showguard_fusion::{DroneRollouts, Fusion, FusionParams, fuse};
use showguard_planner::prioritized::RrtDagPlanner;
use showguard_planner::risk::RiskField;
use showguard_planner::{MotionLimits, formation_with_show, parks_at};
use showguard_predictor::baseline::Ballistic;
use showguard_predictor::{FallenInput, Predictor, RolloutSpec, WindowPose};
use showguard_shared::footprint::{Body, Footprint};
use showguard_shared::grid::{Grid, GridSpec};
use showguard_shared::occupancy::Occupancy;
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showgen::{GenerateParams, generate};

struct Incident {
    show: Show,
    grid: Grid,
    body: Body,
    fusion: Fusion,
    failed: Vec<DroneId>,
}

/// `fallen` drones nearest to a high drone fail at a time of the performance; ballistic
/// rollouts, the real fusion.
fn incident(drones: usize, fallen: usize, seed: u64) -> Incident {
    let show = generate(&GenerateParams {
        drones,
        seed,
        ..GenerateParams::default()
    })
    .unwrap();
    let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
    let body = Body::default();
    let (a, b) = showguard_sim::scenario::performance_window(&show, 15.0).unwrap();
    let t0 = a + (b - a) * (1 + seed as u32 % 7) / 9;
    let mut visible: Vec<&showguard_shared::show::Drone> =
        show.drones().iter().filter(|d| !d.hidden).collect();
    visible.sort_by(|x, y| {
        y.trajectory
            .at_clamped(t0)
            .z
            .total_cmp(&x.trajectory.at_clamped(t0).z)
    });
    let centre = visible[(seed as usize * 7) % (visible.len() / 10).max(1)]
        .trajectory
        .at_clamped(t0);
    let mut by_dist: Vec<(f64, DroneId)> = visible
        .iter()
        .map(|d| ((d.trajectory.at_clamped(t0) - centre).norm(), d.id))
        .collect();
    by_dist.sort_by(|x, y| x.0.total_cmp(&y.0));
    let failed: Vec<DroneId> = by_dist.iter().take(fallen).map(|x| x.1).collect();
    let dt = show.dt();
    let inputs: Vec<FallenInput> = failed
        .iter()
        .map(|&id| {
            let tr = &show.drone(id).unwrap().trajectory;
            FallenInput {
                drone: id.0,
                home: tr.points()[0],
                wind: nalgebra::Vector2::zeros(),
                window: (t0 - 19..=t0)
                    .map(|s| WindowPose {
                        step: s,
                        p: tr.at_clamped(s),
                        v: tr.velocity(s, dt) + Vector3::new(0.0, 0.0, -0.5),
                    })
                    .collect(),
                neighbours: vec![],
            }
        })
        .collect();
    let spec = RolloutSpec {
        n: 32,
        horizon: 120,
        dt,
        seed,
    };
    let sets = Ballistic::default().predict(&inputs, &spec).unwrap();
    let rollouts: Vec<DroneRollouts<'_>> = sets
        .iter()
        .map(|s| DroneRollouts {
            drone: s.drone,
            start_step: s.start_step,
            paths: &s.paths,
        })
        .collect();
    let fusion = fuse(&grid, &body, t0, &rollouts, &FusionParams::default()).unwrap();
    Incident {
        show,
        grid,
        body,
        fusion,
        failed,
    }
}

fn planner() -> RrtDagPlanner {
    RrtDagPlanner {
        limits: MotionLimits::from(&showguard_shared::config::ShowLimits::default()),
        ..RrtDagPlanner::default()
    }
}

/// `Err` with the message unless `cond`.
macro_rules! assert_or {
    ($cond:expr, $($fmt:tt)+) => {
        let ok: bool = $cond;
        if !ok {
            return Err(format!($($fmt)+));
        }
    };
    ($cond:expr) => {
        let ok: bool = $cond;
        if !ok {
            return Err(stringify!($cond).to_string());
        }
    };
}

fn assert_eq_or<T: PartialEq + std::fmt::Debug>(a: T, b: T) -> Result<(), String> {
    if a == b {
        Ok(())
    } else {
        Err(format!("{a:?} != {b:?}"))
    }
}

/// Makes the fall zones' tiles with `Pr > q` from 1 s after `t0` on, more than 3 m from
/// where every mover starts, certain (`Pr = 1`), plans, and checks that no planned
/// footprint holds a certain tile, that the plan is valid and collision-free, that every
/// mover parks in the parking space and that `Psafe = e^(−C*)`. `Ok(false)` when nothing
/// was made certain or nobody moves.
fn avoids_certain_tiles(show_seed: u64, fallen: usize, q: f64, plan_seed: u64) -> Result<bool, String> {
    let mut inc = incident(80, fallen, show_seed);
    let movers = showguard_planner::who_moves(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed);
    let starts: Vec<nalgebra::Point3<f64>> = movers
        .iter()
        .map(|(id, _)| inc.show.drone(*id).unwrap().trajectory.at_clamped(inc.fusion.t0))
        .collect();
    let t0 = inc.fusion.t0;
    let g = inc.grid;
    let mut certain = 0usize;
    let entries: Vec<_> = inc
        .fusion
        .combined
        .iter()
        .map(|(t, p)| {
            let (c, s) = g.split_tile_key(t);
            let centre = g.cell_center(g.cell(c));
            let far = starts.iter().all(|q| (q - centre).norm() > 3.0);
            if p > q && s >= t0 + 10 && far {
                certain += 1;
                (t, 1.0)
            } else {
                (t, p)
            }
        })
        .collect();
    inc.fusion.combined = Occupancy::from_sorted(entries).unwrap();
    if certain == 0 || movers.is_empty() {
        return Ok(false);
    }
    let out = planner()
        .plan(
            &inc.show,
            &inc.grid,
            &inc.body,
            &inc.fusion,
            &inc.failed,
            plan_seed,
        )
        .unwrap();
    assert_or!(out.valid(), "unplaced {:?}", out.unplaced);
    let end = out
        .plan
        .plans
        .iter()
        .map(|p| p.trajectory.end_step())
        .max()
        .unwrap_or(inc.fusion.t_end);
    assert_eq_or(
        formation_with_show(&inc.show, &out.plan, t0, end, &inc.failed)
            .check_collision_free(&inc.grid, &inc.body),
        Ok(()),
    )?;
    let risk = RiskField::new(&inc.grid, &inc.body, &inc.fusion.combined);
    for p in &out.plan.plans {
        let fp = Footprint::of_trajectory(&inc.grid, &inc.body, &p.trajectory).unwrap();
        let hit = fp.tiles().iter().find(|&&t| inc.fusion.combined.get(t) >= 1.0);
        assert_or!(
            hit.is_none(),
            "drone {} enters certain tile {:?}",
            p.drone,
            hit.map(|&t| g.tile(t))
        );
        let last = p.trajectory.at(p.trajectory.end_step()).unwrap();
        assert_or!(
            parks_at(&inc.grid, &inc.body, &inc.fusion.parking, &last)
                != out.outside_parking.contains(&p.drone),
            "drone {} parks {} the parking space but is reported otherwise",
            p.drone,
            if out.outside_parking.contains(&p.drone) {
                "in"
            } else {
                "outside"
            }
        );
        let reported = out.psafe.iter().find(|(d, _)| *d == p.drone).unwrap().1;
        let direct = inc.fusion.combined.psafe(fp.tiles().iter().copied());
        assert_or!(reported > 0.0);
        assert_or!(
            (direct - reported).abs() < 1e-9,
            "psafe {} vs {}",
            direct,
            reported
        );
        let c = risk.trajectory_cost(&p.trajectory, t0);
        assert_or!((reported - (-c).exp()).abs() < 1e-12);
    }
    Ok(true)
}

/// An incident where a planner that ignored certain tiles enters one.
#[test]
fn plans_avoid_certain_tiles_on_a_known_incident() {
    assert_eq!(avoids_certain_tiles(4003, 5, 0.0, 0), Ok(true));
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 8,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20_261_213),
        ..Default::default()
    })]

    /// Random incidents with certain tiles the movers can avoid (see
    /// [`avoids_certain_tiles`]).
    #[test]
    fn plans_avoid_avoidable_certain_tiles(
        show_seed in 10u64..10_000,
        fallen in 2usize..6,
        q in 0.0f64..0.3,
        plan_seed in 0u64..1_000,
    ) {
        let checked = avoids_certain_tiles(show_seed, fallen, q, plan_seed);
        proptest::prop_assert!(checked.is_ok(), "{:?}", checked);
    }
}

/// Who moves is the same set, in show order, on one thread or several (the drones are
/// split over the threads): on incidents where some drones move and most do not.
#[test]
fn who_moves_answers_the_same_on_any_number_of_threads() {
    for seed in 1..=3 {
        let inc = incident(300, 6, seed);
        let zone = showguard_planner::risk::TileBlocks::of_zone(&inc.grid, &inc.fusion.hit_zone);
        let on = |threads: usize| {
            showguard_planner::who_moves_in(
                &inc.show,
                &inc.grid,
                &inc.body,
                &inc.fusion,
                &inc.failed,
                &zone,
                threads,
            )
        };
        let one = on(1);
        for threads in [2, 3, 7] {
            assert_eq!(one, on(threads), "seed {seed}, {threads} threads");
        }
        assert!(
            !one.is_empty() && one.len() < inc.show.drones().len() / 2,
            "seed {seed}: {} movers of {}",
            one.len(),
            inc.show.drones().len()
        );
    }
}
