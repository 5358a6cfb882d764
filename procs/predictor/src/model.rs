//! The Social Attention network (Vemula et al. 2018) adapted to falling drones, in candle.
//!
//! One fallen drone is a node of a spatio-temporal graph; its **temporal edge** is an LSTM
//! (the node LSTM) over its own motion, its **spatial edges** link it to the neighbours of
//! its window (active and fallen drones within the dataset's neighbour radius), each edge
//! an LSTM over the relative position and velocity of the neighbour. At every step the
//! node's hidden state queries the spatial edges' hidden states with scaled dot-product
//! attention; the attended vector and the embedded motion feed the node LSTM, whose hidden
//! state gives a 3-D Gaussian (mean and diagonal scale) of the next displacement.
//!
//! Two clocks:
//!
//! * the **encoder** runs at the telemetry step (0.1 s) over the last
//!   [`ModelConfig::obs_steps`] reported poses; inputs: reported velocity, finite-difference
//!   velocity, altitude, horizontal position (the launch pad, where RTL flies, is below the
//!   show), and the edges' relative position/velocity;
//! * the **decoder** runs at [`ModelConfig::stride`] telemetry steps per LSTM step (0.5 s
//!   by default) and predicts the mean velocity over the next stride, which keeps
//!   back-propagation through time short (40 steps for 20 s) and rollouts cheap.
//!
//! The neighbours' futures are unknown at prediction time, so the spatial-edge LSTMs run
//! over the observed window only; during decoding the node keeps attending over their final
//! hidden states with a query from its current hidden state (the attention weights move,
//! the edge states do not). Training does exactly the same, so there is no train/test
//! mismatch.
//!
//! Inputs are normalised: velocities by [`VEL_SCALE`], altitude by [`ALT_SCALE`],
//! horizontal position by [`POS_SCALE`], relative positions by [`REL_SCALE`]. The Gaussian
//! is over the normalised stride velocity; its scale is `softplus(·) + sigma_floor`.

use candle_core::{D, DType, Device, Tensor};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, Uniform};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Velocities are divided by this, m/s.
pub const VEL_SCALE: f64 = 5.0;
/// Altitudes are divided by this, m.
pub const ALT_SCALE: f64 = 50.0;
/// Horizontal positions are divided by this, m.
pub const POS_SCALE: f64 = 100.0;
/// Relative positions of neighbours are divided by this, m.
pub const REL_SCALE: f64 = 10.0;

/// Encoder features per step: reported velocity (3), finite-difference velocity (3),
/// altitude, x, y; then the wind reading (2) when the model reads it
/// ([`ModelConfig::wind`], [`ModelConfig::f_obs`]).
pub const F_OBS: usize = 9;
/// Decoder features per step: stride velocity (3), altitude, x, y; then the wind reading
/// (2) when the model reads it ([`ModelConfig::f_dec`]).
pub const F_DEC: usize = 6;
/// Features of the wind reading (east, north).
pub const F_WIND: usize = 2;
/// Spatial-edge features per step: relative position (3), relative velocity (3).
pub const F_EDGE: usize = 6;

/// Hyper-parameters of the network (the `[model]` table of the model TOML; missing keys
/// take the defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Reported poses the encoder reads (the newest ones of the window).
    pub obs_steps: usize,
    /// Telemetry steps per decoder step.
    pub stride: usize,
    /// Decoder steps trained (the horizon in strides).
    pub horizon_strides: usize,
    /// Width of the motion embeddings.
    pub embed: usize,
    /// Hidden size of the node (temporal-edge) LSTM.
    pub hidden: usize,
    /// Hidden size of the spatial-edge LSTM (also the attention width).
    pub edge_hidden: usize,
    /// Neighbours attended to (the nearest at the last pose).
    pub max_neighbours: usize,
    /// Floor of the Gaussian scale, normalised units.
    pub sigma_floor: f64,
    /// Whether the encoder and decoder read the base station's wind reading
    /// (`FallenInput::wind`; a falling or GPS-less drone drifts with the wind). New
    /// trainings do; a manifest without the key is a model of an earlier build that does
    /// not.
    #[serde(default)]
    pub wind: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            obs_steps: 10,
            stride: 5,
            horizon_strides: 40,
            embed: 32,
            hidden: 48,
            edge_hidden: 16,
            max_neighbours: 8,
            sigma_floor: 0.01,
            wind: true,
        }
    }
}

impl ModelConfig {
    /// Encoder features per step.
    pub fn f_obs(&self) -> usize {
        F_OBS + if self.wind { F_WIND } else { 0 }
    }

    /// Decoder features per step.
    pub fn f_dec(&self) -> usize {
        F_DEC + if self.wind { F_WIND } else { 0 }
    }

    /// Every parameter tensor: name and shape, sorted by name.
    pub fn param_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (e, h, a) = (self.embed, self.hidden, self.edge_hidden);
        let mut v: Vec<(String, Vec<usize>)> = [
            ("obs_embed.w", vec![self.f_obs(), e]),
            ("obs_embed.b", vec![e]),
            ("dec_embed.w", vec![self.f_dec(), e]),
            ("dec_embed.b", vec![e]),
            ("edge_embed.w", vec![F_EDGE, a]),
            ("edge_embed.b", vec![a]),
            ("edge_lstm.wx", vec![a, 4 * a]),
            ("edge_lstm.wh", vec![a, 4 * a]),
            ("edge_lstm.b", vec![4 * a]),
            ("node_lstm.wx", vec![e + a, 4 * h]),
            ("node_lstm.wh", vec![h, 4 * h]),
            ("node_lstm.b", vec![4 * h]),
            ("att.wq", vec![h, a]),
            ("att.wk", vec![a, a]),
            ("head.w1", vec![h, h]),
            ("head.b1", vec![h]),
            ("head.w2", vec![h, 6]),
            ("head.b2", vec![6]),
        ]
        .into_iter()
        .map(|(n, s)| (n.to_string(), s))
        .collect();
        v.sort();
        v
    }

    /// Number of scalar parameters.
    pub fn n_params(&self) -> usize {
        self.param_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Checks the sizes; `Err` names the field.
    pub fn check(&self) -> Result<(), String> {
        let fields = [
            ("obs_steps", self.obs_steps),
            ("stride", self.stride),
            ("horizon_strides", self.horizon_strides),
            ("embed", self.embed),
            ("hidden", self.hidden),
            ("edge_hidden", self.edge_hidden),
        ];
        for (k, v) in fields {
            if v == 0 || v > 4096 {
                return Err(format!("model.{k} = {v}: must be between 1 and 4096"));
            }
        }
        if self.max_neighbours > 64 {
            return Err(format!(
                "model.max_neighbours = {}: at most 64",
                self.max_neighbours
            ));
        }
        if !(self.sigma_floor.is_finite() && self.sigma_floor > 0.0) {
            return Err(format!(
                "model.sigma_floor = {}: must be positive",
                self.sigma_floor
            ));
        }
        Ok(())
    }

    /// Fresh parameters drawn from `seed`: uniform ±1/√fan-in (PyTorch's default), forget
    /// gate biases at 1, other biases 0. Deterministic (the candle device RNG is not used).
    pub fn init_params(&self, seed: u64, dev: &Device) -> candle_core::Result<BTreeMap<String, Tensor>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = BTreeMap::new();
        for (name, shape) in self.param_shapes() {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if shape.len() == 2 {
                let bound = 1.0 / (shape[0] as f32).sqrt();
                // The bound is positive and finite, so the range is valid.
                let u = Uniform::new(-bound, bound).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                (0..n).map(|_| u.sample(&mut rng)).collect()
            } else if name.ends_with("lstm.b") {
                let q = n / 4;
                (0..n)
                    .map(|i| if (q..2 * q).contains(&i) { 1.0 } else { 0.0 })
                    .collect()
            } else {
                vec![0.0; n]
            };
            out.insert(name, Tensor::from_vec(data, shape, dev)?);
        }
        Ok(out)
    }
}

/// The network's parameters as tensors (views of training variables or loaded weights).
#[derive(Debug, Clone)]
pub struct Net {
    /// Hyper-parameters.
    pub cfg: ModelConfig,
    obs_w: Tensor,
    obs_b: Tensor,
    dec_w: Tensor,
    dec_b: Tensor,
    edge_w: Tensor,
    edge_b: Tensor,
    edge_wx: Tensor,
    edge_wh: Tensor,
    edge_lb: Tensor,
    node_wx: Tensor,
    node_wh: Tensor,
    node_lb: Tensor,
    wq: Tensor,
    wk: Tensor,
    head_w1: Tensor,
    head_b1: Tensor,
    head_w2: Tensor,
    head_b2: Tensor,
}

/// One batch of encoder inputs.
#[derive(Debug, Clone)]
pub struct EncoderBatch {
    /// `(B, obs_steps, f_obs)` ([`ModelConfig::f_obs`]).
    pub obs: Tensor,
    /// `(B, obs_steps, M, F_EDGE)`.
    pub edges: Tensor,
    /// `(B, M)`: 0 for a present neighbour, a large negative number for an absent one.
    pub mask_bias: Tensor,
}

/// Inference constants of an encoded batch ([`Net::prepare`]).
#[derive(Debug, Clone)]
pub struct Prepared {
    node_w: Tensor,
    keys_t: Tensor,
    values: Tensor,
    mask: Tensor,
}

/// The recurrent state of a batch after encoding (or after some decoder steps).
#[derive(Debug, Clone)]
pub struct State {
    /// Node hidden state `(B, H)`.
    pub h: Tensor,
    /// Node cell state `(B, H)`.
    pub c: Tensor,
    /// Attention keys of the spatial edges `(B, M, A)`.
    pub keys: Tensor,
    /// Attention values (the edges' final hidden states) `(B, M, A)`.
    pub values: Tensor,
    /// `(B, M)` mask bias.
    pub mask_bias: Tensor,
}

fn lstm(
    x: &Tensor,
    h: &Tensor,
    c: &Tensor,
    wx: &Tensor,
    wh: &Tensor,
    b: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let gates = x.matmul(wx)?.add(&h.matmul(wh)?)?.broadcast_add(b)?;
    let n = gates.dim(1)? / 4;
    let s = candle_nn::ops::sigmoid(&gates)?;
    let i = s.narrow(1, 0, n)?;
    let f = s.narrow(1, n, n)?;
    let o = s.narrow(1, 3 * n, n)?;
    let g = gates.narrow(1, 2 * n, n)?.tanh()?;
    let c2 = f.mul(c)?.add(&i.mul(&g)?)?;
    let h2 = o.mul(&c2.tanh()?)?;
    Ok((h2, c2))
}

fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.matmul(w)?.broadcast_add(b)
}

impl Net {
    /// The network over `params` (names and shapes as [`ModelConfig::param_shapes`]).
    pub fn new(cfg: ModelConfig, params: &BTreeMap<String, Tensor>) -> candle_core::Result<Self> {
        let get = |n: &str| {
            params
                .get(n)
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg(format!("missing parameter {n}")))
        };
        Ok(Self {
            cfg,
            obs_w: get("obs_embed.w")?,
            obs_b: get("obs_embed.b")?,
            dec_w: get("dec_embed.w")?,
            dec_b: get("dec_embed.b")?,
            edge_w: get("edge_embed.w")?,
            edge_b: get("edge_embed.b")?,
            edge_wx: get("edge_lstm.wx")?,
            edge_wh: get("edge_lstm.wh")?,
            edge_lb: get("edge_lstm.b")?,
            node_wx: get("node_lstm.wx")?,
            node_wh: get("node_lstm.wh")?,
            node_lb: get("node_lstm.b")?,
            wq: get("att.wq")?,
            wk: get("att.wk")?,
            head_w1: get("head.w1")?,
            head_b1: get("head.b1")?,
            head_w2: get("head.w2")?,
            head_b2: get("head.b2")?,
        })
    }

    /// Scaled dot-product attention of the node states `h` `(B·N, H)` over the edges of
    /// `state` (`B` drones, each shared by `N` rows); returns `(B·N, A)`. A zero "nobody"
    /// slot with score 0 keeps the softmax defined when a drone has no neighbours.
    fn attend(
        &self,
        h: &Tensor,
        keys: &Tensor,
        values: &Tensor,
        mask_bias: &Tensor,
        train: bool,
    ) -> candle_core::Result<Tensor> {
        let (b, m, a) = keys.dims3()?;
        let rows = h.dim(0)?;
        let n = rows / b;
        let q = h.matmul(&self.wq)?.reshape((b, n, a))?;
        // (B, N, A) x (B, A, M) -> (B, N, M)
        let scores = q
            .matmul(&keys.transpose(1, 2)?.contiguous()?)?
            .affine(1.0 / (a as f64).sqrt(), 0.0)?;
        let scores = scores.broadcast_add(&mask_bias.unsqueeze(1)?)?;
        let nobody = Tensor::zeros((b, n, 1), DType::F32, h.device())?;
        let scores = Tensor::cat(&[&scores, &nobody], 2)?;
        let w = if train {
            candle_nn::ops::softmax(&scores, D::Minus1)?
        } else {
            candle_nn::ops::softmax_last_dim(&scores)?
        };
        let w = w.narrow(2, 0, m)?.contiguous()?;
        // (B, N, M) x (B, M, A) -> (B, N, A)
        w.matmul(values)?.reshape((rows, a))
    }

    /// Runs the encoder over a batch; `train` keeps every op differentiable.
    pub fn encode(&self, batch: &EncoderBatch, train: bool) -> candle_core::Result<State> {
        let (b, t, _) = batch.obs.dims3()?;
        let m = batch.edges.dim(2)?;
        let (hd, a) = (self.cfg.hidden, self.cfg.edge_hidden);
        let dev = batch.obs.device();
        let mut h = Tensor::zeros((b, hd), DType::F32, dev)?;
        let mut c = Tensor::zeros((b, hd), DType::F32, dev)?;
        let mut he = Tensor::zeros((b * m, a), DType::F32, dev)?;
        let mut ce = Tensor::zeros((b * m, a), DType::F32, dev)?;
        for s in 0..t {
            let x = linear(&batch.obs.narrow(1, s, 1)?.squeeze(1)?, &self.obs_w, &self.obs_b)?.relu()?;
            let xe = batch.edges.narrow(1, s, 1)?.reshape((b * m, F_EDGE))?;
            let xe = linear(&xe, &self.edge_w, &self.edge_b)?.relu()?;
            let (he2, ce2) = lstm(&xe, &he, &ce, &self.edge_wx, &self.edge_wh, &self.edge_lb)?;
            he = he2;
            ce = ce2;
            let values = he.reshape((b, m, a))?;
            let keys = he.matmul(&self.wk)?.reshape((b, m, a))?;
            let att = self.attend(&h, &keys, &values, &batch.mask_bias, train)?;
            let (h2, c2) = lstm(
                &Tensor::cat(&[&x, &att], 1)?,
                &h,
                &c,
                &self.node_wx,
                &self.node_wh,
                &self.node_lb,
            )?;
            h = h2;
            c = c2;
        }
        let values = he.reshape((b, m, a))?;
        let keys = he.matmul(&self.wk)?.reshape((b, m, a))?;
        Ok(State {
            h,
            c,
            keys,
            values,
            mask_bias: batch.mask_bias.clone(),
        })
    }

    /// The Gaussian head: `(B, 6)` raw output → mean `(B, 3)` and scale `(B, 3)`.
    pub fn head(&self, h: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let z = linear(h, &self.head_w1, &self.head_b1)?.relu()?;
        let out = linear(&z, &self.head_w2, &self.head_b2)?;
        let mu = out.narrow(1, 0, 3)?;
        let raw = out.narrow(1, 3, 3)?;
        // softplus(x) = relu(x) + ln(1 + e^-|x|), stable for any x.
        let sp = raw
            .relu()?
            .add(&raw.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
        let sigma = sp.affine(1.0, self.cfg.sigma_floor)?;
        Ok((mu, sigma))
    }

    /// One decoder step: feeds `x` `(B·N, f_dec)` to rows `h`, `c` `(B·N, H)` whose edges
    /// are `state`'s (`B` drones).
    pub fn decode_step(
        &self,
        x: &Tensor,
        h: &Tensor,
        c: &Tensor,
        state: &State,
        train: bool,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let e = linear(x, &self.dec_w, &self.dec_b)?.relu()?;
        let att = self.attend(h, &state.keys, &state.values, &state.mask_bias, train)?;
        lstm(
            &Tensor::cat(&[&e, &att], 1)?,
            h,
            c,
            &self.node_wx,
            &self.node_wh,
            &self.node_lb,
        )
    }

    /// Inference-only constants of a batch after encoding: the node LSTM's input and
    /// recurrent weights stacked (one matmul per step), and the attention keys (scaled,
    /// transposed), values and mask with the "nobody" slot appended once instead of every
    /// step. [`Net::decode_fast`] with these computes exactly [`Net::decode_step`].
    pub fn prepare(&self, state: &State) -> candle_core::Result<Prepared> {
        let (b, _, a) = state.keys.dims3()?;
        let dev = state.keys.device();
        let zk = Tensor::zeros((b, 1, a), DType::F32, dev)?;
        let keys_t = Tensor::cat(&[&state.keys, &zk], 1)?
            .affine(1.0 / (a as f64).sqrt(), 0.0)?
            .transpose(1, 2)?
            .contiguous()?;
        let values = Tensor::cat(&[&state.values, &zk], 1)?.contiguous()?;
        let mask =
            Tensor::cat(&[&state.mask_bias, &Tensor::zeros((b, 1), DType::F32, dev)?], 1)?.unsqueeze(1)?;
        Ok(Prepared {
            node_w: Tensor::cat(&[&self.node_wx, &self.node_wh], 0)?,
            keys_t,
            values,
            mask,
        })
    }

    /// [`Net::decode_step`] for inference, with the constants of [`Net::prepare`].
    pub fn decode_fast(
        &self,
        x: &Tensor,
        h: &Tensor,
        c: &Tensor,
        p: &Prepared,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, a, _) = p.keys_t.dims3()?;
        let rows = h.dim(0)?;
        let e = linear(x, &self.dec_w, &self.dec_b)?.relu()?;
        let q = h.matmul(&self.wq)?.reshape((b, rows / b, a))?;
        let scores = q.matmul(&p.keys_t)?.broadcast_add(&p.mask)?;
        let w = candle_nn::ops::softmax_last_dim(&scores)?;
        let att = w.matmul(&p.values)?.reshape((rows, a))?;
        let gates = Tensor::cat(&[&e, &att, h], 1)?
            .matmul(&p.node_w)?
            .broadcast_add(&self.node_lb)?;
        let n = gates.dim(1)? / 4;
        let s = candle_nn::ops::sigmoid(&gates)?;
        let g = gates.narrow(1, 2 * n, n)?.tanh()?;
        let c2 = s.narrow(1, n, n)?.mul(c)?.add(&s.narrow(1, 0, n)?.mul(&g)?)?;
        let h2 = s.narrow(1, 3 * n, n)?.mul(&c2.tanh()?)?;
        Ok((h2, c2))
    }

    /// The head's raw output `(B, 6)`: means, then the pre-softplus scales.
    pub fn head_raw(&self, h: &Tensor) -> candle_core::Result<Tensor> {
        let z = linear(h, &self.head_w1, &self.head_b1)?.relu()?;
        linear(&z, &self.head_w2, &self.head_b2)
    }

    /// Teacher-forced pass: `dec_in` `(B, K−1, f_dec)` are the true strides fed back;
    /// returns means and scales `(B, K, 3)` of the `K` strides.
    pub fn forward_train(
        &self,
        batch: &EncoderBatch,
        dec_in: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let state = self.encode(batch, true)?;
        let k1 = dec_in.dim(1)?;
        let (mut h, mut c) = (state.h.clone(), state.c.clone());
        let mut mus = Vec::with_capacity(k1 + 1);
        let mut sigmas = Vec::with_capacity(k1 + 1);
        let (mu, s) = self.head(&h)?;
        mus.push(mu);
        sigmas.push(s);
        for k in 0..k1 {
            let x = dec_in.narrow(1, k, 1)?.squeeze(1)?;
            let (h2, c2) = self.decode_step(&x, &h, &c, &state, true)?;
            h = h2;
            c = c2;
            let (mu, s) = self.head(&h)?;
            mus.push(mu);
            sigmas.push(s);
        }
        Ok((Tensor::stack(&mus, 1)?, Tensor::stack(&sigmas, 1)?))
    }
}

/// Mean Gaussian negative log-likelihood (nats per stride, summed over the 3 axes) of
/// `target` under `mu`, `sigma` (all `(B, K, 3)`), over the strides where `valid` `(B, K)`
/// is 1.
pub fn masked_nll(
    mu: &Tensor,
    sigma: &Tensor,
    target: &Tensor,
    valid: &Tensor,
) -> candle_core::Result<Tensor> {
    let z = target.sub(mu)?.div(sigma)?;
    let per = z
        .sqr()?
        .affine(0.5, 0.5 * (2.0 * std::f64::consts::PI).ln())?
        .add(&sigma.log()?)?;
    let per = per.sum(D::Minus1)?; // (B, K)
    let total = per.mul(valid)?.sum_all()?;
    let count = valid.sum_all()?.affine(1.0, 1e-6)?;
    total.div(&count)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn param_count_and_size_budget() {
        let cfg = ModelConfig::default();
        let n = cfg.n_params();
        assert!(n > 10_000 && n * 4 < 5_000_000, "{n} parameters");
        cfg.check().unwrap();
        let bad = ModelConfig { hidden: 0, ..cfg };
        assert!(bad.check().unwrap_err().contains("model.hidden"));
    }

    #[test]
    fn forward_pass_shapes() {
        let dev = Device::Cpu;
        let cfg = ModelConfig {
            obs_steps: 4,
            horizon_strides: 6,
            ..ModelConfig::default()
        };
        let net = Net::new(cfg, &cfg.init_params(1, &dev).unwrap()).unwrap();
        let b = 3;
        let m = cfg.max_neighbours;
        let batch = EncoderBatch {
            obs: Tensor::ones((b, 4, cfg.f_obs()), DType::F32, &dev).unwrap(),
            edges: Tensor::ones((b, 4, m, F_EDGE), DType::F32, &dev).unwrap(),
            mask_bias: Tensor::zeros((b, m), DType::F32, &dev).unwrap(),
        };
        let dec = Tensor::ones((b, 5, cfg.f_dec()), DType::F32, &dev).unwrap();
        let (mu, sigma) = net.forward_train(&batch, &dec).unwrap();
        assert_eq!(mu.dims(), &[b, 6, 3]);
        assert_eq!(sigma.dims(), &[b, 6, 3]);
        let min = sigma
            .flatten_all()
            .unwrap()
            .min(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(f64::from(min) >= cfg.sigma_floor * 0.999);
        let state = net.encode(&batch, false).unwrap();
        assert_eq!(state.h.dims(), &[b, cfg.hidden]);
        assert_eq!(state.keys.dims(), &[b, m, cfg.edge_hidden]);
        // Four rollouts per drone share the drone's edges.
        let h = state.h.repeat((4, 1)).unwrap();
        let x = Tensor::zeros((b * 4, cfg.f_dec()), DType::F32, &dev).unwrap();
        let (h2, c2) = net.decode_step(&x, &h, &h, &state, false).unwrap();
        assert_eq!(h2.dims(), &[b * 4, cfg.hidden]);
        assert_eq!(c2.dims(), &[b * 4, cfg.hidden]);
    }

    #[test]
    fn fast_decoder_equals_the_training_decoder() {
        let dev = Device::Cpu;
        let cfg = ModelConfig {
            obs_steps: 3,
            ..ModelConfig::default()
        };
        let net = Net::new(cfg, &cfg.init_params(2, &dev).unwrap()).unwrap();
        let (b, m) = (2, cfg.max_neighbours);
        let mask: Vec<f32> = (0..b * m)
            .map(|i| if i % 3 == 0 { 0.0 } else { -1.0e4 })
            .collect();
        let batch = EncoderBatch {
            obs: Tensor::randn(0f32, 1.0, (b, 3, cfg.f_obs()), &dev).unwrap(),
            edges: Tensor::randn(0f32, 1.0, (b, 3, m, F_EDGE), &dev).unwrap(),
            mask_bias: Tensor::from_vec(mask, (b, m), &dev).unwrap(),
        };
        let st = net.encode(&batch, false).unwrap();
        let h =
            st.h.unsqueeze(1)
                .unwrap()
                .broadcast_as((b, 3, cfg.hidden))
                .unwrap()
                .reshape((b * 3, cfg.hidden))
                .unwrap();
        let x = Tensor::randn(0f32, 1.0, (b * 3, cfg.f_dec()), &dev).unwrap();
        let (h1, c1) = net.decode_step(&x, &h, &h, &st, true).unwrap();
        let (h2, c2) = net.decode_fast(&x, &h, &h, &net.prepare(&st).unwrap()).unwrap();
        let d = |a: &Tensor, b: &Tensor| {
            a.sub(b)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(d(&h1, &h2) < 1e-5 && d(&c1, &c2) < 1e-5);
        let (mu, _) = net.head(&h1).unwrap();
        let raw = net.head_raw(&h1).unwrap();
        assert!(d(&mu, &raw.narrow(1, 0, 3).unwrap()) < 1e-6);
    }

    #[test]
    fn init_is_deterministic() {
        let cfg = ModelConfig::default();
        let a = cfg.init_params(3, &Device::Cpu).unwrap();
        let b = cfg.init_params(3, &Device::Cpu).unwrap();
        let c = cfg.init_params(4, &Device::Cpu).unwrap();
        let v = |p: &BTreeMap<String, Tensor>| p["head.w1"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&a), v(&b));
        assert_ne!(v(&a), v(&c));
    }
}
