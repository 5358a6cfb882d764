//! The `showguard` command line, run as a user would.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output};

fn showguard(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args(args)
        .output()
        .expect("run showguard")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn info_builtin_prints_a_summary() {
    let o = showguard(&["show", "info", "--builtin"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("525 (500 visible, 25 hidden spares)"), "{out}");
    assert!(
        out.contains("min distance") && out.contains("violations      0"),
        "{out}"
    );
}

#[test]
fn info_json_has_stable_keys() {
    let o = showguard(&[
        "show",
        "info",
        "--builtin",
        "--drones",
        "60",
        "--seed",
        "4",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for key in [
        "name",
        "drones",
        "visible",
        "hidden",
        "duration_s",
        "dt_s",
        "steps",
        "stage_min",
        "stage_max",
        "min_distance_m",
        "min_distance_drones",
        "min_distance_t_s",
        "max_speed_xy_mps",
        "max_speed_z_mps",
        "max_accel_mps2",
        "max_altitude_m",
        "violation_count",
        "violations",
    ] {
        assert!(v.get(key).is_some(), "missing key {key}");
    }
    assert_eq!(v["visible"], 60);
    assert_eq!(v["hidden"], 3);
    assert_eq!(v["violation_count"], 0);
    assert!(v["min_distance_m"].as_f64().unwrap() >= 2.0);
}

fn generate_then_validate(dir: &Path, file: &str) {
    let path = dir.join(file);
    let p = path.to_str().unwrap();
    let o = showguard(&["show", "generate", "--drones", "40", "--seed", "9", "--out", p]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = showguard(&["show", "validate", p, "--format", "json"]);
    assert!(
        o.status.success(),
        "validate failed: {}{}",
        stdout(&o),
        stderr(&o)
    );
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v["drones"], 42);
    assert_eq!(v["hidden"], 2);
    assert_eq!(v["violation_count"], 0, "{}", stdout(&o));
}

#[test]
fn generated_skyc_validates() {
    let dir = tempfile::tempdir().unwrap();
    generate_then_validate(dir.path(), "show.skyc");
}

#[test]
fn generated_native_file_validates() {
    let dir = tempfile::tempdir().unwrap();
    generate_then_validate(dir.path(), "show.sgshow");
}

#[test]
fn tight_limits_make_validate_fail_with_named_violations() {
    let dir = tempfile::tempdir().unwrap();
    let show = dir.path().join("s.sgshow");
    let cfg = dir.path().join("tight.toml");
    std::fs::write(&cfg, "[limits]\nmax_speed_xy = 1.0\n").unwrap();
    let o = showguard(&[
        "show",
        "generate",
        "--drones",
        "30",
        "--out",
        show.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = showguard(&[
        "--config",
        cfg.to_str().unwrap(),
        "show",
        "validate",
        show.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    let out = stdout(&o);
    assert!(
        out.contains("horizontal speed") && out.contains("drone 00"),
        "{out}"
    );
}

#[test]
fn broken_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.skyc");
    std::fs::write(&junk, b"definitely not a zip").unwrap();
    let o = showguard(&["show", "info", junk.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("junk.skyc"), "{}", stderr(&o));

    let o = showguard(&["show", "info", dir.path().join("missing.skyc").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("missing.skyc"), "{}", stderr(&o));

    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[grid]\ncell = \"big\"\n").unwrap();
    let o = showguard(&["--config", cfg.to_str().unwrap(), "config", "print"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("bad.toml") && stderr(&o).contains("cell"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn config_print_shows_defaults_and_overrides() {
    let o = showguard(&["config", "print"]);
    assert!(o.status.success());
    let out = stdout(&o);
    assert!(
        out.contains("cell = 0.5") && out.contains("radius = 0.3") && out.contains("min_spacing = 2.0"),
        "{out}"
    );
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(&cfg, "[drone]\nradius = 0.4\n").unwrap();
    let o = showguard(&["--config", cfg.to_str().unwrap(), "config", "print"]);
    assert!(stdout(&o).contains("radius = 0.4"));
}

#[test]
fn sim_run_prints_an_outcome_with_stable_keys() {
    let o = showguard(&[
        "sim", "run", "--drones", "120", "--fallen", "12", "--seed", "3", "--format", "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for key in [
        "strategy",
        "drones",
        "scheduled_failures",
        "detected",
        "secondary_hits",
        "cascade_failures",
        "active_conflicts",
        "down",
        "planned_drones",
        "parked",
        "plan_collision_free",
        "plan_valid",
        "compute_time_s",
        "t_first_onset_s",
        "t_last_down_s",
        "t_end_s",
        "hits",
    ] {
        assert!(v.get(key).is_some(), "missing key {key}");
    }
    assert_eq!(v["strategy"], "do-nothing");
    assert_eq!(v["scheduled_failures"], 12);
    assert!(v["down"].as_u64().unwrap() >= 10);
    let table = showguard(&["sim", "run", "--drones", "120", "--fallen", "12", "--seed", "3"]);
    assert!(stdout(&table).contains("secondary hits"));
}

#[test]
fn sim_run_writes_a_trace() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.csv");
    let o = showguard(&[
        "sim",
        "run",
        "--drones",
        "60",
        "--fallen",
        "6",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&trace).unwrap();
    assert!(text.starts_with("step,t,drone,x,y,z,status\n"));
    assert!(text.lines().count() > 63 * 10);
    assert!(text.contains(",down"));
}

#[test]
fn sim_dataset_writes_a_file_that_info_reads() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("d.sgds");
    let o = showguard(&[
        "sim",
        "dataset",
        "--episodes",
        "200",
        "--seed",
        "4",
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = showguard(&[
        "sim",
        "dataset",
        "info",
        file.to_str().unwrap(),
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v["episodes"], 200);
    let per_class: u64 = ["drop", "land", "rtl"]
        .iter()
        .map(|k| v[k]["episodes"].as_u64().unwrap())
        .sum();
    assert_eq!(per_class, 200);
    let table = showguard(&["sim", "dataset", "info", file.to_str().unwrap()]);
    assert!(stdout(&table).contains("rtl"));
    std::fs::write(&file, b"SGDATA\0\0\x07\0\0\0rest").unwrap();
    let o = showguard(&["sim", "dataset", "info", file.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("version 7"), "{}", stderr(&o));
}

/// The header and the rows of a `results.csv` whose strategy `keep` accepts, without
/// `plan_ms_max`, the only column that depends on the machine.
fn csv_without_timing(csv: &str, keep: impl Fn(&str) -> bool) -> Vec<String> {
    let header: Vec<&str> = csv.lines().next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name).expect(name);
    let (timing, strategy) = (col("plan_ms_max"), col("strategy"));
    csv.lines()
        .enumerate()
        .filter(|(i, l)| *i == 0 || l.split(',').nth(strategy).is_some_and(&keep))
        .map(|(_, l)| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| *i != timing)
                .map(|(_, c)| c)
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

#[test]
fn eval_strategies_scores_every_strategy_on_the_same_scenarios() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ev");
    let args = [
        "eval",
        "strategies",
        "--scenarios",
        "2",
        "--drones",
        "80",
        "--fallen",
        "6-10",
        "--seed",
        "5",
        "--cluster",
        "--out",
        out.to_str().unwrap(),
        "--format",
        "json",
    ];
    let o = showguard(&[&args[..], &["--jobs", "3"]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let rows = v["strategies"].as_array().expect("strategies");
    let names: Vec<&str> = rows.iter().map(|r| r["strategy"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "do-nothing",
            "hover",
            "land",
            "straight-line",
            "rrt-dag-cv",
            "rrt-dag-learned",
            "rrt-dag-oracle"
        ]
    );
    for r in rows {
        for key in [
            "strategy",
            "scenarios",
            "secondary_hits",
            "cascades",
            "valid_rate",
            "collision_free_rate",
            "conflicts",
            "plan_ms_p50",
            "plan_ms_p99",
            "vacancies_refilled_rate",
            "recovery_collision_free_rate",
            "recovery_s_p50",
            "recovery_s_max",
            "max_transit_s",
        ] {
            assert!(r.get(key).is_some(), "missing key {key} in {r}");
        }
        assert_eq!(r["scenarios"], 2);
    }
    for r in rows {
        let n = |k: &str| r[k].as_u64().unwrap();
        assert!(
            n("hits_undetected") + n("hits_on_planned") <= n("secondary_hits")
                && n("hits_undetected") + n("hits_within_reaction") <= n("secondary_hits")
                && n("hits_plan_late") <= n("hits_on_planned"),
            "the hit split exceeds the hits: {r}"
        );
    }
    let get = |name: &str| rows.iter().find(|r| r["strategy"] == name).unwrap();
    assert_eq!(get("do-nothing")["hits_on_planned"], 0, "do-nothing plans nobody");
    let hits = |name: &str| get(name)["secondary_hits"].as_u64().unwrap();
    assert!(
        hits("do-nothing") > 0,
        "clustered failures must hit someone under do-nothing"
    );
    assert!(
        hits("rrt-dag-oracle") < hits("do-nothing") && hits("rrt-dag-learned") < hits("do-nothing"),
        "planning must beat doing nothing: {v}"
    );
    assert!(
        get("do-nothing")["valid_rate"].is_null(),
        "do-nothing never plans"
    );
    for f in ["results.csv", "strategies.md", "strategies.png"] {
        assert!(out.join(f).exists(), "{f} not written");
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        1 + 2 * 7,
        "one row per scenario and strategy"
    );
    // The seed fully determines the scenarios and the realized outcomes, whether the
    // scenarios are flown side by side (above) or one after the other (here for three of
    // the strategies: each strategy flies its own copy of every scenario).
    let again_strategies = ["do-nothing", "rrt-dag-learned", "rrt-dag-oracle"];
    let again = showguard(
        &[
            &args[..],
            &["--jobs", "1", "--strategies", &again_strategies.join(",")],
        ]
        .concat(),
    );
    assert!(again.status.success(), "{}", stderr(&again));
    let w: serde_json::Value = serde_json::from_str(&stdout(&again)).expect("json");
    let w_rows = w["strategies"].as_array().unwrap();
    assert_eq!(w_rows.len(), again_strategies.len(), "{w}");
    for b in w_rows {
        let a = get(b["strategy"].as_str().unwrap());
        for key in [
            "secondary_hits",
            "cascades",
            "conflicts",
            "valid_rate",
            "collision_free_rate",
            "vacancies_refilled_rate",
        ] {
            assert_eq!(a[key], b[key], "{} {key}", a["strategy"]);
        }
    }
    // Only the rows of the strategies flown again.
    let comparable = |csv: &str| csv_without_timing(csv, |s| again_strategies.contains(&s));
    let csv1 = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let (side_by_side, one_by_one) = (comparable(&csv), comparable(&csv1));
    assert_eq!(one_by_one.len(), 1 + 2 * again_strategies.len());
    assert_eq!(side_by_side, one_by_one, "results.csv depends on --jobs");
}

#[test]
fn an_interrupted_eval_resumes_with_the_flights_it_kept() {
    let dir = tempfile::tempdir().unwrap();
    let (full, part) = (dir.path().join("full"), dir.path().join("part"));
    let args = |out: &Path, seed: &str| -> Vec<String> {
        [
            "eval",
            "strategies",
            "--scenarios",
            "3",
            "--drones",
            "80",
            "--fallen",
            "6-10",
            "--seed",
            seed,
            "--strategies",
            "do-nothing,rrt-dag-oracle",
            "--jobs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| (*s).to_string())
        .collect()
    };
    let run = |a: Vec<String>| showguard(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let o = run(args(&full, "11"));
    assert!(o.status.success(), "{}", stderr(&o));
    let flights = std::fs::read_to_string(full.join("flights.jsonl")).unwrap();
    let lines: Vec<&str> = flights.lines().collect();
    assert_eq!(lines.len(), 1 + 3 * 2, "a header and one line per flight");
    // Interrupted after three flights, in the middle of writing the fourth.
    std::fs::create_dir_all(&part).unwrap();
    let kept = format!("{}\n", lines[..4].join("\n"));
    std::fs::write(
        part.join("flights.jsonl"),
        format!("{kept}{}", &lines[4][..lines[4].len() / 2]),
    )
    .unwrap();
    let mut resume = args(&part, "11");
    resume.push("--resume".into());
    let o = run(resume.clone());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("3 flights kept"), "{}", stderr(&o));
    let after = std::fs::read_to_string(part.join("flights.jsonl")).unwrap();
    assert!(after.starts_with(&kept), "the kept flights stay as they were");
    assert_eq!(
        after.lines().count(),
        1 + 3 * 2,
        "the cut-short flight is flown again"
    );
    // The same report, but for the planning times (the machine's).
    let no_timing = |csv: &str| csv_without_timing(csv, |_| true);
    let read = |d: &Path| std::fs::read_to_string(d.join("results.csv")).unwrap();
    assert_eq!(no_timing(&read(&full)), no_timing(&read(&part)));
    // Another seed's flights are not this run's; a broken line is named.
    let mut other = args(&part, "12");
    other.push("--resume".into());
    let o = run(other);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("seed differs"), "{}", stderr(&o));
    let broken = after.replacen("\"strategy\"", "\"strat", 2);
    std::fs::write(part.join("flights.jsonl"), broken).unwrap();
    let o = run(resume);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("flights.jsonl line 2"), "{}", stderr(&o));
}

/// The row of the JSON report `v` whose `key` is `name`, in its array `list`.
fn row_of<'v>(v: &'v serde_json::Value, list: &str, key: &str, name: &str) -> &'v serde_json::Value {
    v[list]
        .as_array()
        .unwrap_or_else(|| panic!("no {list} rows: {v}"))
        .iter()
        .find(|r| r[key] == name)
        .unwrap_or_else(|| panic!("no {name} row: {v}"))
}

#[test]
fn bench_recovery_compares_the_bottleneck_assigner_with_greedy() {
    let o = showguard(&[
        "bench",
        "recovery",
        "--seeds",
        "1",
        "--repeats",
        "2",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let row = |m: &str| row_of(&v, "recovery", "method", m);
    for m in ["bottleneck", "greedy"] {
        let r = row(m);
        assert_eq!(r["vacancies"], 50);
        assert_eq!(r["hidden"], 150);
        assert_eq!(r["collision_free"], true);
        assert!(r["p50_ms"].as_f64().unwrap() > 0.0);
    }
    assert!(
        row("bottleneck")["bottleneck_s"].as_f64().unwrap()
            <= row("greedy")["bottleneck_s"].as_f64().unwrap() + 1e-9,
        "the bottleneck assignment is never slower to recover than greedy: {v}"
    );
}

/// `bench planner` times both planners on the same incidents, with CPU time beside the
/// wall clock, and the ratio it reports is the one of its own p99s.
#[test]
fn bench_planner_reports_both_planners_with_cpu_time_and_the_p99_ratio() {
    let o = showguard(&[
        "bench",
        "planner",
        "--drones",
        "300",
        "--incidents",
        "3",
        "--fallen",
        "8",
        "--movers",
        "0-100000",
        "--repeats",
        "2",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let row = |m: &str| row_of(&v, "planner", "planner", m);
    let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("no {k}: {v}"));
    let (rrt, line) = (row("rrt-dag"), row("straight-line"));
    for r in [rrt, line] {
        assert_eq!(r["drones"], 300);
        assert_eq!(r["predictor"], "ballistic", "the bench's default workload: {v}");
        assert!(f(r, "incidents") >= 1.0, "{v}");
        assert_eq!(r["repeats"], 2, "{v}");
        assert!(f(r, "p50_ms") > 0.0 && f(r, "p99_ms") >= f(r, "p50_ms"), "{v}");
        assert!(f(r, "p99_first_ms") > 0.0, "{v}");
        assert!(
            f(r, "plan_p50_ms") <= f(r, "p50_ms") + 1e-9,
            "planning is part of the total: {v}"
        );
        assert!(
            f(r, "cpu_p50_ms") > 0.0 && f(r, "cpu_p99_ms") >= f(r, "cpu_p50_ms"),
            "{v}"
        );
    }
    assert_eq!(f(rrt, "valid_rate"), 1.0, "{v}");
    let ratio = f(rrt, "p99_ms") / f(line, "p99_ms");
    assert!((f(rrt, "ratio_p99_vs_straight_line") - ratio).abs() < 1e-9, "{v}");
}

/// `bench planner --predictor` takes the rollouts of the predictor it names (the
/// product's learned one included), names an unknown one in its error, and `--movers`
/// measures only incidents with that many movers.
#[test]
fn bench_planner_takes_the_rollouts_of_the_predictor_it_is_given_and_the_movers_asked_for() {
    let args = |p: &'static str| {
        [
            "bench",
            "planner",
            "--drones",
            "300",
            "--incidents",
            "2",
            "--fallen",
            "8",
            "--predictor",
            p,
            "--movers",
            "10-40",
            "--format",
            "json",
        ]
    };
    let o = showguard(&args("learned"));
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let rrt = row_of(&v, "planner", "planner", "rrt-dag");
    assert_eq!(rrt["predictor"], "learned", "{v}");
    assert_eq!(rrt["movers_range"], serde_json::json!([10, 40]), "{v}");
    assert_eq!(rrt["incidents"], 2, "{v}");
    assert!(rrt["simulated"].as_u64().unwrap_or(0) >= 2, "{v}");
    let movers = rrt["mean_movers"].as_f64().unwrap_or(-1.0);
    assert!((10.0..=40.0).contains(&movers), "{v}");
    let o = showguard(&["bench", "planner", "--movers", "60-40"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--movers 60-40"), "{}", stderr(&o));
    let o = showguard(&args("oracle"));
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown predictor \"oracle\""),
        "{}",
        stderr(&o)
    );
}

/// The real stage processes answer every incident, and the recovery hop is the
/// recovery's work once the bench's fleet is at `t_end`, not the 20 s the fall takes.
#[test]
fn bench_pipeline_answers_every_incident_and_times_the_recovery_not_the_fall() {
    let o = showguard(&[
        "bench",
        "pipeline",
        "--drones",
        "200",
        "--incidents",
        "3",
        "--fallen",
        "5",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let row = &v["pipeline"][0];
    assert_eq!(row["drones"], 200, "{v}");
    assert_eq!(row["incidents"], 3, "{v}");
    for key in [
        "total_p50_ms",
        "total_p99_ms",
        "predictor_p50_ms",
        "fusion_p50_ms",
        "planner_p50_ms",
        "recovery_p50_ms",
    ] {
        assert!(row[key].as_f64().is_some_and(|x| x > 0.0), "{key}: {v}");
    }
    let recovery = row["recovery_p50_ms"].as_f64().unwrap();
    assert!(recovery < 10_000.0, "the recovery waited for the fall: {v}");
}

#[test]
fn bench_without_a_group_prints_one_combined_table_with_stable_keys() {
    let o = showguard(&["bench", "--only", "recovery", "--quick", "--format", "json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let rows = v["bench"].as_array().expect("bench rows");
    assert!(!rows.is_empty(), "{v}");
    for r in rows {
        for key in [
            "group",
            "case",
            "metric",
            "value",
            "unit",
            "baseline",
            "baseline_value",
            "ratio",
            "error",
        ] {
            assert!(r.get(key).is_some(), "missing key {key}: {r}");
        }
        assert_eq!(r["group"], "recovery");
        assert_eq!(r["baseline"], "greedy");
        assert!(r["error"].is_null(), "{r}");
        let (value, base, ratio) = (
            r["value"].as_f64().unwrap(),
            r["baseline_value"].as_f64().unwrap(),
            r["ratio"].as_f64().expect("numeric ratio"),
        );
        assert!(
            (ratio - value / base).abs() < 1e-9,
            "ratio is value / baseline value: {r}"
        );
    }
    assert!(
        rows.iter().any(|r| r["metric"] == "full recovery"),
        "the bottleneck-vs-greedy headline: {v}"
    );
}

#[test]
fn bench_only_rejects_an_unknown_group_by_name() {
    let o = showguard(&["bench", "--only", "recovery,nope"]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("nope") && err.contains("recovery") && err.contains("telemetry"),
        "{err}"
    );
}

#[test]
fn a_failing_bench_group_becomes_an_error_row_and_a_non_zero_exit() {
    // The ipc group makes its socket directory under TMPDIR: a regular file makes it fail.
    let dir = tempfile::tempdir().unwrap();
    let not_a_dir = dir.path().join("file");
    std::fs::write(&not_a_dir, b"").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args(["bench", "--only", "predictor,ipc", "--quick", "--format", "json"])
        .env("TMPDIR", &not_a_dir)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let rows = v["bench"].as_array().unwrap();
    assert_eq!(rows[0]["group"], "ipc", "ipc runs first: {v}");
    assert!(rows[0]["error"].as_str().is_some_and(|e| !e.is_empty()), "{v}");
    assert!(rows[0]["ratio"].is_null(), "{v}");
    assert!(
        rows[1..]
            .iter()
            .any(|r| r["group"] == "predictor" && r["ratio"].as_f64().is_some()),
        "the groups after a failed one still run: {v}"
    );
    assert!(stderr(&o).contains("failed: ipc"), "{}", stderr(&o));
}
