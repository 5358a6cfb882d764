//! What `showguard status` shows: one row per stage, as a table or as JSON with stable keys
//! (`null` where a value is unknown).

use serde::{Deserialize, Serialize};
use std::fmt::Write;

/// Life-cycle state of a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageState {
    /// Spawned, waiting for its `READY`.
    Starting,
    /// Ready and beating.
    Running,
    /// Being stopped (SIGTERM sent, or killed by a watchdog and not reaped yet).
    Stopping,
    /// Exited; waiting out the restart delay.
    Backoff,
    /// Not running and not going to be restarted (orderly stop, or its policy says so).
    Stopped,
    /// Restarted too often within the restart window; stays down until `start`.
    Failed,
}

impl StageState {
    /// The lowercase name used in tables and JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            StageState::Starting => "starting",
            StageState::Running => "running",
            StageState::Stopping => "stopping",
            StageState::Backoff => "backoff",
            StageState::Stopped => "stopped",
            StageState::Failed => "failed",
        }
    }
}

/// One stage's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageStatus {
    /// Stage name.
    pub name: String,
    /// Pid of the running process (leader of its own process group).
    pub pid: Option<u32>,
    /// State.
    pub state: StageState,
    /// Restarts since the supervisor started (automatic and requested).
    pub restarts: u64,
    /// Seconds since the current process was started.
    pub uptime_s: Option<f64>,
    /// How the previous process ended: `exit 3`, `signal 9 (SIGKILL)`,
    /// `killed: heartbeat timeout`, `killed: not ready after 5000 ms`, ...
    pub last_exit: Option<String>,
    /// Milliseconds since the last heartbeat (or `READY`) of the current process.
    pub heartbeat_age_ms: Option<u64>,
    /// Samples received (last heartbeat).
    pub samples_in: Option<u64>,
    /// Samples published (last heartbeat).
    pub samples_out: Option<u64>,
    /// Median latency, µs (last heartbeat).
    pub latency_p50_us: Option<f64>,
    /// 99th percentile latency, µs (last heartbeat).
    pub latency_p99_us: Option<f64>,
    /// The stage's per-kind counters (last heartbeat; e.g. telemetry's rejected packets by
    /// kind), `{}` if it reports none.
    #[serde(default)]
    pub counters: std::collections::BTreeMap<String, u64>,
}

/// The whole report: `{"stages": [...]}` in pipeline order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct StatusReport {
    /// One row per stage, in start order.
    pub stages: Vec<StageStatus>,
}

impl StatusReport {
    /// The row of `name`.
    pub fn stage(&self, name: &str) -> Option<&StageStatus> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// Stages in state `failed`.
    pub fn failed(&self) -> impl Iterator<Item = &StageStatus> {
        self.stages.iter().filter(|s| s.state == StageState::Failed)
    }

    /// A readable table, one line per stage.
    pub fn table(&self) -> String {
        let dash = || "-".to_string();
        let rows: Vec<[String; 10]> = self
            .stages
            .iter()
            .map(|s| {
                [
                    s.name.clone(),
                    s.state.as_str().to_string(),
                    s.pid.map_or_else(dash, |p| p.to_string()),
                    s.restarts.to_string(),
                    s.uptime_s.map_or_else(dash, |u| format!("{u:.1}s")),
                    s.heartbeat_age_ms.map_or_else(dash, |a| format!("{a}ms")),
                    s.samples_in
                        .zip(s.samples_out)
                        .map_or_else(dash, |(i, o)| format!("{i}/{o}")),
                    s.latency_p50_us.map_or_else(dash, |l| format!("{l:.1}")),
                    s.latency_p99_us.map_or_else(dash, |l| format!("{l:.1}")),
                    s.last_exit.clone().unwrap_or_else(dash),
                ]
            })
            .collect();
        let head = [
            "STAGE",
            "STATE",
            "PID",
            "RESTARTS",
            "UPTIME",
            "BEAT",
            "IN/OUT",
            "P50us",
            "P99us",
            "LAST EXIT",
        ];
        let mut width: Vec<usize> = head.iter().map(|h| h.len()).collect();
        for r in &rows {
            for (w, c) in width.iter_mut().zip(r) {
                *w = (*w).max(c.chars().count());
            }
        }
        let mut out = String::new();
        let mut line = |cells: &mut dyn Iterator<Item = &str>| {
            let mut l = String::new();
            for (i, c) in cells.enumerate() {
                if i + 1 == head.len() {
                    l.push_str(c);
                } else {
                    let _ = write!(l, "{c:<w$}  ", w = width[i]);
                }
            }
            out.push_str(l.trim_end());
            out.push('\n');
        };
        line(&mut head.iter().copied());
        for r in &rows {
            line(&mut r.iter().map(String::as_str));
        }
        // Non-zero counters, one line per stage that has any.
        for s in &self.stages {
            let set: Vec<String> = s
                .counters
                .iter()
                .filter(|(_, v)| **v > 0)
                .map(|(k, v)| format!("{k}={v}"))
                .collect();
            if !set.is_empty() {
                let _ = writeln!(out, "{} counters: {}", s.name, set.join(" "));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_has_the_stable_keys_and_nulls() {
        let r = StatusReport {
            stages: vec![StageStatus {
                name: "fusion".into(),
                pid: None,
                state: StageState::Backoff,
                restarts: 2,
                uptime_s: None,
                last_exit: Some("exit 3".into()),
                heartbeat_age_ms: None,
                samples_in: None,
                samples_out: None,
                latency_p50_us: None,
                latency_p99_us: None,
                counters: [("bad_crc".to_string(), 3u64), ("replay".to_string(), 0)].into(),
            }],
        };
        let v = serde_json::to_value(&r).unwrap();
        let row = &v["stages"][0];
        let keys: Vec<_> = row.as_object().unwrap().keys().cloned().collect();
        let mut want = vec![
            "name",
            "pid",
            "state",
            "restarts",
            "uptime_s",
            "last_exit",
            "heartbeat_age_ms",
            "samples_in",
            "samples_out",
            "latency_p50_us",
            "latency_p99_us",
            "counters",
        ];
        let mut got = keys.clone();
        got.sort();
        want.sort();
        assert_eq!(got, want);
        assert_eq!(row["state"], "backoff");
        assert!(row["pid"].is_null());
        assert!(r.table().contains("exit 3"));
        assert_eq!(row["counters"]["bad_crc"], 3);
        assert!(r.table().contains("fusion counters: bad_crc=3"), "{}", r.table());
        assert!(!r.table().contains("replay="));
    }
}
