//! The runtime every stage process shares: its bus node, the event loop, readiness and
//! heartbeats to the supervisor, latency statistics, and the record of the last incident it
//! answered (so a restarted stage neither loses nor duplicates an incident).
//!
//! A stage blocks in an iceoryx2 WaitSet on its inputs' event services and a periodic tick
//! (no busy polling). On the tick it sends a heartbeat (from the loop itself, so a hung or
//! stopped stage stops beating) and refreshes its publishers so that a restarted
//! downstream stage receives the latest sample from the history.

use crate::ipc::{Bus, IpcError};
use crate::notify::{Notifier, StageStats};
use iceoryx2::prelude::*;
use std::path::PathBuf;
use std::time::Duration;

/// Errors of a stage process.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The bus failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The WaitSet failed.
    #[error("stage {stage}: event loop: {message}")]
    Loop {
        /// The stage.
        stage: String,
        /// What failed.
        message: String,
    },
    /// Anything the stage's own processing reports.
    #[error("stage {stage}: {message}")]
    Processing {
        /// The stage.
        stage: String,
        /// What failed.
        message: String,
    },
}

/// Why the event loop woke up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Input `i` (in the order given to [`Runtime::run`]) has samples.
    Input(usize),
    /// The periodic tick.
    Tick,
}

/// The process-wide state of a stage.
pub struct Runtime {
    name: String,
    bus: Bus,
    notifier: Option<Notifier>,
    stats: StageStats,
    latencies_us: Vec<f64>,
    state_file: Option<PathBuf>,
    last_answered: u64,
}

/// Latencies kept for the percentiles (a sliding window).
const LATENCY_WINDOW: usize = 512;

impl Runtime {
    /// The runtime of stage `name`: creates its bus node, connects to the supervisor's
    /// notification pipe if it was started by one, and reads the last answered incident from
    /// `$SHOWGUARD_RUNTIME_DIR/state/<name>.last`.
    pub fn new(name: &str) -> Result<Self, StageError> {
        let bus = Bus::new(name)?;
        let notifier = match Notifier::from_env() {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!(stage = name, "no supervisor notifications: {e}");
                None
            }
        };
        let state_file = std::env::var_os("SHOWGUARD_RUNTIME_DIR")
            .map(|d| PathBuf::from(d).join("state").join(format!("{name}.last")));
        let last_answered = state_file
            .as_ref()
            .and_then(|f| std::fs::read_to_string(f).ok())
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(0);
        Ok(Self {
            name: name.to_string(),
            bus,
            notifier,
            stats: StageStats::default(),
            latencies_us: Vec::new(),
            state_file,
            last_answered,
        })
    }

    /// The stage's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A processing error of this stage.
    pub fn fail(&self, message: impl std::fmt::Display) -> StageError {
        StageError::Processing {
            stage: self.name.clone(),
            message: message.to_string(),
        }
    }

    /// The bus node.
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Whether `incident` was answered already (by this process or before a restart).
    pub fn answered(&self, incident: u64) -> bool {
        incident != 0 && incident <= self.last_answered
    }

    /// The first incident id this stage has not answered yet (`None` before its first
    /// answer). A stage's answers cover consecutive id ranges, `next_unanswered ..= newest`,
    /// so an incident whose sample was lost (overwritten, or pending in a process that died)
    /// is still answered exactly once.
    pub fn next_unanswered(&self) -> Option<u64> {
        (self.last_answered > 0).then(|| self.last_answered + 1)
    }

    /// Takes every pending sample of `input` and returns the newest unanswered one, with
    /// the first incident id its answer covers (from this stage's previous answer on, and
    /// no later than the oldest pending one). `ids(h)` gives a header's incident id and
    /// the first id it covers itself.
    #[allow(clippy::type_complexity)]
    pub fn take_newest<H, T>(
        &mut self,
        input: &crate::ipc::Sub<H, T>,
        ids: impl Fn(&H) -> (u64, u64),
    ) -> Result<Option<(u64, H, crate::ipc::Received<H, T>)>, StageError>
    where
        H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
        T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        // Older samples are released as they are read; only the newest stays borrowed.
        let (headers, newest) = input.take_newest_in_place()?;
        self.count_in(headers.len());
        let Some(first) = headers
            .iter()
            .filter(|h| !self.answered(ids(h).0))
            .map(|h| ids(h).1)
            .min()
        else {
            return Ok(None);
        };
        let first = self.next_unanswered().map_or(first, |n| n.min(first));
        Ok(newest
            .filter(|r| !self.answered(ids(&r.header()).0))
            .map(|r| (first, r.header(), r)))
    }

    /// Records that `incident` is answered; persisted so a restart does not answer it again.
    pub fn mark_answered(&mut self, incident: u64) {
        self.last_answered = self.last_answered.max(incident);
        self.stats.last_incident = self.last_answered;
        if let Some(f) = &self.state_file {
            let tmp = f.with_extension("tmp");
            let write = f
                .parent()
                .map_or(Ok(()), std::fs::create_dir_all)
                .and_then(|()| std::fs::write(&tmp, self.last_answered.to_string()))
                .and_then(|()| std::fs::rename(&tmp, f));
            if let Err(e) = write {
                tracing::warn!(stage = %self.name, "cannot persist the last answered incident in {}: {e}", f.display());
            }
        }
    }

    /// Sets the per-kind counters reported with the next heartbeats (see
    /// [`StageStats::counters`]).
    pub fn set_counters<'a>(&mut self, counters: impl IntoIterator<Item = (&'a str, u64)>) {
        for (k, v) in counters {
            match self.stats.counters.get_mut(k) {
                Some(slot) => *slot = v,
                None => {
                    self.stats.counters.insert(k.to_string(), v);
                }
            }
        }
    }

    /// Counts received samples.
    pub fn count_in(&mut self, n: usize) {
        self.stats.samples_in += n as u64;
    }

    /// Counts a sent sample and its processing latency (from input stamp to output).
    pub fn count_out(&mut self, latency_ns: u64) {
        self.stats.samples_out += 1;
        if self.latencies_us.len() == LATENCY_WINDOW {
            self.latencies_us.remove(0);
        }
        self.latencies_us.push(latency_ns as f64 / 1e3);
        let mut sorted = self.latencies_us.clone();
        sorted.sort_by(f64::total_cmp);
        let pct = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
        self.stats.latency_p50_us = pct(0.5);
        self.stats.latency_p99_us = pct(0.99);
    }

    /// Tells the supervisor the stage is ready.
    pub fn ready(&mut self) {
        tracing::info!(stage = %self.name, "ready");
        if let Some(n) = self.notifier.as_mut() {
            n.ready();
        }
    }

    fn beat(&mut self) {
        if let Some(n) = self.notifier.as_mut() {
            n.heartbeat(&self.stats);
        }
    }

    /// Signals readiness, then blocks on the inputs' listeners and a `tick` interval until
    /// SIGTERM/SIGINT; `f` handles each wake-up. A heartbeat goes out on every tick (after
    /// `f`). Errors of `f` are logged and the loop goes on: one bad sample must not stop the
    /// stage.
    pub fn run(
        &mut self,
        inputs: &[&iceoryx2::port::listener::Listener<ipc::Service>],
        tick: Duration,
        mut f: impl FnMut(&mut Self, Wake) -> Result<(), StageError>,
    ) -> Result<(), StageError> {
        let name = self.name.clone();
        let err = move |e: &dyn std::fmt::Debug| StageError::Loop {
            stage: name.clone(),
            message: format!("{e:?}"),
        };
        let ws = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| err(&e))?;
        let mut guards = Vec::with_capacity(inputs.len());
        for l in inputs {
            guards.push(ws.attach_notification(*l).map_err(|e| err(&e))?);
        }
        let tick_guard = ws.attach_interval(tick).map_err(|e| err(&e))?;
        self.ready();
        self.beat();
        let mut failure: Option<StageError> = None;
        let result = ws.wait_and_process(|id| {
            for (i, g) in guards.iter().enumerate() {
                if id.has_event_from(g)
                    && let Err(e) = f(self, Wake::Input(i))
                {
                    tracing::error!(stage = %self.name, "{e}");
                }
            }
            if id.has_event_from(&tick_guard) {
                if let Err(e) = f(self, Wake::Tick) {
                    if matches!(e, StageError::Ipc(_)) {
                        failure = Some(e);
                        return CallbackProgression::Stop;
                    }
                    tracing::error!(stage = %self.name, "{e}");
                }
                self.beat();
            }
            CallbackProgression::Continue
        });
        if let Some(e) = failure {
            return Err(e);
        }
        match result {
            Ok(_) => Ok(()),
            Err(e) => Err(err(&e)),
        }
    }
}
