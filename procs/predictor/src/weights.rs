//! Model files: a TOML manifest (hyper-parameters, the training run, the weights' size and
//! hash) next to a safetensors file of `f32` tensors.
//!
//! Loading checks everything before the stage uses the model: the manifest parses, the
//! weights file has the size and FNV-1a 64 hash the manifest records, it decodes as
//! safetensors, and every tensor the hyper-parameters call for is present with its shape.
//! Each failure is a [`ModelError`] that names the file and what is wrong.
//!
//! The shipped model (`procs/predictor/model/`) is embedded in the binary
//! ([`ModelFiles::builtin`]) so that the stage runs from a fresh clone or an installed
//! binary; a path overrides it.

use crate::model::ModelConfig;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File name of the shipped manifest.
pub const MANIFEST_NAME: &str = "social_attention.toml";
/// File name of the shipped weights.
pub const WEIGHTS_NAME: &str = "social_attention.safetensors";

const BUILTIN_MANIFEST: &str = include_str!("../model/social_attention.toml");
const BUILTIN_WEIGHTS: &[u8] = include_bytes!("../model/social_attention.safetensors");

/// FNV-1a 64-bit hash of `bytes`, as 16 hex digits (integrity check, not cryptographic).
pub fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// The `[weights]` table: which file, its size and hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsInfo {
    /// File name, relative to the manifest.
    pub file: String,
    /// Size in bytes.
    pub bytes: u64,
    /// FNV-1a 64 hash of the file ([`fnv1a64`]).
    pub fnv1a64: String,
}

/// The `[training]` table: how the weights were made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingInfo {
    /// The dataset file as given to `showguard train`.
    pub dataset: String,
    /// Seed the dataset was generated with (`showguard sim dataset --seed`).
    pub dataset_seed: u64,
    /// Episodes of the dataset.
    pub dataset_episodes: usize,
    /// FNV-1a 64 hash of the dataset file.
    pub dataset_fnv1a64: String,
    /// Training seed (initialisation, split, shuffling).
    pub seed: u64,
    /// Epochs run (early stopping may end before the maximum).
    pub epochs_run: usize,
    /// Maximum epochs.
    pub max_epochs: usize,
    /// Epoch whose weights were kept (best validation NLL), 1-based.
    pub best_epoch: usize,
    /// Training NLL of the best epoch, nats per stride.
    pub train_nll: f64,
    /// Validation NLL of the best epoch, nats per stride.
    pub val_nll: f64,
    /// Episodes trained on / validated on.
    pub train_episodes: usize,
    /// Episodes held out for validation.
    pub val_episodes: usize,
    /// Mini-batch size.
    pub batch: usize,
    /// Initial learning rate (Adam).
    pub lr: f64,
    /// Gradient-norm clip.
    pub clip: f64,
    /// Wall time of the run, seconds.
    pub wall_s: f64,
}

/// The manifest (the model TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Hyper-parameters.
    pub model: ModelConfig,
    /// The weights file.
    pub weights: WeightsInfo,
    /// The training run (absent for untrained test models).
    pub training: Option<TrainingInfo>,
}

/// Why a model cannot be loaded or written.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file cannot be read or written.
    #[error("model file {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The manifest is not valid TOML for a model.
    #[error("model manifest {origin}: {message}")]
    Manifest {
        /// The manifest.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// The weights file does not have the size the manifest records.
    #[error(
        "weights file {origin}: {found} bytes, the manifest records {expected} (truncated or replaced file)"
    )]
    Size {
        /// The weights file.
        origin: String,
        /// Bytes found.
        found: u64,
        /// Bytes recorded.
        expected: u64,
    },
    /// The weights file does not have the hash the manifest records.
    #[error(
        "weights file {origin}: FNV-1a 64 hash {found}, the manifest records {expected} (corrupted or mismatched file)"
    )]
    Hash {
        /// The weights file.
        origin: String,
        /// Hash found.
        found: String,
        /// Hash recorded.
        expected: String,
    },
    /// The weights file is not valid safetensors.
    #[error("weights file {origin}: not a valid safetensors file: {detail}")]
    Format {
        /// The weights file.
        origin: String,
        /// The decoder's message.
        detail: String,
    },
    /// A tensor the hyper-parameters need is absent.
    #[error("weights file {origin}: tensor `{name}` is missing")]
    MissingTensor {
        /// The weights file.
        origin: String,
        /// The tensor.
        name: String,
    },
    /// A tensor has another shape or type than the hyper-parameters call for.
    #[error("weights file {origin}: tensor `{name}` is {found}, the model needs f32 {expected:?}")]
    TensorShape {
        /// The weights file.
        origin: String,
        /// The tensor.
        name: String,
        /// What was found (type and shape).
        found: String,
        /// The shape needed.
        expected: Vec<usize>,
    },
    /// A tensor operation failed.
    #[error("model {origin}: {detail}")]
    Tensor {
        /// The model.
        origin: String,
        /// The candle error.
        detail: String,
    },
}

/// A loaded, checked model: manifest and parameters.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    /// Where it came from (`builtin` or the manifest's path).
    pub origin: String,
    /// The manifest.
    pub manifest: Manifest,
    /// The parameters by name.
    pub params: BTreeMap<String, Tensor>,
}

/// Parses a manifest text; `origin` names it in errors.
pub fn parse_manifest(text: &str, origin: &str) -> Result<Manifest, ModelError> {
    let m: Manifest = toml::from_str(text).map_err(|e| ModelError::Manifest {
        origin: origin.to_string(),
        message: e.to_string(),
    })?;
    m.model.check().map_err(|message| ModelError::Manifest {
        origin: origin.to_string(),
        message,
    })?;
    Ok(m)
}

/// Decodes and checks weights against `cfg`.
pub fn decode_weights(
    bytes: &[u8],
    origin: &str,
    cfg: &ModelConfig,
    dev: &Device,
) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| ModelError::Format {
        origin: origin.to_string(),
        detail: e.to_string(),
    })?;
    let mut out = BTreeMap::new();
    for (name, shape) in cfg.param_shapes() {
        let view = st.tensor(&name).map_err(|_| ModelError::MissingTensor {
            origin: origin.to_string(),
            name: name.clone(),
        })?;
        if view.dtype() != safetensors::Dtype::F32 || view.shape() != shape.as_slice() {
            return Err(ModelError::TensorShape {
                origin: origin.to_string(),
                name,
                found: format!("{:?} {:?}", view.dtype(), view.shape()),
                expected: shape,
            });
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let t = Tensor::from_vec(data, shape, dev).map_err(|e| ModelError::Tensor {
            origin: origin.to_string(),
            detail: e.to_string(),
        })?;
        out.insert(name, t);
    }
    Ok(out)
}

/// Encodes parameters as safetensors bytes (deterministic: sorted by name).
pub fn encode_weights(params: &BTreeMap<String, Tensor>) -> Result<Vec<u8>, ModelError> {
    let err = |detail: String| ModelError::Tensor {
        origin: "weights".into(),
        detail,
    };
    let mut raw: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(params.len());
    for (name, t) in params {
        let v = t
            .flatten_all()
            .and_then(|f| f.to_vec1::<f32>())
            .map_err(|e| err(e.to_string()))?;
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        raw.push((name.clone(), t.dims().to_vec(), bytes));
    }
    let mut views = Vec::with_capacity(raw.len());
    for (name, shape, bytes) in &raw {
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
            .map_err(|e| err(e.to_string()))?;
        views.push((name.clone(), view));
    }
    safetensors::tensor::serialize(views, None).map_err(|e| err(e.to_string()))
}

impl ModelFiles {
    /// Checks `weights` against `manifest` and decodes them.
    pub fn from_parts(
        manifest: Manifest,
        weights: &[u8],
        origin: &str,
        weights_origin: &str,
        dev: &Device,
    ) -> Result<Self, ModelError> {
        let found = weights.len() as u64;
        if found != manifest.weights.bytes {
            return Err(ModelError::Size {
                origin: weights_origin.to_string(),
                found,
                expected: manifest.weights.bytes,
            });
        }
        let hash = fnv1a64(weights);
        if hash != manifest.weights.fnv1a64 {
            return Err(ModelError::Hash {
                origin: weights_origin.to_string(),
                found: hash,
                expected: manifest.weights.fnv1a64.clone(),
            });
        }
        let params = decode_weights(weights, weights_origin, &manifest.model, dev)?;
        Ok(Self {
            origin: origin.to_string(),
            manifest,
            params,
        })
    }

    /// The model shipped in the binary (`procs/predictor/model/`).
    pub fn builtin(dev: &Device) -> Result<Self, ModelError> {
        let manifest = parse_manifest(BUILTIN_MANIFEST, &format!("builtin:{MANIFEST_NAME}"))?;
        Self::from_parts(
            manifest,
            BUILTIN_WEIGHTS,
            "builtin",
            &format!("builtin:{WEIGHTS_NAME}"),
            dev,
        )
    }

    /// Loads a manifest file and the weights file it names (relative to the manifest).
    /// A directory means its [`MANIFEST_NAME`].
    pub fn load(path: &Path, dev: &Device) -> Result<Self, ModelError> {
        let manifest_path = if path.is_dir() {
            path.join(MANIFEST_NAME)
        } else {
            path.to_path_buf()
        };
        let text = std::fs::read_to_string(&manifest_path).map_err(|source| ModelError::Io {
            path: manifest_path.clone(),
            source,
        })?;
        let origin = manifest_path.display().to_string();
        let manifest = parse_manifest(&text, &origin)?;
        let weights_path = manifest_path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join(&manifest.weights.file);
        let bytes = std::fs::read(&weights_path).map_err(|source| ModelError::Io {
            path: weights_path.clone(),
            source,
        })?;
        Self::from_parts(
            manifest,
            &bytes,
            &origin,
            &weights_path.display().to_string(),
            dev,
        )
    }

    /// Writes `params` and a manifest to `dir` (as [`MANIFEST_NAME`] and [`WEIGHTS_NAME`]);
    /// returns the manifest written.
    pub fn save(
        dir: &Path,
        model: ModelConfig,
        params: &BTreeMap<String, Tensor>,
        training: Option<TrainingInfo>,
    ) -> Result<Manifest, ModelError> {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let bytes = encode_weights(params)?;
        let wpath = dir.join(WEIGHTS_NAME);
        std::fs::write(&wpath, &bytes).map_err(|source| ModelError::Io { path: wpath, source })?;
        let manifest = Manifest {
            model,
            weights: WeightsInfo {
                file: WEIGHTS_NAME.to_string(),
                bytes: bytes.len() as u64,
                fnv1a64: fnv1a64(&bytes),
            },
            training,
        };
        let text = manifest_text(&manifest)?;
        let mpath = dir.join(MANIFEST_NAME);
        std::fs::write(&mpath, text).map_err(|source| ModelError::Io { path: mpath, source })?;
        Ok(manifest)
    }
}

/// The manifest as TOML, with a header comment.
pub fn manifest_text(m: &Manifest) -> Result<String, ModelError> {
    let body = toml::to_string_pretty(m).map_err(|e| ModelError::Manifest {
        origin: "manifest".into(),
        message: e.to_string(),
    })?;
    Ok(format!(
        "# ShowGuard learned predictor (Social Attention, Vemula et al. 2018): hyper-parameters,\n\
         # weights file with size and FNV-1a 64 hash, and the training run (see README.md).\n{body}"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ModelConfig {
        ModelConfig {
            embed: 8,
            hidden: 8,
            edge_hidden: 4,
            ..ModelConfig::default()
        }
    }

    #[test]
    fn builtin_model_loads() {
        let m = ModelFiles::builtin(&Device::Cpu).unwrap();
        assert_eq!(m.params.len(), m.manifest.model.param_shapes().len());
        assert!(m.manifest.weights.bytes <= 5_000_000);
    }

    #[test]
    fn save_load_round_trip_and_clear_errors() {
        let dir = std::env::temp_dir().join(format!("sg-weights-{}", std::process::id()));
        let dev = Device::Cpu;
        let cfg = tiny();
        let params = cfg.init_params(5, &dev).unwrap();
        ModelFiles::save(&dir, cfg, &params, None).unwrap();
        let back = ModelFiles::load(&dir, &dev).unwrap();
        let v = |p: &BTreeMap<String, Tensor>| p["att.wq"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&params), v(&back.params));

        let wpath = dir.join(WEIGHTS_NAME);
        let good = std::fs::read(&wpath).unwrap();
        // Truncated.
        std::fs::write(&wpath, &good[..good.len() / 2]).unwrap();
        let e = ModelFiles::load(&dir, &dev).unwrap_err().to_string();
        assert!(e.contains(WEIGHTS_NAME) && e.contains("truncated"), "{e}");
        // Same size, flipped byte.
        let mut bad = good.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0x55;
        std::fs::write(&wpath, &bad).unwrap();
        let e = ModelFiles::load(&dir, &dev).unwrap_err().to_string();
        assert!(e.contains("hash") && e.contains(WEIGHTS_NAME), "{e}");
        // Missing.
        std::fs::remove_file(&wpath).unwrap();
        let e = ModelFiles::load(&dir, &dev).unwrap_err().to_string();
        assert!(e.contains(WEIGHTS_NAME), "{e}");
        // Mismatched: weights of another size of model under this manifest's hash.
        let other = ModelConfig { hidden: 16, ..cfg };
        let obytes = encode_weights(&other.init_params(1, &dev).unwrap()).unwrap();
        let m = parse_manifest(&std::fs::read_to_string(dir.join(MANIFEST_NAME)).unwrap(), "m").unwrap();
        let m = Manifest {
            weights: WeightsInfo {
                bytes: obytes.len() as u64,
                fnv1a64: fnv1a64(&obytes),
                ..m.weights
            },
            ..m
        };
        let e = ModelFiles::from_parts(m, &obytes, "m", "w.safetensors", &dev)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("w.safetensors") && e.contains("the model needs"),
            "{e}"
        );
        // Not safetensors at all (with a matching manifest).
        let junk = b"definitely not safetensors".to_vec();
        let m2 = Manifest {
            model: cfg,
            weights: WeightsInfo {
                file: "x".into(),
                bytes: junk.len() as u64,
                fnv1a64: fnv1a64(&junk),
            },
            training: None,
        };
        let e = ModelFiles::from_parts(m2, &junk, "m", "x.safetensors", &dev)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.safetensors") && e.contains("safetensors"), "{e}");
        // A broken manifest names its file and the key.
        std::fs::write(dir.join(MANIFEST_NAME), "[model]\nhiden = 3\n").unwrap();
        let e = ModelFiles::load(&dir, &dev).unwrap_err().to_string();
        assert!(e.contains(MANIFEST_NAME) && e.contains("hiden"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
