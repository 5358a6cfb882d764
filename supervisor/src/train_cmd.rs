//! `showguard train`: trains the learned predictor on a simulator dataset.

use anyhow::{Context, Result};
use clap::Args;
use showguard_predictor::model::ModelConfig;
use showguard_predictor::train::{DatasetSource, Progress, TrainParams, train};
use showguard_predictor::weights::fnv1a64;
use showguard_sim::dataset;
use std::path::PathBuf;

/// Arguments of `showguard train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Training dataset (`showguard sim dataset --out FILE`).
    #[arg(long)]
    data: PathBuf,
    /// Output directory: the model manifest, its weights and `checkpoints/`.
    #[arg(long)]
    out: PathBuf,
    /// Maximum epochs (early stopping may end sooner).
    #[arg(long, default_value_t = TrainParams::default().epochs)]
    epochs: usize,
    /// Seed of initialisation, validation split and shuffling.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Mini-batch size.
    #[arg(long, default_value_t = TrainParams::default().batch)]
    batch: usize,
    /// Network sizes: a TOML file with a `[model]` table (keys of `ModelConfig`; missing
    /// keys take the defaults).
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Stop after this many minutes (checked after each epoch).
    #[arg(long, default_value_t = TrainParams::default().max_seconds / 60.0)]
    max_minutes: f64,
}

/// Runs `showguard train`.
pub fn run(a: &TrainArgs) -> Result<()> {
    let bytes = std::fs::read(&a.data).with_context(|| format!("reading {}", a.data.display()))?;
    let source = DatasetSource {
        path: a.data.display().to_string(),
        fnv1a64: fnv1a64(&bytes),
    };
    let ds = dataset::decode_dataset(&bytes, &a.data)?;
    drop(bytes);
    let model = match &a.model_config {
        Some(p) => {
            #[derive(serde::Deserialize)]
            #[serde(deny_unknown_fields)]
            struct File {
                model: ModelConfig,
            }
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let f: File = toml::from_str(&text).with_context(|| format!("model config {}", p.display()))?;
            f.model
        }
        None => ModelConfig::default(),
    };
    let params = TrainParams {
        model,
        epochs: a.epochs,
        seed: a.seed,
        batch: a.batch,
        max_seconds: a.max_minutes * 60.0,
        ..TrainParams::default()
    };
    eprintln!(
        "training on {} episodes of {} (seed {}), {} parameters",
        ds.episodes.len(),
        a.data.display(),
        ds.params.seed,
        params.model.n_params()
    );
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} epoch {prefix} {bar:40} {pos}/{len} batches ({per_sec}, eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut epoch = 1usize;
    let mut ema: Option<f64> = None;
    let mut on_progress = |p: Progress| match p {
        Progress::Start { batches, .. } => {
            bar.set_length(batches as u64);
            bar.set_prefix("1");
        }
        Progress::Batch { loss } => {
            let e = ema.map_or(loss, |e| 0.95 * e + 0.05 * loss);
            ema = Some(e);
            bar.set_message(format!("nll {e:.3}"));
            bar.inc(1);
        }
        Progress::Epoch(r) => {
            let line = format!(
                "epoch {:3}  train nll {:8.4}  val nll {:8.4}  lr {:.2e}  {:5.1} s{}",
                r.epoch,
                r.train_nll,
                r.val_nll,
                r.lr,
                r.seconds,
                if r.best { "  *best" } else { "" }
            );
            if bar.is_hidden() {
                eprintln!("{line}");
            } else {
                bar.println(line);
            }
            epoch = r.epoch + 1;
            bar.set_prefix(epoch.to_string());
            bar.reset();
        }
    };
    let report = train(&ds, &source, &params, &a.out, &mut on_progress)?;
    bar.finish_and_clear();
    let t = report.manifest.training.as_ref();
    println!(
        "wrote {} ({} bytes, fnv1a64 {}): best epoch {} of {}, val nll {:.4}, {:.1} s",
        a.out.join(showguard_predictor::weights::MANIFEST_NAME).display(),
        report.manifest.weights.bytes,
        report.manifest.weights.fnv1a64,
        t.map_or(0, |t| t.best_epoch),
        report.epochs.len(),
        t.map_or(f64::NAN, |t| t.val_nll),
        t.map_or(f64::NAN, |t| t.wall_s),
    );
    Ok(())
}
