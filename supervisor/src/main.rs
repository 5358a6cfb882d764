//! `showguard`: the ShowGuard command line.

mod bench;
mod bench_all;
mod bench_predictor;
mod bench_telemetry;
mod eval_cmd;
mod train_cmd;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use showguard_shared::config::Config;
use showguard_shared::show::Show;
use showguard_shared::showfile;
use showguard_shared::showgen::{GenerateParams, generate};
use showguard_sim::dataset;
use showguard_sim::evaluate::{DoNothing, EvalConfig, Trace, evaluate};
use showguard_sim::scenario::{Layout, Scenario, ScenarioParams};
use showguard_supervisor::daemon::{self, RuntimeDir, cli::StageVerb};
use showguard_supervisor::output::{Format, emit};
use showguard_supervisor::service;
use showguard_supervisor::sim_report::outcome_table;
use showguard_supervisor::summary::ShowSummary;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// ShowGuard keeps a drone light show safe when drones fail mid-show.
#[derive(Parser, Debug)]
#[command(name = "showguard", version, about)]
struct Cli {
    /// Configuration file (TOML); defaults are embedded.
    #[arg(long, global = true, env = "SHOWGUARD_CONFIG")]
    config: Option<PathBuf>,
    /// Runtime directory of the supervisor (control socket, pid file, logs).
    #[arg(long, global = true, env = "SHOWGUARD_RUNTIME_DIR")]
    runtime_dir: Option<PathBuf>,
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate, inspect and validate shows.
    #[command(subcommand)]
    Show(ShowCmd),
    /// Configuration.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// The simulator: scenarios, datasets.
    #[command(subcommand)]
    Sim(SimCmd),
    /// Benchmarks, each printing a table with ratios against its baseline; without a group,
    /// all of them and one combined table of their headline rows.
    Bench(BenchArgs),
    /// The echo side of `bench ipc` (started by it).
    #[command(hide = true)]
    BenchEcho {
        /// `uds`, `iox-event` or `iox-poll`.
        #[arg(long)]
        transport: String,
        /// iceoryx2 namespace.
        #[arg(long)]
        namespace: String,
        /// Socket path (uds).
        #[arg(long)]
        socket: PathBuf,
        /// Largest payload, bytes.
        #[arg(long)]
        max_size: usize,
    },
    /// Run one pipeline stage process in the foreground (the supervisor starts these).
    Stage {
        /// Which stage.
        #[arg(value_enum)]
        name: StageName,
        /// Telemetry: fleet source, `sim` or `mavlink` (overrides `pipeline.source`).
        #[arg(long)]
        source: Option<String>,
        /// Telemetry: MAVLink listen address `udp:host:port`, repeat for more links
        /// (overrides `telemetry.listen`).
        #[arg(long)]
        listen: Vec<String>,
        /// Predictor: `learned`, `ballistic` or `cv` (overrides `pipeline.predictor`).
        #[arg(long)]
        model: Option<String>,
    },
    /// Start the supervisor and its stages (detached, unless --foreground).
    Up {
        /// Run the supervisor in this terminal instead of detaching it.
        #[arg(long)]
        foreground: bool,
    },
    /// The supervisor daemon itself (what `up` starts).
    #[command(hide = true)]
    Supervise,
    /// State of the supervised stages.
    Status {
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Start a stopped or failed stage.
    Start {
        /// The stage.
        stage: String,
    },
    /// Stop a stage (it stays down until `start`).
    Stop {
        /// The stage.
        stage: String,
    },
    /// Stop a stage and start it again.
    Restart {
        /// The stage.
        stage: String,
    },
    /// Print a stage's log.
    Logs {
        /// The stage.
        stage: String,
        /// Keep printing what is appended.
        #[arg(short, long)]
        follow: bool,
    },
    /// Stop every stage (in reverse order), then the supervisor.
    Down,
    /// The whole system on one command: the supervised pipeline on the default show and
    /// incident, fed by the MAVLink fleet emulator, with its report (report.html, PNGs,
    /// summary.json) in --out.
    Demo {
        #[command(flatten)]
        args: showguard_supervisor::demo::DemoArgs,
        /// Output: `table` (the headline figures) or `json` (summary.json).
        #[arg(long, value_enum, default_value_t = Format::Table)]
        format: Format,
    },
    /// Train the learned predictor on a simulator dataset.
    Train(train_cmd::TrainArgs),
    /// Offline evaluations on datasets.
    Eval {
        /// What to evaluate.
        #[command(subcommand)]
        what: eval_cmd::EvalCmd,
    },
    /// Deployment: the systemd unit that runs the supervisor.
    #[command(subcommand)]
    Service(ServiceCmd),
}

#[derive(Subcommand, Debug)]
enum ServiceCmd {
    /// Write `showguard.service` (runs this executable's `up --foreground`, with --config
    /// and --runtime-dir when given): a user unit in $XDG_CONFIG_HOME/systemd/user by default.
    Install {
        /// A system unit in /etc/systemd/system (needs root) instead of a user unit.
        #[arg(long)]
        system: bool,
        /// Print the unit instead of writing it.
        #[arg(long)]
        print: bool,
        /// Replace an existing unit with other content.
        #[arg(long)]
        force: bool,
    },
    /// Remove `showguard.service` (and its enablement link).
    Uninstall {
        /// The system unit instead of the user unit.
        #[arg(long)]
        system: bool,
    },
}

/// `bench [GROUP]`: one group, or all of them (`bench_all`) when none is given.
#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
struct BenchArgs {
    #[command(subcommand)]
    group: Option<BenchCmd>,
    #[command(flatten)]
    all: bench_all::AllArgs,
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// predict() latency: learned model vs the cv and ballistic baselines.
    Predictor {
        /// Fallen drones per call.
        #[arg(long, default_value_t = 50)]
        fallen: usize,
        /// Rollouts per drone.
        #[arg(long, default_value_t = 64)]
        rollouts: usize,
        /// Steps per rollout.
        #[arg(long, default_value_t = 60)]
        steps: usize,
        /// Timed calls per model.
        #[arg(long, default_value_t = 30)]
        iterations: usize,
        /// Model manifest instead of the built-in model.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Hop round trip between two processes: iceoryx2 vs Unix socket + bincode, 1 KiB–4 MiB.
    Ipc {
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// MAVLink telemetry: detection latency per detector and the 30k msg/s load run,
    /// against the real telemetry stage process (taskset -c 0,1).
    Telemetry(bench_telemetry::TelemetryArgs),
    /// Detection → formation plan through the real stage processes, with the per-stage split.
    Pipeline {
        /// Fleet sizes (visible drones of the built-in show).
        #[arg(long, value_delimiter = ',', default_value = "500,1000")]
        drones: Vec<usize>,
        /// Incidents per fleet size.
        #[arg(long, default_value_t = 200)]
        incidents: usize,
        /// Failing drones per incident.
        #[arg(long, default_value_t = 10)]
        fallen: usize,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Recovery: bottleneck assignment + collision-free merge against greedy-nearest,
    /// 50 vacancies × 150 hidden drones on a 500-drone show (JSON: `{"recovery": [{"seed",
    /// "method", "vacancies", "hidden", "p50_ms", "p99_ms", "cpu_p50_ms", "filled",
    /// "bottleneck_s", "max_transit_s", "total_travel_m", "collision_free",
    /// "ratio_vs_greedy" (full-recovery time over greedy's), …}]}`).
    Recovery {
        /// Incident seeds (one show and incident each).
        #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
        seeds: Vec<u64>,
        /// Plans per method and seed.
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Fusion + planning in process: the RRT-DAG against the straight-line baseline on the
    /// same simulated incidents, each timed `--repeats` times and counted with its medians
    /// (JSON: `{"planner": [{"planner", "drones", "incidents", "repeats",
    /// "predictor", "movers_range", "simulated", "mean_movers", "mean_evacuees", "p50_ms", "p99_ms", "p99_first_ms", "plan_p50_ms", "plan_p99_ms", "cpu_p50_ms",
    /// "cpu_p99_ms", "valid_rate",
    /// "collision_free_rate", "mean_psafe", "ratio_p99_vs_straight_line"}]}`).
    Planner {
        /// Visible drones of the built-in show.
        #[arg(long, default_value_t = 1000)]
        drones: usize,
        /// Incidents.
        #[arg(long, default_value_t = 50)]
        incidents: usize,
        /// Failing drones per incident (with ballistic rollouts a clustered failure of 12
        /// moves 66 drones on average, from none to about 190).
        #[arg(long, default_value_t = 12)]
        fallen: usize,
        /// Predictor whose rollouts the fusion takes: `ballistic` (the bench's workload
        /// since it was made: about 66 movers an incident), `learned` (the product's: its
        /// 20 s rollouts of LAND and RTL reach further, about twice the movers) or `cv`.
        #[arg(long, default_value = "ballistic")]
        predictor: String,
        /// Only incidents with this many movers count (`N` or `LO-HI`; the issue's
        /// workload is 50): incidents are simulated until `--incidents` of them qualify
        /// (at most 20 times as many). `0-100000` counts every incident.
        #[arg(long, default_value = "40-60")]
        movers: String,
        /// Times each incident's fusion and plans are timed; the incident counts with the
        /// medians (`p99_first_ms` gives the first runs alone).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
}

/// The five stage processes, in pipeline order.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum StageName {
    /// Fleet intake and failure detection.
    Telemetry,
    /// Rollouts of the fallen drones.
    Predictor,
    /// Occupancy, zones, parking space.
    Fusion,
    /// Evacuation and detour plans.
    Planner,
    /// Spares take over the vacancies.
    Recovery,
}

#[derive(Subcommand, Debug)]
enum SimCmd {
    /// Fly one failure scenario with the DoNothing baseline and print the outcome.
    Run {
        /// Visible drones of the built-in show (ignored with --show).
        #[arg(long, default_value_t = 500)]
        drones: usize,
        /// Drones that fail.
        #[arg(long, default_value_t = 40)]
        fallen: usize,
        /// Seed of the scenario and the flight.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seed of the built-in show.
        #[arg(long, default_value_t = 1)]
        show_seed: u64,
        /// Show file instead of the built-in show.
        #[arg(long)]
        show: Option<PathBuf>,
        /// How the failing drones are chosen.
        #[arg(long, value_enum, default_value_t = LayoutArg::Clustered)]
        layout: LayoutArg,
        /// Write per-step positions (CSV: step,t,drone,x,y,z,status).
        #[arg(long)]
        trace: Option<PathBuf>,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Generate the predictor's training data (`sim dataset info FILE` to inspect one).
    Dataset(DatasetArgs),
    /// The MAVLink fleet emulator: fly the simulator and send every drone's MAVLink 2
    /// stream over UDP at 10 Hz, failures included.
    Fleet(FleetArgs),
}

/// `sim fleet` arguments.
#[derive(Args, Debug)]
struct FleetArgs {
    /// Visible drones of the built-in show (overrides `pipeline.drones`).
    #[arg(long)]
    drones: Option<usize>,
    /// Target `udp:host:port` of link k (repeat for more links; default `telemetry.listen`).
    #[arg(long)]
    mavlink: Vec<String>,
    /// Drones that fail (clustered).
    #[arg(long, default_value_t = 40)]
    fallen: usize,
    /// Seed of the scenario and the flight.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Real-time factor.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many seconds (default: the end of the show).
    #[arg(long)]
    duration: Option<f64>,
    /// Seconds flown before the first failure.
    #[arg(long, default_value_t = 5.0)]
    lead_in: f64,
    /// How failures show on the wire: auto, mode, disarm, status, silent, mute.
    #[arg(long, default_value = "auto")]
    signal: showguard_telemetry::emulator::Signal,
    /// Failure responses: mix, drop, land or rtl.
    #[arg(long, default_value = "mix")]
    modes: String,
    /// Output format of the final report.
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct DatasetArgs {
    #[command(subcommand)]
    cmd: Option<DatasetCmd>,
    /// Episodes to generate.
    #[arg(long, default_value_t = 20_000)]
    episodes: usize,
    /// Seed (the same seed gives the same file, whatever the thread count).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output file (`.sgds`).
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Share of episodes cut later in the failure than its detection (0: at detection
    /// only, as the datasets of earlier builds).
    #[arg(long, default_value_t = dataset::DatasetParams::default().late_share)]
    late_share: f64,
    /// Latest end of a late window after the onset, s.
    #[arg(long, default_value_t = dataset::DatasetParams::default().late_max_s)]
    late_max_s: f64,
}

impl FleetArgs {
    fn as_params(&self) -> Result<bench_telemetry::FleetParams> {
        let targets = self
            .mavlink
            .iter()
            .map(|t| showguard_shared::config::parse_udp(t).map_err(anyhow::Error::msg))
            .collect::<Result<Vec<_>>>()?;
        Ok(bench_telemetry::FleetParams {
            fallen: self.fallen,
            seed: self.seed,
            speed: self.speed,
            duration_s: self.duration,
            lead_in_s: self.lead_in,
            targets,
            signal: self.signal,
            modes: bench_telemetry::mode_weights(&self.modes)?,
        })
    }
}

#[derive(Subcommand, Debug)]
enum DatasetCmd {
    /// Counts and per-mode statistics of a dataset file.
    Info {
        /// The dataset file.
        file: PathBuf,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LayoutArg {
    /// A spatial cluster (jamming of a region).
    Clustered,
    /// Uniformly over the fleet.
    Uniform,
}

#[derive(Args, Debug)]
struct GenArgs {
    /// Visible drones.
    #[arg(long, default_value_t = 500)]
    drones: usize,
    /// Hidden spares (default 5 % of the drones).
    #[arg(long)]
    spares: Option<usize>,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Subcommand, Debug)]
enum ShowCmd {
    /// Generate a show with the built-in generator.
    Generate {
        #[command(flatten)]
        gen_args: GenArgs,
        /// Output file: `.skyc` (Skybrush) or `.sgshow` (native, exact).
        #[arg(long)]
        out: PathBuf,
    },
    /// One-screen summary of a show.
    Info {
        /// Show file (`.skyc` or `.sgshow`).
        #[arg(required_unless_present = "builtin", conflicts_with = "builtin")]
        file: Option<PathBuf>,
        /// Use the built-in generated show.
        #[arg(long)]
        builtin: bool,
        #[command(flatten)]
        gen_args: GenArgs,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Validate a show against the configured limits; exits with 1 on violations.
    Validate {
        /// Show file (`.skyc` or `.sgshow`).
        file: PathBuf,
        /// Output format.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
}

#[derive(Subcommand, Debug)]
enum ConfigCmd {
    /// Print the effective configuration (defaults merged with --config).
    Print,
    /// Check a configuration file: the main keys and the `[supervisor]` section.
    Validate {
        /// The file (default: --config).
        file: Option<PathBuf>,
    },
}

/// Before a stage is respawned: remove the shared-memory resources its dead iceoryx2 node
/// left behind (publisher slots, segments), so the new process never finds a stale slot.
fn remove_stale_iceoryx2(stage: &str) {
    match showguard_shared::ipc::remove_dead_nodes(Some(stage)) {
        Ok(c) if c.removed + c.failed > 0 => {
            tracing::info!(
                stage,
                removed = c.removed,
                failed = c.failed,
                "stale iceoryx2 nodes cleaned"
            );
        }
        Ok(_) => {}
        Err(e) => tracing::warn!(stage, "iceoryx2 cleanup failed: {e}"),
    }
}

/// A private scratch directory for benchmark sockets.
fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("showguard-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn load_config(path: Option<&PathBuf>) -> Result<Config> {
    match path {
        // The file may also hold the `[supervisor]` section; both parts are checked.
        Some(p) => Ok(daemon::config::load_file(p)?.0),
        None => Ok(Config::default()),
    }
}

fn builtin(cfg: &Config, g: &GenArgs) -> Result<Show> {
    let params = GenerateParams {
        drones: g.drones,
        spares: g.spares,
        seed: g.seed,
        dt: cfg.grid.dt,
        limits: cfg.limits,
        stage_margin: cfg.stage.margin,
    };
    let mut show = generate(&params)?;
    if let Some(stage) = cfg.stage()? {
        show.set_stage(stage);
    }
    Ok(show)
}

#[allow(unsafe_code)]
fn main() -> std::process::ExitCode {
    // SAFETY: first thing in main, before any thread starts.
    let matmul_threads = unsafe { showguard_predictor::learned::fix_candle_threads() };
    let cli = Cli::parse();
    init_tracing(cli.verbose);
    tracing::debug!(matmul_threads, "candle's matrix products use this many threads");
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<std::process::ExitCode> {
    let cfg = load_config(cli.config.as_ref())?;
    let rt = RuntimeDir::resolve(cli.runtime_dir.as_deref());
    match cli.command {
        Command::Config(ConfigCmd::Print) => print!("{}", cfg.to_toml()),
        Command::Config(ConfigCmd::Validate { file }) => {
            let file = file.or(cli.config).context("give a config file (or --config)")?;
            daemon::cli::validate(&file)?;
        }
        Command::Up { foreground } => {
            let hook = &mut remove_stale_iceoryx2;
            return Ok(daemon::cli::up(&rt, cli.config.as_deref(), foreground, hook)?);
        }
        Command::Supervise => daemon::cli::supervise(&rt, cli.config.as_deref(), &mut remove_stale_iceoryx2)?,
        Command::Status { format } => {
            let st = daemon::cli::status(&rt)?;
            emit(format, &st, &st.table())?;
        }
        Command::Start { stage } => daemon::cli::stage_command(&rt, StageVerb::Start, &stage)?,
        Command::Stop { stage } => daemon::cli::stage_command(&rt, StageVerb::Stop, &stage)?,
        Command::Restart { stage } => daemon::cli::stage_command(&rt, StageVerb::Restart, &stage)?,
        Command::Logs { stage, follow } => daemon::cli::logs(&rt, &stage, follow)?,
        Command::Down => daemon::cli::down(&rt)?,
        Command::Train(args) => train_cmd::run(&args)?,
        Command::Service(ServiceCmd::Install { system, print, force }) => {
            let scope = service::Scope::from_system_flag(system);
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            let unit = service::Unit::new(scope, &exe, cli.config.as_deref(), cli.runtime_dir.as_deref())?;
            if print {
                print!("{}", unit.text());
            } else {
                let path = service::unit_path(scope)?;
                match service::install(&unit, &path, force)? {
                    service::Installed::Written => println!("wrote {}", path.display()),
                    service::Installed::Unchanged => println!("{} is up to date", path.display()),
                }
                print!("{}", service::next_steps(scope));
            }
        }
        Command::Service(ServiceCmd::Uninstall { system }) => {
            let scope = service::Scope::from_system_flag(system);
            let path = service::unit_path(scope)?;
            if service::uninstall(scope, &path)? {
                println!("removed {}", path.display());
                print!("{}", service::after_uninstall(scope));
            } else {
                println!("no unit at {}", path.display());
            }
        }
        Command::Bench(BenchArgs {
            group:
                Some(BenchCmd::Predictor {
                    fallen,
                    rollouts,
                    steps,
                    iterations,
                    model,
                    format,
                }),
            ..
        }) => {
            let bar = indicatif::ProgressBar::new(0);
            let report = bench_predictor::run(fallen, rollouts, steps, iterations, model.as_deref(), &bar)?;
            bar.finish_and_clear();
            emit(format, &report, &report.table())?;
        }
        Command::Eval { what } => eval_cmd::run(what, &cfg)?,
        Command::Demo { args, format } => {
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            let summary = showguard_supervisor::demo::run(&exe, &cfg, &args)?;
            let table = showguard_supervisor::demo::report::table(&summary, &args.out);
            emit(format, &summary, &table)?;
        }
        Command::Bench(BenchArgs { group: None, all }) => {
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            return bench_all::run(&exe, &cfg, &all);
        }
        Command::Bench(BenchArgs {
            group: Some(BenchCmd::Ipc { format }),
            ..
        }) => {
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            let dir = tempfile_dir()?;
            let bar = indicatif::ProgressBar::new((bench::SIZES.len() * 3) as u64);
            let report = bench::run_ipc(&exe, &dir, &bar)?;
            bar.finish_and_clear();
            let _ = std::fs::remove_dir_all(&dir);
            emit(format, &report, &report.table())?;
        }
        Command::Bench(BenchArgs {
            group: Some(BenchCmd::Telemetry(args)),
            ..
        }) => {
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            let report = bench_telemetry::run(&exe, &cfg, &args)?;
            emit(args.format, &report, &report.table())?;
        }
        Command::Bench(BenchArgs {
            group:
                Some(BenchCmd::Pipeline {
                    drones,
                    incidents,
                    fallen,
                    format,
                }),
            ..
        }) => {
            let exe = std::env::current_exe().context("locating the showguard executable")?;
            let bar = indicatif::ProgressBar::new((drones.len() * incidents) as u64);
            let report = bench::run_pipeline(&exe, &drones, incidents, fallen, &bar)?;
            bar.finish_and_clear();
            emit(format, &report, &report.table())?;
        }
        Command::Bench(BenchArgs {
            group:
                Some(BenchCmd::Planner {
                    drones,
                    incidents,
                    fallen,
                    predictor,
                    movers,
                    repeats,
                    format,
                }),
            ..
        }) => {
            let movers = eval_cmd::parse_range("--movers", &movers)?;
            if movers.0 > movers.1 {
                anyhow::bail!(
                    "--movers {}-{}: the low end is above the high end",
                    movers.0,
                    movers.1
                );
            }
            if !showguard_shared::config::PREDICTORS.contains(&predictor.as_str()) {
                anyhow::bail!(
                    "unknown predictor {predictor:?} (one of {})",
                    showguard_shared::config::PREDICTORS.join(", ")
                );
            }
            let pipeline = showguard_shared::config::PipelineConfig {
                predictor,
                ..cfg.pipeline.clone()
            };
            let bar = indicatif::ProgressBar::new(incidents as u64);
            let report = bench::run_planner(
                &cfg.planner,
                &cfg.fusion,
                &pipeline,
                drones,
                incidents,
                fallen,
                movers,
                repeats,
                &bar,
            )?;
            bar.finish_and_clear();
            emit(format, &report, &report.table())?;
        }
        Command::Bench(BenchArgs {
            group:
                Some(BenchCmd::Recovery {
                    seeds,
                    repeats,
                    format,
                }),
            ..
        }) => {
            let bar = indicatif::ProgressBar::new(seeds.len() as u64);
            let mut rows = Vec::new();
            for seed in seeds {
                let params = showguard_recovery::bench::BenchParams {
                    seed,
                    repeats: repeats.max(1),
                    limits: showguard_recovery::stage::transit_limits(&cfg),
                    ..showguard_recovery::bench::BenchParams::default()
                };
                let report = showguard_recovery::bench::bench(&params)?;
                for r in report.rows {
                    rows.push((seed, r));
                }
                bar.inc(1);
            }
            bar.finish_and_clear();
            let mut table = String::from(
                "seed  method       vacancies  hidden  p50 ms  p99 ms  cpu p50 ms  filled  full recovery s  max transit s  travel m  collision-free  recovery s × greedy\n",
            );
            let mut json = Vec::new();
            for (seed, r) in &rows {
                table.push_str(&format!(
                    "{:<5} {:<12} {:>9} {:>7} {:>7.1} {:>7.1} {:>11.1} {:>7} {:>16.1} {:>14.1} {:>9.0} {:>15} {:>16}\n",
                    seed,
                    r.method,
                    r.vacancies,
                    r.hidden,
                    r.p50_ms,
                    r.p99_ms,
                    r.cpu_p50_ms,
                    r.filled,
                    r.bottleneck_s,
                    r.max_transit_s,
                    r.total_travel_m,
                    r.collision_free,
                    r.ratio_vs_greedy.map_or_else(|| "—".into(), |x| format!("{x:.2}"))
                ));
                let mut v = serde_json::to_value(r)?;
                v["seed"] = serde_json::json!(seed);
                json.push(v);
            }
            emit(format, &serde_json::json!({ "recovery": json }), &table)?;
        }
        Command::BenchEcho {
            transport,
            namespace,
            socket,
            max_size,
        } => {
            bench::echo(&transport, &namespace, &socket, max_size)?;
        }
        Command::Stage {
            name,
            source,
            listen,
            model,
        } => match name {
            StageName::Telemetry => {
                let mut cfg = cfg;
                if let Some(s) = source {
                    cfg.pipeline.source = s;
                }
                if !listen.is_empty() {
                    cfg.telemetry.listen = listen;
                }
                let cfg = Config::from_toml(&cfg.to_toml(), "command line")?;
                showguard_telemetry::stage::run(&cfg)?
            }
            StageName::Predictor => {
                let mut cfg = cfg;
                if let Some(m) = model {
                    cfg.pipeline.predictor = m;
                }
                let cfg = Config::from_toml(&cfg.to_toml(), "command line")?;
                showguard_predictor::stage::run(&cfg)?
            }
            StageName::Fusion => showguard_fusion::stage::run(&cfg)?,
            StageName::Planner => showguard_planner::stage::run(&cfg)?,
            StageName::Recovery => showguard_recovery::stage::run(&cfg)?,
        },
        Command::Sim(SimCmd::Fleet(a)) => {
            let report = bench_telemetry::sim_fleet(&cfg, &a.as_params()?, a.drones)?;
            emit(a.format, &report, &bench_telemetry::fleet_table(&report))?;
        }
        Command::Sim(SimCmd::Dataset(args)) => match args.cmd {
            Some(DatasetCmd::Info { file, format }) => {
                let ds = dataset::read_dataset(&file)?;
                let info = dataset::dataset_info(&ds);
                emit(format, &info, &info.table())?;
            }
            None => {
                let out = args.out.context("--out is required")?;
                let params = dataset::DatasetParams {
                    episodes: args.episodes,
                    seed: args.seed,
                    threads: args.threads.max(1),
                    late_share: args.late_share,
                    late_max_s: args.late_max_s,
                    ..dataset::DatasetParams::default()
                };
                let t0 = Instant::now();
                let bar = indicatif::ProgressBar::new(args.episodes as u64);
                bar.set_style(
                    indicatif::ProgressStyle::with_template(
                        "{spinner} episodes {bar:40} {pos}/{len} ({per_sec}, eta {eta})",
                    )
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
                );
                let ds = dataset::generate_dataset(&params, Some(&bar))?;
                bar.finish_and_clear();
                dataset::write_dataset(&ds, &out)?;
                println!(
                    "wrote {} ({} episodes, seed {}) in {:.1} s",
                    out.display(),
                    ds.episodes.len(),
                    args.seed,
                    t0.elapsed().as_secs_f64()
                );
            }
        },
        Command::Sim(SimCmd::Run {
            drones,
            fallen,
            seed,
            show_seed,
            show,
            layout,
            trace,
            format,
        }) => {
            let show = match show {
                Some(f) => showfile::load(&f, &cfg)?,
                None => builtin(
                    &cfg,
                    &GenArgs {
                        drones,
                        spares: None,
                        seed: show_seed,
                    },
                )?,
            };
            let layout = match layout {
                LayoutArg::Clustered => Layout::Clustered,
                LayoutArg::Uniform => Layout::Uniform,
            };
            let params = ScenarioParams {
                fallen,
                layout,
                ..ScenarioParams::default()
            };
            let scenario = Scenario::random(Arc::new(show), &params, seed)?;
            let eval = EvalConfig {
                grid: cfg.grid,
                body: cfg.drone,
                reaction_s: showguard_sim::evaluate::reaction_time(&cfg.drone, cfg.limits.max_accel),
                ..EvalConfig::default()
            };
            let outcome = match trace {
                Some(path) => {
                    let file = std::fs::File::create(&path)
                        .with_context(|| format!("creating {}", path.display()))?;
                    let mut tr = Trace::new(std::io::BufWriter::new(file))?;
                    evaluate(&scenario, &mut DoNothing, &eval, Some(&mut tr))?
                }
                None => evaluate::<std::io::Sink>(&scenario, &mut DoNothing, &eval, None)?,
            };
            emit(format, &outcome, &outcome_table(&outcome, &scenario))?;
        }
        Command::Show(ShowCmd::Generate { gen_args, out }) => {
            let t0 = Instant::now();
            let show = builtin(&cfg, &gen_args)?;
            showfile::save(&show, &out).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "wrote {} ({} drones, {:.1} s) in {:.2} s",
                out.display(),
                show.drones().len(),
                show.duration(),
                t0.elapsed().as_secs_f64()
            );
        }
        Command::Show(ShowCmd::Info {
            file,
            builtin: use_builtin,
            gen_args,
            format,
        }) => {
            let show = match (&file, use_builtin) {
                (Some(f), false) => showfile::load(f, &cfg)?,
                (None, true) => builtin(&cfg, &gen_args)?,
                _ => bail!("give a show file or --builtin"),
            };
            let report = show.validate(&cfg.limits, show.stage());
            let summary = ShowSummary::new(&show, &report);
            emit(format, &summary, &summary.table(10))?;
        }
        Command::Show(ShowCmd::Validate { file, format }) => {
            let show = showfile::load(&file, &cfg)?;
            let report = show.validate(&cfg.limits, show.stage());
            let summary = ShowSummary::new(&show, &report);
            emit(format, &summary, &summary.table(usize::MAX))?;
            if !report.is_clean() {
                return Ok(std::process::ExitCode::from(1));
            }
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}
