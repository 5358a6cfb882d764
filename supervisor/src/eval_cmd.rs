//! `showguard eval …`: offline evaluations (`eval predictor`, `eval strategies`).

use anyhow::{Context, Result};
use clap::Subcommand;
use nalgebra::{Point3, Vector2};
use showguard_predictor::Predictor;
use showguard_predictor::baseline::{Ballistic, ConstantVelocity};
use showguard_predictor::eval::{EvalParams, EvalReport, Example, evaluate};
use showguard_predictor::learned::Learned;
use showguard_shared::config::Config;
use showguard_sim::dataset;
use showguard_supervisor::output::{Format, emit};
use showguard_supervisor::plot::{PALETTE, Panel, Series, panels_png};
use std::path::{Path, PathBuf};

/// What to evaluate.
#[derive(Subcommand, Debug)]
pub enum EvalCmd {
    /// Learned predictor vs the constant-velocity and ballistic baselines on a test dataset.
    Predictor {
        /// Test dataset (made with a seed never used for training).
        #[arg(long)]
        data: PathBuf,
        /// Directory for the markdown table and the PNG of example rollouts.
        #[arg(long, default_value = "predictor-eval")]
        out: PathBuf,
        /// Model manifest (or its directory) instead of the built-in model.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Rollouts per drone (default: pipeline.rollouts).
        #[arg(long)]
        rollouts: Option<usize>,
        /// Horizon, seconds (default: pipeline.horizon_s).
        #[arg(long)]
        horizon_s: Option<f64>,
        /// Evaluate at most this many episodes (the first ones).
        #[arg(long)]
        limit: Option<usize>,
        /// Seed of the rollouts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Every evacuation strategy on the same simulated scenarios, scored on the ground truth.
    Strategies {
        /// Scenarios (each flown by every strategy).
        #[arg(long, default_value_t = 20)]
        scenarios: usize,
        /// Index of the first scenario: `--first 142 --scenarios 1` flies scenario 142 of
        /// the seed alone (the seed and the index determine a scenario).
        #[arg(long, default_value_t = 0)]
        first: usize,
        /// Drones of the built-in show (ignored with --show).
        #[arg(long, default_value_t = 500)]
        drones: usize,
        /// Hidden spares of the built-in show (default: `pipeline.spares`, else 5 % of
        /// the drones; ignored with --show).
        #[arg(long)]
        spares: Option<usize>,
        /// Failing drones per scenario: a number or a range `LO-HI` (drawn per scenario).
        #[arg(long, default_value = "10-50")]
        fallen: String,
        /// Seed: fully determines the scenarios.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Every scenario clustered (same as --layouts clustered).
        #[arg(long)]
        cluster: bool,
        /// Layouts of the scenarios.
        #[arg(long, value_enum, default_value_t)]
        layouts: showguard_supervisor::eval_strategies::Layouts,
        /// A show file (.skyc or ShowGuard TOML/JSON) instead of the built-in show.
        #[arg(long)]
        show: Option<PathBuf>,
        /// Recovery after t_end: `bottleneck`, `greedy` (nearest spare) or `off` (the show
        /// goes on with holes); default: `recovery.assigner` of the config.
        #[arg(long)]
        recovery: Option<String>,
        /// Minimum time between a call and a refresh of a strategy whose picture of a
        /// fallen drone went stale, s (also caps --detection-interval).
        #[arg(long, default_value_t = 1.0)]
        replan_interval: f64,
        /// Minimum time between a call and a call for newly detected drones, s (0: each
        /// detection is handed over at the step it is made, as the pipeline's stages do;
        /// capped by the replan interval, which then paces only the refreshes).
        #[arg(long, default_value_t = 0.0)]
        detection_interval: f64,
        /// How long after a call its answer takes effect, s: plans start that much after
        /// the telemetry they are made from, and the next call waits for the answer
        /// (e.g. the pipeline's measured p99; 0 applies answers at once, optimistic).
        #[arg(long, default_value_t = 0.0)]
        latency_s: f64,
        /// Comma-separated strategies (default: all seven).
        #[arg(long, value_delimiter = ',')]
        strategies: Option<Vec<String>>,
        /// Scenarios flown side by side (default: the cores; the results do not depend on
        /// it, the planning times do; use 1 for clean timings).
        #[arg(long)]
        jobs: Option<usize>,
        /// Directory for results.csv, strategies.md, strategies.png and flights.jsonl
        /// (every flight, appended as it lands).
        #[arg(long, default_value = "strategies-eval")]
        out: PathBuf,
        /// Keep the flights already in OUT/flights.jsonl (an interrupted run of the same
        /// executable, show, configuration, seed, fallen range, layouts and replan
        /// interval) and fly only the missing ones; the report is the same as an
        /// uninterrupted run's.
        #[arg(long)]
        resume: bool,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
}

/// `N` or `LO-HI`, the value of the option `flag` (named in the error).
pub(crate) fn parse_range(flag: &str, s: &str) -> Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("{flag} {s:?}: expected a number or a range LO-HI");
    match s.split_once('-') {
        Some((a, b)) => Ok((
            a.trim().parse().map_err(|_| bad())?,
            b.trim().parse().map_err(|_| bad())?,
        )),
        None => {
            let n = s.trim().parse().map_err(|_| bad())?;
            Ok((n, n))
        }
    }
}

/// Runs an `eval` subcommand.
pub fn run(cmd: EvalCmd, cfg: &Config) -> Result<()> {
    match cmd {
        EvalCmd::Strategies {
            scenarios,
            first,
            drones,
            spares,
            fallen,
            seed,
            cluster,
            layouts,
            show,
            strategies,
            recovery,
            replan_interval,
            detection_interval,
            latency_s,
            jobs,
            out,
            resume,
            format,
        } => {
            if !(replan_interval.is_finite() && replan_interval >= 0.0) {
                anyhow::bail!("--replan-interval {replan_interval}: expected seconds ≥ 0");
            }
            if !(detection_interval.is_finite() && detection_interval >= 0.0) {
                anyhow::bail!("--detection-interval {detection_interval}: expected seconds ≥ 0");
            }
            if !(latency_s.is_finite() && latency_s >= 0.0) {
                anyhow::bail!("--latency-s {latency_s}: expected seconds ≥ 0");
            }
            use showguard_supervisor::eval_strategies::{self as es, Layouts};
            let mut c = cfg.clone();
            if let Some(r) = recovery {
                if showguard_recovery::Assigner::from_name(&r).is_none() {
                    anyhow::bail!("--recovery {r:?}: expected bottleneck, greedy or off");
                }
                c.recovery.assigner = r;
            }
            c.pipeline.drones = drones;
            if spares.is_some() {
                c.pipeline.spares = spares;
            }
            if show.is_some() {
                c.pipeline.show = show;
            }
            let show = std::sync::Arc::new(
                showguard_shared::showfile::pipeline_show(&c).context("loading the show")?,
            );
            let run = es::RunParams {
                scenarios,
                first,
                fallen: parse_range("--fallen", &fallen)?,
                seed,
                layouts: if cluster { Layouts::Clustered } else { layouts },
                replan_interval,
                detection_interval,
                latency_s,
                jobs: jobs
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
                    .max(1),
                strategies: strategies.unwrap_or_else(|| {
                    showguard_supervisor::strategies::NAMES
                        .iter()
                        .map(|s| (*s).to_string())
                        .collect()
                }),
            };
            let bar = indicatif::ProgressBar::new((scenarios * run.strategies.len()) as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} flights {bar:40} {pos}/{len} {msg} (eta {eta})",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let identity = es::RunIdentity::of(&show, &c, &run)?;
            let checkpoint = es::Checkpoint::open(&out, &identity, resume)?;
            if checkpoint.resumed() > 0 {
                eprintln!(
                    "resuming: {} flights kept from {}",
                    checkpoint.resumed(),
                    out.join(es::Checkpoint::FILE).display()
                );
            }
            let report = es::run(show, &c, &run, Some(&checkpoint), &bar)?;
            bar.finish_and_clear();
            report.write(&out)?;
            emit(
                format,
                &report,
                &format!(
                    "{}\nwrote {dir}/results.csv, {dir}/strategies.md and {dir}/strategies.png\n",
                    report.markdown(),
                    dir = out.display()
                ),
            )?;
        }
        EvalCmd::Predictor {
            data,
            out,
            model,
            rollouts,
            horizon_s,
            limit,
            seed,
            format,
        } => {
            let mut ds = dataset::read_dataset(&data)?;
            if let Some(l) = limit {
                ds.episodes.truncate(l);
            }
            let learned = Learned::load(model.as_deref())?.with_sigma_scale(cfg.pipeline.sigma_scale);
            let origin = learned.origin().to_string();
            let mut models: Vec<Box<dyn Predictor>> = vec![
                Box::new(learned),
                Box::new(ConstantVelocity::default()),
                Box::new(Ballistic::default()),
            ];
            let horizon =
                ((horizon_s.unwrap_or(cfg.pipeline.horizon_s) / cfg.grid.dt).ceil() as usize).max(1);
            let params = EvalParams {
                n: rollouts.unwrap_or(cfg.pipeline.rollouts).max(1),
                horizon,
                seed,
                grid: cfg.grid,
                body: cfg.drone,
                rollout_margin: cfg.fusion.rollout_margin,
                ..EvalParams::default()
            };
            let bar = indicatif::ProgressBar::new(ds.episodes.len() as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} episodes {bar:40} {pos}/{len} ({per_sec}, eta {eta})",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let report = evaluate(&ds, &mut models, &params, &mut |n| bar.set_position(n as u64))?;
            bar.finish_and_clear();
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let md = format!(
                "{}\nDataset: {} (seed {}); model: {}.\n",
                report.markdown(),
                data.display(),
                ds.params.seed,
                origin
            );
            let md_path = out.join("predictor_eval.md");
            std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
            let png = out.join("predictor_eval.png");
            plot(&report, &png)?;
            tracing::info!(table = %md_path.display(), png = %png.display(), "evaluation written");
            emit(
                format,
                &report,
                &format!("{md}\nwrote {} and {}\n", md_path.display(), png.display()),
            )?;
        }
    }
    Ok(())
}

/// Along-track coordinate (horizontal distance along the truth's overall horizontal
/// direction, from the last reported position) and altitude.
fn projector(e: &Example) -> impl Fn(&Point3<f64>) -> (f64, f64) + use<> {
    let o = e.window.last().copied().unwrap_or_else(Point3::origin);
    let end = e.truth.last().copied().unwrap_or(o);
    let d = Vector2::new(end.x - o.x, end.y - o.y);
    let u = if d.norm() > 1.0 {
        d / d.norm()
    } else {
        Vector2::new(1.0, 0.0)
    };
    move |p: &Point3<f64>| ((p.x - o.x) * u.x + (p.y - o.y) * u.y, p.z)
}

fn plot(report: &EvalReport, path: &Path) -> Result<()> {
    let names: Vec<&str> = report.models.iter().map(|m| m.model.as_str()).collect();
    let mut panels = Vec::new();
    for e in &report.examples {
        let proj = projector(e);
        for (mi, name) in names.iter().enumerate() {
            let mut series: Vec<Series> = Vec::new();
            let color = PALETTE[mi % PALETTE.len()];
            for r in e.rollouts.get(mi).into_iter().flatten() {
                series.push(Series {
                    label: format!("{name} rollouts"),
                    color,
                    alpha: 0.45,
                    width: 1,
                    points: r.iter().map(&proj).collect(),
                });
            }
            series.push(Series {
                label: "reported window".into(),
                color: plotters::style::RGBColor(120, 120, 120),
                alpha: 1.0,
                width: 3,
                points: e.window.iter().map(&proj).collect(),
            });
            series.push(Series {
                label: "truth".into(),
                color: plotters::style::RGBColor(0, 0, 0),
                alpha: 1.0,
                width: 3,
                points: e.truth.iter().map(&proj).collect(),
            });
            panels.push(Panel {
                title: format!("{} — {name}", e.mode),
                x_label: "along-track distance (m)".into(),
                y_label: "altitude (m)".into(),
                series,
            });
        }
    }
    let rows = panels.len().div_ceil(names.len().max(1)).max(1) as u32;
    panels_png(
        path,
        &format!(
            "Example rollouts over the truth ({} s horizon; along-track = horizontal distance toward the truth's end)",
            report.horizon_s
        ),
        names.len().max(1),
        &panels,
        (1500, 60 + 380 * rows),
    )?;
    Ok(())
}
