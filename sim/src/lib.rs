//! The ShowGuard simulator: the ground truth of the project.
//!
//! It flies a show with point-mass drone dynamics, wind and telemetry noise, injects
//! failures (drop, land, return-to-launch) calibrated on ArduPilot Copter defaults (see
//! `sim/CALIBRATION.md`), makes the predictor's training data and scores every evacuation
//! strategy in closed loop.
//!
//! * [`params`]: every calibration constant, with defaults.
//! * [`dynamics`]: point mass, controller, wind, failure guidance.
//! * [`episode`]: one drone's failure flown on its own (dataset building block).
//! * [`dataset`]: the predictor's training episodes and their `.sgds` file format.
//! * [`fleet`]: the whole fleet in flight, cascades and contacts.
//! * [`telemetry`]: noisy, delayed poses and failure detection.
//! * [`scenario`]: random failure scenarios (uniform or clustered).
//! * [`evaluate`]: closed-loop scoring of a strategy, the `DoNothing` baseline.

pub mod dataset;
pub mod dynamics;
pub mod episode;
pub mod evaluate;
pub mod fleet;
pub mod params;
pub mod scenario;
pub mod telemetry;

/// Errors of the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// A scenario that cannot be built or flown.
    #[error("scenario: {0}")]
    Scenario(String),
    /// Writing a trace or a dataset failed.
    #[error("{0}")]
    Io(String),
    /// The strategy under evaluation failed.
    #[error("strategy {0}")]
    Strategy(String),
}
