//! The RRT-DAG planner and its prioritized merge on real incidents: a generated show, a
//! cluster of fallen drones, ballistic rollouts, the real fusion.
#![allow(clippy::unwrap_used)]

use nalgebra::Vector3;
use showguard_fusion::{DroneRollouts, Fusion, FusionParams, fuse};
use showguard_planner::commanded::{By, Commanded};
use showguard_planner::prioritized::RrtDagPlanner;
use showguard_planner::risk::RiskField;
use showguard_planner::straight_line::StraightLine;
use showguard_planner::{MotionLimits, PlanOutcome, formation_with_show, parks_at};
use showguard_predictor::baseline::Ballistic;
use showguard_predictor::{FallenInput, Predictor, RolloutSpec, WindowPose};
use showguard_shared::footprint::{Body, Footprint};
use showguard_shared::grid::{Grid, GridSpec};
use showguard_shared::ipc::{plan_points, plans_of};
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showgen::{GenerateParams, generate};

struct Incident {
    show: Show,
    grid: Grid,
    body: Body,
    fusion: Fusion,
    failed: Vec<DroneId>,
}

/// `fallen` drones nearest to a random drone fail at a random time of the performance.
fn incident(drones: usize, fallen: usize, seed: u64) -> Incident {
    incident_at(drones, fallen, seed, 0)
}

/// [`incident`], detected `later` steps later.
fn incident_at(drones: usize, fallen: usize, seed: u64, later: u32) -> Incident {
    let show = generate(&GenerateParams {
        drones,
        seed,
        ..GenerateParams::default()
    })
    .unwrap();
    let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
    let body = Body::default();
    let (a, b) = showguard_sim::scenario::performance_window(&show, 15.0).unwrap();
    let t0 = a + (b - a) * (1 + seed as u32 % 7) / 9 + later;
    let visible: Vec<&showguard_shared::show::Drone> = show.drones().iter().filter(|d| !d.hidden).collect();
    // Around a drone high in the formation, so that the falls cross it.
    let mut high: Vec<&&showguard_shared::show::Drone> = visible.iter().collect();
    high.sort_by(|x, y| {
        y.trajectory
            .at_clamped(t0)
            .z
            .total_cmp(&x.trajectory.at_clamped(t0).z)
    });
    let centre = high[(seed as usize * 7) % (high.len() / 10).max(1)]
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
            let window = (t0 - 19..=t0)
                .map(|s| WindowPose {
                    step: s,
                    p: tr.at_clamped(s),
                    v: tr.velocity(s, dt) + Vector3::new(0.0, 0.0, -0.5),
                })
                .collect();
            FallenInput {
                drone: id.0,
                home: tr.points()[0],
                wind: nalgebra::Vector2::zeros(),
                window,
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

/// The independent check: the whole formation (movers and the drones that keep flying)
/// through the tile-by-tile collision check of `shared`.
fn full_check(inc: &Incident, out: &PlanOutcome) -> Result<(), showguard_shared::plan::PlanConflict> {
    let end = out
        .plan
        .plans
        .iter()
        .map(|p| p.trajectory.end_step())
        .max()
        .unwrap_or(inc.fusion.t_end);
    formation_with_show(&inc.show, &out.plan, inc.fusion.t0, end, &inc.failed)
        .check_collision_free(&inc.grid, &inc.body)?;
    // And as the recovery stage and the fleet receive it: positions rounded to `f32`.
    let wire = FormationPlan {
        plans: plans_of(&plan_points(&out.plan))
            .into_iter()
            .map(|(d, trajectory)| DronePlan {
                drone: DroneId(d),
                trajectory,
            })
            .collect(),
    };
    assert_eq!(wire.plans.len(), out.plan.plans.len());
    let whole = formation_with_show(&inc.show, &wire, inc.fusion.t0, end, &inc.failed);
    whole.check_collision_free(&inc.grid, &inc.body)?;
    // The movers keep the clearance from everyone: bodies of the planning radius do not
    // touch either (the show drones among themselves are the show's business).
    let movers: std::collections::HashSet<DroneId> = out.plan.plans.iter().map(|p| p.drone).collect();
    whole.check_collision_free_for(&inc.grid, &Body::of_radius(inc.body.planning_radius()), &movers)
}

#[test]
fn rrt_dag_plans_are_valid_collision_free_and_parked() {
    for seed in 1..=6 {
        let inc = incident(150, 6, seed);
        let started = std::time::Instant::now();
        let out = planner()
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, seed)
            .unwrap();
        let ms = started.elapsed().as_secs_f64() * 1e3;
        eprintln!(
            "seed {seed}: movers {} t0 {} t_end {} tiles {} planned in {ms:.0} ms",
            out.movers.len(),
            inc.fusion.t0,
            inc.fusion.t_end,
            inc.fusion.combined.len()
        );
        assert!(!out.movers.is_empty(), "seed {seed}: nobody moves");
        assert!(
            out.unplaced.is_empty(),
            "seed {seed}: unplaced {:?}",
            out.unplaced
        );
        assert_eq!(out.plan.plans.len(), out.movers.len());
        assert_eq!(out.collision, Ok(()), "seed {seed}");
        assert_eq!(
            full_check(&inc, &out),
            Ok(()),
            "seed {seed}: the independent check disagrees"
        );
        assert!(out.valid());
        // The parked drones stay clear of the drones that keep flying for the hold margin
        // after the deadline too (the show goes on around them until recovery moves them).
        let margin = (planner().hold_margin_s / inc.grid.spec().dt).round() as u32;
        let until = inc.fusion.t_end + margin;
        let held = FormationPlan {
            plans: out
                .plan
                .plans
                .iter()
                .map(|p| DronePlan {
                    drone: p.drone,
                    trajectory: p.trajectory.held_until(until),
                })
                .collect(),
        };
        assert_eq!(
            formation_with_show(&inc.show, &held, inc.fusion.t0, until, &inc.failed)
                .check_collision_free(&inc.grid, &inc.body),
            Ok(()),
            "seed {seed}: a parked drone meets the show within the hold margin"
        );
        let risk = RiskField::new(&inc.grid, &inc.body, &inc.fusion.combined);
        for p in &out.plan.plans {
            let t = &p.trajectory;
            assert_eq!(t.start_step(), inc.fusion.t0);
            assert!(t.end_step() >= inc.fusion.t_end);
            // Parked: at rest at the end, in the parking space unless reported outside it.
            let last = t.at(t.end_step()).unwrap();
            let before = t.at(t.end_step() - 1).unwrap();
            assert!(
                (last - before).norm() < 1e-9,
                "drone {} still moving at the end",
                p.drone
            );
            assert_eq!(
                parks_at(&inc.grid, &inc.body, &inc.fusion.parking, &last),
                !out.outside_parking.contains(&p.drone)
            );
            // Psafe = e^(−C*), checked against the occupancy's own product over the tiles.
            let fp = Footprint::of_trajectory(&inc.grid, &inc.body, t).unwrap();
            let direct = inc.fusion.combined.psafe(fp.tiles().iter().copied());
            let reported = out.psafe.iter().find(|(d, _)| *d == p.drone).unwrap().1;
            assert!((direct - reported).abs() < 1e-9, "psafe {direct} vs {reported}");
            assert!((risk.trajectory_cost(t, inc.fusion.t0) - (-reported.ln())).abs() < 1e-9);
            // Within the speed and acceleration limits.
            let lim = planner().limits;
            let dt = inc.grid.spec().dt;
            for s in t.start_step()..t.end_step() {
                let v: Vector3<f64> = t.velocity(s, dt);
                assert!(v.xy().norm() <= lim.max_speed_xy + 1e-9 && v.z.abs() <= lim.max_speed_z + 1e-9);
                if s > t.start_step() {
                    let a = (v - t.velocity(s - 1, dt)) / dt;
                    assert!(
                        a.norm() <= lim.max_accel * 1.02,
                        "drone {} accelerates at {:.2} m/s²",
                        p.drone,
                        a.norm()
                    );
                }
            }
        }
    }
}

/// A cascade as the planner stage sees it: the first detection (part of the cluster) is
/// planned against the show; one second later the whole cluster is planned against the
/// formation as the first plan commanded it, the parked drones in the way moved again.
/// Every mover of both plans is placed, and the whole formation (both plans, the drones
/// still flying their show) is collision-free.
#[test]
fn a_later_detection_is_planned_over_the_earlier_plan() {
    for seed in 1..=8 {
        let first = incident(150, 4, seed);
        let second = incident_at(150, 9, seed, 10);
        let (grid, body) = (&second.grid, &second.body);
        let out1 = planner()
            .plan(&first.show, grid, body, &first.fusion, &first.failed, seed)
            .unwrap();
        assert!(
            out1.valid(),
            "seed {seed}: first plan unplaced {:?}",
            out1.unplaced
        );
        let mut commanded = Commanded::new();
        commanded.record(By::Planner, &out1.plan);
        let mut failed = second.failed.clone();
        failed.extend(first.failed.iter().filter(|d| !second.failed.contains(d)));
        let now = commanded.show(&second.show).unwrap();
        let (t0, t_end) = (second.fusion.t0, second.fusion.t_end);
        let held = commanded.held_in_the_way(
            &now,
            grid,
            body,
            &failed,
            t0,
            planner().hold_until(&second.fusion, grid.spec().dt),
        );
        let out2 = planner()
            .plan_with(&now, grid, body, &second.fusion, &failed, &held, seed)
            .unwrap();
        eprintln!(
            "seed {seed}: first {} movers, then {} movers ({} held in the way)",
            out1.movers.len(),
            out2.movers.len(),
            held.len()
        );
        assert!(
            out2.unplaced.is_empty(),
            "seed {seed}: unplaced {:?}",
            out2.unplaced
        );
        assert_eq!(out2.collision, Ok(()), "seed {seed}");
        // The new parkers keep the parking spacing from the drones the first plan parked
        // and the second left where they are.
        let spacing = planner().limits.parking_spacing;
        for p2 in &out2.plan.plans {
            let e2 = p2.trajectory.at(p2.trajectory.end_step()).unwrap();
            for p1 in
                out1.plan.plans.iter().filter(|p| {
                    !failed.contains(&p.drone) && !out2.plan.plans.iter().any(|q| q.drone == p.drone)
                })
            {
                let e1 = p1.trajectory.at(p1.trajectory.end_step()).unwrap();
                assert!(
                    (e2 - e1).norm() >= spacing - 1e-9,
                    "seed {seed}: {} parks {:.2} m from {}, parked earlier",
                    p2.drone,
                    (e2 - e1).norm(),
                    p1.drone
                );
            }
        }
        commanded.record(By::Planner, &out2.plan);
        let whole = commanded.planner_formation(&failed, t_end).unwrap();
        let end = whole.plans.iter().map(|p| p.trajectory.end_step()).max().unwrap();
        let check = formation_with_show(&now, &whole, t0, end, &failed).check_collision_free(grid, body);
        assert_eq!(check, Ok(()), "seed {seed}: the whole formation collides");
    }
}

#[test]
fn same_seed_same_plan() {
    let inc = incident(120, 5, 4);
    let a = planner()
        .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 9)
        .unwrap();
    let b = planner()
        .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 9)
        .unwrap();
    let one = RrtDagPlanner {
        threads: 1,
        ..planner()
    }
    .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 9)
    .unwrap();
    assert_eq!(a, b);
    assert_eq!(a, one, "the plan depends on the number of threads");
}

/// The straight-line baseline ignores the other drones; the RRT-DAG's merge does not.
#[test]
fn rrt_dag_is_collision_free_where_the_straight_line_baseline_collides() {
    let inc = incident(150, 8, 5);
    let rrt = planner()
        .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 1)
        .unwrap();
    let straight = StraightLine {
        limits: planner().limits,
        ..StraightLine::default()
    }
    .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed)
    .unwrap();
    let mean = |o: &PlanOutcome| o.psafe.iter().map(|x| x.1).sum::<f64>() / o.psafe.len().max(1) as f64;
    eprintln!(
        "movers {}: mean psafe rrt-dag {:.4}, straight-line {:.4}; straight-line collision {:?}",
        rrt.movers.len(),
        mean(&rrt),
        mean(&straight),
        straight.collision
    );
    assert!(
        straight.collision.is_err(),
        "this incident was chosen because the baseline collides"
    );
    assert_eq!(rrt.collision, Ok(()));
    assert_eq!(full_check(&inc, &rrt), Ok(()));
    assert!(rrt.valid());
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 6, ..Default::default() })]

    /// Random incidents (show, time, cluster size, planner seed): the merged plan passes the
    /// independent formation check, every mover is parked (in the parking space unless
    /// reported outside it, [`PlanOutcome::outside_parking`]), and no
    /// planned path is less safe than `e^(−C*)` says.
    #[test]
    fn merge_is_collision_free_for_random_incidents(
        show_seed in 10u64..10_000,
        fallen in 2usize..7,
        plan_seed in 0u64..1_000,
    ) {
        let inc = incident(80, fallen, show_seed);
        let out = planner()
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, plan_seed)
            .unwrap();
        proptest::prop_assert_eq!(&out.collision, &Ok(()));
        proptest::prop_assert_eq!(full_check(&inc, &out), Ok(()));
        proptest::prop_assert!(out.valid(), "unplaced {:?}", out.unplaced);
        for p in &out.plan.plans {
            let last = p.trajectory.at(p.trajectory.end_step()).unwrap();
            proptest::prop_assert_eq!(
                parks_at(&inc.grid, &inc.body, &inc.fusion.parking, &last),
                !out.outside_parking.contains(&p.drone)
            );
            let fp = Footprint::of_trajectory(&inc.grid, &inc.body, &p.trajectory).unwrap();
            let direct = inc.fusion.combined.psafe(fp.tiles().iter().copied());
            let reported = out.psafe.iter().find(|(d, _)| *d == p.drone).unwrap().1;
            proptest::prop_assert!((direct - reported).abs() < 1e-9);
        }
    }
}

#[test]
fn a_refresh_just_before_touchdown_still_parks_every_mover() {
    // The fusion of a refresh when the last fallen drone is about to touch down: its
    // deadline is 1.2 s away. Movers flying at show speed still need to brake and park.
    let p = planner();
    let mut checked = 0;
    for seed in 1..=4 {
        let mut inc = incident(150, 6, seed);
        inc.fusion.t_end = inc.fusion.t0 + 12;
        let out = p
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, seed)
            .unwrap();
        assert!(
            out.valid(),
            "seed {seed}: unplaced {:?}, {:?}",
            out.unplaced,
            out.collision
        );
        full_check(&inc, &out).unwrap();
        let dt = inc.grid.spec().dt;
        for plan in &out.plan.plans {
            let t = &plan.trajectory;
            let pts = t.points();
            assert!(
                (pts[pts.len() - 1] - pts[pts.len() - 2]).norm() < 1e-9,
                "at rest at the end"
            );
            assert!(t.end_step() >= inc.fusion.t0 + p.min_actions(dt) * p.dag.action_steps);
            // The first step continues the show's motion (a fast mover cannot stop at once).
            let show = &inc.show.drone(plan.drone).unwrap().trajectory;
            let v = (t.at(inc.fusion.t0 + 1).unwrap() - t.at(inc.fusion.t0).unwrap()) / dt;
            assert!((v - show.velocity(inc.fusion.t0, dt)).norm() <= p.limits.max_accel * dt * 1.5 + 1e-6);
        }
        checked += out.plan.plans.len();
    }
    assert!(checked > 0, "nobody moved");
}

#[test]
fn a_parked_drone_that_finds_no_new_plan_stays_parked() {
    // A refresh finds a drone parked by an earlier plan now in the hit zone, and a DAG too
    // small to reach anywhere: it stays where it is (still parked: the plan stays valid)
    // while a mover flying its show with no plan is unplaced.
    let inc = incident(150, 6, 3);
    let t0 = inc.fusion.t0;
    let first = planner()
        .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 3)
        .unwrap();
    let evacuee = first.movers.first().map(|(d, _)| *d).expect("a mover");
    // Parked by an earlier plan, since a while, 3 m below a drone that falls now.
    let at = inc.show.drone(inc.failed[0]).unwrap().trajectory.at_clamped(t0) - Vector3::new(0.0, 0.0, 3.0);
    let mut commanded = Commanded::new();
    commanded.record(
        By::Planner,
        &FormationPlan {
            plans: vec![DronePlan {
                drone: evacuee,
                trajectory: showguard_shared::Trajectory::hover(t0 - 20, at, 400).unwrap(),
            }],
        },
    );
    let show = commanded.show(&inc.show).unwrap();
    let mut tiny = planner();
    tiny.dag.vertex_budget = 1;
    tiny.max_attempts = 1;
    // Without the rest-spot fallbacks (tested below), which would place both.
    tiny.rest_fallback = false;
    let out = tiny
        .plan(&show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 3)
        .unwrap();
    assert!(
        out.movers.iter().any(|(d, _)| *d == evacuee),
        "the parked drone is in the hit zone"
    );
    assert_eq!(out.kept, vec![evacuee]);
    assert!(!out.unplaced.contains(&evacuee));
    assert!(out.plan.plans.iter().all(|p| p.drone != evacuee));
    // Everyone else who had to move and got no plan flies its show: unplaced.
    assert_eq!(
        out.unplaced.len() + out.kept.len() + out.plan.plans.len(),
        out.movers.len()
    );
    assert!(!out.unplaced.is_empty());
}

#[test]
fn a_mover_without_a_parking_vertex_rests_outside_the_parking_space_where_that_is_free() {
    // A DAG too small to reach any parking cell: a mover whose rest spot (its start, when
    // at rest, or where it brakes to rest) and the way there are free of everyone and of
    // certain tiles parks there at that spot's risk (and brakes over plans accepted before,
    // made again around it, when only those refuse it); without the fallback the same
    // drone flies its show, unplaced.
    let mut tiny = planner();
    tiny.dag.vertex_budget = 1;
    tiny.max_attempts = 1;
    let mut off = tiny;
    off.rest_fallback = false;
    let mut braked = 0;
    for seed in 1..=3 {
        let inc = incident(150, 6, seed);
        let (t0, dt) = (inc.fusion.t0, inc.grid.spec().dt);
        let out = tiny
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, seed)
            .unwrap();
        let without = off
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, seed)
            .unwrap();
        assert!(without.outside_parking.is_empty());
        full_check(&inc, &out).unwrap();
        assert!(out.collision.is_ok(), "{:?}", out.collision);
        let risk = RiskField::new(&inc.grid, &inc.body, &inc.fusion.combined);
        for d in &out.outside_parking {
            // Placed by the fallback: the DAG could not, or its plan was taken back for a
            // drone that braked over it and the DAG could not make it again.
            assert!(
                without.unplaced.contains(d) || without.plan.plans.iter().any(|p| p.drone == *d),
                "seed {seed}: {d} is no mover"
            );
            assert!(!out.unplaced.contains(d));
            let plan = out
                .plan
                .plans
                .iter()
                .find(|p| p.drone == *d)
                .expect("a braked drone has a plan");
            let t = &plan.trajectory;
            let pts = t.points();
            assert!(t.end_step() >= inc.fusion.t_end, "held until the deadline");
            assert!(
                (pts[pts.len() - 1] - pts[pts.len() - 2]).norm() < 1e-9,
                "at rest at the end"
            );
            // It brakes from the show's motion within the acceleration limit.
            let show = &inc.show.drone(*d).unwrap().trajectory;
            let v0 = (t.at(t0 + 1).unwrap() - t.at(t0).unwrap()) / dt;
            assert!((v0 - show.velocity(t0, dt)).norm() <= tiny.limits.max_accel * dt + 1e-6);
            let vel: Vec<Vector3<f64>> = pts.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
            for w in vel.windows(2) {
                assert!(((w[1] - w[0]) / dt).norm() <= tiny.limits.max_accel + 1e-6);
            }
            // No certain tile on the way, and its reported Psafe is that of its tiles.
            let c = risk.trajectory_cost(t, t0);
            assert!(
                c < showguard_planner::rrt_dag::CERTAIN_TILE,
                "seed {seed}: {d} enters a Pr = 1 tile"
            );
            let (_, psafe) = out.psafe.iter().find(|(x, _)| x == d).unwrap();
            assert!(
                (psafe - (-c).exp()).abs() < 1e-6 * psafe.max(1e-12),
                "{psafe} vs {}",
                (-c).exp()
            );
        }
        assert!(
            out.unplaced.len() < without.unplaced.len() || without.unplaced.is_empty(),
            "seed {seed}: the fallback places drones the DAG could not ({} unplaced, {} without it)",
            out.unplaced.len(),
            without.unplaced.len()
        );
        braked += out.outside_parking.len();
    }
    assert!(braked > 0, "no mover rested outside the parking space");
}

/// A show whose file makes one drone that keeps flying jump a thousand kilometres away
/// and back during the incident (a broken keyframe): its bodies stretch across the
/// stage's diagonal for two steps. The planner still answers at once with a valid plan
/// (a reservation table once widened every query by the jump and took minutes).
#[test]
fn a_show_drone_that_jumps_far_away_does_not_stall_the_planner() {
    let inc = incident(150, 6, 2);
    let t0 = inc.fusion.t0;
    let centre = inc.show.drone(inc.failed[0]).unwrap().trajectory.at_clamped(t0);
    // The drone furthest from the fall keeps flying.
    let far = inc
        .show
        .drones()
        .iter()
        .filter(|d| !d.hidden && !inc.failed.contains(&d.id))
        .max_by(|a, b| {
            let da = (a.trajectory.at_clamped(t0) - centre).norm();
            let db = (b.trajectory.at_clamped(t0) - centre).norm();
            da.total_cmp(&db)
        })
        .unwrap()
        .id;
    let mut drones = inc.show.drones().to_vec();
    let d = &mut drones[far.0 as usize];
    let mut pts = d.trajectory.points().to_vec();
    pts[(t0 + 10) as usize] = nalgebra::Point3::new(1e6, 1e6, 1e6);
    d.trajectory = showguard_shared::Trajectory::new(0, pts).unwrap();
    let show = Show::new("jump", inc.show.dt(), *inc.show.stage(), drones).unwrap();
    let out = planner()
        .plan(&show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, 2)
        .unwrap();
    assert!(!out.movers.is_empty());
    assert!(
        !out.movers.iter().any(|m| m.0 == far),
        "the far drone is no mover"
    );
    assert_eq!(out.collision, Ok(()));
    assert!(out.valid(), "unplaced {:?}", out.unplaced);
    // The whole formation's check refuses the broken show itself (the drone out of the
    // stage); the movers' plans pass it on the show as it should have been.
    assert_eq!(full_check(&inc, &out), Ok(()));
}

/// A mover whose every way out meets one drone that keeps flying the show beside it (a
/// formation neighbour) is not left flying its show into the hit zone: that drone moves
/// too, planned first, and the mover is planned around it. Small DAGs make movers boxed in
/// often; every drone moved this way has a plan, and the whole formation stays
/// collision-free.
#[test]
fn a_mover_boxed_in_by_a_drone_that_keeps_flying_moves_that_drone_first() {
    let mut small = planner();
    small.dag.vertex_budget = 12;
    small.max_attempts = 1;
    small.rest_fallback = false;
    let mut promoted = 0;
    for seed in 1..=6 {
        let inc = incident(150, 6, seed);
        let must = showguard_planner::who_moves(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed);
        let out = small
            .plan(&inc.show, &inc.grid, &inc.body, &inc.fusion, &inc.failed, seed)
            .unwrap();
        full_check(&inc, &out).unwrap();
        assert!(out.collision.is_ok(), "{:?}", out.collision);
        for (d, _) in &out.movers {
            if must.iter().any(|(m, _)| m == d) {
                continue;
            }
            promoted += 1;
            assert!(!inc.failed.contains(d));
            assert!(
                out.plan.plans.iter().any(|p| p.drone == *d),
                "seed {seed}: {d} was moved off the show without a plan"
            );
            assert!(!out.unplaced.contains(d));
        }
    }
    assert!(promoted > 0, "no mover was boxed in by a drone that keeps flying");
}
