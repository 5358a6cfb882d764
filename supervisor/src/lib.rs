//! The `showguard` command line and (in later issues) the supervisor daemon that starts,
//! watches and restarts the five stage processes.
//!
//! * [`summary`]: the one-screen summary of a show (`showguard show info`) as a table or
//!   as JSON with stable keys.
//! * [`sim_report`]: the readable table of a simulated scenario's outcome.
//! * [`output`]: the `--format table|json` switch shared by every reporting command.
//! * [`daemon`]: the supervisor daemon (config section, runtime directory, spawning,
//!   restart semantics, status) and the CLI verbs that drive it.
//! * [`control`]: the supervisor's control socket (JSON lines) and its client.
//! * [`demo`]: `showguard demo`, the whole supervised pipeline on one incident with its
//!   report (HTML, PNGs, summary.json).
//! * [`plot`]: PNG charts with the embedded font and palette (`eval predictor`).
//! * [`strategies`]: the evacuation strategies (pipeline in process) of the closed-loop
//!   evaluation; [`eval_strategies`]: `showguard eval strategies` over many scenarios.
//! * [`service`]: deployment, the systemd unit of the supervisor (`showguard service`).

pub mod control;
pub mod daemon;
pub mod demo;
pub mod eval_strategies;
pub mod output;
pub mod plot;
pub mod service;
pub mod sim_report;
pub mod strategies;
pub mod summary;
