//! Training of the Social Attention network on a simulator dataset.
//!
//! * The episodes are split once, from the seed, into training and validation
//!   ([`TrainParams::val_fraction`]).
//! * Each epoch shuffles the training episodes (from the seed), runs teacher-forced
//!   mini-batches (the true strides are fed back), minimises the masked Gaussian NLL of the
//!   stride velocities with Adam, clipping the global gradient norm.
//! * After each epoch the validation NLL is measured and the weights are checkpointed
//!   (`checkpoints/epoch-NNN.safetensors`); the learning rate halves after
//!   [`TrainParams::lr_patience`] epochs without improvement and training stops after
//!   [`TrainParams::patience`]. The best epoch's weights are the result.
//!
//! Everything random (initialisation, split, shuffling) comes from the seed; the run is
//! deterministic on one machine.

use crate::features::{encode_input, episode_input, episode_targets};
use crate::model::{EncoderBatch, F_EDGE, ModelConfig, Net, masked_nll};
use crate::weights::{Manifest, ModelError, ModelFiles, TrainingInfo, encode_weights};
use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rand::seq::SliceRandom;
use showguard_sim::dataset::Dataset;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// How to train.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainParams {
    /// Network sizes.
    pub model: ModelConfig,
    /// Maximum epochs.
    pub epochs: usize,
    /// Seed of initialisation, split and shuffling.
    pub seed: u64,
    /// Mini-batch size.
    pub batch: usize,
    /// Initial learning rate.
    pub lr: f64,
    /// Global gradient-norm clip.
    pub clip: f64,
    /// Share of the episodes held out for validation.
    pub val_fraction: f64,
    /// Stop after this many epochs without a better validation NLL.
    pub patience: usize,
    /// Halve the learning rate after this many epochs without improvement.
    pub lr_patience: usize,
    /// Stop when this much wall time has passed (checked after each epoch), seconds.
    pub max_seconds: f64,
}

impl Default for TrainParams {
    fn default() -> Self {
        Self {
            model: ModelConfig::default(),
            epochs: 30,
            seed: 1,
            batch: 128,
            lr: 2e-3,
            clip: 5.0,
            val_fraction: 0.1,
            patience: 5,
            lr_patience: 2,
            max_seconds: 1500.0,
        }
    }
}

/// Where the dataset came from (recorded in the manifest).
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSource {
    /// The file as given.
    pub path: String,
    /// FNV-1a 64 of its bytes.
    pub fnv1a64: String,
}

/// One epoch's losses.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EpochReport {
    /// 1-based.
    pub epoch: usize,
    /// Mean training NLL, nats per stride.
    pub train_nll: f64,
    /// Validation NLL, nats per stride.
    pub val_nll: f64,
    /// Learning rate of the epoch.
    pub lr: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
    /// Whether it is the best so far.
    pub best: bool,
}

/// Progress events for a progress bar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    /// Training starts: batches per epoch.
    Start {
        /// Mini-batches per epoch.
        batches: usize,
        /// Maximum epochs.
        epochs: usize,
    },
    /// A mini-batch is done.
    Batch {
        /// Its loss.
        loss: f64,
    },
    /// An epoch is done.
    Epoch(EpochReport),
}

/// Why training fails.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Bad parameters or data.
    #[error("training: {0}")]
    Invalid(String),
    /// A tensor operation failed.
    #[error("training: tensor operation failed: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Writing the model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The loss diverged.
    #[error("training: the loss is not finite at epoch {epoch} ({loss})")]
    Diverged {
        /// The epoch.
        epoch: usize,
        /// The loss.
        loss: f64,
    },
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Per-epoch losses.
    pub epochs: Vec<EpochReport>,
    /// The manifest written (weights of the best epoch).
    pub manifest: Manifest,
    /// The best parameters.
    pub params: BTreeMap<String, Tensor>,
}

/// Episodes as flat arrays of features and targets.
struct Samples {
    obs: Vec<f32>,
    edges: Vec<f32>,
    mask: Vec<f32>,
    target: Vec<f32>,
    valid: Vec<f32>,
    dec: Vec<f32>,
    n: usize,
}

fn samples(ds: &Dataset, cfg: &ModelConfig) -> Result<Samples, TrainError> {
    let mut s = Samples {
        obs: Vec::new(),
        edges: Vec::new(),
        mask: Vec::new(),
        target: Vec::new(),
        valid: Vec::new(),
        dec: Vec::new(),
        n: 0,
    };
    for ep in &ds.episodes {
        let dt = f64::from(ep.dt);
        let input = episode_input(ep);
        let e = encode_input(&input, cfg, dt)
            .map_err(|e| TrainError::Invalid(format!("episode {}: {e}", ep.id)))?;
        let (t, v, d) = episode_targets(ep, &e.p0, cfg, dt);
        s.obs.extend(e.obs);
        s.edges.extend(e.edges);
        s.mask.extend(e.mask_bias);
        s.target.extend(t);
        s.valid.extend(v);
        s.dec.extend(d);
        s.n += 1;
    }
    Ok(s)
}

fn gather(src: &[f32], per: usize, idx: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(per * idx.len());
    for &i in idx {
        out.extend_from_slice(&src[i * per..(i + 1) * per]);
    }
    out
}

struct Batch {
    enc: EncoderBatch,
    dec: Tensor,
    target: Tensor,
    valid: Tensor,
}

fn batch(s: &Samples, cfg: &ModelConfig, idx: &[usize], dev: &Device) -> candle_core::Result<Batch> {
    let (b, t, m, k) = (idx.len(), cfg.obs_steps, cfg.max_neighbours, cfg.horizon_strides);
    Ok(Batch {
        enc: EncoderBatch {
            obs: Tensor::from_vec(gather(&s.obs, t * cfg.f_obs(), idx), (b, t, cfg.f_obs()), dev)?,
            edges: Tensor::from_vec(gather(&s.edges, t * m * F_EDGE, idx), (b, t, m, F_EDGE), dev)?,
            mask_bias: Tensor::from_vec(gather(&s.mask, m, idx), (b, m), dev)?,
        },
        dec: Tensor::from_vec(
            gather(&s.dec, (k - 1) * cfg.f_dec(), idx),
            (b, k - 1, cfg.f_dec()),
            dev,
        )?,
        target: Tensor::from_vec(gather(&s.target, 3 * k, idx), (b, k, 3), dev)?,
        valid: Tensor::from_vec(gather(&s.valid, k, idx), (b, k), dev)?,
    })
}

fn loss_of(net: &Net, b: &Batch) -> candle_core::Result<Tensor> {
    let (mu, sigma) = net.forward_train(&b.enc, &b.dec)?;
    masked_nll(&mu, &sigma, &b.target, &b.valid)
}

/// Mean NLL over `idx` (weighted by known strides).
fn evaluate(
    net: &Net,
    s: &Samples,
    cfg: &ModelConfig,
    idx: &[usize],
    bs: usize,
    dev: &Device,
) -> candle_core::Result<f64> {
    let (mut total, mut count) = (0.0, 0.0);
    for chunk in idx.chunks(bs) {
        let b = batch(s, cfg, chunk, dev)?;
        let w = f64::from(b.valid.sum_all()?.to_scalar::<f32>()?);
        let l = f64::from(loss_of(net, &b)?.detach().to_scalar::<f32>()?);
        total += l * w;
        count += w;
    }
    Ok(if count > 0.0 { total / count } else { f64::NAN })
}

fn snapshot(vars: &[(String, Var)]) -> candle_core::Result<BTreeMap<String, Tensor>> {
    vars.iter()
        .map(|(n, v)| Ok((n.clone(), v.as_tensor().detach().copy()?)))
        .collect()
}

/// Trains on `ds` and writes the model (manifest + weights of the best epoch) and the
/// per-epoch checkpoints to `out`.
pub fn train(
    ds: &Dataset,
    source: &DatasetSource,
    p: &TrainParams,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<TrainReport, TrainError> {
    p.model.check().map_err(TrainError::Invalid)?;
    if p.batch == 0 || p.epochs == 0 || !(p.val_fraction > 0.0 && p.val_fraction < 1.0) {
        return Err(TrainError::Invalid(
            "batch and epochs must be positive and val_fraction within (0, 1)".into(),
        ));
    }
    if p.model.horizon_strides < 2 {
        return Err(TrainError::Invalid(
            "model.horizon_strides must be at least 2".into(),
        ));
    }
    let t0 = Instant::now();
    let dev = Device::Cpu;
    let cfg = p.model;
    let s = samples(ds, &cfg)?;
    let n_val = ((s.n as f64 * p.val_fraction).round() as usize).clamp(1, s.n.saturating_sub(1).max(1));
    if s.n < 2 {
        return Err(TrainError::Invalid(format!("{} episodes: need at least 2", s.n)));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let mut order: Vec<usize> = (0..s.n).collect();
    order.shuffle(&mut rng);
    let val_idx: Vec<usize> = order[..n_val].to_vec();
    let mut train_idx: Vec<usize> = order[n_val..].to_vec();

    let init = cfg.init_params(p.seed, &dev)?;
    let mut vars: Vec<(String, Var)> = Vec::with_capacity(init.len());
    for (name, t) in &init {
        vars.push((name.clone(), Var::from_tensor(t)?));
    }
    let net = Net::new(
        cfg,
        &vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect(),
    )?;
    let mut opt = AdamW::new(
        vars.iter().map(|(_, v)| v.clone()).collect(),
        ParamsAdamW {
            lr: p.lr,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )?;
    let batches = train_idx.len().div_ceil(p.batch);
    progress(Progress::Start {
        batches,
        epochs: p.epochs,
    });
    let ckpt = out.join("checkpoints");
    std::fs::create_dir_all(&ckpt).map_err(|source| ModelError::Io {
        path: ckpt.clone(),
        source,
    })?;
    let mut reports: Vec<EpochReport> = Vec::new();
    let mut best: Option<(usize, f64, f64, BTreeMap<String, Tensor>)> = None;
    let mut since_best = 0usize;
    let mut lr = p.lr;
    for epoch in 1..=p.epochs {
        let te = Instant::now();
        train_idx.shuffle(&mut rng);
        let (mut sum, mut cnt) = (0.0, 0usize);
        for chunk in train_idx.chunks(p.batch) {
            let b = batch(&s, &cfg, chunk, &dev)?;
            let loss = loss_of(&net, &b)?;
            let lv = f64::from(loss.to_scalar::<f32>()?);
            if !lv.is_finite() {
                return Err(TrainError::Diverged { epoch, loss: lv });
            }
            let mut grads = loss.backward()?;
            let mut sq = 0.0f64;
            for (_, v) in &vars {
                if let Some(g) = grads.get(v.as_tensor()) {
                    sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
                }
            }
            let norm = sq.sqrt();
            if norm > p.clip {
                let f = p.clip / norm;
                for (_, v) in &vars {
                    if let Some(g) = grads.remove(v.as_tensor()) {
                        grads.insert(v.as_tensor(), g.affine(f, 0.0)?);
                    }
                }
            }
            opt.step(&grads)?;
            sum += lv;
            cnt += 1;
            progress(Progress::Batch { loss: lv });
        }
        let train_nll = sum / cnt.max(1) as f64;
        let val_nll = evaluate(&net, &s, &cfg, &val_idx, 512, &dev)?;
        if !val_nll.is_finite() {
            return Err(TrainError::Diverged { epoch, loss: val_nll });
        }
        let params = snapshot(&vars)?;
        let bytes = encode_weights(&params)?;
        let path = ckpt.join(format!("epoch-{epoch:03}.safetensors"));
        std::fs::write(&path, bytes).map_err(|source| ModelError::Io { path, source })?;
        let is_best = best.as_ref().is_none_or(|b| val_nll < b.2);
        if is_best {
            best = Some((epoch, train_nll, val_nll, params));
            since_best = 0;
        } else {
            since_best += 1;
        }
        let r = EpochReport {
            epoch,
            train_nll,
            val_nll,
            lr,
            seconds: te.elapsed().as_secs_f64(),
            best: is_best,
        };
        tracing::info!(epoch, train_nll, val_nll, lr, "epoch done");
        progress(Progress::Epoch(r));
        reports.push(r);
        if since_best >= p.patience || t0.elapsed().as_secs_f64() > p.max_seconds {
            break;
        }
        if since_best > 0 && since_best.is_multiple_of(p.lr_patience.max(1)) {
            lr *= 0.5;
            opt.set_learning_rate(lr);
        }
    }
    let Some((best_epoch, train_nll, val_nll, params)) = best else {
        return Err(TrainError::Invalid("no epoch ran".into()));
    };
    let info = TrainingInfo {
        dataset: source.path.clone(),
        dataset_seed: ds.params.seed,
        dataset_episodes: ds.episodes.len(),
        dataset_fnv1a64: source.fnv1a64.clone(),
        seed: p.seed,
        epochs_run: reports.len(),
        max_epochs: p.epochs,
        best_epoch,
        train_nll,
        val_nll,
        train_episodes: train_idx.len(),
        val_episodes: val_idx.len(),
        batch: p.batch,
        lr: p.lr,
        clip: p.clip,
        wall_s: (t0.elapsed().as_secs_f64() * 10.0).round() / 10.0,
    };
    let manifest = ModelFiles::save(out, cfg, &params, Some(info))?;
    Ok(TrainReport {
        epochs: reports,
        manifest,
        params,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_sim::dataset::{DatasetParams, generate_dataset};

    pub(crate) fn tiny_dataset(episodes: usize, seed: u64) -> Dataset {
        let p = DatasetParams {
            episodes,
            seed,
            shows: 1,
            show_drones: 60,
            max_future_steps: 400,
            threads: 2,
            ..DatasetParams::default()
        };
        generate_dataset(&p, None).unwrap()
    }

    fn tiny_params(epochs: usize) -> TrainParams {
        TrainParams {
            model: ModelConfig {
                embed: 16,
                hidden: 16,
                edge_hidden: 8,
                horizon_strides: 12,
                ..ModelConfig::default()
            },
            epochs,
            batch: 16,
            lr: 5e-3,
            patience: 100,
            ..TrainParams::default()
        }
    }

    #[test]
    fn loss_decreases_and_training_is_deterministic() {
        let ds = tiny_dataset(48, 3);
        let src = DatasetSource {
            path: "tiny".into(),
            fnv1a64: "0".into(),
        };
        let dir = std::env::temp_dir().join(format!("sg-train-{}", std::process::id()));
        let a = train(&ds, &src, &tiny_params(3), &dir.join("a"), &mut |_| {}).unwrap();
        assert_eq!(a.epochs.len(), 3);
        let first = a.epochs[0].train_nll;
        let last = a.epochs[2].train_nll;
        assert!(last < first, "training NLL {first} -> {last}");
        assert!(dir.join("a/checkpoints/epoch-003.safetensors").exists());
        let loaded = ModelFiles::load(&dir.join("a"), &Device::Cpu).unwrap();
        let t = loaded.manifest.training.unwrap();
        assert_eq!(t.dataset_seed, 3);
        assert_eq!(t.epochs_run, 3);

        let b = train(&ds, &src, &tiny_params(3), &dir.join("b"), &mut |_| {}).unwrap();
        assert_eq!(
            a.manifest.weights.fnv1a64, b.manifest.weights.fnv1a64,
            "same seed, same weights"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
