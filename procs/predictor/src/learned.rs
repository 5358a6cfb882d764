//! The learned predictor: autoregressive rollouts of the Social Attention network.
//!
//! All fallen drones of a call are encoded in one batch; then every decoder step runs one
//! tensor batch of `drones × rollouts` rows (rows of a drone are contiguous and share its
//! spatial edges). Each row samples its stride velocity from the predicted Gaussian with
//! noise from its drone's own ChaCha8 stream (seeded by the spec's seed and the drone id),
//! so a drone's rollouts are deterministic and do not depend on the other drones of the
//! call (up to the float rounding of batched matrix products, below a millimetre).
//!
//! Cost: about 45 k floating-point operations and 0.3 k transcendental functions (the
//! LSTM's sigmoids and tanhs, which dominate the time) per row and decoder step with the
//! default sizes; 40 fallen × 64 rollouts × 200 steps is 40 decoder steps of 2 560 rows.
//! Under contention (other processes on the 2 cores) candle's spinning thread pool loses
//! time at every op barrier; `CANDLE_NUM_THREADS=1` is then faster. A process that runs the
//! model calls [`fix_candle_threads`] first (candle otherwise counts the cores again at
//! every matrix product). A row that reaches the ground (`z ≤ 0`) stops at the crossing point and stays
//! there. The stride points are interpolated linearly back to the telemetry step.

use crate::features::{Encoded, dec_features, encode_input};
use crate::model::{EncoderBatch, F_EDGE, ModelConfig, Net, VEL_SCALE};
use crate::weights::{ModelError, ModelFiles};
use crate::{FallenInput, PredictError, Predictor, RolloutSet, RolloutSpec};
use candle_core::{Device, Tensor};
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The environment variable candle's CPU matrix products read for their thread count.
pub const MATMUL_THREADS_VAR: &str = "RAYON_NUM_THREADS";

/// Fixes the thread count of candle's CPU matrix products for the whole process (and the
/// processes it starts), at the count candle would pick itself; returns it. A count
/// already in the environment is kept.
///
/// candle 0.11 asks for that count at every matrix product and, unless
/// [`MATMUL_THREADS_VAR`] is set, counts the physical cores again each time: on x86 Linux
/// by reading `/proc/cpuinfo` (about 0.1 ms here), a hundred times and more per `predict`
/// call of the default model. The variable, set once, keeps candle's choice and drops the reads.
///
/// # Safety
///
/// It writes the process environment, which must not race with another thread reading or
/// writing it: call it first thing in `main`, before any thread starts.
#[allow(unsafe_code)]
pub unsafe fn fix_candle_threads() -> usize {
    let set = std::env::var(MATMUL_THREADS_VAR)
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|n| *n > 0);
    if let Some(n) = set {
        return n;
    }
    let n = num_cpus::get_physical().max(1);
    // SAFETY: the caller guarantees no other thread runs yet.
    unsafe { std::env::set_var(MATMUL_THREADS_VAR, n.to_string()) };
    n
}

/// The learned predictor (name `learned`).
#[derive(Debug, Clone)]
pub struct Learned {
    net: Net,
    origin: String,
    /// FNV-1a 64 hash of the weights file, as its manifest records it.
    weights: String,
    dev: Device,
    /// Scale of the sampling noise ([`Learned::with_sigma_scale`]).
    sigma_scale: f64,
}

/// Per-drone RNG of the rollout noise.
fn drone_rng(seed: u64, drone: u32) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ (u64::from(drone).wrapping_mul(0x9E37_79B9_7F4A_7C15)) ^ 0x5157_A77E)
}

impl Learned {
    /// The predictor over loaded model files.
    pub fn new(files: &ModelFiles) -> Result<Self, ModelError> {
        let net = Net::new(files.manifest.model, &files.params).map_err(|e| ModelError::Tensor {
            origin: files.origin.clone(),
            detail: e.to_string(),
        })?;
        Ok(Self {
            net,
            origin: files.origin.clone(),
            weights: files.manifest.weights.fnv1a64.clone(),
            dev: Device::Cpu,
            sigma_scale: 1.0,
        })
    }

    /// Rollouts drawn with the network's Gaussian scales times `scale`
    /// (`pipeline.sigma_scale`): each stride velocity is `μ + scale · σ · ε`. 1 samples the
    /// trained Gaussian; above 1 widens the rollouts around the same means.
    pub fn with_sigma_scale(mut self, scale: f64) -> Self {
        self.sigma_scale = scale;
        self
    }

    /// The scale of the sampling noise.
    pub fn sigma_scale(&self) -> f64 {
        self.sigma_scale
    }

    /// The shipped model.
    pub fn builtin() -> Result<Self, ModelError> {
        Self::new(&ModelFiles::builtin(&Device::Cpu)?)
    }

    /// The model of a manifest file (or its directory), or the shipped one for `None`.
    pub fn load(path: Option<&std::path::Path>) -> Result<Self, ModelError> {
        match path {
            Some(p) => Self::new(&ModelFiles::load(p, &Device::Cpu)?),
            None => Self::builtin(),
        }
    }

    /// Where the weights came from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// FNV-1a 64 hash of the weights file (hex, as the manifest records it).
    pub fn weights_fnv1a64(&self) -> &str {
        &self.weights
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &ModelConfig {
        &self.net.cfg
    }

    fn tensor_err(&self, e: candle_core::Error) -> PredictError {
        PredictError::Model {
            detail: format!("{}: {e}", self.origin),
        }
    }

    fn run(
        &self,
        inputs: &[FallenInput],
        spec: &RolloutSpec,
    ) -> candle_core::Result<Result<Vec<RolloutSet>, PredictError>> {
        let cfg = self.net.cfg;
        let mut enc: Vec<Encoded> = Vec::with_capacity(inputs.len());
        for input in inputs {
            match encode_input(input, &cfg, spec.dt) {
                Ok(e) => enc.push(e),
                Err(e) => return Ok(Err(e)),
            }
        }
        if inputs.is_empty() {
            return Ok(Ok(Vec::new()));
        }
        let d = inputs.len();
        let n = spec.n.max(1);
        let (t, m, hd) = (cfg.obs_steps, cfg.max_neighbours, cfg.hidden);
        let batch = EncoderBatch {
            obs: Tensor::from_vec(
                enc.iter()
                    .flat_map(|e| e.obs.iter().copied())
                    .collect::<Vec<f32>>(),
                (d, t, cfg.f_obs()),
                &self.dev,
            )?,
            edges: Tensor::from_vec(
                enc.iter()
                    .flat_map(|e| e.edges.iter().copied())
                    .collect::<Vec<f32>>(),
                (d, t, m, F_EDGE),
                &self.dev,
            )?,
            mask_bias: Tensor::from_vec(
                enc.iter()
                    .flat_map(|e| e.mask_bias.iter().copied())
                    .collect::<Vec<f32>>(),
                (d, m),
                &self.dev,
            )?,
        };
        let state = self.net.encode(&batch, false)?;
        let prep = self.net.prepare(&state)?;
        let rows = d * n;
        let expand = |x: &Tensor| -> candle_core::Result<Tensor> {
            x.unsqueeze(1)?.broadcast_as((d, n, hd))?.reshape((rows, hd))
        };
        let mut h = expand(&state.h)?;
        let mut c = expand(&state.c)?;
        let stride = cfg.stride;
        let k_max = spec.horizon.div_ceil(stride);
        let sdt = stride as f64 * spec.dt;
        let mut rngs: Vec<ChaCha8Rng> = inputs.iter().map(|i| drone_rng(spec.seed, i.drone)).collect();
        // Stride points per row: k = 0..=k_max.
        let mut pts: Vec<Vec<Point3<f64>>> = (0..rows)
            .map(|r| {
                let mut v = Vec::with_capacity(k_max + 1);
                v.push(enc[r / n].p0);
                v
            })
            .collect();
        let mut landed: Vec<bool> = (0..rows).map(|r| enc[r / n].p0.z <= 0.0).collect();
        let fd = cfg.f_dec();
        let mut x = vec![0f32; rows * fd];
        for k in 1..=k_max {
            // Means and scales (softplus + floor, as in `Net::head`) on the host.
            let raw = self.net.head_raw(&h)?.to_vec2::<f32>()?;
            let floor = cfg.sigma_floor;
            let scale = self.sigma_scale;
            for r in 0..rows {
                let rng = &mut rngs[r / n];
                let mut e = [0f64; 3];
                for v in &mut e {
                    *v = StandardNormal.sample(rng);
                }
                let prev = pts[r][k - 1];
                let vel = if landed[r] {
                    Vector3::zeros()
                } else {
                    Vector3::from_fn(|i, _| {
                        let x = f64::from(raw[r][i + 3]);
                        let sigma = x.max(0.0) + (-x.abs()).exp().ln_1p() + floor;
                        (f64::from(raw[r][i]) + scale * sigma * e[i]) * VEL_SCALE
                    })
                };
                let mut q = prev + vel * sdt;
                if !landed[r] && q.z <= 0.0 {
                    let f = if prev.z - q.z > 0.0 {
                        prev.z / (prev.z - q.z)
                    } else {
                        0.0
                    };
                    q = prev + (q - prev) * f;
                    q.z = 0.0;
                    landed[r] = true;
                }
                pts[r].push(q);
                dec_features(&cfg, &vel, &q, &enc[r / n].wind, &mut x[r * fd..(r + 1) * fd]);
            }
            if k < k_max {
                let xt = Tensor::from_slice(&x, (rows, fd), &self.dev)?;
                let (h2, c2) = self.net.decode_fast(&xt, &h, &c, &prep)?;
                h = h2;
                c = c2;
            }
        }
        let mut sets = Vec::with_capacity(d);
        for (i, input) in inputs.iter().enumerate() {
            let paths = (0..n)
                .map(|j| {
                    let p = &pts[i * n + j];
                    (0..=spec.horizon)
                        .map(|s| {
                            let k = s / stride;
                            if k >= k_max {
                                return p[k_max];
                            }
                            let f = (s % stride) as f64 / stride as f64;
                            p[k] + (p[k + 1] - p[k]) * f
                        })
                        .collect()
                })
                .collect();
            sets.push(RolloutSet {
                drone: input.drone,
                start_step: input.last_step(),
                paths,
            });
        }
        Ok(Ok(sets))
    }
}

impl Predictor for Learned {
    fn name(&self) -> &'static str {
        "learned"
    }

    fn predict(
        &mut self,
        inputs: &[FallenInput],
        spec: &RolloutSpec,
    ) -> Result<Vec<RolloutSet>, PredictError> {
        match self.run(inputs, spec) {
            Ok(r) => r,
            Err(e) => Err(self.tensor_err(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WindowPose;

    fn spec(n: usize, horizon: usize, seed: u64) -> RolloutSpec {
        RolloutSpec {
            n,
            horizon,
            dt: 0.1,
            seed,
        }
    }

    fn falling(drone: u32, z: f64, vx: f64, vz: f64) -> FallenInput {
        let window = (0..20)
            .map(|s| WindowPose {
                step: 300 + s,
                p: Point3::new(10.0 + vx * 0.1 * f64::from(s), 5.0, z + vz * 0.1 * f64::from(s)),
                v: Vector3::new(vx, 0.0, vz),
            })
            .collect::<Vec<_>>();
        let nb = vec![
            window
                .iter()
                .map(|w| WindowPose {
                    p: w.p + Vector3::new(2.0, 0.0, 0.0),
                    v: Vector3::zeros(),
                    ..*w
                })
                .collect(),
        ];
        FallenInput {
            drone,
            home: Point3::origin(),
            wind: nalgebra::Vector2::zeros(),
            window,
            neighbours: nb,
        }
    }

    #[test]
    fn rollouts_shape_determinism_seeds_and_batching() {
        let mut p = Learned::builtin().unwrap();
        let inputs = [
            falling(4, 40.0, 2.0, -3.0),
            falling(9, 60.0, -1.0, -0.5),
            falling(12, 30.0, 0.0, 0.0),
        ];
        let a = p.predict(&inputs, &spec(16, 60, 3)).unwrap();
        assert_eq!(a.len(), 3);
        for (s, i) in a.iter().zip(&inputs) {
            assert_eq!(s.drone, i.drone);
            assert_eq!(s.start_step, 319);
            assert_eq!(s.paths.len(), 16);
            for path in &s.paths {
                assert_eq!(path.len(), 61);
                assert_eq!(path[0], i.window[19].p);
                assert!(
                    path.iter()
                        .all(|q| q.z >= 0.0 && q.coords.iter().all(|c| c.is_finite()))
                );
            }
            assert_ne!(s.paths[0], s.paths[1], "rollouts differ");
        }
        let b = p.predict(&inputs, &spec(16, 60, 3)).unwrap();
        assert_eq!(a, b, "same seed, same rollouts");
        let c = p.predict(&inputs, &spec(16, 60, 4)).unwrap();
        assert_ne!(a[0].paths, c[0].paths, "another seed, other rollouts");
        // Batching across drones equals predicting each drone alone (up to float rounding).
        let alone = p.predict(&inputs[1..2], &spec(16, 60, 3)).unwrap();
        for (x, y) in a[1].paths.iter().zip(&alone[0].paths) {
            for (u, v) in x.iter().zip(y) {
                assert!((u - v).norm() < 1e-3, "{u} vs {v}");
            }
        }
    }

    /// The sampling noise scale spreads the rollouts around the network's mean: at the
    /// first stride (one Gaussian draw from the same network state) the spread grows with
    /// the scale, and scale 1 samples as the trained model does.
    #[test]
    fn the_sigma_scale_widens_the_rollouts_around_the_same_mean() {
        let inputs = [falling(4, 60.0, 2.0, -3.0)];
        let spec = spec(64, 5, 7);
        let first = |scale: f64| {
            let mut p = Learned::builtin().unwrap().with_sigma_scale(scale);
            assert_eq!(p.sigma_scale(), scale);
            let sets = p.predict(&inputs, &spec).unwrap();
            let pts: Vec<Point3<f64>> = sets[0].paths.iter().map(|path| path[5]).collect();
            let mean = pts.iter().fold(Vector3::zeros(), |acc, q| acc + q.coords) / pts.len() as f64;
            let spread = pts.iter().map(|q| (q.coords - mean).norm()).sum::<f64>() / pts.len() as f64;
            (sets, mean, spread)
        };
        let (one, mean1, s1) = first(1.0);
        let (def, _, _) = {
            let mut p = Learned::builtin().unwrap();
            (p.predict(&inputs, &spec).unwrap(), (), ())
        };
        assert_eq!(one, def, "scale 1 is the trained model's sampling");
        let (_, mean2, s2) = first(2.0);
        let (_, mean_half, s_half) = first(0.5);
        // Same noise draws, scaled: the spread scales with them, and the points move
        // linearly in the scale about the network's mean.
        assert!(s1 > 0.0);
        assert!(
            (s2 / s1 - 2.0).abs() < 1e-6 && (s_half / s1 - 0.5).abs() < 1e-6,
            "{s_half} {s1} {s2}"
        );
        assert!(((mean2 - mean1) - (mean1 - mean_half) * 2.0).norm() < 1e-6);
    }

    #[test]
    fn rollouts_stop_on_the_ground() {
        let mut p = Learned::builtin().unwrap();
        // Last reported pose 3 m above the ground, descending at 6 m/s.
        let low = falling(1, 3.0 + 6.0 * 1.9, 0.0, -6.0);
        assert!((low.window[19].p.z - 3.0).abs() < 1e-9);
        let sets = p.predict(&[low], &spec(8, 100, 1)).unwrap();
        for path in &sets[0].paths {
            let first = path.iter().position(|q| q.z == 0.0);
            let Some(i) = first else {
                continue;
            };
            assert!(path[i..].iter().all(|q| *q == path[i]), "held where it landed");
            assert_eq!(path.last().unwrap().z, 0.0);
        }
        let ground = sets[0]
            .paths
            .iter()
            .filter(|p| p.last().unwrap().z == 0.0)
            .count();
        assert!(
            ground > 0,
            "a drone 3 m up falling at 6 m/s reaches the ground in 10 s"
        );
    }

    #[test]
    fn empty_inputs_and_windows() {
        let mut p = Learned::builtin().unwrap();
        assert!(p.predict(&[], &spec(4, 10, 0)).unwrap().is_empty());
        let e = FallenInput {
            drone: 7,
            home: Point3::origin(),
            wind: nalgebra::Vector2::zeros(),
            window: vec![],
            neighbours: vec![],
        };
        assert_eq!(
            p.predict(&[e], &spec(4, 10, 0)).unwrap_err(),
            PredictError::EmptyWindow { drone: 7 }
        );
    }
}
