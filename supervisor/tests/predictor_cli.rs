//! `showguard train`, `eval predictor` and `bench predictor`, run as a user would.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output};

fn showguard(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args(args)
        .output()
        .expect("run showguard")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn dataset(dir: &Path, name: &str, episodes: &str, seed: &str) -> String {
    let f = dir.join(name).display().to_string();
    let o = showguard(&[
        "sim",
        "dataset",
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--out",
        &f,
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    f
}

#[test]
fn train_writes_a_loadable_model_and_eval_reports_three_models() {
    let dir = tempfile::tempdir().unwrap();
    let train = dataset(dir.path(), "train.sgds", "60", "11");
    let test = dataset(dir.path(), "test.sgds", "30", "12");
    let out = dir.path().join("model");
    let o = showguard(&[
        "train",
        "--data",
        &train,
        "--out",
        out.to_str().unwrap(),
        "--epochs",
        "1",
        "--seed",
        "3",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).contains("best epoch 1 of 1"),
        "{}",
        text(&o.stdout)
    );
    let manifest = std::fs::read_to_string(out.join("social_attention.toml")).unwrap();
    assert!(
        manifest.contains("dataset_seed = 11") && manifest.contains("fnv1a64"),
        "{manifest}"
    );
    assert!(out.join("checkpoints/epoch-001.safetensors").exists());

    let evdir = dir.path().join("eval");
    let o = showguard(&[
        "eval",
        "predictor",
        "--data",
        &test,
        "--model",
        out.to_str().unwrap(),
        "--out",
        evdir.to_str().unwrap(),
        "--rollouts",
        "8",
        "--horizon-s",
        "6",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&text(&o.stdout)).expect("json");
    let models = v["models"].as_array().unwrap();
    let names: Vec<&str> = models.iter().map(|m| m["model"].as_str().unwrap()).collect();
    assert_eq!(names, ["learned", "cv", "ballistic"]);
    for m in models {
        for k in ["ade", "fde", "min_ade", "min_fde", "nll", "coverage", "mean_pr"] {
            assert!(m[k].as_f64().unwrap().is_finite(), "{k} of {m}");
        }
        let per_mode = m["per_mode"].as_object().unwrap();
        assert!(!per_mode.is_empty());
        for (mode, x) in per_mode {
            assert!(
                ["drop", "land", "land_no_gps", "rtl"].contains(&mode.as_str()),
                "{mode}"
            );
            assert!(x["coverage"].as_f64().unwrap() >= 0.0);
        }
    }
    let md = std::fs::read_to_string(evdir.join("predictor_eval.md")).unwrap();
    assert!(md.contains("| learned |") && md.contains("### overall"), "{md}");
    let png = std::fs::read(evdir.join("predictor_eval.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn a_corrupted_model_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let test = dataset(dir.path(), "test.sgds", "5", "13");
    let m = dir.path().join("m");
    std::fs::create_dir_all(&m).unwrap();
    let toml = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../procs/predictor/model/social_attention.toml"
    ))
    .unwrap();
    std::fs::write(m.join("social_attention.toml"), toml).unwrap();
    let w = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../procs/predictor/model/social_attention.safetensors"
    ))
    .unwrap();
    std::fs::write(m.join("social_attention.safetensors"), &w[..w.len() - 100]).unwrap();
    let o = showguard(&[
        "eval",
        "predictor",
        "--data",
        &test,
        "--model",
        m.to_str().unwrap(),
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(
        e.contains("social_attention.safetensors") && e.contains("truncated"),
        "{e}"
    );
}

#[test]
fn bench_predictor_times_the_three_models() {
    let o = showguard(&[
        "bench",
        "predictor",
        "--fallen",
        "4",
        "--rollouts",
        "8",
        "--steps",
        "20",
        "--iterations",
        "2",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&text(&o.stdout)).expect("json");
    let models = v["models"].as_array().unwrap();
    assert_eq!(models.len(), 3);
    for m in models {
        assert!(m["p50_ms"].as_f64().unwrap() > 0.0);
        assert!(m["rollout_steps_per_s"].as_f64().unwrap() > 0.0);
    }
}

#[test]
fn stage_model_flag_is_validated() {
    let o = showguard(&["stage", "predictor", "--model", "lstm"]);
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(e.contains("pipeline.predictor") && e.contains("learned"), "{e}");
}
