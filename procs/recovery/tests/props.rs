//! Properties of recovery planning on generated shows and random incidents:
//!
//! * the bottleneck assignment is never worse than greedy-nearest (more vacancies filled,
//!   or as many and a latest rendezvous no later); nor is the merged plan (the merge may
//!   re-time transits that meet other drones; `plan_recovery` then keeps the greedy
//!   assignment's merge if it is better, and the 200-incident test reports how often);
//! * the recovery formation is collision-free, by the library's own check and by the
//!   shared `FormationPlan::check_collision_free` of the whole merged formation;
//! * every transit keeps within the speed and acceleration limits (discrete velocities and
//!   accelerations of the sampled plan, the joins to the drone's prior motion and to the
//!   slot included), and from its rendezvous on a drone flies exactly its slot's samples.
//!
//! And the acceptance figure: on 200 incidents where spares + parked ≥ vacancies, ≥ 95 %
//! of the vacancies are refilled and every plan is collision-free.

#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use showguard_planner::MotionLimits;
use showguard_recovery::bench::synthetic_incident;
use showguard_recovery::{Assigner, RecoveryInput, RecoveryParams, RecoveryPlan, plan_recovery};
use showguard_shared::footprint::Body;
use showguard_shared::grid::{Grid, GridSpec};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showgen::{GenerateParams, generate};
use std::collections::HashSet;
use std::sync::LazyLock;

/// Three generated shows (80 visible drones, 16 spares) and their grids.
static SHOWS: LazyLock<Vec<(Show, Grid)>> = LazyLock::new(|| {
    (1..=3)
        .map(|seed| {
            let show = generate(&GenerateParams {
                drones: 80,
                spares: Some(16),
                seed,
                ..GenerateParams::default()
            })
            .unwrap();
            let grid = Grid::new(*show.stage(), GridSpec::default()).unwrap();
            (show, grid)
        })
        .collect()
});

fn input<'a>(
    show: &'a Show,
    grid: &'a Grid,
    frac: f64,
    fallen: usize,
    parked: usize,
    seed: u64,
) -> RecoveryInput<'a> {
    // t_end somewhere in the show's middle 60 %.
    let n = show.n_steps() as f64;
    let t_end = (n * (0.2 + 0.6 * frac)) as u32;
    let (f, p) = synthetic_incident(show, t_end, fallen, parked, seed);
    RecoveryInput::from_incident(
        show,
        grid,
        Default::default(),
        MotionLimits::default(),
        t_end,
        t_end,
        &f,
        &p,
    )
    .unwrap()
}

fn plan(input: &RecoveryInput<'_>, assigner: Assigner) -> RecoveryPlan {
    plan_recovery(
        input,
        &RecoveryParams {
            assigner,
            ..RecoveryParams::default()
        },
    )
    .unwrap()
}

/// Every transit within the limits, then the slot exactly.
fn check_transits(input: &RecoveryInput<'_>, plan: &RecoveryPlan) -> Result<(), String> {
    let dt = input.show.dt();
    let lim = &input.limits;
    let tol = 1e-6;
    for a in &plan.assignments {
        let h = input.hidden.iter().find(|h| h.id == a.hidden).unwrap();
        let slot = &input.show.drone(a.slot).unwrap().trajectory;
        let t = &a.trajectory;
        if t.start_step() != input.start || t.end_step() != slot.end_step() {
            return Err(format!(
                "{}: plan spans {}..{}",
                a.hidden,
                t.start_step(),
                t.end_step()
            ));
        }
        if t.at(input.start) != Some(h.p) {
            return Err(format!("{}: does not start where the drone is", a.hidden));
        }
        for s in a.rendezvous_step..=slot.end_step() {
            if t.at(s) != slot.at(s) {
                return Err(format!("{}: leaves its slot at step {s}", a.hidden));
            }
        }
        let last = (a.rendezvous_step + 1).min(t.end_step());
        let mut prev_v = h.v;
        for s in input.start..last {
            let v = (t.at(s + 1).unwrap() - t.at(s).unwrap()) / dt;
            if s < a.rendezvous_step
                && (v.xy().norm() > lim.max_speed_xy * (1.0 + tol)
                    || v.z.abs() > lim.max_speed_z * (1.0 + tol))
            {
                return Err(format!("{}: speed {v:?} at step {s}", a.hidden));
            }
            let acc = (v - prev_v).norm() / dt;
            if acc > lim.max_accel * (1.0 + tol) {
                return Err(format!("{}: acceleration {acc} at step {s}", a.hidden));
            }
            prev_v = v;
        }
        if a.lit_from_step != a.rendezvous_step {
            return Err(format!(
                "{}: lit at {} not at its rendezvous",
                a.hidden, a.lit_from_step
            ));
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    #[test]
    fn bottleneck_never_worse_than_greedy_collision_free_and_within_limits(
        which in 0usize..3,
        frac in 0.0f64..1.0,
        fallen in 1usize..10,
        parked in 0usize..8,
        seed in 0u64..1_000,
    ) {
        let (show, grid) = &SHOWS[which];
        let input = input(show, grid, frac, fallen, parked, seed);
        let b = plan(&input, Assigner::Bottleneck);
        let g = plan(&input, Assigner::Greedy);
        // The assignment itself (what the assigner optimises) …
        let (bm, gm) = (&b.metrics, &g.metrics);
        prop_assert!(
            bm.assigned > gm.assigned
                || (bm.assigned == gm.assigned && bm.assigned_recovery_s <= gm.assigned_recovery_s + 1e-9),
            "assignment: bottleneck {bm:?} vs greedy {gm:?}"
        );
        for p in [&b, &g] {
            prop_assert!(p.collision.is_ok(), "{:?}: {:?}", p.assigner, p.collision);
            let merged = p.merged_formation(&input);
            prop_assert_eq!(merged.check_collision_free(grid, &input.body), Ok(()));
            // The drones the plan moves keep the clearance from everyone.
            let moved: HashSet<DroneId> = p.formation().plans.iter().map(|q| q.drone).collect();
            let planning = Body::of_radius(input.body.planning_radius());
            prop_assert_eq!(merged.check_collision_free_for(grid, &planning, &moved), Ok(()));
            if let Err(e) = check_transits(&input, p) {
                return Err(TestCaseError::fail(e));
            }
            prop_assert_eq!(p.assignments.len() + p.unfilled.len(), input.vacancies.len());
        }
        prop_assert!(bm.no_worse_than(gm, 1e-9), "plan: bottleneck {bm:?} vs greedy {gm:?}");
    }
}

#[test]
fn two_hundred_incidents_refill_at_least_95_percent_collision_free() {
    let (mut vacancies, mut filled, mut colliding, mut worse, mut compared) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut fallbacks = 0usize;
    for k in 0..200u64 {
        let (show, grid) = &SHOWS[(k % 3) as usize];
        let frac = ((k * 37) % 100) as f64 / 100.0;
        // Spares (16) + parked ≥ vacancies (fallen + parked): at most 16 fall.
        let fallen = 1 + (k as usize * 7) % 16;
        let parked = (k as usize * 5) % 9;
        let input = input(show, grid, frac, fallen, parked, k);
        let b = plan(&input, Assigner::Bottleneck);
        assert!(input.hidden.len() >= input.vacancies.len());
        vacancies += b.metrics.vacancies;
        filled += b.metrics.filled;
        colliding += usize::from(b.collision.is_err());
        if k % 20 == 0 {
            assert_eq!(
                b.merged_formation(&input).check_collision_free(grid, &input.body),
                Ok(())
            );
        }
        fallbacks += usize::from(b.metrics.greedy_fallback);
        if k % 4 == 0 {
            let g = plan(&input, Assigner::Greedy);
            compared += 1;
            worse += usize::from(!b.metrics.no_worse_than(&g.metrics, 1e-9));
        }
    }
    let rate = filled as f64 / vacancies as f64;
    eprintln!(
        "200 incidents: {filled}/{vacancies} vacancies refilled ({:.1} %), {colliding} colliding; \
         merged bottleneck plan later than greedy's in {worse}/{compared}; greedy merge kept in {fallbacks}/200",
        100.0 * rate
    );
    assert!(rate >= 0.95, "refilled {:.1} %", 100.0 * rate);
    assert_eq!(colliding, 0);
    assert_eq!(
        worse, 0,
        "bottleneck plan later than greedy's in {worse}/{compared}"
    );
}
