//! `showguard bench` without a group: every benchmark group (`ipc`, `pipeline`,
//! `predictor`, `planner`, `recovery`, `telemetry`) one after the other, through the same
//! library functions as `showguard bench <group>`, summed up in ONE table of headline rows.
//!
//! Each row is one figure of one group against the baseline that group already compares
//! with: `group`, `case`, `metric`, `value`, `unit`, `baseline`, `baseline value` and
//! `ratio` = value / baseline value (so below 1 means smaller than the baseline; note that
//! `bench ipc` itself prints the inverse, "× faster than UDS"). Groups without a baseline
//! (`pipeline`, telemetry's latencies) have none: `null` in JSON, `—` in the table.
//!
//! Sizes: the groups keep their standalone defaults, except two that are shortened so the
//! whole run stays near 10 minutes on two cores (see [`Sizes::all_run`]; the table's footer
//! says so): `pipeline` runs 10 incidents at 1,000 drones (standalone: 200 incidents at 500
//! and 1,000 drones; each incident takes about 20 s because the recovery stage waits for the
//! fleet to reach the plan's end), and telemetry's load run lasts 30 s (standalone: 60 s).
//!
//! `--quick` runs every group at smoke-test sizes ([`Sizes::quick`]), for CI and a check
//! that all groups work; its figures are not for reporting (the footer says so).
//!
//! A failing group (an error or a panic, e.g. a busy port) does not stop the others: it
//! becomes an error row (`"error"` in JSON, an `error:` line in the table) and the command
//! exits with 1 at the end.
//!
//! JSON keys (stable): `{"bench": [{"group", "case", "metric", "value", "unit",
//! "baseline", "baseline_value", "ratio", "error"}]}`; every key is present in every row,
//! `null` where it does not apply (`error` is `null` on a measured row, the figures are
//! `null` on an error row).

use crate::{bench, bench_predictor, bench_telemetry};
use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::Serialize;
use showguard_shared::config::Config;
use showguard_supervisor::output::{Format, emit};
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

/// A benchmark group, in the order the all-run runs them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
pub enum Group {
    /// `bench ipc`: iceoryx2 against Unix socket + bincode.
    Ipc,
    /// `bench pipeline`: detection → plan through the real stage processes.
    Pipeline,
    /// `bench predictor`: the learned model against the cv and ballistic baselines.
    Predictor,
    /// `bench planner`: the RRT-DAG against the straight-line baseline.
    Planner,
    /// `bench recovery`: the bottleneck assignment against greedy-nearest.
    Recovery,
    /// `bench telemetry`: detection latency per detector and the load run.
    Telemetry,
}

impl Group {
    /// Every group, in run order.
    pub const ALL: [Group; 6] = [
        Group::Ipc,
        Group::Pipeline,
        Group::Predictor,
        Group::Planner,
        Group::Recovery,
        Group::Telemetry,
    ];

    /// The group's name, as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Group::Ipc => "ipc",
            Group::Pipeline => "pipeline",
            Group::Predictor => "predictor",
            Group::Planner => "planner",
            Group::Recovery => "recovery",
            Group::Telemetry => "telemetry",
        }
    }
}

/// The arguments of `showguard bench` without a group.
#[derive(clap::Args, Debug)]
pub struct AllArgs {
    /// Only these groups (comma-separated; default all). They run in the order ipc,
    /// pipeline, predictor, planner, recovery, telemetry, whatever the order given.
    #[arg(long, value_delimiter = ',', value_enum, value_name = "GROUP")]
    pub only: Vec<Group>,
    /// Smoke-test sizes (see [`Sizes::quick`]): every group runs its real code at a
    /// fraction of its size, in seconds instead of minutes. For CI and a quick check that
    /// the groups work; the figures are too noisy to report.
    #[arg(long)]
    pub quick: bool,
    /// Output format (JSON: `{"bench": [{"group", "case", "metric", "value", "unit",
    /// "baseline", "baseline_value", "ratio", "error"}]}`).
    #[arg(long, value_enum, default_value_t)]
    pub format: Format,
}

/// The sizes of one all-run.
#[derive(Debug, Clone)]
pub struct Sizes {
    /// `bench predictor`: fallen drones, rollouts, steps, timed calls.
    pub predictor: (usize, usize, usize, usize),
    /// `bench pipeline`: fleet sizes, incidents per size, fallen per incident.
    pub pipeline: (Vec<usize>, usize, usize),
    /// `bench planner`: drones, incidents, fallen per incident, movers range counted,
    /// timings per incident.
    pub planner: (usize, usize, usize, (usize, usize), usize),
    /// `bench recovery`: seeds, plans per method and seed.
    pub recovery: (Vec<u64>, usize),
    /// `bench telemetry`: latency-run drones, fallen, load-run drones, load-run seconds.
    pub telemetry: (usize, usize, usize, f64),
    /// Whether these are the [`Sizes::quick`] smoke-test sizes (the footer says so).
    pub quick: bool,
}

impl Sizes {
    /// The all-run's sizes: the standalone defaults, except `pipeline` (10 incidents at
    /// 1,000 drones instead of 200 at 500 and 1,000) and telemetry's load run (30 s, not 60).
    pub fn all_run() -> Self {
        Self {
            predictor: (50, 64, 60, 30),
            pipeline: (vec![1000], 10, 10),
            planner: (1000, 50, 12, (40, 60), 3),
            recovery: (vec![1, 2, 3], 20),
            telemetry: (200, 40, 1000, 30.0),
            quick: false,
        }
    }

    /// `--quick`: the smallest sizes at which every group still runs its whole path
    /// (the real stage processes, the model, both assigners at the full 50 × 150 problem
    /// of `bench recovery`, the load run), one seed or a few calls each.
    pub fn quick() -> Self {
        Self {
            predictor: (10, 16, 30, 3),
            pipeline: (vec![200], 1, 5),
            planner: (300, 3, 8, (0, usize::MAX), 1),
            recovery: (vec![1], 2),
            telemetry: (60, 6, 200, 3.0),
            quick: true,
        }
    }

    /// The footer line naming the sizes of the groups in `ran` that differ from the
    /// standalone defaults.
    fn footer(&self, ran: &[Group]) -> String {
        if self.quick {
            return "sizes: --quick smoke-test sizes (too small and noisy to report)\n".to_string();
        }
        let mut short = Vec::new();
        if ran.contains(&Group::Pipeline) {
            let (drones, incidents, fallen) = &self.pipeline;
            let sizes: Vec<String> = drones.iter().map(usize::to_string).collect();
            short.push(format!(
                "pipeline {} drones × {incidents} incidents × {fallen} fallen (bench pipeline: 500,1000 drones × 200)",
                sizes.join(",")
            ));
        }
        if ran.contains(&Group::Telemetry) {
            short.push(format!(
                "telemetry load run {:.0} s (bench telemetry: 60 s)",
                self.telemetry.3
            ));
        }
        if short.is_empty() {
            "sizes: the bench <group> defaults\n".to_string()
        } else {
            format!(
                "sizes: shortened for the all-run: {}; the other groups at their bench <group> defaults\n",
                short.join(", ")
            )
        }
    }
}

/// One row of the combined table: a measured figure or a group's error.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Row {
    /// The group (`ipc`, `pipeline`, …).
    pub group: &'static str,
    /// What was measured (transport and size, model, planner, fleet size…).
    pub case: Option<String>,
    /// The figure (`p50`, `full recovery`, …).
    pub metric: Option<String>,
    /// Its value (`null` in JSON when not a number).
    pub value: Option<f64>,
    /// Its unit.
    pub unit: Option<String>,
    /// The baseline it is compared with, if any.
    pub baseline: Option<String>,
    /// The baseline's value of the same figure.
    pub baseline_value: Option<f64>,
    /// `value / baseline_value`.
    pub ratio: Option<f64>,
    /// Why the group failed (error rows only).
    pub error: Option<String>,
}

impl Row {
    fn new(group: Group, case: &str, metric: &str, value: f64, unit: &str) -> Self {
        Self {
            group: group.name(),
            case: Some(case.to_string()),
            metric: Some(metric.to_string()),
            value: Some(value).filter(|v| v.is_finite()),
            unit: Some(unit.to_string()),
            baseline: None,
            baseline_value: None,
            ratio: None,
            error: None,
        }
    }

    fn against(mut self, baseline: &str, baseline_value: f64) -> Self {
        self.baseline = Some(baseline.to_string());
        self.baseline_value = Some(baseline_value).filter(|v| v.is_finite());
        self.ratio = match (self.value, self.baseline_value) {
            (Some(v), Some(b)) if b != 0.0 => Some(v / b).filter(|r| r.is_finite()),
            _ => None,
        };
        self
    }

    fn error(group: Group, e: &anyhow::Error) -> Self {
        Self {
            group: group.name(),
            case: None,
            metric: None,
            value: None,
            unit: None,
            baseline: None,
            baseline_value: None,
            ratio: None,
            error: Some(format!("{e:#}")),
        }
    }
}

/// The combined report.
#[derive(Debug, Clone, Serialize)]
pub struct AllReport {
    /// Headline rows of every group run, then error rows in their place.
    pub bench: Vec<Row>,
    /// Wall time per group run, s (table footer only).
    #[serde(skip)]
    pub seconds: Vec<(Group, f64)>,
    /// The sizes used (table footer only).
    #[serde(skip)]
    pub sizes: Option<Sizes>,
}

impl AllReport {
    /// Groups that failed.
    pub fn failed(&self) -> Vec<&'static str> {
        self.bench
            .iter()
            .filter(|r| r.error.is_some())
            .map(|r| r.group)
            .collect()
    }

    /// A readable table, with a footer naming the shortened sizes and the wall times.
    pub fn table(&self) -> String {
        let dash = || "—".to_string();
        let cells: Vec<[String; 8]> = self
            .bench
            .iter()
            .filter(|r| r.error.is_none())
            .map(|r| {
                [
                    r.group.to_string(),
                    r.case.clone().unwrap_or_else(dash),
                    r.metric.clone().unwrap_or_else(dash),
                    r.value.map_or_else(dash, number),
                    r.unit.clone().unwrap_or_else(dash),
                    r.baseline.clone().unwrap_or_else(dash),
                    r.baseline_value.map_or_else(dash, number),
                    r.ratio.map_or_else(dash, |x| format!("{x:.3}")),
                ]
            })
            .collect();
        let head = [
            "group",
            "case",
            "metric",
            "value",
            "unit",
            "baseline",
            "baseline value",
            "ratio",
        ];
        let mut width = head.map(|h| h.chars().count());
        for c in &cells {
            for (w, s) in width.iter_mut().zip(c) {
                *w = (*w).max(s.chars().count());
            }
        }
        // Text columns left-aligned, numbers right-aligned.
        let right = [false, false, false, true, false, false, true, true];
        let line = |c: &[String]| {
            let mut s = String::new();
            for (i, x) in c.iter().enumerate() {
                let pad = " ".repeat(width[i].saturating_sub(x.chars().count()));
                if right[i] {
                    s.push_str(&pad);
                    s.push_str(x);
                } else {
                    s.push_str(x);
                    s.push_str(&pad);
                }
                s.push_str("  ");
            }
            format!("{}\n", s.trim_end())
        };
        let mut s = line(&head.map(String::from));
        for c in &cells {
            s.push_str(&line(c));
        }
        for r in self.bench.iter().filter(|r| r.error.is_some()) {
            s.push_str(&format!(
                "{:<w$}  error: {}\n",
                r.group,
                r.error.as_deref().unwrap_or_default(),
                w = width[0]
            ));
        }
        s.push_str("\nratio = value / baseline value (below 1: smaller than the baseline)\n");
        if let Some(sizes) = &self.sizes {
            let ran: Vec<Group> = self.seconds.iter().map(|x| x.0).collect();
            s.push_str(&sizes.footer(&ran));
        }
        if !self.seconds.is_empty() {
            let t: Vec<String> = self
                .seconds
                .iter()
                .map(|(g, t)| format!("{} {t:.0} s", g.name()))
                .collect();
            let total: f64 = self.seconds.iter().map(|x| x.1).sum();
            s.push_str(&format!("wall time: {} (total {total:.0} s)\n", t.join(", ")));
        }
        s
    }
}

/// A figure with a precision that fits its magnitude.
fn number(x: f64) -> String {
    match x.abs() {
        a if a >= 1000.0 => format!("{x:.0}"),
        a if a >= 100.0 => format!("{x:.1}"),
        a if a >= 1.0 => format!("{x:.2}"),
        _ => format!("{x:.3}"),
    }
}

fn kib(n: usize) -> String {
    if n >= 1 << 20 {
        format!("{} MiB", n >> 20)
    } else {
        format!("{} KiB", n >> 10)
    }
}

/// `showguard bench` without a group: runs the chosen groups (all by default) and prints
/// the combined table; exit code 1 when a group failed.
pub fn run(exe: &Path, cfg: &Config, args: &AllArgs) -> Result<ExitCode> {
    let mut groups: Vec<Group> = if args.only.is_empty() {
        Group::ALL.to_vec()
    } else {
        args.only.clone()
    };
    groups.sort();
    groups.dedup();
    let sizes = if args.quick {
        Sizes::quick()
    } else {
        Sizes::all_run()
    };
    let report = run_groups(exe, cfg, &groups, &sizes);
    emit(args.format, &report, &report.table())?;
    let failed = report.failed();
    if failed.is_empty() {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!(
            "error: {} of {} benchmark groups failed: {}",
            failed.len(),
            groups.len(),
            failed.join(", ")
        );
        Ok(ExitCode::from(1))
    }
}

/// Runs `groups` one after the other with an overall progress bar and one bar per group;
/// a group's error or panic becomes its error row.
pub fn run_groups(exe: &Path, cfg: &Config, groups: &[Group], sizes: &Sizes) -> AllReport {
    let multi = MultiProgress::new();
    let overall = multi.add(ProgressBar::new(groups.len() as u64));
    overall.set_style(
        ProgressStyle::with_template("bench {pos}/{len} {bar:20} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut report = AllReport {
        bench: Vec::new(),
        seconds: Vec::new(),
        sizes: Some(sizes.clone()),
    };
    for &g in groups {
        overall.set_message(g.name());
        let bar = multi.add(ProgressBar::new(0));
        bar.set_style(
            ProgressStyle::with_template("  {prefix:<10} {bar:30} {pos}/{len} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(g.name());
        let t0 = Instant::now();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_group(g, exe, cfg, sizes, &bar)
        }))
        .unwrap_or_else(|p| {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(anyhow::anyhow!("panicked: {msg}"))
        });
        bar.finish_and_clear();
        multi.remove(&bar);
        report.seconds.push((g, t0.elapsed().as_secs_f64()));
        match result {
            Ok(rows) => report.bench.extend(rows),
            Err(e) => {
                let _ = multi.println(format!("bench {}: error: {e:#}", g.name()));
                report.bench.push(Row::error(g, &e));
            }
        }
        overall.inc(1);
    }
    overall.finish_and_clear();
    report
}

/// One group through its library function, reduced to its headline rows.
fn run_group(g: Group, exe: &Path, cfg: &Config, sizes: &Sizes, bar: &ProgressBar) -> Result<Vec<Row>> {
    match g {
        Group::Ipc => {
            let dir = crate::tempfile_dir()?;
            bar.set_length((bench::SIZES.len() * 3) as u64);
            let report = bench::run_ipc(exe, &dir, bar);
            let _ = std::fs::remove_dir_all(&dir);
            Ok(ipc_rows(&report?))
        }
        Group::Pipeline => {
            let (drones, incidents, fallen) = &sizes.pipeline;
            bar.set_length((drones.len() * incidents) as u64);
            let report = bench::run_pipeline(exe, drones, *incidents, *fallen, bar)?;
            Ok(pipeline_rows(&report))
        }
        Group::Predictor => {
            let (fallen, rollouts, steps, iterations) = sizes.predictor;
            let report = bench_predictor::run(fallen, rollouts, steps, iterations, None, bar)?;
            Ok(predictor_rows(&report))
        }
        Group::Planner => {
            let (drones, incidents, fallen, movers, repeats) = sizes.planner;
            // The workload of `bench planner`'s default (`--predictor ballistic`).
            let ballistic = showguard_shared::config::PipelineConfig {
                predictor: "ballistic".into(),
                ..cfg.pipeline.clone()
            };
            bar.set_length(incidents as u64);
            let report = bench::run_planner(
                &cfg.planner,
                &cfg.fusion,
                &ballistic,
                drones,
                incidents,
                fallen,
                movers,
                repeats,
                bar,
            )?;
            Ok(planner_rows(&report))
        }
        Group::Recovery => {
            let (seeds, repeats) = &sizes.recovery;
            bar.set_length(seeds.len() as u64);
            let mut rows = Vec::new();
            for &seed in seeds {
                let params = showguard_recovery::bench::BenchParams {
                    seed,
                    repeats: (*repeats).max(1),
                    limits: showguard_recovery::stage::transit_limits(cfg),
                    ..showguard_recovery::bench::BenchParams::default()
                };
                let report = showguard_recovery::bench::bench(&params)
                    .with_context(|| format!("recovery bench, seed {seed}"))?;
                rows.extend(recovery_rows(seed, &report));
                bar.inc(1);
            }
            Ok(rows)
        }
        Group::Telemetry => {
            let (drones, fallen, load_drones, load_s) = sizes.telemetry;
            let args = bench_telemetry::TelemetryArgs {
                drones,
                fallen,
                load_drones,
                load_s,
                detectors: Vec::new(),
                format: Format::Table,
            };
            // Seven runs: six detectors and the load run (the group prints its own steps).
            bar.set_length(1);
            let report = bench_telemetry::run(exe, cfg, &args)?;
            bar.inc(1);
            Ok(telemetry_rows(&report))
        }
    }
}

/// ipc: iceoryx2-event p50 at every size and p99 at 1 MiB, against uds-bincode.
fn ipc_rows(r: &bench::IpcReport) -> Vec<Row> {
    let find = |t: &str, size: usize| r.ipc.iter().find(|x| x.transport == t && x.size_bytes == size);
    let mut rows = Vec::new();
    for &size in &bench::SIZES {
        let (Some(ev), Some(uds)) = (find("iceoryx2-event", size), find("uds-bincode", size)) else {
            continue;
        };
        let case = format!("iceoryx2-event {}", kib(size));
        rows.push(
            Row::new(Group::Ipc, &case, "round trip p50", ev.p50_us, "µs").against("uds-bincode", uds.p50_us),
        );
        if size == 1 << 20 {
            rows.push(
                Row::new(Group::Ipc, &case, "round trip p99", ev.p99_us, "µs")
                    .against("uds-bincode", uds.p99_us),
            );
        }
    }
    rows
}

/// pipeline: detection → plan p50/p99 and the five-hop transport overhead p50/p99 per
/// fleet size (no baseline).
fn pipeline_rows(r: &bench::PipelineReport) -> Vec<Row> {
    let mut rows = Vec::new();
    for p in &r.pipeline {
        let case = format!("{} drones", p.drones);
        rows.push(Row::new(
            Group::Pipeline,
            &case,
            "detection→plan p50",
            p.total_p50_ms,
            "ms",
        ));
        rows.push(Row::new(
            Group::Pipeline,
            &case,
            "detection→plan p99",
            p.total_p99_ms,
            "ms",
        ));
        rows.push(Row::new(
            Group::Pipeline,
            &case,
            "transport overhead p50",
            p.overhead_p50_us,
            "µs",
        ));
        rows.push(Row::new(
            Group::Pipeline,
            &case,
            "transport overhead p99",
            p.overhead_p99_us,
            "µs",
        ));
    }
    rows
}

/// predictor: the learned model's p50 and p99 against cv, its p50 against ballistic.
fn predictor_rows(r: &bench_predictor::PredictorBench) -> Vec<Row> {
    let find = |m: &str| r.models.iter().find(|x| x.model == m);
    let mut rows = Vec::new();
    let case = format!("learned, {} fallen × {} rollouts", r.fallen, r.rollouts);
    if let Some(learned) = r.models.first() {
        if let Some(cv) = find("cv") {
            rows.push(
                Row::new(Group::Predictor, &case, "predict p50", learned.p50_ms, "ms")
                    .against("cv", cv.p50_ms),
            );
            rows.push(
                Row::new(Group::Predictor, &case, "predict p99", learned.p99_ms, "ms")
                    .against("cv", cv.p99_ms),
            );
        }
        if let Some(b) = find("ballistic") {
            rows.push(
                Row::new(Group::Predictor, &case, "predict p50", learned.p50_ms, "ms")
                    .against("ballistic", b.p50_ms),
            );
        }
    }
    rows
}

/// planner: the RRT-DAG's p99 and p50 (fusion + planning) and its valid-plan rate against
/// the straight-line baseline.
fn planner_rows(r: &bench::PlannerReport) -> Vec<Row> {
    let find = |p: &str| r.planner.iter().find(|x| x.planner == p);
    let (Some(rrt), Some(sl)) = (find("rrt-dag"), find("straight-line")) else {
        return Vec::new();
    };
    let case = format!(
        "rrt-dag, {} drones × {} incidents (medians of {} runs)",
        rrt.drones, rrt.incidents, rrt.repeats
    );
    let base = "straight-line";
    vec![
        Row::new(Group::Planner, &case, "fusion+plan p99", rrt.p99_ms, "ms").against(base, sl.p99_ms),
        Row::new(Group::Planner, &case, "fusion+plan p50", rrt.p50_ms, "ms").against(base, sl.p50_ms),
        Row::new(Group::Planner, &case, "valid plans", rrt.valid_rate, "share").against(base, sl.valid_rate),
    ]
}

/// recovery: per seed, the bottleneck assignment's full-recovery time and planning p50
/// against greedy-nearest.
fn recovery_rows(seed: u64, r: &showguard_recovery::bench::BenchReport) -> Vec<Row> {
    let find = |m: &str| r.rows.iter().find(|x| x.method == m);
    let (Some(b), Some(g)) = (find("bottleneck"), find("greedy")) else {
        return Vec::new();
    };
    let case = format!("bottleneck, seed {seed} ({}×{})", b.vacancies, b.hidden);
    vec![
        Row::new(Group::Recovery, &case, "full recovery", b.bottleneck_s, "s")
            .against("greedy", g.bottleneck_s),
        Row::new(Group::Recovery, &case, "plan p50", b.p50_ms, "ms").against("greedy", g.p50_ms),
    ]
}

/// telemetry: detection latency p50/p99 per detector (no baseline); the load run's handled
/// datagrams against those sent, and the stage's CPU share.
fn telemetry_rows(r: &bench_telemetry::TelemetryReport) -> Vec<Row> {
    let mut rows = Vec::new();
    for l in &r.latency {
        let case = format!("{} detector ({}/{} detected)", l.detector, l.detected, l.failed);
        rows.push(Row::new(Group::Telemetry, &case, "detection p50", l.p50_ms, "ms"));
        rows.push(Row::new(Group::Telemetry, &case, "detection p99", l.p99_ms, "ms"));
    }
    if let Some(l) = &r.load {
        let case = format!("load, {} drones × 10 Hz, {:.0} s", l.drones, l.seconds);
        rows.push(
            Row::new(
                Group::Telemetry,
                &case,
                "datagrams handled",
                l.handled as f64,
                "datagrams",
            )
            .against("sent", l.sent as f64),
        );
        rows.push(Row::new(
            Group::Telemetry,
            &case,
            "stage CPU",
            l.stage_cpu_pct,
            "% of a core",
        ));
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_is_value_over_baseline_and_null_without_one() {
        let r = Row::new(Group::Ipc, "c", "m", 2.0, "µs").against("uds", 8.0);
        assert_eq!(r.ratio, Some(0.25));
        assert_eq!(Row::new(Group::Ipc, "c", "m", 2.0, "µs").ratio, None);
        assert_eq!(
            Row::new(Group::Ipc, "c", "m", 2.0, "µs")
                .against("uds", 0.0)
                .ratio,
            None
        );
        assert_eq!(
            Row::new(Group::Ipc, "c", "m", f64::NAN, "µs")
                .against("uds", 1.0)
                .value,
            None
        );
    }

    #[test]
    fn table_lists_rows_then_errors() {
        let report = AllReport {
            bench: vec![
                Row::new(Group::Planner, "rrt-dag", "p99", 582.3, "ms").against("straight-line", 298.6),
                Row::error(Group::Ipc, &anyhow::anyhow!("port busy")),
            ],
            seconds: vec![(Group::Ipc, 1.0), (Group::Planner, 30.0)],
            sizes: None,
        };
        let t = report.table();
        assert!(t.contains("planner  rrt-dag  p99"), "{t}");
        assert!(t.contains("1.950"), "{t}");
        assert!(t.contains("ipc      error: port busy"), "{t}");
        assert!(t.contains("total 31 s"), "{t}");
        assert_eq!(report.failed(), vec!["ipc"]);
    }
}
