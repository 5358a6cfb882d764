//! Common vocabulary of ShowGuard, shared by every stage process, the simulator and the CLI.
//!
//! The terms follow the paper: the **stage** is the box the show is flown in; it is cut into
//! **cells**; a **tile** is a cell during one time step; a **footprint** is the set of tiles a
//! drone's body covers; a **zone** is a set of tiles (fall zone, hit zone, safe zone) and a
//! **space** a set of cells (parking space). Units are SI throughout: metres in an ENU frame
//! (x east, y north, z up, ground at z = 0), seconds, m/s.
//!
//! * [`grid`]: stage, grid spec, cells, tiles and their dense keys.
//! * [`runtime`]: the runtime every pipeline process shares (event loop, heartbeats).
//! * [`trajectory`]: positions sampled at the grid's time step.
//! * [`tracking`]: where a drone flying a trajectory really is (behind it in a headwind).
//! * [`footprint`]: the cells and tiles a body covers, swept segments included.
//! * [`ipc`]: the `#[repr(C)]` messages the stage processes exchange over iceoryx2.
//! * [`notify`]: readiness and heartbeat messages from a stage to its supervisor.
//! * [`occupancy`]: per-tile probabilities, `combine`, `psafe`, zones and spaces.
//! * [`plan`]: formation plans and their collision check.
//! * [`par`]: work shared by the two cores.
//! * [`show`]: the show model and its validation.
//! * [`showgen`]: the built-in, seeded show generator.
//! * [`showfile`]: loading and saving show files (`.skyc`, `.sgshow`).
//! * [`skyc`]: import and export of Skybrush `.skyc` show files.
//! * [`config`]: the TOML configuration with embedded defaults.

pub mod config;
pub mod footprint;
pub mod grid;
pub mod ipc;
pub mod notify;
pub mod occupancy;
pub mod par;
pub mod plan;
pub mod runtime;
pub mod show;
pub mod showfile;
pub mod showgen;
pub mod skyc;

pub mod tracking;
pub mod trajectory;

/// Standard gravity, m/s²: the one figure the simulator, the baselines and the tracking
/// model share.
pub const G: f64 = 9.806_65;

pub use config::{Config, ShowLimits};
pub use footprint::{Body, Footprint};
pub use grid::{Cell, CellKey, Grid, GridError, GridSpec, Stage, Tile, TileKey};
pub use occupancy::{Occupancy, Space, Zone};
pub use plan::{DronePlan, FormationPlan};
pub use show::{Drone, DroneId, Rgb, Show};
pub use trajectory::Trajectory;
