//! The supervisor's event loop: one thread owns every stage's state and reacts to events
//! (notification lines, exits, control requests, signals) and to deadlines.
//!
//! The loop blocks on its event channel with a timeout equal to the nearest deadline (a
//! readiness timeout, a heartbeat timeout, a stop timeout, the end of a restart delay), so it
//! wakes exactly when something is due and never polls.
//!
//! Semantics (Erlang/OTP `one_for_one` with systemd's `failed` state):
//! * start-up starts the stages in list order, each after the previous one is ready (or has
//!   finally failed or stopped); `down` stops them in reverse order, one after the other;
//! * a stage that exits is restarted according to its policy, after an exponential delay
//!   (`backoff_initial_ms` × 2ⁿ, capped at `backoff_max_ms`, back to the initial delay once
//!   it ran healthy for `restart_period_s`); only that stage is touched;
//! * more than `max_restarts` restarts within the sliding `restart_period_s` window mark the
//!   stage `failed`: it stays down, the others keep running, until `start <stage>`;
//! * a stage not ready within `ready_timeout_ms`, or silent for `heartbeat_timeout_ms` once
//!   ready, is SIGKILLed and counts as an abnormal exit;
//! * an orderly stop first disables the stage's restarts, then sends SIGTERM (and SIGCONT, so
//!   a stopped process can act on it) to its process group, then SIGKILL after
//!   `stop_timeout_ms`;
//! * before a stage is started again, the caller's [`RespawnHook`] runs (stale shared-memory
//!   cleanup).

use super::child::{self, SpawnSpec, Spawned};
use super::config::{RestartPolicy, StageSpec, SupervisorConfig};
use super::runtime::{RUNTIME_DIR_ENV, RuntimeDir};
use super::status::{StageState, StageStatus, StatusReport};
use crate::control::{Incoming, Request, Response};
use nix::sys::signal::Signal;
use showguard_shared::notify::{Message, StageStats};
use std::collections::VecDeque;
use std::ffi::OsString;
use std::path::PathBuf;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::{Duration, Instant};

/// Called before a stage is started again after an earlier run of it (crash, kill, stop):
/// the place to remove what a dead process left behind (iceoryx2: `Node::list`, dead nodes,
/// `remove_stale_resources`). Runs on the event loop: keep it short.
pub trait RespawnHook {
    /// `stage` is about to be started again.
    fn on_before_respawn(&mut self, stage: &str);
}

impl<F: FnMut(&str)> RespawnHook for F {
    fn on_before_respawn(&mut self, stage: &str) {
        self(stage)
    }
}

/// What the loop reacts to.
#[derive(Debug)]
pub enum Event {
    /// A notification line from a child.
    Notify {
        /// Stage index.
        stage: usize,
        /// Which child of the stage.
        generation: u64,
        /// The message.
        message: Message,
    },
    /// A child has exited (not reaped yet).
    Exited {
        /// Stage index.
        stage: usize,
        /// Which child of the stage.
        generation: u64,
    },
    /// A control request.
    Control(Incoming),
    /// SIGTERM, SIGINT or SIGHUP: orderly shutdown.
    Signal(Signal),
}

/// A live child of a stage.
#[derive(Debug)]
struct Child {
    proc: Spawned,
    generation: u64,
    started: Instant,
    ready_at: Option<Instant>,
    last_beat: Option<Instant>,
    stats: Option<StageStats>,
    /// SIGTERM sent; SIGKILL at this instant.
    term_deadline: Option<Instant>,
    /// SIGKILL sent by the supervisor, for this reason.
    kill_reason: Option<String>,
}

#[derive(Debug)]
enum Phase {
    Stopped,
    Failed,
    Backoff { until: Instant },
    Alive(Box<Child>),
}

#[derive(Debug)]
struct Stage {
    spec: StageSpec,
    argv: Vec<String>,
    phase: Phase,
    /// Whether the stage should be running (false once an orderly stop was asked for).
    want_up: bool,
    /// Start again as soon as the current process has stopped (`restart`).
    restart_after_stop: bool,
    /// Processes started so far.
    attempts: u64,
    /// Instants of the automatic restarts within the restart window.
    window: VecDeque<Instant>,
    next_backoff: Duration,
    last_exit: Option<String>,
}

#[derive(Debug)]
enum Waiter {
    /// Answer when the stage runs a child of at least this generation, or gave up.
    Up {
        stage: usize,
        min_generation: u64,
        reply: mpsc::Sender<Response>,
    },
    /// Answer when the stage has no process any more.
    Down {
        stage: usize,
        reply: mpsc::Sender<Response>,
    },
    /// Answer when the start-up sequence is over.
    Startup { reply: mpsc::Sender<Response> },
}

#[derive(Debug)]
struct Shutdown {
    order: VecDeque<usize>,
    replies: Vec<mpsc::Sender<Response>>,
}

/// The supervisor state and its event loop.
pub struct Engine<'h> {
    cfg: SupervisorConfig,
    rt: RuntimeDir,
    config_path: Option<PathBuf>,
    stages: Vec<Stage>,
    tx: mpsc::Sender<Event>,
    rx: mpsc::Receiver<Event>,
    next_generation: u64,
    startup: VecDeque<usize>,
    startup_current: Option<usize>,
    startup_reported: bool,
    shutdown: Option<Shutdown>,
    waiters: Vec<Waiter>,
    hook: &'h mut dyn RespawnHook,
}

impl std::fmt::Debug for Engine<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("stages", &self.stages)
            .field("shutdown", &self.shutdown)
            .finish_non_exhaustive()
    }
}

impl<'h> Engine<'h> {
    /// A supervisor for `cfg`'s stages; `default_program` runs stages without a `command`
    /// (as `<default_program> stage <name>`). Nothing starts before [`Engine::run`].
    pub fn new(
        cfg: SupervisorConfig,
        rt: RuntimeDir,
        config_path: Option<PathBuf>,
        default_program: &std::path::Path,
        hook: &'h mut dyn RespawnHook,
    ) -> Self {
        let (tx, rx) = mpsc::channel();
        let stages = cfg
            .stages
            .iter()
            .map(|spec| Stage {
                argv: spec.command.clone().unwrap_or_else(|| {
                    vec![
                        default_program.display().to_string(),
                        "stage".to_string(),
                        spec.name.clone(),
                    ]
                }),
                spec: spec.clone(),
                phase: Phase::Stopped,
                want_up: false,
                restart_after_stop: false,
                attempts: 0,
                window: VecDeque::new(),
                next_backoff: Duration::from_millis(cfg.backoff_initial_ms),
                last_exit: None,
            })
            .collect();
        Self {
            cfg,
            rt,
            config_path,
            stages,
            tx,
            rx,
            next_generation: 1,
            startup: VecDeque::new(),
            startup_current: None,
            startup_reported: false,
            shutdown: None,
            waiters: Vec::new(),
            hook,
        }
    }

    /// A sender for events (control server, signal thread).
    pub fn sender(&self) -> mpsc::Sender<Event> {
        self.tx.clone()
    }

    /// Starts the stages and supervises them until an orderly shutdown (a `down` request
    /// or a signal) has stopped them all. Returns the replies still owed to the `down`
    /// requesters, to be sent once the daemon has cleaned up.
    pub fn run(&mut self) -> Vec<(mpsc::Sender<Response>, Response)> {
        self.startup = (0..self.stages.len()).collect();
        loop {
            self.advance();
            if self.finished() {
                break;
            }
            let event = match self.next_deadline() {
                Some(at) => {
                    match self.rx.recv_timeout(at.saturating_duration_since(Instant::now())) {
                        Ok(e) => Some(e),
                        Err(RecvTimeoutError::Timeout) => None,
                        // Impossible: the engine holds a sender itself.
                        Err(RecvTimeoutError::Disconnected) => break,
                    }
                }
                None => match self.rx.recv() {
                    Ok(e) => Some(e),
                    Err(_) => break,
                },
            };
            if let Some(e) = event {
                self.handle(e);
            }
            self.check_deadlines(Instant::now());
        }
        self.finish()
    }

    fn finish(&mut self) -> Vec<(mpsc::Sender<Response>, Response)> {
        let status = self.status();
        // Requests that raced with the shutdown.
        while let Ok(e) = self.rx.try_recv() {
            if let Event::Control(inc) = e {
                let _ = inc
                    .reply
                    .send(Response::error("the supervisor is shutting down", None));
            }
        }
        for w in self.waiters.drain(..) {
            let reply = match w {
                Waiter::Up { reply, .. } | Waiter::Down { reply, .. } | Waiter::Startup { reply } => reply,
            };
            let _ = reply.send(Response::error("the supervisor shut down", Some(status.clone())));
        }
        let replies = self.shutdown.take().map(|s| s.replies).unwrap_or_default();
        tracing::info!("all stages stopped");
        replies
            .into_iter()
            .map(|r| {
                (
                    r,
                    Response::ok("all stages stopped; supervisor exiting", Some(status.clone())),
                )
            })
            .collect()
    }

    fn finished(&self) -> bool {
        self.shutdown.as_ref().is_some_and(|s| s.order.is_empty())
            && self.stages.iter().all(|s| !matches!(s.phase, Phase::Alive(_)))
    }

    fn advance(&mut self) {
        self.advance_startup();
        self.advance_shutdown();
        self.answer_waiters();
    }

    fn startup_done(&self) -> bool {
        self.startup.is_empty() && self.startup_current.is_none()
    }

    fn advance_startup(&mut self) {
        loop {
            if let Some(i) = self.startup_current {
                let settled = match &self.stages[i].phase {
                    Phase::Alive(c) => {
                        c.ready_at.is_some() && c.term_deadline.is_none() && c.kill_reason.is_none()
                    }
                    Phase::Failed | Phase::Stopped => true,
                    Phase::Backoff { .. } => false,
                };
                if !settled {
                    return;
                }
                self.startup_current = None;
            }
            let Some(i) = self.startup.pop_front() else {
                break;
            };
            self.stages[i].want_up = true;
            self.start_now(i, false);
            self.startup_current = Some(i);
        }
        if !self.startup_reported && self.shutdown.is_none() {
            self.startup_reported = true;
            let st = self.status();
            let running = st
                .stages
                .iter()
                .filter(|s| s.state == StageState::Running)
                .count();
            let failed: Vec<_> = st.failed().map(|s| s.name.as_str()).collect();
            tracing::info!(
                "start-up done: {running}/{} running, failed: [{}]",
                st.stages.len(),
                failed.join(", ")
            );
        }
    }

    fn advance_shutdown(&mut self) {
        let Some(sd) = &mut self.shutdown else {
            return;
        };
        while let Some(&i) = sd.order.front() {
            let stage = &mut self.stages[i];
            if let Phase::Alive(c) = &mut stage.phase {
                if c.term_deadline.is_none() && c.kill_reason.is_none() {
                    tracing::info!(stage = %stage.spec.name, pid = c.proc.pid(), "stopping");
                    begin_stop(c, self.cfg.stop_timeout_ms);
                }
                return;
            }
            sd.order.pop_front();
        }
    }

    fn answer_waiters(&mut self) {
        if self.waiters.is_empty() {
            return;
        }
        let mut keep = Vec::new();
        for w in std::mem::take(&mut self.waiters) {
            match self.settle(&w) {
                Some(resp) => {
                    let reply = match &w {
                        Waiter::Up { reply, .. } | Waiter::Down { reply, .. } | Waiter::Startup { reply } => {
                            reply
                        }
                    };
                    let _ = reply.send(resp);
                }
                None => keep.push(w),
            }
        }
        self.waiters = keep;
    }

    /// The answer for a waiter, if it is due.
    fn settle(&self, w: &Waiter) -> Option<Response> {
        match w {
            Waiter::Startup { .. } => self
                .startup_done()
                .then(|| Response::ok("start-up done", Some(self.status()))),
            Waiter::Up {
                stage,
                min_generation,
                ..
            } => {
                let s = &self.stages[*stage];
                let name = &s.spec.name;
                let last = s.last_exit.as_deref().unwrap_or("unknown");
                match &s.phase {
                    Phase::Alive(c) => (c.generation >= *min_generation
                        && c.ready_at.is_some()
                        && c.term_deadline.is_none()
                        && c.kill_reason.is_none())
                    .then(|| {
                        Response::ok(
                            format!("{name} running (pid {})", c.proc.pid()),
                            Some(self.status()),
                        )
                    }),
                    Phase::Failed => Some(Response::error(
                        format!(
                            "stage {name} failed after {} restarts within {} s; last exit: {last}",
                            s.window.len(),
                            self.cfg.restart_period_s
                        ),
                        Some(self.status()),
                    )),
                    Phase::Stopped if !s.restart_after_stop => Some(Response::error(
                        format!("stage {name} stopped ({last}) and is not restarted"),
                        Some(self.status()),
                    )),
                    _ => None,
                }
            }
            Waiter::Down { stage, .. } => {
                let s = &self.stages[*stage];
                let name = &s.spec.name;
                if s.want_up {
                    return Some(Response::error(
                        format!("stage {name} was started again meanwhile"),
                        Some(self.status()),
                    ));
                }
                (!matches!(s.phase, Phase::Alive(_))).then(|| {
                    Response::ok(
                        format!(
                            "{name} stopped ({})",
                            s.last_exit.as_deref().unwrap_or("was not running")
                        ),
                        Some(self.status()),
                    )
                })
            }
        }
    }

    fn next_deadline(&self) -> Option<Instant> {
        let ready = Duration::from_millis(self.cfg.ready_timeout_ms);
        let beat = Duration::from_millis(self.cfg.heartbeat_timeout_ms);
        self.stages
            .iter()
            .filter_map(|s| match &s.phase {
                Phase::Backoff { until } => Some(*until),
                Phase::Alive(c) if c.kill_reason.is_some() => None,
                Phase::Alive(c) => c.term_deadline.or(match (c.ready_at, c.last_beat) {
                    (None, _) => Some(c.started + ready),
                    (Some(r), b) => Some(b.unwrap_or(r) + beat),
                }),
                _ => None,
            })
            .min()
    }

    fn check_deadlines(&mut self, now: Instant) {
        let ready = Duration::from_millis(self.cfg.ready_timeout_ms);
        let beat = Duration::from_millis(self.cfg.heartbeat_timeout_ms);
        for i in 0..self.stages.len() {
            let stage = &mut self.stages[i];
            match &mut stage.phase {
                Phase::Backoff { until } if *until <= now => {
                    stage.phase = Phase::Stopped;
                    self.start_now(i, false);
                }
                Phase::Alive(c) if c.kill_reason.is_none() => {
                    let reason = match (c.term_deadline, c.ready_at) {
                        (Some(d), _) if d <= now => Some(format!(
                            "killed: still running {} ms after SIGTERM",
                            self.cfg.stop_timeout_ms
                        )),
                        (Some(_), _) => None,
                        (None, None) if c.started + ready <= now => Some(format!(
                            "killed: not ready after {} ms",
                            self.cfg.ready_timeout_ms
                        )),
                        (None, Some(r)) if c.last_beat.unwrap_or(r) + beat <= now => {
                            Some("killed: heartbeat timeout".to_string())
                        }
                        _ => None,
                    };
                    if let Some(reason) = reason {
                        tracing::warn!(stage = %stage.spec.name, pid = c.proc.pid(), "{reason}");
                        c.proc.signal_group(Signal::SIGKILL);
                        c.kill_reason = Some(reason);
                    }
                }
                _ => {}
            }
        }
    }

    fn handle(&mut self, event: Event) {
        match event {
            Event::Notify {
                stage,
                generation,
                message,
            } => {
                let Some(Phase::Alive(c)) = self.stages.get_mut(stage).map(|s| &mut s.phase) else {
                    return;
                };
                if c.generation != generation {
                    return;
                }
                let now = Instant::now();
                match message {
                    Message::Ready => {
                        if c.ready_at.is_none() {
                            c.ready_at = Some(now);
                            c.last_beat = Some(now);
                            tracing::info!(
                                stage = %self.stages[stage].spec.name,
                                "ready after {} ms",
                                now.duration_since(c.started).as_millis()
                            );
                        }
                    }
                    Message::Heartbeat(stats) => {
                        c.last_beat = Some(now);
                        c.stats = Some(stats);
                    }
                }
            }
            Event::Exited { stage, generation } => {
                let current = matches!(
                    self.stages.get(stage).map(|s| &s.phase),
                    Some(Phase::Alive(c)) if c.generation == generation
                );
                if current {
                    self.handle_exit(stage);
                }
            }
            Event::Control(inc) => self.handle_request(inc),
            Event::Signal(sig) => {
                tracing::info!("{sig}: orderly shutdown");
                self.begin_shutdown(None);
            }
        }
    }

    fn handle_exit(&mut self, i: usize) {
        let now = Instant::now();
        let stage = &mut self.stages[i];
        let Phase::Alive(c) = std::mem::replace(&mut stage.phase, Phase::Stopped) else {
            return;
        };
        let healthy_for = c.ready_at.map(|r| now.duration_since(r));
        let killed = c.kill_reason.is_some();
        let pid = c.proc.pid();
        let (status, how) = c.proc.reap(c.kill_reason.as_deref());
        let abnormal = killed || !status.is_some_and(|s| s.success());
        stage.last_exit = Some(how.clone());
        let name = stage.spec.name.clone();
        if !stage.want_up {
            tracing::info!(stage = %name, pid, "stopped ({how})");
            if stage.restart_after_stop {
                stage.restart_after_stop = false;
                stage.want_up = true;
                self.start_now(i, true);
            }
            return;
        }
        let restart = match stage.spec.restart {
            RestartPolicy::Permanent => true,
            RestartPolicy::Transient => abnormal,
            RestartPolicy::Temporary => false,
        };
        if !restart {
            tracing::info!(stage = %name, pid, "exited ({how}); not restarted (policy {:?})", stage.spec.restart);
            stage.want_up = false;
            return;
        }
        self.schedule_restart(i, healthy_for, now);
    }

    fn schedule_restart(&mut self, i: usize, healthy_for: Option<Duration>, now: Instant) {
        let period = self.cfg.restart_period();
        let max = Duration::from_millis(self.cfg.backoff_max_ms);
        let s = &mut self.stages[i];
        while s.window.front().is_some_and(|t| now.duration_since(*t) > period) {
            s.window.pop_front();
        }
        let last = s.last_exit.as_deref().unwrap_or("unknown");
        if s.window.len() >= self.cfg.max_restarts as usize {
            tracing::error!(
                stage = %s.spec.name,
                "failed: {} restarts within {} s, last exit: {last}; stays down until `showguard start {}`",
                s.window.len(),
                self.cfg.restart_period_s,
                s.spec.name
            );
            s.phase = Phase::Failed;
            s.want_up = false;
            return;
        }
        if healthy_for.is_some_and(|h| h >= period) {
            s.next_backoff = Duration::from_millis(self.cfg.backoff_initial_ms);
        }
        let delay = s.next_backoff;
        s.next_backoff = (delay * 2).min(max);
        s.window.push_back(now);
        tracing::warn!(
            stage = %s.spec.name,
            "exited ({last}); restart {} of {} in {} ms",
            s.window.len(),
            self.cfg.max_restarts,
            delay.as_millis()
        );
        s.phase = Phase::Backoff { until: now + delay };
    }

    /// Starts stage `i` now (its phase must not be `Alive`); `manual` resets its restart
    /// window and backoff (an operator's `start`/`restart`).
    fn start_now(&mut self, i: usize, manual: bool) {
        let s = &mut self.stages[i];
        if manual {
            s.window.clear();
            s.next_backoff = Duration::from_millis(self.cfg.backoff_initial_ms);
        }
        if s.attempts > 0 {
            let name = s.spec.name.clone();
            self.hook.on_before_respawn(&name);
        }
        let generation = self.next_generation;
        self.next_generation += 1;
        let s = &mut self.stages[i];
        s.attempts += 1;
        let log = self.rt.stage_log(&s.spec.name);
        let mut env: Vec<(&str, OsString)> = vec![
            ("SHOWGUARD_STAGE", s.spec.name.clone().into()),
            (RUNTIME_DIR_ENV, self.rt.path().as_os_str().to_owned()),
        ];
        if let Some(p) = &self.config_path {
            env.push(("SHOWGUARD_CONFIG", p.as_os_str().to_owned()));
        }
        let spec = SpawnSpec {
            name: &s.spec.name,
            argv: &s.argv,
            log: &log,
            attempt: s.attempts,
            env: &env,
        };
        let (tx_msg, tx_exit) = (self.tx.clone(), self.tx.clone());
        let spawned = child::spawn(
            &spec,
            move |message| {
                let _ = tx_msg.send(Event::Notify {
                    stage: i,
                    generation,
                    message,
                });
            },
            move || {
                let _ = tx_exit.send(Event::Exited { stage: i, generation });
            },
        );
        match spawned {
            Ok(proc) => {
                tracing::info!(stage = %s.spec.name, pid = proc.pid(), attempt = s.attempts, "started");
                s.phase = Phase::Alive(Box::new(Child {
                    proc,
                    generation,
                    started: Instant::now(),
                    ready_at: None,
                    last_beat: None,
                    stats: None,
                    term_deadline: None,
                    kill_reason: None,
                }));
            }
            Err(e) => {
                tracing::error!(stage = %s.spec.name, "{e}");
                s.last_exit = Some(format!("spawn failed: {e}"));
                s.phase = Phase::Stopped;
                if s.want_up {
                    self.schedule_restart(i, None, Instant::now());
                }
            }
        }
    }

    fn begin_shutdown(&mut self, reply: Option<mpsc::Sender<Response>>) {
        if let Some(sd) = &mut self.shutdown {
            sd.replies.extend(reply);
            return;
        }
        tracing::info!("shutting down: stopping the stages in reverse order");
        self.startup.clear();
        self.startup_current = None;
        for s in &mut self.stages {
            s.want_up = false;
            s.restart_after_stop = false;
            if matches!(s.phase, Phase::Backoff { .. }) {
                s.phase = Phase::Stopped;
            }
        }
        self.shutdown = Some(Shutdown {
            order: (0..self.stages.len()).rev().collect(),
            replies: reply.into_iter().collect(),
        });
    }

    fn handle_request(&mut self, inc: Incoming) {
        let Incoming { request, reply } = inc;
        let stage_name = match &request {
            Request::Status => {
                let _ = reply.send(Response::ok("status", Some(self.status())));
                return;
            }
            Request::WaitStartup => {
                self.waiters.push(Waiter::Startup { reply });
                return;
            }
            Request::Down => {
                self.begin_shutdown(Some(reply));
                return;
            }
            Request::Start { stage } | Request::Stop { stage } | Request::Restart { stage } => stage.clone(),
        };
        let Some(i) = self.cfg.stage_index(&stage_name) else {
            let _ = reply.send(Response::error(
                format!(
                    "unknown stage `{stage_name}`; valid stages: {}",
                    self.cfg.stage_names()
                ),
                None,
            ));
            return;
        };
        if self.shutdown.is_some() {
            let _ = reply.send(Response::error("the supervisor is shutting down", None));
            return;
        }
        // An explicit request takes the stage out of the start-up sequence.
        self.startup.retain(|&j| j != i);
        let stop_timeout = self.cfg.stop_timeout_ms;
        let next_generation = self.next_generation;
        let s = &mut self.stages[i];
        let waiter = match request {
            Request::Start { .. } => match &s.phase {
                Phase::Alive(c) if c.term_deadline.is_some() => {
                    // Being stopped: start again once it is down.
                    s.restart_after_stop = true;
                    Waiter::Up {
                        stage: i,
                        min_generation: c.generation + 1,
                        reply,
                    }
                }
                Phase::Alive(c) => {
                    s.want_up = true;
                    let min_generation = if c.kill_reason.is_some() {
                        c.generation + 1
                    } else {
                        c.generation
                    };
                    Waiter::Up {
                        stage: i,
                        min_generation,
                        reply,
                    }
                }
                _ => {
                    s.want_up = true;
                    s.phase = Phase::Stopped;
                    self.start_now(i, true);
                    Waiter::Up {
                        stage: i,
                        min_generation: next_generation,
                        reply,
                    }
                }
            },
            Request::Restart { .. } => match &mut s.phase {
                Phase::Alive(c) => {
                    s.want_up = false;
                    s.restart_after_stop = true;
                    if c.term_deadline.is_none() && c.kill_reason.is_none() {
                        tracing::info!(stage = %s.spec.name, pid = c.proc.pid(), "restart requested");
                        begin_stop(c, stop_timeout);
                    }
                    Waiter::Up {
                        stage: i,
                        min_generation: c.generation + 1,
                        reply,
                    }
                }
                _ => {
                    s.want_up = true;
                    s.phase = Phase::Stopped;
                    self.start_now(i, true);
                    Waiter::Up {
                        stage: i,
                        min_generation: next_generation,
                        reply,
                    }
                }
            },
            _ => {
                s.want_up = false;
                s.restart_after_stop = false;
                match &mut s.phase {
                    Phase::Alive(c) => {
                        if c.term_deadline.is_none() && c.kill_reason.is_none() {
                            tracing::info!(stage = %s.spec.name, pid = c.proc.pid(), "stop requested");
                            begin_stop(c, stop_timeout);
                        }
                    }
                    _ => s.phase = Phase::Stopped,
                }
                Waiter::Down { stage: i, reply }
            }
        };
        self.waiters.push(waiter);
    }

    /// The current status report.
    pub fn status(&self) -> StatusReport {
        let now = Instant::now();
        StatusReport {
            stages: self
                .stages
                .iter()
                .map(|s| {
                    let (state, child) = match &s.phase {
                        Phase::Stopped => (StageState::Stopped, None),
                        Phase::Failed => (StageState::Failed, None),
                        Phase::Backoff { .. } => (StageState::Backoff, None),
                        Phase::Alive(c) => {
                            let state = if c.term_deadline.is_some() || c.kill_reason.is_some() {
                                StageState::Stopping
                            } else if c.ready_at.is_some() {
                                StageState::Running
                            } else {
                                StageState::Starting
                            };
                            (state, Some(c))
                        }
                    };
                    let stats = child.and_then(|c| c.stats.as_ref());
                    StageStatus {
                        name: s.spec.name.clone(),
                        pid: child.map(|c| c.proc.pid()),
                        state,
                        restarts: s.attempts.saturating_sub(1),
                        uptime_s: child.map(|c| now.duration_since(c.started).as_secs_f64()),
                        last_exit: s.last_exit.clone(),
                        heartbeat_age_ms: child
                            .and_then(|c| c.last_beat)
                            .map(|b| now.duration_since(b).as_millis() as u64),
                        samples_in: stats.map(|x| x.samples_in),
                        samples_out: stats.map(|x| x.samples_out),
                        latency_p50_us: stats.map(|x| x.latency_p50_us),
                        latency_p99_us: stats.map(|x| x.latency_p99_us),
                        counters: stats.map(|x| x.counters.clone()).unwrap_or_default(),
                    }
                })
                .collect(),
        }
    }
}

/// SIGTERM (and SIGCONT, so that a stopped process can act on it) to the child's group,
/// SIGKILL due after `stop_timeout_ms`.
fn begin_stop(c: &mut Child, stop_timeout_ms: u64) {
    c.proc.signal_group(Signal::SIGTERM);
    c.proc.signal_group(Signal::SIGCONT);
    c.term_deadline = Some(Instant::now() + Duration::from_millis(stop_timeout_ms));
}
