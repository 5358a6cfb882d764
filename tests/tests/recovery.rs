//! Recovery end to end, under the supervisor: after a simulated incident a recovery plan
//! may come early (every moved drone parked, planned around the fallen drones still in the
//! air: it starts before `t_end`), and one comes after `t_end`; then the simulated show's
//! picture comes back.
//!
//! The picture is measured by the telemetry stage (counters in `showguard status`, see
//! `procs/telemetry/src/stage.rs`): every visible slot is shown by its own drone while it
//! flies the show, or by the recovery drone sent to it once its LEDs are on; a slot shown
//! by nobody is missing. **Threshold** (documented in README "Recovery"): once every
//! recovery drone has joined its slot, at most the plan's unfilled vacancies are missing
//! and the RMS distance of the showing drones to the picture is below
//! [`RMS_THRESHOLD_MM`] (the simulated drones' own tracking error is a few centimetres).

#![allow(clippy::unwrap_used)]

use serde_json::Value;
use showguard_shared::config::Config;
use showguard_shared::ipc::{Bus, DroneSample, FleetHeader, PlanHeader, PlanPoint, plans_of, topic};
use showguard_shared::showfile::pipeline_show;
use showguard_tests::workspace_bin;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// RMS distance of the showing drones to the show's picture once recovered, mm.
const RMS_THRESHOLD_MM: u64 = 500;

fn sg(rt: &Path, ns: &str, args: &[&str]) -> Output {
    Command::new(workspace_bin("showguard"))
        .args(args)
        .env("SHOWGUARD_RUNTIME_DIR", rt)
        .env("SHOWGUARD_NAMESPACE", ns)
        .output()
        .unwrap()
}

/// Runs `down` when the test ends, whatever happens.
struct Down<'a>(&'a Path, &'a str);

impl Drop for Down<'_> {
    fn drop(&mut self) {
        let _ = sg(self.0, self.1, &["down"]);
    }
}

/// The telemetry stage's counters.
fn counters(rt: &Path, ns: &str) -> BTreeMap<String, u64> {
    let o = sg(rt, ns, &["status", "--format", "json"]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
    v["stages"]
        .as_array()
        .and_then(|a| a.iter().find(|s| s["name"] == "telemetry"))
        .and_then(|s| s["counters"].as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| v.as_u64().map(|x| (k.clone(), x)))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn after_an_incident_recovery_plans_come_once_parked_and_at_t_end_and_the_picture_comes_back() {
    let dir = tempfile::tempdir().unwrap();
    let rt = dir.path().join("rt");
    let ns = format!("sg-recovery-{}", std::process::id());
    let cfg = dir.path().join("cfg.toml");
    // 200 drones have 10 hidden spares; 5 fall (clustered), so spares + parked ≥ vacancies.
    let pipeline = "[pipeline]\ndrones = 200\nfallen = 5\nspeed = 3.0\nlead_in_s = 2.0\nrepeat = false\n";
    std::fs::write(
        &cfg,
        format!("{pipeline}\n[supervisor]\nheartbeat_timeout_ms = 5000\n"),
    )
    .unwrap();
    // The same show as the stages (the supervisor keys are the supervisor's).
    let config = Config::from_toml(pipeline, "test").unwrap();
    let show = pipeline_show(&config).unwrap();
    let bus = Bus::with_namespace("recovery-observer", &ns).unwrap();
    let recoveries = bus.subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY).unwrap();
    let fleet = bus.subscriber::<FleetHeader, DroneSample>(topic::FLEET).unwrap();
    let up = sg(&rt, &ns, &["--config", cfg.to_str().unwrap(), "up"]);
    let _down = Down(&rt, &ns);
    assert!(
        up.status.success(),
        "up failed: {}{}",
        String::from_utf8_lossy(&up.stdout),
        String::from_utf8_lossy(&up.stderr)
    );
    let logs = || {
        ["telemetry", "planner", "recovery"]
            .iter()
            .map(|s| {
                let o = sg(&rt, &ns, &["logs", s]);
                format!("--- {s}\n{}", String::from_utf8_lossy(&o.stdout))
            })
            .collect::<Vec<_>>()
            .join("\n")
    };
    // The recovery plans up to the one made at t_end, and the fleet's step when each
    // arrived.
    let mut fleet_step = 0u32;
    let deadline = Instant::now() + Duration::from_secs(90);
    let mut plans: Vec<(PlanHeader, Vec<PlanPoint>, u32)> = Vec::new();
    let mut before = None;
    loop {
        for (fh, _) in fleet.take_all().unwrap() {
            fleet_step = fleet_step.max(fh.step);
        }
        let got = recoveries.take_all().unwrap();
        if !got.is_empty() {
            for (fh, _) in fleet.take_all().unwrap() {
                fleet_step = fleet_step.max(fh.step);
            }
            before.get_or_insert_with(|| counters(&rt, &ns));
        }
        for (h, items) in got {
            eprintln!(
                "recovery plan: incident {}, t_end {}, start {}, fleet at {fleet_step}, {} drones, {} unfilled, collision-free {}",
                h.incident_id, h.t_end_step, h.t0_step, h.n_drones, h.n_unplaced, h.collision_free
            );
            plans.push((h, items, fleet_step));
        }
        if plans.last().is_some_and(|(h, _, _)| h.t0_step >= h.t_end_step) {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no recovery plan at t_end within 90 s ({} early):\n{}",
            plans.len(),
            logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = before.unwrap_or_default();
    eprintln!("at the first plan's arrival: {before:?}");
    let (h, _, at) = plans.last().unwrap();
    // The last comes after t_end: the fleet has reached t_end, and the plan starts after
    // it and (within 1/3 s of slack for a loaded machine) after its own arrival. Those
    // before it start before t_end (around the fallen drones still in the air).
    assert!(
        *at >= h.t_end_step,
        "plan arrived at fleet step {at} before t_end {}",
        h.t_end_step
    );
    assert!(
        h.t0_step >= h.t_end_step && h.t0_step + 10 >= *at,
        "plan starts at {} (fleet at {at}):\n{}",
        h.t0_step,
        logs()
    );
    for (e, _, at) in &plans[..plans.len() - 1] {
        assert!(
            e.t0_step < e.t_end_step && e.t0_step + 10 >= *at,
            "early plan starts at {}",
            e.t0_step
        );
    }
    for (p, _, _) in &plans {
        assert_eq!(
            p.collision_free,
            1,
            "recovery formation not collision-free:\n{}",
            logs()
        );
    }
    let n_drones: u32 = plans.iter().map(|(p, _, _)| p.n_drones).sum();
    assert!(n_drones >= 1, "nobody recovers anything:\n{}", logs());
    // At the first plan the picture has holes: the fallen drones' slots are missing.
    assert!(
        before.get("formation_missing").copied().unwrap_or(0) >= 1,
        "no hole in the picture at the first recovery: {before:?}"
    );
    let h = *h;
    // When every recovery drone has joined its slot (its plan coincides with the show from
    // there on; the latest such step, plus 2 s of show time) …
    let plans: Vec<(u32, showguard_shared::Trajectory)> =
        plans.iter().flat_map(|(_, items, _)| plans_of(items)).collect();
    let joined = plans
        .iter()
        .filter_map(|(_, t)| {
            let end = t.end_step();
            let last = t.at(end)?;
            let slot = show
                .drones()
                .iter()
                .find(|d| !d.hidden && d.trajectory.at(end).is_some_and(|q| (q - last).norm() < 1e-3))?;
            let mut s = end;
            while s > t.start_step()
                && t.at(s - 1)
                    .zip(slot.trajectory.at(s - 1))
                    .is_some_and(|(a, b)| (a - b).norm() < 1e-3)
            {
                s -= 1;
            }
            Some(s)
        })
        .collect::<Vec<_>>();
    assert!(!joined.is_empty(), "no recovery drone joins a slot");
    let target = joined.iter().max().copied().unwrap_or(0) + (2.0 / show.dt()) as u32;
    let deadline = Instant::now() + Duration::from_secs(60);
    let after = loop {
        let c = counters(&rt, &ns);
        if c.get("formation_step").copied().unwrap_or(0) >= u64::from(target) {
            break c;
        }
        assert!(
            Instant::now() < deadline,
            "fleet never reached step {target}: {c:?}\n{}",
            logs()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("after recovery (step ≥ {target}): {after:?}");
    let missing = after.get("formation_missing").copied().unwrap_or(u64::MAX);
    let rms = after.get("formation_rms_mm").copied().unwrap_or(u64::MAX);
    assert!(
        after.get("recovery_lit").copied().unwrap_or(0) >= joined.len() as u64,
        "not every recovery drone is lit: {after:?}"
    );
    assert!(
        missing <= u64::from(h.n_unplaced),
        "{missing} slots missing after recovery, {} unfilled: {after:?}\n{}",
        h.n_unplaced,
        logs()
    );
    assert!(
        rms < RMS_THRESHOLD_MM,
        "formation error {rms} mm ≥ {RMS_THRESHOLD_MM} mm after recovery: {after:?}"
    );
}
