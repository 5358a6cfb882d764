//! `showguard demo` end to end, shortened (100 drones, 10 fallen): the supervisor starts the
//! five stage processes, the MAVLink emulator feeds them over loopback, and the report's
//! numbers are the summary's.

#![allow(clippy::unwrap_used)]

use std::process::Command;

/// Every leaf of a JSON value with its dotted path (arrays by index).
fn leaves(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, x, out);
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                leaves(&format!("{prefix}.{i}"), x, out);
            }
        }
        serde_json::Value::String(s) => out.push((prefix.to_string(), s.clone())),
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[test]
fn shortened_demo_runs_the_supervised_pipeline_and_reports_consistently() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args([
            "demo", "--drones", "100", "--fallen", "10", "--format", "json", "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "demo failed: {stderr}");
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(printed, summary, "--format json prints summary.json");

    // The real pipeline ran: incidents answered by plans and a recovery, every stage up.
    let n = |k: &str| {
        summary
            .pointer(k)
            .and_then(serde_json::Value::as_f64)
            .unwrap_or(f64::NAN)
    };
    assert!(n("/incidents") >= 1.0, "{text}");
    assert!(n("/plans") >= 1.0 && n("/recoveries") >= 1.0, "{text}");
    assert_eq!(summary["plans_collision_free"], true, "{text}");
    assert!(n("/moved_drones") >= 1.0, "{text}");
    assert!(n("/latency_ms/detect_to_plan") > 0.0, "{text}");
    assert!(n("/latency_ms/onset_to_detect") >= 0.0, "{text}");
    let stages = summary["stages"].as_array().unwrap();
    let names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
    for want in ["telemetry", "predictor", "fusion", "planner", "recovery"] {
        assert!(names.contains(&want), "stage {want} missing: {text}");
    }
    for s in stages {
        assert_eq!(s["state"], "running", "{text}");
        assert_eq!(s["restarts"], 0, "{text}");
    }
    // ShowGuard does better than doing nothing on the simulator's ground truth, and the
    // spares refill slots.
    assert!(
        n("/do_nothing/secondary_hits") > n("/showguard/secondary_hits"),
        "{text}"
    );
    assert!(n("/formation/refilled") >= 1.0, "{text}");
    assert!(
        n("/formation/missing_after") < n("/formation/missing_at_recovery"),
        "{text}"
    );

    // The report: every PNG written and embedded, every summary value in the HTML.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    let figures = summary["figures"].as_array().unwrap();
    for f in [
        "hits.png",
        "timeline.png",
        "occupancy.png",
        "paths.png",
        "formation.png",
    ] {
        assert!(figures.iter().any(|x| x == f), "figure {f} missing: {text}");
        let bytes = std::fs::read(out.join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
    assert_eq!(
        html.matches("src=\"data:image/png;base64,").count(),
        figures.len()
    );
    let mut rows = Vec::new();
    leaves("", &summary, &mut rows);
    assert!(rows.len() > 40);
    for (k, v) in rows {
        let cell = format!("data-key=\"{}\">{}<", html_escape(&k), html_escape(&v));
        assert!(html.contains(&cell), "report.html lacks {k} = {v}");
    }
    assert!(out.join("logs").join("planner.log").exists());
}
