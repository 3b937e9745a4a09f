//! The networks of the paper's "Implementation" section, on candle (CPU):
//! a LiDAR encoder (each 720-beam scan min-pooled into sectors, a 1D CNN per scan,
//! a GRU over the scan window, giving h_t), small embeddings of the velocity and of
//! the waypoint, an actor MLP with a tanh output scaled to the action box, and twin
//! critic heads over [h_t, embeddings, action].
//!
//! Where the encoders are ([`Encoders`]): `separate`, as the authors' ConvGRU
//! actor and critics — the actor's encoder trained by the actor's loss, each
//! critic with its own; or `shared`, one encoder trained by the critic loss,
//! read by both heads and, detached, by the actor (as in SAC-AE/DrQ), which
//! halves the encoder work per update.
//!
//! Shapes are written as comments: B = batch, H = scans in the window (4),
//! S = sectors per scan, A = action dimension (2).

use super::gru::GruLastState;
use super::scan_conv::ScanConv;
use super::twin_heads::TwinHeads;
use candle_core::{D, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use protocol::VelocityLimits;
use serde::{Deserialize, Serialize};

/// Which networks have a scan encoder of their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Encoders {
    /// Actor, Q1 and Q2 each with their own (the authors' networks).
    Separate,
    /// One, the critic's: trained by the critic loss, read detached by the actor.
    Shared,
}

/// The box a command policy's tanh output is scaled to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandBox {
    /// The robot's velocity limits (`command_box = "robot"`).
    Robot,
    /// [-m, m] on v and w, m tanh(.) as the authors' actor (their max_action
    /// 2.0), the robot clipping what it cannot execute
    /// (`command_box = { symmetric = 2.0 }`).
    Symmetric(f32),
}

/// Sizes of every network. [`NetConfig::paper`] (the default) is structured
/// as the authors' networks; [`NetConfig::tether_v1`] is the faster
/// shared-encoder design Tether trained before.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    pub beams: usize,
    pub history: usize,
    pub max_range: f32,
    /// Each scan is min-pooled into this many sectors (beams must divide evenly).
    pub sectors: usize,
    pub conv_channels: [usize; 2],
    pub scan_features: usize,
    pub gru_hidden: usize,
    pub embed: usize,
    pub hidden: [usize; 2],
    pub encoders: Encoders,
    /// The command policies' output box.
    pub command_box: CommandBox,
    /// Box of the actor's output: (v, w) for the command policies, the DWA
    /// parameter vector for APPLR. Its length is the action dimension.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig::paper()
    }
}

impl NetConfig {
    /// The authors' structure: an encoder per network, the actor's output
    /// 2 tanh(.) on both commands. The paper gives no layer sizes (the authors'
    /// `models/conv_gru.py` is not published): these are Tether's.
    pub fn paper() -> NetConfig {
        const MAX_ACTION: f32 = 2.0;
        NetConfig {
            encoders: Encoders::Separate,
            command_box: CommandBox::Symmetric(MAX_ACTION),
            action_low: vec![-MAX_ACTION; 2],
            action_high: vec![MAX_ACTION; 2],
            ..NetConfig::tether_v1()
        }
    }

    /// Tether's networks before the paper preset: one shared encoder, the
    /// actor's output scaled to the robot's velocity box.
    pub fn tether_v1() -> NetConfig {
        NetConfig {
            beams: 720,
            history: 4,
            max_range: 3.5,
            // Sized for the 2-core budget (server bench-update): 60 sectors, GRU 64
            // and 256-256 heads cost 78 ms per update, these 36 ms.
            sectors: 36,
            conv_channels: [8, 16],
            scan_features: 64,
            gru_hidden: 32,
            embed: 16,
            hidden: [128, 128],
            encoders: Encoders::Shared,
            command_box: CommandBox::Robot,
            // The robot's limits; `TrainConfig::net_for` sets each method's box.
            action_low: VelocityLimits::PAPER.low.map(|x| x as f32).to_vec(),
            action_high: VelocityLimits::PAPER.high.map(|x| x as f32).to_vec(),
        }
    }
}

impl NetConfig {
    /// Length of the flat observation: scans, then v, w, sin, cos, distance.
    pub fn obs_dim(&self) -> usize {
        self.history * self.beams + 5
    }

    /// Length of a pooled observation: sectors of every scan, then the 5 scalars.
    pub fn pooled_dim(&self) -> usize {
        self.history * self.sectors + 5
    }

    /// Length of the actor's output.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Half the width of the action box per dimension (TD3's a_max).
    pub fn action_half_span(&self) -> Vec<f64> {
        self.action_low
            .iter()
            .zip(&self.action_high)
            .map(|(l, h)| (*h as f64 - *l as f64) / 2.0)
            .collect()
    }

    /// Width of [h_t, velocity embedding, waypoint embedding].
    pub fn feature_dim(&self) -> usize {
        self.gru_hidden + 2 * self.embed
    }

    /// The observation these networks read.
    pub fn layout(&self) -> protocol::ObservationLayout {
        protocol::ObservationLayout {
            history: self.history,
            beams: self.beams,
            range_max: self.max_range,
        }
    }

    pub fn validate(&self) -> std::result::Result<(), NetConfigError> {
        if self.sectors == 0 || !self.beams.is_multiple_of(self.sectors) {
            return Err(NetConfigError(format!(
                "sectors ({}) must divide beams ({})",
                self.sectors, self.beams
            )));
        }
        if self.history == 0 || self.max_range <= 0.0 {
            return Err(NetConfigError(
                "history must be >= 1 and max_range > 0".into(),
            ));
        }
        if self.conv_out_len() == 0 {
            return Err(NetConfigError(format!(
                "{} sectors are too few for the convolutions",
                self.sectors
            )));
        }
        if let CommandBox::Symmetric(m) = self.command_box
            && !(m.is_finite() && m > 0.0)
        {
            return Err(NetConfigError(format!(
                "command_box.symmetric must be a positive number, got {m}"
            )));
        }
        if self.action_low.is_empty() || self.action_low.len() != self.action_high.len() {
            return Err(NetConfigError(format!(
                "action bounds need equal, non-zero lengths, got {} and {}",
                self.action_low.len(),
                self.action_high.len()
            )));
        }
        if (0..self.action_dim()).any(|i| {
            self.action_high[i].partial_cmp(&self.action_low[i])
                != Some(std::cmp::Ordering::Greater)
        }) {
            return Err(NetConfigError(format!(
                "action box {:?}..{:?} is empty",
                self.action_low, self.action_high
            )));
        }
        Ok(())
    }

    /// Sectors left after conv1 (k=5, stride 2) and conv2 (k=3, stride 2).
    fn conv_out_len(&self) -> usize {
        let l1 = (self.sectors.saturating_sub(5)) / 2 + 1;
        if self.sectors < 5 || l1 < 3 {
            return 0;
        }
        (l1 - 3) / 2 + 1
    }
}

/// Network sizes that do not fit together.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct NetConfigError(pub String);

/// Min-pool a flat observation on the CPU exactly as [`Encoder::pool`] does:
/// [H*beams + 5] -> [H*S + 5]. The replay buffer stores observations this way
/// (2885 -> 245 floats with the defaults).
pub fn pool_observation(cfg: &NetConfig, obs: &[f32]) -> Vec<f32> {
    let per = cfg.beams / cfg.sectors;
    let n = cfg.history * cfg.beams;
    let mut out = Vec::with_capacity(cfg.pooled_dim());
    for sector in obs[..n].chunks(per) {
        let m = sector.iter().copied().fold(f32::INFINITY, f32::min);
        out.push(m * (1.0 / cfg.max_range));
    }
    out.extend_from_slice(&obs[n..n + 5]);
    out
}

/// The observation split into its parts.
pub struct ObsParts {
    /// [B, H*beams]
    pub scans: Tensor,
    /// [B, 2]
    pub velocity: Tensor,
    /// [B, 3]
    pub waypoint: Tensor,
}

pub fn split_obs(cfg: &NetConfig, obs: &Tensor) -> Result<ObsParts> {
    let n = cfg.history * cfg.beams;
    Ok(ObsParts {
        scans: obs.narrow(1, 0, n)?,
        velocity: obs.narrow(1, n, 2)?,
        waypoint: obs.narrow(1, n + 2, 3)?,
    })
}

/// x [N, in] -> x W^T + b [N, out], the affine map of a [`Linear`] layer.
///
/// The bias enters as ones [N, 1] x b [1, out] rather than candle's
/// `broadcast_add`: the backward of a broadcast sums the gradient over the N rows
/// with a per-element divide-and-modulo loop, which was 24% of a TD3+OE update on
/// one core (the convolutions have N = B*H*positions = 16384 rows); the backward of
/// a matmul makes the same sum one gemm.
pub fn dense(layer: &Linear, x: &Tensor) -> Result<Tensor> {
    affine_rows(x, layer.weight(), layer.bias())
}

/// x [N, in] W^T [in, out] + b [out], with the bias added as in [`dense`].
fn affine_rows(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let y = x.matmul(&weight.t()?)?; // [N, out]
    match bias {
        None => Ok(y),
        Some(b) => {
            let ones = Tensor::ones((x.dim(0)?, 1), x.dtype(), x.device())?; // [N, 1]
            y + ones.matmul(&b.unsqueeze(0)?)? // [N, 1] x [1, out]
        }
    }
}

/// Scans -> h_t, plus the two embeddings: the state features both networks use.
#[derive(Debug, Clone)]
pub struct Encoder {
    cfg: NetConfig,
    /// The 1D convolutions as unfold + shared linear map: kernel 5 then 3, stride 2
    /// (weights [c_out, k * c_in], taps outer). Written this way because candle's
    /// conv1d backward was the largest single cost of an update: encoder
    /// forward + backward at batch 256 went from 46 ms to 33 ms on one thread.
    conv1: Linear,
    conv2: Linear,
    /// Window indices for each unfold (positions x kernel taps).
    unfold1: Tensor,
    unfold2: Tensor,
    proj: Linear,
    /// The GRU's parameters in PyTorch's layout (gate order r, z, n):
    /// W_ih [3G, F], W_hh [3G, G], b_ih [3G], b_hh [3G].
    gru_params: [Tensor; 4],
    vel: Linear,
    wp: Linear,
}

impl Encoder {
    pub fn new(cfg: &NetConfig, vb: VarBuilder) -> Result<Self> {
        let [c1, c2] = cfg.conv_channels;
        let l1 = (cfg.sectors - 5) / 2 + 1;
        let l2 = cfg.conv_out_len();
        let windows = |len: usize, k: usize| -> Vec<u32> {
            (0..len)
                .flat_map(|p| (0..k).map(move |j| (2 * p + j) as u32))
                .collect()
        };
        let dev = vb.device().clone();
        Ok(Encoder {
            cfg: cfg.clone(),
            conv1: linear(5, c1, vb.pp("conv1"))?,
            conv2: linear(3 * c1, c2, vb.pp("conv2"))?,
            unfold1: Tensor::new(windows(l1, 5), &dev)?,
            unfold2: Tensor::new(windows(l2, 3), &dev)?,
            proj: linear(c2 * cfg.conv_out_len(), cfg.scan_features, vb.pp("proj"))?,
            gru_params: {
                // Names and shapes of candle_nn's (and PyTorch's) GRU, the layer this
                // replaces, so older checkpoints load; `seeded_init` draws the values.
                let (g, f) = (cfg.gru_hidden, cfg.scan_features);
                let v = vb.pp("gru");
                [
                    v.get((3 * g, f), "weight_ih_l0")?,
                    v.get((3 * g, g), "weight_hh_l0")?,
                    v.get(3 * g, "bias_ih_l0")?,
                    v.get(3 * g, "bias_hh_l0")?,
                ]
            },
            vel: linear(2, cfg.embed, vb.pp("vel"))?,
            wp: linear(3, cfg.embed, vb.pp("wp"))?,
        })
    }

    /// Window indices of unfold `k` (0: conv1, 1: conv2) and its output length.
    pub fn unfold_indices(&self, k: usize) -> Result<(Vec<i64>, usize)> {
        let (t, taps) = if k == 0 {
            (&self.unfold1, 5)
        } else {
            (&self.unfold2, 3)
        };
        let v: Vec<i64> = t.to_vec1::<u32>()?.into_iter().map(|i| i as i64).collect();
        let len = v.len() / taps;
        Ok((v, len))
    }
    pub fn conv1(&self) -> &Linear {
        &self.conv1
    }
    pub fn conv2(&self) -> &Linear {
        &self.conv2
    }
    pub fn proj(&self) -> &Linear {
        &self.proj
    }
    pub fn vel(&self) -> &Linear {
        &self.vel
    }
    pub fn wp(&self) -> &Linear {
        &self.wp
    }
    /// (W_ih [3G, F], W_hh [3G, G], b_ih [3G], b_hh [3G]), gate order r, z, n.
    pub fn gru_weights(&self) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let [a, b, c, d] = &self.gru_params;
        Ok((a.clone(), b.clone(), c.clone(), d.clone()))
    }

    /// Min-pool each scan into sectors (nearest return per sector), scaled to [0, 1].
    pub fn pool(&self, scans: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let b = scans.dim(0)?;
        // [B, H*beams] -> [B*H, S, beams/S] -> min -> [B*H, S]
        scans
            .reshape((b * c.history, c.sectors, c.beams / c.sectors))?
            .min(D::Minus1)?
            .affine(1.0 / c.max_range as f64, 0.0)
    }

    /// obs [B, obs_dim] -> features [B, gru_hidden + 2*embed]
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        let parts = split_obs(&self.cfg, obs)?;
        let b = obs.dim(0)?;
        let pooled = self.pool(&parts.scans)?.reshape((b, ()))?; // [B, H*S]
        let rest = Tensor::cat(&[&parts.velocity, &parts.waypoint], 1)?;
        self.forward_pooled(&Tensor::cat(&[&pooled, &rest], 1)?)
    }

    /// The same from a pooled observation [B, H*S + 5] (what the replay buffer
    /// stores: pooling is the encoder's first, parameter-free step).
    pub fn forward_pooled(&self, pooled_obs: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let b = pooled_obs.dim(0)?;
        let n = c.history * c.sectors;
        let parts = ObsParts {
            scans: pooled_obs.narrow(1, 0, n)?,
            velocity: pooled_obs.narrow(1, n, 2)?,
            waypoint: pooled_obs.narrow(1, n + 2, 3)?,
        };
        let m = b * c.history;
        let pooled = parts.scans.reshape((m, c.sectors))?; // [B*H, S]
        let x = self.conv_stage(&pooled)?; // [B*H, L2*c2]
        let x = dense(&self.proj, &x)?.relu()?; // [B*H, F]
        let h = self.gru_last_state(&x, b)?; // [B, G]
        let v = dense(&self.vel, &parts.velocity)?.relu()?; // [B, E]
        let w = dense(&self.wp, &parts.waypoint)?.relu()?; // [B, E]
        Tensor::cat(&[&h, &v, &w], 1)
    }

    /// Both convolutions with their ReLUs, fused: [B*H, S] -> [B*H, L2*c2]
    /// (see [`super::scan_conv`]). Weight and bias of each layer are packed into
    /// one parameter tensor by a `cat`, whose backward splits the gradient again.
    pub fn conv_stage(&self, pooled: &Tensor) -> Result<Tensor> {
        let [c1, c2] = self.cfg.conv_channels;
        let pack = |l: &Linear| -> Result<Tensor> {
            let b = l.bias().expect("conv layers have a bias").unsqueeze(1)?;
            Tensor::cat(&[l.weight(), &b], 1)
        };
        let op = ScanConv {
            sectors: self.cfg.sectors,
            c1,
            c2,
        };
        op.forward(pooled, &pack(&self.conv1)?, &pack(&self.conv2)?)
    }

    /// The same as [`Encoder::conv_stage`] written with candle ops (unfold by
    /// index_select, matmul, bias, ReLU): the reference the fused op is tested on.
    #[cfg(test)]
    pub fn conv_stage_unfused(&self, pooled: &Tensor) -> Result<Tensor> {
        let [c1, c2] = self.cfg.conv_channels;
        let m = pooled.dim(0)?;
        let l1 = self.unfold1.dim(0)? / 5;
        let l2 = self.unfold2.dim(0)? / 3;
        // conv1: windows of 5 sectors every 2 -> [B*H*L1, 5] -> [B*H, L1, c1]
        let x = pooled
            .index_select(&self.unfold1, 1)?
            .reshape((m * l1, 5))?;
        let x = dense(&self.conv1, &x)?.relu()?.reshape((m, l1, c1))?;
        // conv2: windows of 3 positions every 2 -> [B*H*L2, 3*c1] -> [B*H, L2*c2]
        let x = x
            .index_select(&self.unfold2, 1)?
            .reshape((m * l2, 3 * c1))?;
        dense(&self.conv2, &x)?.relu()?.reshape((m, l2 * c2))
    }

    /// The GRU over the scan window, PyTorch's equations (what ONNX's GRU computes
    /// with linear_before_reset = 1), from h_0 = 0, as the fused op
    /// [`GruLastState`] (see there for the equations and why by hand).
    /// x [B*H, F] (rows ordered batch-major) -> h_H [B, G]
    pub(crate) fn gru_last_state(&self, x: &Tensor, b: usize) -> Result<Tensor> {
        let c = &self.cfg;
        let [w_ih, w_hh, b_ih, b_hh] = &self.gru_params;
        let pack = |w: &Tensor, bias: &Tensor| Tensor::cat(&[w, &bias.unsqueeze(1)?], 1);
        let x = x.reshape((b * c.history, ()))?;
        GruLastState::new(c.history, c.scan_features, c.gru_hidden).forward(
            &x,
            &pack(w_ih, b_ih)?,
            &pack(w_hh, b_hh)?,
        )
    }

    /// The same GRU written with candle ops: the reference [`GruLastState`] is
    /// tested on (with candle_nn's GRU).
    #[cfg(test)]
    pub(crate) fn gru_last_state_unfused(&self, x: &Tensor, b: usize) -> Result<Tensor> {
        let c = &self.cfg;
        let g = c.gru_hidden;
        let [w_ih, w_hh, b_ih, b_hh] = &self.gru_params;
        let gi = affine_rows(x, w_ih, Some(b_ih))?.reshape((b, c.history, 3 * g))?; // [B, H, 3G]
        let mut h = Tensor::zeros((b, g), x.dtype(), x.device())?; // [B, G]
        for t in 0..c.history {
            let gi_t = gi.narrow(1, t, 1)?.squeeze(1)?; // [B, 3G]
            let gh = affine_rows(&h, w_hh, Some(b_hh))?; // [B, 3G]
            // r and z in one add and one sigmoid over [B, 2G]
            let rz =
                candle_nn::ops::sigmoid(&(gi_t.narrow(1, 0, 2 * g)? + gh.narrow(1, 0, 2 * g)?)?)?;
            let (r, z) = (rz.narrow(1, 0, g)?, rz.narrow(1, g, g)?);
            let n = (gi_t.narrow(1, 2 * g, g)? + (r * gh.narrow(1, 2 * g, g)?)?)?.tanh()?;
            // h' = (1 - z) n + z h, written n + z (h - n): three ops instead of four
            h = (&n + (z * (&h - &n)?)?)?;
        }
        Ok(h)
    }
}

/// Two ReLU layers and a linear output, with its pre-activations kept so the
/// input-gradient can be written as explicit tensor ops.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub l1: Linear,
    pub l2: Linear,
    pub l3: Linear,
}

/// Forward pass with the pre-activations.
pub struct MlpTrace {
    pub z1: Tensor,
    pub z2: Tensor,
    pub out: Tensor,
}

impl Mlp {
    pub fn new(input: usize, hidden: [usize; 2], output: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Mlp {
            l1: linear(input, hidden[0], vb.pp("l1"))?,
            l2: linear(hidden[0], hidden[1], vb.pp("l2"))?,
            l3: linear(hidden[1], output, vb.pp("l3"))?,
        })
    }

    /// x [B, in] -> out [B, out]
    pub fn trace(&self, x: &Tensor) -> Result<MlpTrace> {
        let z1 = dense(&self.l1, x)?; // [B, H1]
        let z2 = dense(&self.l2, &z1.relu()?)?; // [B, H2]
        let out = dense(&self.l3, &z2.relu()?)?; // [B, out]
        Ok(MlpTrace { z1, z2, out })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.trace(x)?.out)
    }

    /// The parameters flattened, in [`TwinHeads`]' layout: W1, b1, W2, b2, W3, b3.
    fn packed_parts(&self) -> Result<Vec<Tensor>> {
        let mut parts = Vec::with_capacity(6);
        for l in [&self.l1, &self.l2, &self.l3] {
            parts.push(l.weight().flatten_all()?);
            parts.push(l.bias().expect("MLP layers have a bias").clone());
        }
        Ok(parts)
    }

    /// d out / d x[.., cols] for a scalar-output MLP, as a differentiable tensor of
    /// the weights: W3 (m2 .) W2 (m1 .) W1[:, cols]. The ReLU masks are constants
    /// (their derivative is zero almost everywhere), so candle's first-order
    /// autograd differentiates this exactly with respect to the weights — the
    /// double backward candle lacks is not needed. Shape [B, len].
    #[cfg(test)]
    pub fn input_gradient(&self, trace: &MlpTrace, start: usize, len: usize) -> Result<Tensor> {
        let m1 = trace
            .z1
            .detach()
            .gt(0f64)?
            .to_dtype(candle_core::DType::F32)?; // [B, H1]
        let m2 = trace
            .z2
            .detach()
            .gt(0f64)?
            .to_dtype(candle_core::DType::F32)?; // [B, H2]
        let g2 = m2.broadcast_mul(self.l3.weight())?; // [B, H2] (W3 is [1, H2])
        let g1 = g2.matmul(self.l2.weight())?.mul(&m1)?; // [B, H1]
        g1.matmul(&self.l1.weight().narrow(1, start, len)?) // [B, len]
    }
}

/// pi(s): features -> tanh -> scaled to [action_low, action_high].
#[derive(Debug, Clone)]
pub struct Actor {
    pub encoder: Encoder,
    pub head: Mlp,
    low: Tensor,
    span: Tensor,
}

impl Actor {
    /// An actor with an encoder of its own.
    pub fn new(cfg: &NetConfig, vb: VarBuilder) -> Result<Self> {
        let encoder = Encoder::new(cfg, vb.pp("encoder"))?;
        Self::with_encoder(cfg, encoder, vb)
    }

    /// An actor reading another network's encoder (the critic's, in training:
    /// candle tensors share storage, so it sees every update of those weights).
    pub fn with_encoder(cfg: &NetConfig, encoder: Encoder, vb: VarBuilder) -> Result<Self> {
        let dev = vb.device().clone();
        let low = Tensor::new(cfg.action_low.as_slice(), &dev)?.unsqueeze(0)?; // [1, A]
        let high = Tensor::new(cfg.action_high.as_slice(), &dev)?.unsqueeze(0)?;
        Ok(Actor {
            encoder,
            head: Mlp::new(
                cfg.feature_dim(),
                cfg.hidden,
                cfg.action_dim(),
                vb.pp("head"),
            )?,
            span: (high - &low)?,
            low,
        })
    }

    /// obs [B, obs_dim] -> action [B, A]
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        self.act_from_features(&self.encoder.forward(obs)?)
    }

    /// pooled obs [B, pooled_dim] -> action [B, A]
    pub fn forward_pooled(&self, pooled: &Tensor) -> Result<Tensor> {
        self.act_from_features(&self.encoder.forward_pooled(pooled)?)
    }

    /// features [B, F] -> action [B, A]
    pub fn act_from_features(&self, f: &Tensor) -> Result<Tensor> {
        let t = self.head.forward(f)?.tanh()?; // [B, A] in (-1, 1)
        // low + (t + 1)/2 * span
        ((t + 1.0)? * 0.5)?
            .broadcast_mul(&self.span)?
            .broadcast_add(&self.low)
    }
}

/// Twin Q heads over one shared encoder, or each over its own
/// (`encoder` is Q1's, `encoder_q2` Q2's).
#[derive(Debug, Clone)]
pub struct TwinCritic {
    pub encoder: Encoder,
    pub encoder_q2: Option<Encoder>,
    pub q1: Mlp,
    pub q2: Mlp,
    feature_dim: usize,
    hidden: [usize; 2],
}

/// Both heads' values and action-gradients at (s, a).
pub struct CriticEval {
    /// [B, 1] each
    pub q1: Tensor,
    pub q2: Tensor,
    /// [B, A] each: grad_a Q_i(s, a)
    pub grad1: Tensor,
    pub grad2: Tensor,
}

impl TwinCritic {
    pub fn new(cfg: &NetConfig, vb: VarBuilder) -> Result<Self> {
        let input = cfg.feature_dim() + cfg.action_dim();
        let encoder_q2 = match cfg.encoders {
            Encoders::Separate => Some(Encoder::new(cfg, vb.pp("encoder_q2"))?),
            Encoders::Shared => None,
        };
        Ok(TwinCritic {
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            encoder_q2,
            q1: Mlp::new(input, cfg.hidden, 1, vb.pp("q1"))?,
            q2: Mlp::new(input, cfg.hidden, 1, vb.pp("q2"))?,
            feature_dim: cfg.feature_dim(),
            hidden: cfg.hidden,
        })
    }

    /// obs [B, obs_dim] -> features [B, F], or [B, 2F] = (Q1's | Q2's) with
    /// an encoder each.
    pub fn features(&self, obs: &Tensor) -> Result<Tensor> {
        let f1 = self.encoder.forward(obs)?;
        match &self.encoder_q2 {
            None => Ok(f1),
            Some(e2) => Tensor::cat(&[&f1, &e2.forward(obs)?], 1),
        }
    }

    /// The same from a pooled observation [B, pooled_dim].
    pub fn features_pooled(&self, pooled: &Tensor) -> Result<Tensor> {
        let f1 = self.encoder.forward_pooled(pooled)?;
        match &self.encoder_q2 {
            None => Ok(f1),
            Some(e2) => Tensor::cat(&[&f1, &e2.forward_pooled(pooled)?], 1),
        }
    }

    /// Q1's and Q2's features [B, F] out of [`TwinCritic::features`] (the
    /// same tensor twice with a shared encoder).
    fn per_head(&self, features: &Tensor) -> Result<[Tensor; 2]> {
        match self.encoder_q2 {
            None => Ok([features.clone(), features.clone()]),
            Some(_) => {
                let f = self.feature_dim;
                Ok([features.narrow(1, 0, f)?, features.narrow(1, f, f)?])
            }
        }
    }

    /// Q1's features out of [`TwinCritic::features`].
    pub fn q1_features(&self, features: &Tensor) -> Result<Tensor> {
        let [f1, _] = self.per_head(features)?;
        Ok(f1)
    }

    /// The twin heads' input: [f, a], or [f1, a, f2, a] with an encoder each.
    fn heads_input(&self, features: &Tensor, action: &Tensor) -> Result<Tensor> {
        match self.encoder_q2 {
            None => Tensor::cat(&[features, action], 1), // [B, F + A]
            Some(_) => {
                let [f1, f2] = self.per_head(features)?;
                Tensor::cat(&[&f1, action, &f2, action], 1) // [B, 2(F + A)]
            }
        }
    }

    /// Both heads' parameters, [2, P] (see [`TwinHeads`]).
    fn packed_heads(&self) -> Result<Tensor> {
        // One copy: both heads' pieces concatenated, then viewed as two rows.
        let mut parts = self.q1.packed_parts()?;
        parts.extend(self.q2.packed_parts()?);
        let flat = Tensor::cat(&parts, 0)?; // [2P]
        let p = flat.dim(0)? / 2;
        flat.reshape((2, p))
    }

    fn heads_op(&self, action_dim: usize, action_gradients: bool) -> TwinHeads {
        let input = self.feature_dim + action_dim;
        let op = TwinHeads::new(input, action_dim, self.hidden, action_gradients);
        match self.encoder_q2 {
            None => op,
            Some(_) => op.with_per_head_inputs(),
        }
    }

    /// (Q1, Q2) at precomputed features ([`TwinCritic::features`]) and actions [B, A].
    pub fn q(&self, features: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.heads_input(features, action)?;
        let out = self
            .heads_op(action.dim(1)?, false)
            .forward(&x, &self.packed_heads()?)?; // [B, 2]
        Ok((out.narrow(1, 0, 1)?, out.narrow(1, 1, 1)?))
    }

    /// Q1 only (the actor's objective), from [`TwinCritic::features`].
    pub fn q1(&self, features: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.q1
            .forward(&Tensor::cat(&[&self.q1_features(features)?, action], 1)?)
    }

    /// Values and differentiable action-gradients of both heads, by the fused op
    /// [`TwinHeads`].
    pub fn eval_with_gradients(&self, features: &Tensor, action: &Tensor) -> Result<CriticEval> {
        let a = action.dim(1)?;
        let x = self.heads_input(features, action)?;
        let out = self.heads_op(a, true).forward(&x, &self.packed_heads()?)?; // [B, 2 + 2A]
        Ok(CriticEval {
            q1: out.narrow(1, 0, 1)?,
            q2: out.narrow(1, 1, 1)?,
            grad1: out.narrow(1, 2, a)?,
            grad2: out.narrow(1, 2 + a, a)?,
        })
    }

    /// The same written with candle ops ([`Mlp::trace`], [`Mlp::input_gradient`]):
    /// the reference the fused op is tested on.
    #[cfg(test)]
    pub fn eval_with_gradients_unfused(
        &self,
        features: &Tensor,
        action: &Tensor,
    ) -> Result<CriticEval> {
        let a_dim = action.dim(1)?;
        let [f1, f2] = self.per_head(features)?;
        let t1 = self.q1.trace(&Tensor::cat(&[&f1, action], 1)?)?;
        let t2 = self.q2.trace(&Tensor::cat(&[&f2, action], 1)?)?;
        Ok(CriticEval {
            grad1: self.q1.input_gradient(&t1, self.feature_dim, a_dim)?,
            grad2: self.q2.input_gradient(&t2, self.feature_dim, a_dim)?,
            q1: t1.out,
            q2: t2.out,
        })
    }
}
