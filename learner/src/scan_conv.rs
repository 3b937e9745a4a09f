//! The encoder's two 1D convolutions (kernel 5 then 3, stride 2, each followed by
//! a ReLU) as one candle custom op with a hand-written backward.
//!
//! Why by hand: written with candle ops (unfold by `index_select`, a matmul, a
//! bias add, a ReLU per layer) the convolutions' forward and backward were ~3.4 ms
//! of the 6.2 ms the encoder takes on half a batch (512 scans), almost all of it
//! per-op work on [8192, 8]-shaped intermediates (allocation, zero-filling, the
//! ReLU mask, the gradient accumulations), not arithmetic: the two layers are
//! ~1.7 M multiply-adds per 512 scans. Neither candle nor candle-nn has a fused
//! convolution with a CPU backward; this op is that, for our shapes only.
//!
//! Layouts (the same as the candle formulation it replaces, so checkpoints and
//! the ONNX export are unchanged):
//! - x [M, S]: M = B*H scans, S sectors;
//! - p1 [c1, 5 + 1]: conv1's weight [c1, 5] with its bias as the last column;
//! - p2 [c2, 3*c1 + 1]: conv2's weight [c2, 3*c1] (taps outer, input channel
//!   inner) with its bias as the last column;
//! - out [M, L2*c2], position-major: out[m, p*c2 + o] = relu(conv2)[m, p, o],
//!   with L1 = (S - 5)/2 + 1 and L2 = (L1 - 3)/2 + 1.

use super::kernels::f32_slice;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// Sizes of the two layers.
#[derive(Debug, Clone, Copy)]
pub struct ScanConv {
    pub sectors: usize,
    pub c1: usize,
    pub c2: usize,
}

const K1: usize = 5;
const K2: usize = 3;

impl ScanConv {
    pub fn l1(&self) -> usize {
        (self.sectors - K1) / 2 + 1
    }
    pub fn l2(&self) -> usize {
        (self.l1() - K2) / 2 + 1
    }

    /// x [M, S], p1 [c1, 6], p2 [c2, 3*c1 + 1] -> [M, L2*c2]
    pub fn forward(&self, x: &Tensor, p1: &Tensor, p2: &Tensor) -> Result<Tensor> {
        x.contiguous()?
            .apply_op3(&p1.contiguous()?, &p2.contiguous()?, *self)
    }

    /// conv1 + ReLU for one scan: a1 [L1 * c1] (position-major) from x [S].
    /// w1t [5 * c1] is conv1's weight transposed (tap-major), b1 [c1].
    fn conv1_row(&self, x: &[f32], w1t: &[f32], b1: &[f32], a1: &mut [f32]) {
        let c1 = self.c1;
        for q in 0..self.l1() {
            let acc = &mut a1[q * c1..(q + 1) * c1];
            acc.copy_from_slice(b1);
            for j in 0..K1 {
                let xv = x[2 * q + j];
                for (a, w) in acc.iter_mut().zip(&w1t[j * c1..(j + 1) * c1]) {
                    *a += w * xv;
                }
            }
            for a in acc.iter_mut() {
                *a = a.max(0.0);
            }
        }
    }

    /// conv2 + ReLU for one scan: y [L2 * c2] from a1 [L1 * c1].
    /// w2t [3*c1 * c2] is conv2's weight transposed, b2 [c2].
    fn conv2_row(&self, a1: &[f32], w2t: &[f32], b2: &[f32], y: &mut [f32]) {
        let (c1, c2) = (self.c1, self.c2);
        for p in 0..self.l2() {
            let acc = &mut y[p * c2..(p + 1) * c2];
            acc.copy_from_slice(b2);
            // The window of position p is a1 positions 2p..2p+3, flattened
            // (tap, channel) — contiguous in a1's position-major layout.
            let window = &a1[2 * p * c1..(2 * p + K2) * c1];
            for (k, &av) in window.iter().enumerate() {
                if av == 0.0 {
                    continue;
                }
                for (a, w) in acc.iter_mut().zip(&w2t[k * c2..(k + 1) * c2]) {
                    *a += w * av;
                }
            }
            for a in acc.iter_mut() {
                *a = a.max(0.0);
            }
        }
    }

    fn check(&self, m_s: (usize, usize), p1: (usize, usize), p2: (usize, usize)) -> Result<()> {
        let ok = m_s.1 == self.sectors
            && p1 == (self.c1, K1 + 1)
            && p2 == (self.c2, K2 * self.c1 + 1)
            && self.sectors >= K1
            && self.l1() >= K2;
        if !ok {
            candle_core::bail!(
                "scan-conv: x {m_s:?}, p1 {p1:?}, p2 {p2:?} do not fit {} sectors, channels {} and {}",
                self.sectors,
                self.c1,
                self.c2
            );
        }
        Ok(())
    }
}

/// One packed layer [rows, k + 1] (weight [rows, k], bias last) split into its
/// weight transposed, [k][rows], and its bias [rows]: the forward's inner loops
/// then run over the output channels, contiguous.
fn split_transposed(p: &[f32], rows: usize, k: usize) -> (Vec<f32>, Vec<f32>) {
    let mut wt = vec![0.0; k * rows];
    let mut b = vec![0.0; rows];
    for (r, row) in p.chunks_exact(k + 1).take(rows).enumerate() {
        for (j, w) in row[..k].iter().enumerate() {
            wt[j * rows + r] = *w;
        }
        b[r] = row[k];
    }
    (wt, b)
}

fn dims2(l: &Layout) -> Result<(usize, usize)> {
    l.shape().dims2()
}

impl CustomOp3 for ScanConv {
    fn name(&self) -> &'static str {
        "scan-conv"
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
        let (m, s) = dims2(l1)?;
        self.check((m, s), dims2(l2)?, dims2(l3)?)?;
        let (x, p1, p2) = (f32_slice(s1, l1)?, f32_slice(s2, l2)?, f32_slice(s3, l3)?);
        let (w1t, b1) = split_transposed(p1, self.c1, K1);
        let (w2t, b2) = split_transposed(p2, self.c2, K2 * self.c1);
        let (n1, n2) = (self.l1() * self.c1, self.l2() * self.c2);
        let mut out = vec![0.0f32; m * n2];
        let mut a1 = vec![0.0f32; n1];
        for (row, y) in x.chunks_exact(s).zip(out.chunks_exact_mut(n2)) {
            self.conv1_row(row, &w1t, &b1, &mut a1);
            self.conv2_row(&a1, &w2t, &b2, y);
        }
        Ok((CpuStorage::F32(out), Shape::from((m, n2))))
    }

    /// Gradients of p1 and p2 (x is data: no gradient); conv1 is recomputed
    /// rather than kept from the forward. With dz2 = g * [y > 0]:
    ///   dW2[o, k] = sum_{m,p} dz2[m,p,o] a1[m, 2p*c1 + k],  db2[o] = sum dz2[m,p,o]
    ///   da1[m, 2p*c1 + k] += sum_o dz2[m,p,o] W2[o, k],      dz1 = da1 * [a1 > 0]
    ///   dW1[c, j] = sum_{m,q} dz1[m,q,c] x[m, 2q + j],      db1[c] = sum dz1[m,q,c]
    fn bwd(
        &self,
        x: &Tensor,
        p1: &Tensor,
        p2: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (c1, c2) = (self.c1, self.c2);
        let (l1, l2) = (self.l1(), self.l2());
        let k2 = K2 * c1;
        let s = self.sectors;
        let xv = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let y = res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let g = grad_res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let p2v = p2.flatten_all()?.to_vec1::<f32>()?;
        let (w1t, b1) = split_transposed(&p1.flatten_all()?.to_vec1::<f32>()?, c1, K1);
        // conv2's weight in its own layout [c2, 3*c1] (the bias column dropped):
        // both backward products below then run over k, contiguous.
        let w2: Vec<f32> = p2v
            .chunks_exact(k2 + 1)
            .flat_map(|r| r[..k2].iter().copied())
            .collect();
        let (n1, n2) = (l1 * c1, l2 * c2);
        let mut gw1t = vec![0.0f32; K1 * c1];
        let mut gb1 = vec![0.0f32; c1];
        let mut gw2 = vec![0.0f32; c2 * k2];
        let mut gb2 = vec![0.0f32; c2];
        let mut a1 = vec![0.0f32; n1];
        let mut da1 = vec![0.0f32; n1];
        for ((row, yr), gr) in xv
            .chunks_exact(s)
            .zip(y.chunks_exact(n2))
            .zip(g.chunks_exact(n2))
        {
            self.conv1_row(row, &w1t, &b1, &mut a1);
            da1.iter_mut().for_each(|v| *v = 0.0);
            for p in 0..l2 {
                let base = 2 * p * c1;
                let window = &a1[base..base + k2];
                let dwin = &mut da1[base..base + k2];
                for o in 0..c2 {
                    let i = p * c2 + o;
                    if yr[i] <= 0.0 || gr[i] == 0.0 {
                        continue;
                    }
                    let d = gr[i];
                    gb2[o] += d;
                    let gw = &mut gw2[o * k2..(o + 1) * k2];
                    for (gw, a) in gw.iter_mut().zip(window) {
                        *gw += d * a;
                    }
                    for (da, w) in dwin.iter_mut().zip(&w2[o * k2..(o + 1) * k2]) {
                        *da += d * w;
                    }
                }
            }
            for q in 0..l1 {
                let xs = &row[2 * q..2 * q + K1];
                for c in 0..c1 {
                    let i = q * c1 + c;
                    if a1[i] <= 0.0 || da1[i] == 0.0 {
                        continue;
                    }
                    let dz1 = da1[i];
                    gb1[c] += dz1;
                    for (j, xv) in xs.iter().enumerate() {
                        gw1t[j * c1 + c] += dz1 * xv;
                    }
                }
            }
        }
        // Back to the packed layouts of p1 and p2.
        let mut gp1 = vec![0.0f32; c1 * (K1 + 1)];
        for c in 0..c1 {
            for j in 0..K1 {
                gp1[c * (K1 + 1) + j] = gw1t[j * c1 + c];
            }
            gp1[c * (K1 + 1) + K1] = gb1[c];
        }
        let mut gp2 = vec![0.0f32; c2 * (k2 + 1)];
        for o in 0..c2 {
            gp2[o * (k2 + 1)..o * (k2 + 1) + k2].copy_from_slice(&gw2[o * k2..(o + 1) * k2]);
            gp2[o * (k2 + 1) + k2] = gb2[o];
        }
        let dev = p1.device();
        Ok((
            None,
            Some(Tensor::from_vec(gp1, (c1, K1 + 1), dev)?),
            Some(Tensor::from_vec(gp2, (c2, k2 + 1), dev)?),
        ))
    }
}
