//! What the network reads: a fallen drone's window (and its neighbours') turned into the
//! normalised encoder features, and a dataset episode turned into a [`FallenInput`] plus
//! the training targets. Training, evaluation and the stage all go through
//! [`encode_input`], so they see exactly the same features.

use crate::model::{ALT_SCALE, F_DEC, F_EDGE, F_WIND, ModelConfig, POS_SCALE, REL_SCALE, VEL_SCALE};
use crate::{FallenInput, PredictError, WindowPose};
use nalgebra::{Point3, Vector2, Vector3};
use showguard_sim::dataset::{Episode, PoseSample};

/// Added to the attention score of an absent neighbour.
pub const ABSENT: f32 = -1.0e4;

/// One fallen drone's encoder features.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    /// `obs_steps × f_obs`.
    pub obs: Vec<f32>,
    /// `obs_steps × max_neighbours × F_EDGE`.
    pub edges: Vec<f32>,
    /// `max_neighbours`: 0 present, [`ABSENT`] absent.
    pub mask_bias: Vec<f32>,
    /// The last reported position (where the rollouts start).
    pub p0: Point3<f64>,
    /// The wind reading (the decoder reads it every stride).
    pub wind: Vector2<f64>,
}

/// Decoder features of a stride under `cfg` into `out` (`cfg.f_dec()` values): its mean
/// velocity `vel`, the position `p` it ends at and, when the model reads it, the wind
/// reading `wind`.
pub fn dec_features(
    cfg: &ModelConfig,
    vel: &Vector3<f64>,
    p: &Point3<f64>,
    wind: &Vector2<f64>,
    out: &mut [f32],
) {
    let base = [
        (vel.x / VEL_SCALE) as f32,
        (vel.y / VEL_SCALE) as f32,
        (vel.z / VEL_SCALE) as f32,
        (p.z / ALT_SCALE) as f32,
        (p.x / POS_SCALE) as f32,
        (p.y / POS_SCALE) as f32,
    ];
    out[..F_DEC].copy_from_slice(&base);
    if cfg.wind {
        out[F_DEC..F_DEC + F_WIND].copy_from_slice(&wind_features(wind));
    }
}

/// The normalised wind reading.
fn wind_features(wind: &Vector2<f64>) -> [f32; F_WIND] {
    [(wind.x / VEL_SCALE) as f32, (wind.y / VEL_SCALE) as f32]
}

/// The last `n` poses of `w`, padded at the front with the oldest one when shorter.
fn last_n(w: &[WindowPose], n: usize) -> Vec<WindowPose> {
    let mut out: Vec<WindowPose> = w.iter().rev().take(n).rev().copied().collect();
    while out.len() < n {
        out.insert(0, out[0]);
    }
    out
}

/// Encoder features of `input` under `cfg`; `dt` is the telemetry step.
pub fn encode_input(input: &FallenInput, cfg: &ModelConfig, dt: f64) -> Result<Encoded, PredictError> {
    if input.window.is_empty() {
        return Err(PredictError::EmptyWindow { drone: input.drone });
    }
    let t = cfg.obs_steps;
    let m = cfg.max_neighbours;
    let w = last_n(&input.window, t + 1);
    let mut obs = Vec::with_capacity(t * cfg.f_obs());
    for i in 1..=t {
        let (a, b) = (&w[i - 1], &w[i]);
        let steps = f64::from(b.step.saturating_sub(a.step).max(1));
        let fd = if a.step == b.step {
            b.v
        } else {
            (b.p - a.p) / (steps * dt)
        };
        obs.extend_from_slice(&[
            (b.v.x / VEL_SCALE) as f32,
            (b.v.y / VEL_SCALE) as f32,
            (b.v.z / VEL_SCALE) as f32,
            (fd.x / VEL_SCALE) as f32,
            (fd.y / VEL_SCALE) as f32,
            (fd.z / VEL_SCALE) as f32,
            (b.p.z / ALT_SCALE) as f32,
            (b.p.x / POS_SCALE) as f32,
            (b.p.y / POS_SCALE) as f32,
        ]);
        if cfg.wind {
            obs.extend_from_slice(&wind_features(&input.wind));
        }
    }
    let focal = &w[1..];
    let p0 = focal[t - 1].p;
    // The nearest neighbours at the last pose.
    let mut nb: Vec<(f64, &Vec<WindowPose>)> = input
        .neighbours
        .iter()
        .filter_map(|n| n.last().map(|l| ((l.p - p0).norm(), n)))
        .collect();
    nb.sort_by(|a, b| a.0.total_cmp(&b.0));
    nb.truncate(m);
    let mut edges = vec![0f32; t * m * F_EDGE];
    let mut mask_bias = vec![ABSENT; m];
    for (j, (_, poses)) in nb.iter().enumerate() {
        mask_bias[j] = 0.0;
        let np = last_n(poses, t);
        for s in 0..t {
            let rp = (np[s].p - focal[s].p) / REL_SCALE;
            let rv = (np[s].v - focal[s].v) / VEL_SCALE;
            let o = (s * m + j) * F_EDGE;
            edges[o..o + F_EDGE].copy_from_slice(&[
                rp.x as f32,
                rp.y as f32,
                rp.z as f32,
                rv.x as f32,
                rv.y as f32,
                rv.z as f32,
            ]);
        }
    }
    Ok(Encoded {
        obs,
        edges,
        mask_bias,
        p0,
        wind: input.wind,
    })
}

fn pose(s: &PoseSample, step: u32) -> WindowPose {
    WindowPose {
        step,
        p: Point3::from(s.p.map(f64::from)),
        v: Vector3::from(s.v.map(f64::from)),
    }
}

/// An episode's wind reading.
fn episode_wind(ep: &Episode) -> Vector2<f64> {
    Vector2::from(ep.wind.map(f64::from))
}

/// The predictor's view of an episode: its window and neighbours at their true steps (the
/// window ends at the detection step). The label is not used.
pub fn episode_input(ep: &Episode) -> FallenInput {
    let n = ep.window.len() as u32;
    let first = (ep.detection_step + 1).saturating_sub(n);
    let steps = |poses: &[PoseSample]| -> Vec<WindowPose> {
        poses
            .iter()
            .enumerate()
            .map(|(i, s)| pose(s, first + i as u32))
            .collect()
    };
    FallenInput {
        drone: ep.drone,
        home: Point3::from(ep.home.map(f64::from)),
        wind: episode_wind(ep),
        window: steps(&ep.window),
        neighbours: ep.neighbours.iter().map(|nw| steps(&nw.poses)).collect(),
    }
}

/// Training targets of an episode: per stride `k = 1..=K` the normalised mean velocity over
/// the stride (`3·K` values), whether the stride is known (`K` values, 1/0), and the
/// teacher-forced decoder inputs of strides `1..K` (`(K−1)·f_dec`).
///
/// Stride `k` ends at `future[k·stride − 1]`, clamped to the last future position; it is
/// known while it starts before the future ends (after ground contact or stage exit the
/// loss ignores it; the rollouts hold a landed drone on the ground).
pub fn episode_targets(
    ep: &Episode,
    p0: &Point3<f64>,
    cfg: &ModelConfig,
    dt: f64,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let k_max = cfg.horizon_strides;
    let s = cfg.stride;
    let len = ep.future.len();
    let at = |i: usize| -> Point3<f64> {
        ep.future
            .get(i.min(len.saturating_sub(1)))
            .map_or(*p0, |q| Point3::from(q.map(f64::from)))
    };
    let mut target = Vec::with_capacity(3 * k_max);
    let mut valid = Vec::with_capacity(k_max);
    let fd = cfg.f_dec();
    let mut dec = vec![0f32; (k_max - 1) * fd];
    let mut prev = *p0;
    let wind = episode_wind(ep);
    for k in 1..=k_max {
        let q = at(k * s - 1);
        let vel = (q - prev) / (s as f64 * dt);
        target.extend_from_slice(&[
            (vel.x / VEL_SCALE) as f32,
            (vel.y / VEL_SCALE) as f32,
            (vel.z / VEL_SCALE) as f32,
        ]);
        valid.push(if (k - 1) * s < len { 1.0 } else { 0.0 });
        if k < k_max {
            dec_features(cfg, &vel, &q, &wind, &mut dec[(k - 1) * fd..k * fd]);
        }
        prev = q;
    }
    (target, valid, dec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::F_OBS;

    fn input(neighbours: usize) -> FallenInput {
        let window: Vec<WindowPose> = (0..20)
            .map(|i| WindowPose {
                step: 100 + i,
                p: Point3::new(f64::from(i) * 0.1, 0.0, 50.0),
                v: Vector3::new(1.0, 0.0, 0.0),
            })
            .collect();
        let nb = (0..neighbours)
            .map(|j| {
                window
                    .iter()
                    .map(|w| WindowPose {
                        p: w.p + Vector3::new(0.0, 2.0 + j as f64, 0.0),
                        ..*w
                    })
                    .collect()
            })
            .collect();
        FallenInput {
            drone: 1,
            home: Point3::origin(),
            wind: nalgebra::Vector2::zeros(),
            window,
            neighbours: nb,
        }
    }

    #[test]
    fn features_have_the_configured_sizes_and_keep_the_nearest() {
        let cfg = ModelConfig::default();
        let e = encode_input(&input(11), &cfg, 0.1).unwrap();
        assert_eq!(e.obs.len(), cfg.obs_steps * cfg.f_obs());
        assert_eq!(e.edges.len(), cfg.obs_steps * cfg.max_neighbours * F_EDGE);
        assert!(e.mask_bias.iter().all(|&b| b == 0.0));
        // Nearest first: relative y of the first edge is 2 m.
        assert!((e.edges[1] - 0.2).abs() < 1e-6);
        // Finite-difference velocity 1 m/s.
        assert!((e.obs[3] - 0.2).abs() < 1e-5, "{}", e.obs[3]);
        let e = encode_input(&input(2), &cfg, 0.1).unwrap();
        assert_eq!(e.mask_bias.iter().filter(|&&b| b == 0.0).count(), 2);
        let short = FallenInput {
            window: input(0).window[..1].to_vec(),
            ..input(0)
        };
        assert_eq!(
            encode_input(&short, &cfg, 0.1).unwrap().obs.len(),
            cfg.obs_steps * cfg.f_obs()
        );
    }

    #[test]
    fn a_model_that_reads_the_wind_gets_it_every_step_and_one_that_does_not_never() {
        let with = ModelConfig::default();
        assert!(with.wind, "new trainings read the wind");
        let without = ModelConfig { wind: false, ..with };
        let windy = FallenInput {
            wind: Vector2::new(2.0, -1.0),
            ..input(3)
        };
        let e = encode_input(&windy, &with, 0.1).unwrap();
        let f = with.f_obs();
        assert_eq!(f, F_OBS + F_WIND);
        for s in 0..with.obs_steps {
            assert!(
                (e.obs[s * f + F_OBS] - 0.4).abs() < 1e-6 && (e.obs[s * f + F_OBS + 1] + 0.2).abs() < 1e-6
            );
        }
        assert_eq!(e.wind, windy.wind);
        // Without it the features are those of the earlier builds, wind or not.
        let calm = encode_input(&input(3), &without, 0.1).unwrap();
        assert_eq!(encode_input(&windy, &without, 0.1).unwrap().obs, calm.obs);
        assert_eq!(calm.obs.len(), without.obs_steps * F_OBS);
        let (v, p) = (Vector3::new(1.0, 0.0, -2.0), Point3::new(0.0, 0.0, 30.0));
        let mut d = vec![0f32; with.f_dec()];
        dec_features(&with, &v, &p, &windy.wind, &mut d);
        assert_eq!(&d[F_DEC..], &[0.4, -0.2]);
        let mut d0 = vec![0f32; without.f_dec()];
        dec_features(&without, &v, &p, &windy.wind, &mut d0);
        assert_eq!(&d0[..], &d[..F_DEC]);
    }
}
