//! Loading and saving show files: Skybrush `.skyc` and ShowGuard's native `.sgshow`.
//!
//! `.sgshow` is the exact sampled show (hidden flags and per-step LEDs included) encoded with
//! bincode behind a magic header and a format version. The format is chosen by the file's
//! content when reading (a ZIP is a `.skyc`) and by its extension when writing.

use crate::config::Config;
use crate::show::Show;
use crate::skyc::{self, ImportOptions, SkycError, SkycLayout};
use std::path::Path;

const MAGIC: &[u8; 8] = b"SGSHOW\0\x01";

/// Errors reading or writing a show file.
#[derive(Debug, thiserror::Error)]
pub enum ShowFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A Skybrush file problem.
    #[error(transparent)]
    Skyc(#[from] SkycError),
    /// A native file that does not decode.
    #[error("{path}: not a valid .sgshow file: {reason}")]
    Native {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// Neither format.
    #[error("{path}: unknown show format (expected a Skybrush .skyc ZIP or a ShowGuard .sgshow file)")]
    UnknownFormat {
        /// The file.
        path: String,
    },
}

/// Reads a show; a `.skyc` is sampled at the config's time step, on the config's stage
/// when it gives one.
pub fn load(path: &Path, config: &Config) -> Result<Show, ShowFileError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| ShowFileError::Io {
        path: p.clone(),
        source,
    })?;
    if bytes.starts_with(b"PK") {
        let opts = ImportOptions {
            dt: config.grid.dt,
            stage: config.stage().ok().flatten(),
            stage_margin: config.stage.margin,
        };
        return Ok(skyc::read_skyc_bytes(&bytes, &p, &opts)?);
    }
    if let Some(body) = bytes.strip_prefix(MAGIC.as_slice()) {
        let (show, used): (Show, usize) =
            bincode::serde::decode_from_slice(body, bincode::config::standard()).map_err(|e| {
                ShowFileError::Native {
                    path: p.clone(),
                    reason: e.to_string(),
                }
            })?;
        if used != body.len() {
            return Err(ShowFileError::Native {
                path: p,
                reason: "trailing bytes".into(),
            });
        }
        let mut show = show;
        if let Ok(Some(stage)) = config.stage() {
            show.set_stage(stage);
        }
        return Ok(show);
    }
    Err(ShowFileError::UnknownFormat { path: p })
}

/// Writes a show: `.sgshow` natively, anything else as a Skybrush `.skyc` (inline layout).
pub fn save(show: &Show, path: &Path) -> Result<(), ShowFileError> {
    let p = path.display().to_string();
    if path.extension().is_some_and(|e| e == "sgshow") {
        let mut bytes = MAGIC.to_vec();
        let body = bincode::serde::encode_to_vec(show, bincode::config::standard()).map_err(|e| {
            ShowFileError::Native {
                path: p.clone(),
                reason: e.to_string(),
            }
        })?;
        bytes.extend_from_slice(&body);
        std::fs::write(path, bytes).map_err(|source| ShowFileError::Io { path: p, source })
    } else {
        Ok(skyc::write_skyc(show, path, SkycLayout::Inline)?)
    }
}

/// Errors of [`pipeline_show`].
#[derive(Debug, thiserror::Error)]
pub enum PipelineShowError {
    /// The show file.
    #[error(transparent)]
    File(#[from] ShowFileError),
    /// The built-in generator.
    #[error(transparent)]
    Generate(#[from] crate::showgen::GenerateError),
}

/// The show the pipeline runs on: `pipeline.show` if set, else the built-in show of
/// `pipeline.drones`, `pipeline.spares` and `pipeline.show_seed`; on the config's stage
/// when it gives one.
/// Every stage calls this with the same config and gets the same show.
pub fn pipeline_show(config: &Config) -> Result<Show, PipelineShowError> {
    let p = &config.pipeline;
    let mut show = match &p.show {
        Some(path) => load(path, config)?,
        None => crate::showgen::generate(&crate::showgen::GenerateParams {
            drones: p.drones,
            spares: p.spares,
            seed: p.show_seed,
            dt: config.grid.dt,
            limits: config.limits,
            stage_margin: config.stage.margin,
        })?,
    };
    if let Ok(Some(stage)) = config.stage() {
        show.set_stage(stage);
    }
    Ok(show)
}
