//! The encoder's GRU over the scan window, as one candle custom op with a
//! hand-written backward (backpropagation through the H steps).
//!
//! Why by hand: written with candle ops the GRU was ~15 ops per step forward and
//! twice that backward, on [B, 3G] = [128, 96] tensors — per-op allocation and
//! gradient accumulation, not arithmetic, was its cost. Here each step is one
//! matrix product and a loop over the gates. The equations are PyTorch's (what
//! ONNX's GRU computes with linear_before_reset = 1), from h_0 = 0:
//!   r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
//!   z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
//!   n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
//!   h' = (1 - z) * n + z * h
//! Layouts (the candle formulation's, `Encoder::gru_last_state_unfused`, so
//! checkpoints and the ONNX export are unchanged):
//! - x [B*H, F], rows batch-major (row b*H + t is step t of sample b);
//! - p_ih [3G, F + 1]: W_ih (gate order r, z, n) with b_ih as the last column;
//! - p_hh [3G, G + 1]: W_hh with b_hh as the last column;
//! - out h_H [B, G].

use super::kernels::{Mat, MatMut, f32_slice, gemm_into, repeat_rows};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

pub struct GruLastState {
    pub history: usize,
    pub input: usize,
    pub hidden: usize,
    /// The forward's per-step gates, kept for the backward (one op per forward).
    trace: Mutex<Option<GruTrace>>,
}

/// Per step t, each [B, G]: the gates, W_hn h + b_hn, and the state entering it.
struct GruTrace {
    r: Vec<Vec<f32>>,
    z: Vec<Vec<f32>>,
    n: Vec<Vec<f32>>,
    hn: Vec<Vec<f32>>,
    h_prev: Vec<Vec<f32>>,
}

/// One sample's gates at one step, G wide: r = sigmoid(gi_r + gh_r),
/// z = sigmoid(gi_z + gh_z), n = tanh(gi_n + r gh_n), h' = n + z (h - n),
/// with sigmoid x = 1 / (1 + e^{-x}) and tanh x = 1 - 2 / (e^{2x} + 1).
///
/// tanh by `exp`: glibc's `tanhf` (through `expm1f`) was 6% of an update.
/// Absolute error ~1e-7 (relative error grows only for |x| < 1e-6, where the
/// value itself is below 1e-6); e^{2x} overflowing to infinity gives exactly
/// 1, underflowing to 0 exactly -1.
///
/// Computed in passes, the `exp` calls (glibc's, scalar) in loops of their
/// own, so the additions, divisions and products around them vectorise;
/// every element is computed by the same operations in the same order as
/// element by element.
fn gates(gi: [&[f32]; 3], gh: [&[f32]; 3], h: &[f32], out: [&mut [f32]; 3], h_next: &mut [f32]) {
    let [r, z, n] = out;
    for j in 0..r.len() {
        r[j] = -(gi[0][j] + gh[0][j]);
        z[j] = -(gi[1][j] + gh[1][j]);
    }
    for v in r.iter_mut().chain(z.iter_mut()) {
        *v = v.exp();
    }
    for j in 0..r.len() {
        r[j] = 1.0 / (1.0 + r[j]);
        z[j] = 1.0 / (1.0 + z[j]);
        n[j] = 2.0 * (gi[2][j] + r[j] * gh[2][j]);
    }
    for v in n.iter_mut() {
        *v = v.exp();
    }
    for j in 0..n.len() {
        n[j] = 1.0 - 2.0 / (n[j] + 1.0);
        h_next[j] = n[j] + z[j] * (h[j] - n[j]);
    }
}

impl GruLastState {
    pub fn new(history: usize, input: usize, hidden: usize) -> Self {
        GruLastState {
            history,
            input,
            hidden,
            trace: Mutex::new(None),
        }
    }

    /// x [B*H, F], p_ih [3G, F+1], p_hh [3G, G+1] -> h_H [B, G]
    pub fn forward(self, x: &Tensor, p_ih: &Tensor, p_hh: &Tensor) -> Result<Tensor> {
        x.contiguous()?
            .apply_op3(&p_ih.contiguous()?, &p_hh.contiguous()?, self)
    }

    /// The forward on B samples: h_H and the per-step trace.
    fn run(&self, x: &[f32], p_ih: &[f32], p_hh: &[f32], b: usize) -> (Vec<f32>, GruTrace) {
        let (hs, f, g) = (self.history, self.input, self.hidden);
        let g3 = 3 * g;
        // All H input projections at once: gi [B*H, 3G] = x W_ih^T + b_ih.
        let mut gi = repeat_rows(&bias_column(p_ih, g3, f), b * hs);
        gemm_into(
            MatMut::rows(&mut gi, b * hs, g3),
            Mat::rows(x, b * hs, f),
            Mat::rows(p_ih, g3, f + 1).columns(0, f).t(),
            true,
        );
        let mut trace = GruTrace {
            r: Vec::with_capacity(hs),
            z: Vec::with_capacity(hs),
            n: Vec::with_capacity(hs),
            hn: Vec::with_capacity(hs),
            h_prev: Vec::with_capacity(hs),
        };
        let b_hh = bias_column(p_hh, g3, g);
        let mut h = vec![0.0f32; b * g];
        for t in 0..hs {
            // gh [B, 3G] = h W_hh^T + b_hh
            let mut gh = repeat_rows(&b_hh, b);
            gemm_into(
                MatMut::rows(&mut gh, b, g3),
                Mat::rows(&h, b, g),
                Mat::rows(p_hh, g3, g + 1).columns(0, g).t(),
                true,
            );
            let (mut r, mut z, mut n, mut hn) = (
                vec![0.0f32; b * g],
                vec![0.0f32; b * g],
                vec![0.0f32; b * g],
                vec![0.0f32; b * g],
            );
            let mut h_next = vec![0.0f32; b * g];
            for s in 0..b {
                let gi_t = &gi[(s * hs + t) * g3..(s * hs + t + 1) * g3];
                let gh_s = &gh[s * g3..(s + 1) * g3];
                let k = s * g..(s + 1) * g;
                gates(
                    [&gi_t[..g], &gi_t[g..2 * g], &gi_t[2 * g..]],
                    [&gh_s[..g], &gh_s[g..2 * g], &gh_s[2 * g..]],
                    &h[k.clone()],
                    [&mut r[k.clone()], &mut z[k.clone()], &mut n[k.clone()]],
                    &mut h_next[k.clone()],
                );
                hn[k].copy_from_slice(&gh_s[2 * g..]);
            }
            trace.r.push(r);
            trace.z.push(z);
            trace.n.push(n);
            trace.hn.push(hn);
            trace.h_prev.push(std::mem::replace(&mut h, h_next));
        }
        (h, trace)
    }

    fn check(&self, x: (usize, usize), p_ih: (usize, usize), p_hh: (usize, usize)) -> Result<()> {
        let g3 = 3 * self.hidden;
        if x.1 != self.input
            || !x.0.is_multiple_of(self.history)
            || p_ih != (g3, self.input + 1)
            || p_hh != (g3, self.hidden + 1)
        {
            candle_core::bail!(
                "gru: expected x [B*{}, {}], p_ih [{g3}, {}], p_hh [{g3}, {}], got {x:?}, {p_ih:?}, {p_hh:?}",
                self.history,
                self.input,
                self.input + 1,
                self.hidden + 1
            );
        }
        Ok(())
    }
}

/// The last column of a [n, k + 1] packed parameter (its bias) [n].
fn bias_column(p: &[f32], n: usize, k: usize) -> Vec<f32> {
    (0..n).map(|i| p[i * (k + 1) + k]).collect()
}

/// Add the column sums of a row-major [_, n] matrix into `db` [n], row by
/// row (the lanes are the columns, so it vectorises).
fn add_column_sums(db: &mut [f32], m: &[f32]) {
    for row in m.chunks_exact(db.len()) {
        for (d, v) in db.iter_mut().zip(row) {
            *d += v;
        }
    }
}

/// Write `db` [n] into the bias column of a packed [n, k + 1] gradient.
fn set_bias_column(dp: &mut [f32], k: usize, db: &[f32]) {
    for (i, v) in db.iter().enumerate() {
        dp[i * (k + 1) + k] = *v;
    }
}

impl CustomOp3 for GruLastState {
    fn name(&self) -> &'static str {
        "gru-last-state"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x_dims = l1.shape().dims2()?;
        self.check(x_dims, l2.shape().dims2()?, l3.shape().dims2()?)?;
        let b = x_dims.0 / self.history;
        let (h, trace) = self.run(
            f32_slice(s1, l1)?,
            f32_slice(s2, l2)?,
            f32_slice(s3, l3)?,
            b,
        );
        *self.trace.lock().expect("gru trace lock") = Some(trace);
        Ok((CpuStorage::F32(h), Shape::from((b, self.hidden))))
    }

    /// Backpropagation through the H steps. With dh the gradient reaching h_t:
    ///   dn = dh (1 - z),  dz = dh (h_{t-1} - n),  dh_{t-1} = dh z + da_h W_hh
    ///   da_n = dn (1 - n^2),  da_r = da_n (W_hn h + b_hn) r (1 - r),  da_z = dz z (1 - z)
    /// where the input side's pre-activations get (da_r, da_z, da_n) and the
    /// hidden side's da_h = (da_r, da_z, da_n r); then dW_hh += da_h^T h_{t-1},
    /// and over all steps dW_ih = da_i^T x, dx = da_i W_ih, the biases the sums.
    fn bwd(
        &self,
        x: &Tensor,
        p_ih: &Tensor,
        p_hh: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (hs, f, g) = (self.history, self.input, self.hidden);
        let g3 = 3 * g;
        let (rows, _) = x.dims2()?;
        let b = rows / hs;
        let xv = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let pi = p_ih.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let ph = p_hh.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut dh = grad_res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let kept = self.trace.lock().expect("gru trace lock").take();
        let t = match kept {
            Some(t) => t,
            None => self.run(&xv, &pi, &ph, b).1,
        };
        let mut dgi = vec![0.0f32; b * hs * g3]; // [B*H, 3G], rows as x's
        let mut dp_hh = vec![0.0f32; g3 * (g + 1)];
        let mut dgh = vec![0.0f32; b * g3]; // [B, 3G]
        // The biases' gradients, summed where they are contiguous and written
        // into the packed bias columns at the end (the same additions in the
        // same order as summing in place).
        let mut db_hh = vec![0.0f32; g3];
        for step in (0..hs).rev() {
            let (r, z, n, hn, hp) = (
                &t.r[step],
                &t.z[step],
                &t.n[step],
                &t.hn[step],
                &t.h_prev[step],
            );
            let mut dh_prev = vec![0.0f32; b * g];
            for s in 0..b {
                let di = &mut dgi[(s * hs + step) * g3..(s * hs + step + 1) * g3];
                let dhh = &mut dgh[s * g3..(s + 1) * g3];
                for j in 0..g {
                    let k = s * g + j;
                    let d = dh[k];
                    let dn = d * (1.0 - z[k]);
                    let dz = d * (hp[k] - n[k]);
                    dh_prev[k] = d * z[k];
                    let dan = dn * (1.0 - n[k] * n[k]);
                    let dar = dan * hn[k] * r[k] * (1.0 - r[k]);
                    let daz = dz * z[k] * (1.0 - z[k]);
                    di[j] = dar;
                    di[g + j] = daz;
                    di[2 * g + j] = dan;
                    dhh[j] = dar;
                    dhh[g + j] = daz;
                    dhh[2 * g + j] = dan * r[k];
                }
            }
            gemm_into(
                MatMut::rows(&mut dp_hh, g3, g + 1).columns(0, g),
                Mat::rows(&dgh, b, g3).t(),
                Mat::rows(hp, b, g),
                true,
            );
            add_column_sums(&mut db_hh, &dgh);
            gemm_into(
                MatMut::rows(&mut dh_prev, b, g),
                Mat::rows(&dgh, b, g3),
                Mat::rows(&ph, g3, g + 1).columns(0, g),
                true,
            );
            dh = dh_prev;
        }
        let mut dp_ih = vec![0.0f32; g3 * (f + 1)];
        gemm_into(
            MatMut::rows(&mut dp_ih, g3, f + 1).columns(0, f),
            Mat::rows(&dgi, b * hs, g3).t(),
            Mat::rows(&xv, b * hs, f),
            false,
        );
        set_bias_column(&mut dp_hh, g, &db_hh);
        let mut db_ih = vec![0.0f32; g3];
        add_column_sums(&mut db_ih, &dgi);
        set_bias_column(&mut dp_ih, f, &db_ih);
        let mut dx = vec![0.0f32; b * hs * f];
        gemm_into(
            MatMut::rows(&mut dx, b * hs, f),
            Mat::rows(&dgi, b * hs, g3),
            Mat::rows(&pi, g3, f + 1).columns(0, f),
            false,
        );
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (b * hs, f), dev)?),
            Some(Tensor::from_vec(dp_ih, (g3, f + 1), dev)?),
            Some(Tensor::from_vec(dp_hh, (g3, g + 1), dev)?),
        ))
    }
}
