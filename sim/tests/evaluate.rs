//! Closed-loop scoring with the DoNothing baseline: cascades and determinism.

#![allow(clippy::unwrap_used)]

use nalgebra::Point3;
use showguard_shared::show::{Drone, DroneId, Show};
use showguard_shared::showgen::{GenerateParams, generate};
use showguard_shared::{Stage, Trajectory};
use showguard_sim::dynamics::FailureMode;
use showguard_sim::evaluate::{
    DoNothing, EvalConfig, Incident, Response, Strategy, StrategyError, Trace, evaluate,
};
use showguard_sim::fleet::ScheduledFailure;
use showguard_sim::params::{SimParams, Tumble, WindParams};
use showguard_sim::scenario::{Layout, Scenario, ScenarioParams};
use std::sync::Arc;

fn hover(name: &str, at: Point3<f64>) -> Drone {
    let pts = vec![at; 600];
    Drone {
        id: DroneId(0),
        name: name.into(),
        hidden: false,
        trajectory: Trajectory::new(0, pts).unwrap(),
        leds: vec![],
    }
}

/// Drone A hovers 2 m above drone B (offset sideways by `offset`), then drops.
fn drop_onto(offset: f64) -> showguard_sim::evaluate::Outcome {
    drop_onto_with(offset, &mut DoNothing)
}

fn drop_onto_with(offset: f64, strategy: &mut dyn Strategy) -> showguard_sim::evaluate::Outcome {
    drop_from(2.0, offset, strategy)
}

/// Drone A hovers `height` m above drone B (offset sideways by `offset`), then drops.
fn drop_from(height: f64, offset: f64, strategy: &mut dyn Strategy) -> showguard_sim::evaluate::Outcome {
    drop_from_with(height, offset, strategy, |_| {}).unwrap()
}

/// [`drop_from`] with the evaluation's configuration changed by `tweak`.
fn drop_from_with(
    height: f64,
    offset: f64,
    strategy: &mut dyn Strategy,
    tweak: impl Fn(&mut EvalConfig),
) -> Result<showguard_sim::evaluate::Outcome, showguard_sim::SimError> {
    let stage = Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]).unwrap();
    let a = hover("A", Point3::new(0.0, 0.0, 50.0 + height));
    let b = hover("B", Point3::new(offset, 0.0, 50.0));
    let c = hover("C", Point3::new(20.0, 0.0, 30.0));
    let show = Arc::new(Show::new("scripted", 0.1, stage, vec![a, b, c]).unwrap());
    let still = WindParams {
        mean: [0.0, 0.0],
        gust_sigma: 0.0,
        gust_tau: 5.0,
    };
    let scenario = Scenario {
        show,
        failures: vec![ScheduledFailure {
            drone: DroneId(0),
            onset: 10.0,
            mode: FailureMode::Drop,
        }],
        wind: still,
        seed: 1,
    };
    // Scripted physics: no tumble, so the fall is straight down.
    let params = SimParams {
        tumble: Tumble {
            lateral_sigma: 0.0,
            cd_area_spread: 0.0,
            ..Tumble::default()
        },
        ..SimParams::default()
    };
    let mut cfg = EvalConfig {
        params,
        ..EvalConfig::default()
    };
    tweak(&mut cfg);
    evaluate::<std::io::Sink>(&scenario, strategy, &cfg, None)
}

#[test]
fn drop_directly_onto_a_drone_below_is_one_hit_and_one_cascade() {
    let o = drop_onto(0.0);
    assert_eq!(o.secondary_hits, 1, "{o:?}");
    assert_eq!(o.cascade_failures, 1);
    assert_eq!(o.hits[0].a, DroneId(0));
    assert_eq!(o.hits[0].b, DroneId(1));
    // A fall of 1.4 m takes 0.53 s; the detection came 0.2–0.5 s after the onset, so
    // the hit was within the reaction time (0.63 s for 0.3 m bodies kept 0.2 m apart).
    assert_eq!(o.hits_within_reaction, 1);
    // Both end on the ground; C keeps flying.
    assert_eq!(o.down, 2);
    assert_eq!(o.active_conflicts, 0);
}

/// At its first call plans drone B to hover where it is (under the falling drone).
struct HoldB;

impl Strategy for HoldB {
    fn name(&self) -> &str {
        "hold-b"
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        Ok(Response {
            plan: Some(hover_here(incident, 1, 100)),
            ..Response::default()
        })
    }
}

/// A plan of `steps` samples that keeps drone `i` where its show has it at the incident.
fn hover_here(incident: &Incident<'_>, i: u32, steps: usize) -> showguard_shared::plan::FormationPlan {
    let at = incident.show.drones()[i as usize]
        .trajectory
        .at_clamped(incident.step);
    showguard_shared::plan::FormationPlan {
        plans: vec![showguard_shared::plan::DronePlan {
            drone: DroneId(i),
            trajectory: Trajectory::new(incident.step, vec![at; steps]).unwrap(),
        }],
    }
}

#[test]
fn a_hit_sooner_than_the_reaction_time_after_the_first_plan_is_a_plan_too_late() {
    // 2 m: the hit comes 0.03–0.33 s after the detection, and so after B's plan.
    let o = drop_from(2.0, 0.0, &mut HoldB);
    assert_eq!((o.secondary_hits, o.hits_on_planned), (1, 1), "{o:?}");
    assert_eq!(o.hits_plan_late, 1);
    // 10 m: the fall takes about 1.3 s, so B's plan had begun about 1 s before the hit.
    let o = drop_from(10.0, 0.0, &mut HoldB);
    assert_eq!((o.secondary_hits, o.hits_on_planned), (1, 1), "{o:?}");
    assert_eq!(o.hits_plan_late, 0);
    assert_eq!(o.hits_within_reaction, 0);
}

/// Parks drone B where it is at its call and recovers 2 s later (and again at `t_end`,
/// when it gives one) by moving C: the `k`-th recovery sends C to B's slot, meeting it
/// `transits[k]` steps after the recovery's step, or only hovers C past the list.
#[derive(Default)]
struct ParkB {
    t_end_after: Option<u32>,
    transits: Vec<u32>,
    recovered: Vec<u32>,
}

impl Strategy for ParkB {
    fn name(&self) -> &str {
        "park-b"
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        Ok(Response {
            plan: Some(hover_here(incident, 1, 10)),
            t_end: self.t_end_after.map(|d| incident.step + d),
            recover_at: Some(incident.step + 20),
            ..Response::default()
        })
    }

    fn recover(
        &mut self,
        incident: &Incident<'_>,
    ) -> Result<Option<showguard_sim::evaluate::Recovery>, StrategyError> {
        let transit = self.transits.get(self.recovered.len()).copied();
        self.recovered.push(incident.step);
        Ok(Some(showguard_sim::evaluate::Recovery {
            plan: hover_here(incident, 2, 10),
            vacancies: vec![DroneId(1)],
            assignments: transit
                .map(|t| (DroneId(1), DroneId(2), incident.step + t))
                .into_iter()
                .collect(),
            hidden: 1,
        }))
    }
}

/// A (at the origin, 52 m up) drops 10 s in beside B, C and the `others`: no wind.
fn a_drops_beside_b_and_c(others: Vec<Drone>) -> Scenario {
    let stage = Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]).unwrap();
    let a = hover("A", Point3::new(0.0, 0.0, 52.0));
    let b = hover("B", Point3::new(3.0, 0.0, 50.0));
    let c = hover("C", Point3::new(20.0, 0.0, 30.0));
    let drones = [a, b, c].into_iter().chain(others).collect();
    let show = Arc::new(Show::new("scripted", 0.1, stage, drones).unwrap());
    Scenario {
        show,
        failures: vec![ScheduledFailure {
            drone: DroneId(0),
            onset: 10.0,
            mode: FailureMode::Drop,
        }],
        wind: WindParams {
            mean: [0.0, 0.0],
            gust_sigma: 0.0,
            gust_tau: 5.0,
        },
        seed: 1,
    }
}

/// A drops beside B; D flies along y = `d_y` through x = 3 (where B hovers) 30 s after the
/// onset, long after the recovery's plan has ended.
fn park_b_and_fly_past(d_y: f64) -> showguard_sim::evaluate::Outcome {
    // D waits at x = -20 until 40 s, then flies +x at 2 m/s.
    let pts = (0..600)
        .map(|s| {
            let t = f64::from(s) * 0.1;
            Point3::new(-20.0 + 2.0 * (t - 40.0).max(0.0), d_y, 50.0)
        })
        .collect();
    let d = Drone {
        trajectory: Trajectory::new(0, pts).unwrap(),
        ..hover("D", Point3::origin())
    };
    let scenario = a_drops_beside_b_and_c(vec![d]);
    evaluate::<std::io::Sink>(&scenario, &mut ParkB::default(), &EvalConfig::default(), None).unwrap()
}

#[test]
fn a_recovery_is_checked_until_the_show_ends_with_the_drones_it_leaves_parked() {
    // D's show runs through the spot where B stays parked, 30 s after the recovery.
    let o = park_b_and_fly_past(0.0);
    assert_eq!(o.recovery_collision_free, Some(false), "{o:?}");
    // It assigned nobody: no transit.
    assert_eq!(o.max_transit_s, None);
    // 10 m to the side it meets nobody.
    let o = park_b_and_fly_past(10.0);
    assert_eq!(o.recovery_collision_free, Some(true), "{o:?}");
}

/// Does nothing, records when it is called, and says its picture is stale as told.
struct Watcher {
    stale: bool,
    calls: Vec<(u32, usize)>,
}

impl Strategy for Watcher {
    fn name(&self) -> &str {
        "watcher"
    }

    fn stale(&mut self, _incident: &Incident<'_>) -> bool {
        self.stale
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        self.calls.push((incident.step, incident.newly_detected.len()));
        Ok(Response::default())
    }
}

#[test]
fn a_stale_strategy_is_called_again_without_new_detections() {
    let mut quiet = Watcher {
        stale: false,
        calls: Vec::new(),
    };
    drop_onto_with(3.0, &mut quiet);
    assert_eq!(quiet.calls.len(), 1, "one detection, one call: {:?}", quiet.calls);
    assert_eq!(quiet.calls[0].1, 1);
    let mut stale = Watcher {
        stale: true,
        calls: Vec::new(),
    };
    drop_onto_with(3.0, &mut stale);
    assert!(stale.calls.len() > 2, "{:?}", stale.calls);
    assert_eq!(stale.calls[0], quiet.calls[0]);
    // The later calls bring no detection and keep the replan interval (1 s = 10 steps).
    for w in stale.calls.windows(2) {
        assert_eq!(w[1].1, 0);
        assert!(w[1].0 - w[0].0 >= 10, "{:?}", stale.calls);
    }
}

/// Always stale: plans drone B to hover where its show has it when the answer takes
/// effect, and records each call's `(step, plan_from)`.
struct Replanner {
    calls: Vec<(u32, u32)>,
}

impl Strategy for Replanner {
    fn name(&self) -> &str {
        "replanner"
    }

    fn stale(&mut self, _incident: &Incident<'_>) -> bool {
        true
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        self.calls.push((incident.step, incident.plan_from));
        let at = incident.show.drones()[1]
            .trajectory
            .at_clamped(incident.plan_from);
        Ok(Response {
            plan: Some(showguard_shared::plan::FormationPlan {
                plans: vec![showguard_shared::plan::DronePlan {
                    drone: DroneId(1),
                    trajectory: Trajectory::new(incident.plan_from, vec![at; 30]).unwrap(),
                }],
            }),
            ..Response::default()
        })
    }
}

#[test]
fn with_a_latency_plans_start_later_and_the_next_call_waits_for_the_answer() {
    let mut late = Replanner { calls: Vec::new() };
    let o = drop_from_with(3.0, 3.0, &mut late, |c| {
        c.latency_s = 0.5;
        c.replan_interval = 0.0;
    })
    .unwrap();
    assert!(late.calls.len() > 3, "{:?}", late.calls);
    assert_eq!(o.responses, late.calls.len());
    // The answer takes effect 5 steps (0.5 s) after the call, and the next call comes
    // when it has.
    assert!(
        late.calls.iter().all(|&(step, from)| from == step + 5),
        "{:?}",
        late.calls
    );
    assert!(
        late.calls.windows(2).all(|w| w[1].0 == w[0].1),
        "{:?}",
        late.calls
    );
    // Without latency: at once, and called again at the next step.
    let mut prompt = Replanner { calls: Vec::new() };
    drop_from_with(3.0, 3.0, &mut prompt, |c| c.replan_interval = 0.0).unwrap();
    assert_eq!(prompt.calls[0].0, late.calls[0].0, "the same detection");
    assert!(prompt.calls.iter().all(|&(step, from)| from == step));
    assert!(
        prompt.calls.windows(2).all(|w| w[1].0 == w[0].0 + 1),
        "{:?}",
        prompt.calls
    );
    // A negative latency is refused, by name.
    let e = drop_from_with(3.0, 3.0, &mut DoNothing, |c| c.latency_s = -1.0).unwrap_err();
    assert!(e.to_string().contains("latency -1 s"), "{e}");
}

/// Answers with an early recovery step and a later `t_end`; records its recoveries.
struct EarlyRecoverer {
    answered: Option<u32>,
    recovered: Vec<u32>,
}

impl Strategy for EarlyRecoverer {
    fn name(&self) -> &str {
        "early"
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        self.answered = Some(incident.step);
        Ok(Response {
            t_end: Some(incident.step + 100),
            recover_at: Some(incident.step + 20),
            ..Response::default()
        })
    }

    fn recover(
        &mut self,
        incident: &Incident<'_>,
    ) -> Result<Option<showguard_sim::evaluate::Recovery>, StrategyError> {
        self.recovered.push(incident.step);
        Ok(None)
    }
}

#[test]
fn the_longest_transit_of_any_recovery_is_reported() {
    // The early recovery sends C on a 3 s transit, the one at `t_end` on a 1.5 s one.
    let mut s = ParkB {
        t_end_after: Some(100),
        transits: vec![30, 15],
        ..ParkB::default()
    };
    let scenario = a_drops_beside_b_and_c(Vec::new());
    let o = evaluate::<std::io::Sink>(&scenario, &mut s, &EvalConfig::default(), None).unwrap();
    assert_eq!(s.recovered.len(), 2, "precondition: early and at t_end");
    let longest = o.max_transit_s.expect("a transit");
    assert!((longest - 3.0).abs() < 1e-9, "{longest} s over {:?}", s.recovered);
}

#[test]
fn a_strategy_recovering_early_is_asked_at_its_step_and_again_at_t_end() {
    let mut s = EarlyRecoverer {
        answered: None,
        recovered: Vec::new(),
    };
    drop_onto_with(3.0, &mut s);
    let t0 = s.answered.unwrap();
    assert_eq!(s.recovered, vec![t0 + 20, t0 + 100], "answered at {t0}");
}

/// Answers every call with its own recovery step, and asks to be called again (its
/// picture of the fallen drone stale) `refreshes` times.
struct StaleRecoverer {
    refreshes: usize,
    answered: Vec<u32>,
    recovered: Vec<u32>,
}

impl Strategy for StaleRecoverer {
    fn name(&self) -> &str {
        "stale"
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        self.answered.push(incident.step);
        Ok(Response {
            t_end: Some(incident.step + 100),
            recover_at: Some(incident.step + 20),
            ..Response::default()
        })
    }

    fn stale(&mut self, _incident: &Incident<'_>) -> bool {
        self.answered.len() <= self.refreshes
    }

    fn recover(
        &mut self,
        incident: &Incident<'_>,
    ) -> Result<Option<showguard_sim::evaluate::Recovery>, StrategyError> {
        self.recovered.push(incident.step);
        Ok(None)
    }
}

#[test]
fn a_strategy_refreshed_again_and_again_recovers_at_each_answers_step_not_after_the_last() {
    let mut s = StaleRecoverer {
        refreshes: 3,
        answered: Vec::new(),
        recovered: Vec::new(),
    };
    drop_onto_with(3.0, &mut s);
    assert_eq!(s.answered.len(), 4, "{:?}", s.answered);
    // Calls are a replan interval (10 steps) apart at least, so each answer's recovery
    // step comes in turn, the first long before the last call; then the incident's end.
    let last = *s.answered.last().unwrap();
    let expected: Vec<u32> = s
        .answered
        .iter()
        .map(|t| t + 20)
        .chain(std::iter::once(last + 100))
        .collect();
    assert!(
        s.answered.windows(2).all(|w| w[1] - w[0] >= 10),
        "{:?}",
        s.answered
    );
    assert!(expected[0] < last, "{:?}", s.answered);
    assert_eq!(s.recovered, expected, "answered at {:?}", s.answered);
}

#[test]
fn drop_beside_a_drone_is_no_hit() {
    let o = drop_onto(3.0);
    assert_eq!(o.secondary_hits, 0, "{o:?}");
    assert_eq!(o.cascade_failures, 0);
    assert_eq!(o.down, 1);
}

fn show500() -> Arc<Show> {
    Arc::new(
        generate(&GenerateParams {
            drones: 200,
            seed: 2,
            ..GenerateParams::default()
        })
        .unwrap(),
    )
}

#[test]
fn same_seed_same_outcome_other_seed_differs() {
    let show = show500();
    let params = ScenarioParams {
        fallen: 30,
        ..ScenarioParams::default()
    };
    let run = |seed: u64| {
        let sc = Scenario::random(show.clone(), &params, seed).unwrap();
        let mut o = evaluate::<std::io::Sink>(&sc, &mut DoNothing, &EvalConfig::default(), None).unwrap();
        // Wall-clock times are the only thing a rerun may change.
        o.compute_time_s = 0.0;
        o.response_ms.iter_mut().for_each(|t| *t = 0.0);
        (sc.failures.clone(), o)
    };
    let (fa, a) = run(5);
    let (fb, b) = run(5);
    let (fc, c) = run(6);
    assert_eq!(fa, fb);
    assert_eq!(a, b);
    assert_ne!(fa, fc);
    assert_ne!((a.hits.clone(), a.t_end_s), (c.hits.clone(), c.t_end_s));
}

#[test]
fn clustered_failures_cause_secondary_hits_under_do_nothing() {
    let show = show500();
    let params = ScenarioParams {
        fallen: 40,
        layout: Layout::Clustered,
        ..ScenarioParams::default()
    };
    let mut total_hits = 0;
    for seed in 0..4 {
        let sc = Scenario::random(show.clone(), &params, seed).unwrap();
        let o = evaluate::<std::io::Sink>(&sc, &mut DoNothing, &EvalConfig::default(), None).unwrap();
        assert_eq!(o.scheduled_failures, 40);
        assert!(o.detected >= 40, "{o:?}");
        assert!(o.down >= 40 - 5, "most failed drones reach the ground: {o:?}");
        assert_eq!(o.plan_valid, None);
        total_hits += o.secondary_hits;
    }
    assert!(
        total_hits > 0,
        "a dense formation with 40 clustered failures must see hits"
    );
}

#[test]
fn trace_has_a_row_per_drone_and_step() {
    let show = show500();
    let sc = Scenario::random(
        show.clone(),
        &ScenarioParams {
            fallen: 5,
            ..ScenarioParams::default()
        },
        3,
    )
    .unwrap();
    let mut buf = Vec::new();
    let mut trace = Trace::new(&mut buf).unwrap();
    let o = evaluate(&sc, &mut DoNothing, &EvalConfig::default(), Some(&mut trace)).unwrap();
    let text = String::from_utf8(buf).unwrap();
    let rows = text.lines().count() - 1;
    let steps = ((o.t_end_s - (sc.first_onset() - 3.0)) / 0.1).round() as usize;
    assert!(
        rows.abs_diff(steps * show.drones().len()) <= show.drones().len(),
        "{rows} rows, {steps} steps"
    );
    assert!(text.starts_with("step,t,drone,x,y,z,status"));
}

/// A plan that starts later than the drone's current plan takes over only from its first
/// step: in between the drone holds what it was told before, not its show position.
#[test]
fn a_later_plan_takes_over_from_its_first_step() {
    let stage = Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]).unwrap();
    let show = Arc::new(Show::new("one", 0.1, stage, vec![hover("A", Point3::new(0.0, 0.0, 50.0))]).unwrap());
    let still = SimParams {
        wind: WindParams {
            mean: [0.0, 0.0],
            gust_sigma: 0.0,
            gust_tau: 5.0,
        },
        ..SimParams::default()
    };
    let mut fleet = showguard_sim::fleet::Fleet::new(show, still, 0.3, vec![], 0.0, 1);
    // Sent 3 m sideways from step 1 (slowly), then at step 60 a plan from step 100 on.
    let away: Vec<Point3<f64>> = (0..=30)
        .map(|k| Point3::new(0.1 * f64::from(k), 0.0, 50.0))
        .collect();
    fleet.set_plan(DroneId(0), Trajectory::new(1, away).unwrap());
    for _ in 0..60 {
        fleet.advance();
    }
    let later = Trajectory::hover(100, Point3::new(3.0, 2.0, 50.0), 50).unwrap();
    fleet.set_plan(DroneId(0), later);
    for _ in 60..95 {
        fleet.advance();
        let p = fleet.states()[0].p;
        assert!(
            (p - Point3::new(3.0, 0.0, 50.0)).norm() < 0.3,
            "drifted to {p} at step {}",
            fleet.step_index()
        );
    }
    for _ in 95..140 {
        fleet.advance();
    }
    assert!((fleet.states()[0].p - Point3::new(3.0, 2.0, 50.0)).norm() < 0.3);
}

/// The wind and a failing drone's fall do not depend on what else fails: strategies are
/// compared on the same weather and the same falls (common random numbers), however many
/// cascades one of them lets happen.
#[test]
fn the_wind_and_each_fall_are_the_same_whatever_else_fails() {
    let stage = Stage::new([-100.0, -100.0, 0.0], [100.0, 100.0, 100.0]).unwrap();
    let drones: Vec<Drone> = [(-40.0, 0.0), (0.0, 0.0), (40.0, 0.0), (0.0, 40.0)]
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| Drone {
            id: DroneId(i as u32),
            ..hover(&format!("d{i}"), Point3::new(x, y, 60.0))
        })
        .collect();
    let show = Arc::new(Show::new("four", 0.1, stage, drones).unwrap());
    let fail = |d: u32, mode: FailureMode| ScheduledFailure {
        drone: DroneId(d),
        onset: 1.0,
        mode,
    };
    let one = vec![fail(0, FailureMode::Drop)];
    let two = vec![
        fail(0, FailureMode::Drop),
        fail(2, FailureMode::Land { gps: false }),
    ];
    let fly = |schedule: Vec<ScheduledFailure>| {
        let mut fleet =
            showguard_sim::fleet::Fleet::new(show.clone(), SimParams::default(), 0.3, schedule, 0.0, 7);
        (0..40)
            .map(|_| {
                fleet.advance();
                (
                    fleet.wind(),
                    fleet.states()[0].p,
                    fleet.states()[1].p,
                    fleet.states()[3].p,
                )
            })
            .collect::<Vec<_>>()
    };
    let (a, b) = (fly(one), fly(two));
    assert!(a.iter().any(|x| x.0.norm() > 0.0), "the wind blows");
    for (step, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(
            x, y,
            "step {step}: wind, the fall of #0 and the hover of #1 and #3"
        );
    }
}

/// Never stale; records the step of each call and the drones it was handed.
struct DetectionLog {
    calls: Vec<(u32, Vec<DroneId>)>,
}

impl Strategy for DetectionLog {
    fn name(&self) -> &str {
        "detection-log"
    }

    fn respond(&mut self, incident: &Incident<'_>) -> Result<Response, StrategyError> {
        self.calls.push((incident.step, incident.newly_detected.to_vec()));
        Ok(Response::default())
    }
}

/// Two drones far apart drop half a second apart; the calls the strategy gets.
fn two_drops(tweak: impl Fn(&mut EvalConfig)) -> Vec<(u32, Vec<DroneId>)> {
    let stage = Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]).unwrap();
    let a = hover("A", Point3::new(-20.0, 0.0, 50.0));
    let b = hover("B", Point3::new(20.0, 0.0, 50.0));
    let c = hover("C", Point3::new(0.0, 20.0, 30.0));
    let show = Arc::new(Show::new("scripted", 0.1, stage, vec![a, b, c]).unwrap());
    let scenario = Scenario {
        show,
        failures: [(0, 10.0), (1, 10.5)]
            .into_iter()
            .map(|(d, onset)| ScheduledFailure {
                drone: DroneId(d),
                onset,
                mode: FailureMode::Drop,
            })
            .collect(),
        wind: WindParams {
            mean: [0.0, 0.0],
            gust_sigma: 0.0,
            gust_tau: 5.0,
        },
        seed: 1,
    };
    let mut cfg = EvalConfig::default();
    tweak(&mut cfg);
    let mut log = DetectionLog { calls: Vec::new() };
    evaluate::<std::io::Sink>(&scenario, &mut log, &cfg, None).unwrap();
    log.calls
}

#[test]
fn a_detection_is_handed_over_at_once_unless_a_detection_interval_holds_it() {
    // By default each detection gets its own call at the step it is made.
    let at_once = two_drops(|_| {});
    assert_eq!(at_once.len(), 2, "{at_once:?}");
    assert_eq!(at_once[0].1, vec![DroneId(0)]);
    assert_eq!(at_once[1].1, vec![DroneId(1)]);
    let gap = at_once[1].0 - at_once[0].0;
    assert!((1..10).contains(&gap), "{at_once:?}");
    // With a 1 s detection interval the second drop waits for it: one second after the
    // first call at the earliest (the same detections, so the same first call).
    let held = two_drops(|c| c.detection_interval = 1.0);
    assert_eq!(held.len(), 2, "{held:?}");
    assert_eq!(held[0], at_once[0]);
    assert_eq!(held[1].0, at_once[0].0 + 10, "{held:?}");
    assert_eq!(held[1].1, vec![DroneId(1)]);
}
