//! The five stage processes, started as separate processes, carry incidents from the
//! simulated fleet to formation plans and recovery plans: every incident is answered by
//! exactly one plan and one recovery plan (a plan may cover older incidents that were still
//! pending, `first_incident_id..=incident_id`).

#![allow(clippy::unwrap_used)]

use showguard_shared::config::Config;
use showguard_shared::grid::Grid;
use showguard_shared::ipc::{Bus, IncidentHeader, PlanHeader, PlanPoint, WindowSample, plans_of, topic};
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::DroneId;
use showguard_shared::showfile::pipeline_show;
use showguard_tests::workspace_bin;
use std::collections::BTreeMap;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Kills the stage processes when the test ends, whatever happens.
struct Stages(Vec<(&'static str, Child)>);

impl Drop for Stages {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

type Seen = BTreeMap<u64, (IncidentHeader, Vec<PlanHeader>, Vec<PlanHeader>)>;

#[test]
fn incidents_flow_through_all_five_stages() {
    let dir = tempfile::tempdir().unwrap();
    let ns = format!("sg-e2e-{}", std::process::id());
    let cfg = dir.path().join("cfg.toml");
    let toml = "[pipeline]\ndrones = 100\nfallen = 8\nspeed = 4.0\nlead_in_s = 1.0\nrepeat = false\n";
    std::fs::write(&cfg, toml).unwrap();
    // The same show as the stages, for the independent collision check of the plans.
    let config = Config::from_toml(toml, "test").unwrap();
    let show = pipeline_show(&config).unwrap();
    let grid = Grid::new(*show.stage(), config.grid).unwrap();
    let mut plan_items: BTreeMap<u64, Vec<PlanPoint>> = BTreeMap::new();
    // Per drone, the recovery plans heard (publication time, trajectory), in order: the
    // planner plans around the drones the recoveries sent.
    let mut recovered: BTreeMap<u32, Vec<(u64, showguard_shared::Trajectory)>> = BTreeMap::new();
    // Listen before the stages start, so nothing is missed.
    let bus = Bus::with_namespace("e2e-observer", &ns).unwrap();
    let incidents = bus
        .subscriber::<IncidentHeader, WindowSample>(topic::INCIDENT)
        .unwrap();
    let plans = bus.subscriber::<PlanHeader, PlanPoint>(topic::PLAN).unwrap();
    let recoveries = bus.subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY).unwrap();
    let mut stages = Stages(Vec::new());
    for name in ["recovery", "planner", "fusion", "predictor", "telemetry"] {
        let log = std::fs::File::create(dir.path().join(format!("{name}.log"))).unwrap();
        let child = Command::new(workspace_bin("showguard"))
            .args(["--config", cfg.to_str().unwrap(), "stage", name])
            .env("SHOWGUARD_NAMESPACE", &ns)
            .env("SHOWGUARD_RUNTIME_DIR", dir.path())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap();
        stages.0.push((name, child));
    }
    let mut collect = |seen: &mut Seen| -> bool {
        let mut any = false;
        for (h, items) in incidents.take_all().unwrap() {
            assert!(h.n_fallen >= 1);
            assert!(
                items
                    .iter()
                    .all(|w| h.fallen[..h.n_fallen as usize].contains(&w.owner))
            );
            seen.entry(h.incident_id).or_insert((h, vec![], vec![]));
            any = true;
        }
        for (h, items) in plans.take_all().unwrap() {
            assert_eq!(items.len(), h.n_points as usize);
            plan_items.insert(h.incident_id, items.clone());
            assert!(
                seen.contains_key(&h.incident_id),
                "a plan answers a published incident"
            );
            for (_, v) in seen.range_mut(h.first_incident_id..=h.incident_id) {
                v.1.push(h);
            }
            any = true;
        }
        for (h, items) in recoveries.take_all().unwrap() {
            assert!(
                seen.contains_key(&h.incident_id),
                "a recovery plan answers a published incident"
            );
            for (d, t) in plans_of(&items) {
                recovered.entry(d).or_default().push((h.stamp_ns, t));
            }
            // An early recovery (before t_end, around the fallen drones still in the
            // air) does not answer its incident; the one at t_end does.
            if h.early == 1 {
                assert!(h.t0_step < h.t_end_step, "an early recovery starts before t_end");
                any = true;
                continue;
            }
            assert!(
                h.t0_step >= h.t_end_step,
                "the answering recovery starts after t_end"
            );
            for (_, v) in seen.range_mut(h.first_incident_id..=h.incident_id) {
                v.2.push(h);
            }
            any = true;
        }
        any
    };
    let answered =
        |seen: &Seen| !seen.is_empty() && seen.values().all(|(_, p, r)| !p.is_empty() && !r.is_empty());
    let mut seen = Seen::new();
    // Let the incident and its cascades stream in …
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut quiet_since = Instant::now();
    while Instant::now() < deadline && !(answered(&seen) && quiet_since.elapsed() > Duration::from_secs(3)) {
        if collect(&mut seen) {
            quiet_since = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for (name, c) in &mut stages.0 {
        let log = std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap_or_default();
        assert!(c.try_wait().unwrap().is_none(), "stage {name} died: {log}");
    }
    // … then stop the source and let the pipeline drain what is in flight.
    let _ = stages.0.last_mut().unwrap().1.kill();
    let drain = Instant::now() + Duration::from_secs(10);
    while Instant::now() < drain && !answered(&seen) {
        collect(&mut seen);
        std::thread::sleep(Duration::from_millis(20));
    }
    collect(&mut seen);
    assert!(!seen.is_empty(), "no incident within 30 s");
    for (id, (inc, p, r)) in &seen {
        assert_eq!(p.len(), 1, "incident {id}: exactly one plan, got {}", p.len());
        assert_eq!(
            r.len(),
            1,
            "incident {id}: exactly one recovery plan, got {}",
            r.len()
        );
        let plan = &p[0];
        if plan.incident_id != *id {
            eprintln!(
                "incident {id}: covered by the plan of incident {}",
                plan.incident_id
            );
            continue;
        }
        assert_eq!(
            &plan.fallen[..plan.n_fallen as usize],
            &inc.fallen[..inc.n_fallen as usize]
        );
        assert!(plan.t_end_step >= plan.t0_step);
        // A plan starts where the fleet will be once it is out, after the detection.
        assert!(
            plan.t0_step > inc.t0_step,
            "incident {id}: the plan starts at step {}, not after the detection at step {}",
            plan.t0_step,
            inc.t0_step
        );
        assert!(plan.detected_ns == inc.detected_ns && plan.stamp_ns >= inc.detected_ns);
        // The planner says collision-free and valid (every mover parked by t_end) …
        assert_eq!(plan.collision_free, 1, "incident {id}: plan not collision-free");
        let planner_log = || std::fs::read_to_string(dir.path().join("planner.log")).unwrap_or_default();
        assert_eq!(
            plan.n_unplaced,
            0,
            "incident {id}: movers left unplaced: {}",
            planner_log()
        );
        assert_eq!(plan.valid, 1, "incident {id}: plan not valid: {}", planner_log());
        // … and the shared collision check agrees on the whole formation: the movers'
        // plans and every other drone still flying its show, from t0 to the plan's end.
        let moved = plans_of(&plan_items[id]);
        assert_eq!(moved.len(), plan.n_drones as usize);
        // Every drone that failed so far (an incident lists those still in the air; the
        // planner treats the ones down since as gone too).
        let fallen: Vec<u32> = seen
            .range(..=*id)
            .flat_map(|(_, (h, _, _))| h.fallen[..h.n_fallen as usize].to_vec())
            .collect();
        let end = moved
            .iter()
            .map(|(_, t)| t.end_step())
            .max()
            .unwrap_or(plan.t_end_step);
        let mut all: Vec<DronePlan> = moved
            .iter()
            .map(|(d, t)| {
                assert!(
                    t.end_step() >= plan.t_end_step,
                    "drone {d} not parked until t_end"
                );
                DronePlan {
                    drone: DroneId(*d),
                    trajectory: t.clone(),
                }
            })
            .collect();
        for d in show.drones() {
            if fallen.contains(&d.id.0) || moved.iter().any(|(m, _)| *m == d.id.0) {
                continue;
            }
            let e = end.min(d.trajectory.end_step());
            // Flown at each step: the newest recovery plan started by then (a recovery
            // plan is checked against the formation as commanded when it is made), else
            // the show.
            if let Some(recs) = recovered.get(&d.id.0) {
                let pts = (plan.t0_step..=end)
                    .map(|s| {
                        recs.iter()
                            .rev()
                            .find(|(_, r)| r.start_step() <= s)
                            .map_or_else(|| d.trajectory.at_clamped(s), |(_, r)| r.at_clamped(s))
                    })
                    .collect();
                all.push(DronePlan {
                    drone: d.id,
                    trajectory: showguard_shared::Trajectory::new(plan.t0_step, pts).unwrap(),
                });
            } else if let Some(w) = d.trajectory.window(plan.t0_step.min(e), e) {
                all.push(DronePlan {
                    drone: d.id,
                    trajectory: w,
                });
            }
        }
        let check = FormationPlan { plans: all }.check_collision_free(&grid, &config.drone);
        if let Err(showguard_shared::plan::PlanConflict::Collision { a, b, tile }) = &check {
            let role = |d: &DroneId| {
                if moved.iter().any(|(m, _)| *m == d.0) {
                    "moved"
                } else {
                    "show"
                }
            };
            eprintln!(
                "DIAG {id}: {a} {} / {b} {} at step {} (t0 {}, t_end {}, plan end {end})",
                role(a),
                role(b),
                tile.step,
                plan.t0_step,
                plan.t_end_step
            );
            for (d, t) in &moved {
                if *d == a.0 || *d == b.0 {
                    eprintln!("DIAG moved {d}: steps {}..{}", t.start_step(), t.end_step());
                }
            }
        }
        assert_eq!(check, Ok(()), "incident {id}: the formation plan collides");
        eprintln!(
            "incident {id}: {} fallen, {} movers, collision-free {}, detect→plan {:.1} ms",
            inc.n_fallen,
            plan.n_drones,
            plan.collision_free,
            (plan.stamp_ns - inc.detected_ns) as f64 / 1e6
        );
    }
}
