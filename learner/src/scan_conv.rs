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
    #[inline(always)]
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
    #[inline(always)]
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
        let n2 = self.l2() * self.c2;
        let mut out = vec![0.0f32; m * n2];
        forward_rows(*self, x, [&w1t, &b1, &w2t, &b2], &mut out);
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
        let k2 = K2 * c1;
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
        let Grads {
            w1t: gw1t,
            b1: gb1,
            w2: gw2,
            b2: gb2,
        } = backward_rows(*self, [&xv, &y, &g], [&w1t, &b1, &w2]);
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

/// The parameters' gradients the backward sums over the rows: conv1's
/// weight transposed [5][c1] and bias [c1], conv2's weight [c2, 3*c1] and bias [c2].
struct Grads {
    w1t: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
}

impl Grads {
    fn zeros(conv: ScanConv) -> Grads {
        Grads {
            w1t: vec![0.0; K1 * conv.c1],
            b1: vec![0.0; conv.c1],
            w2: vec![0.0; conv.c2 * K2 * conv.c1],
            b2: vec![0.0; conv.c2],
        }
    }
}

// The row loops are compiled once per instruction set and the widest the CPU
// has is chosen at run time (the build targets baseline x86-64, whose SSE2 is
// 4 lanes). For the paper's channels (8 and 16) they run with the channel
// counts as constants, so a position's accumulators stay in registers instead
// of a load and store per tap, and a ReLU's zero is multiplied rather than
// branched around. Every output channel is its own lane and every sum keeps
// its order. A skipped zero product and an added one give the same bits:
// with finite weights the product is ±0, and x + ±0 = x for every x but -0
// (+0 + -0 = +0), so the sums differ only if a bias is exactly -0 with no
// other term (the gradients' accumulators start at +0). The backward masks
// its input products by selection, so a non-finite input the generic loop
// skips is skipped here too. Tested against the generic loops bit for bit.

/// The paper network's channels (conv1, conv2), for which the row loops run
/// with constant widths.
const PAPER_CHANNELS: (usize, usize) = (8, 16);

/// The forward over all rows into `out` [M, L2*c2]: [w1t, b1, w2t, b2] as
/// `split_transposed` gives them.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2"))]
fn forward_rows(conv: ScanConv, x: &[f32], params: [&[f32]; 4], out: &mut [f32]) {
    if (conv.c1, conv.c2) == PAPER_CHANNELS {
        fixed::forward::<8, 16, 24>(conv, x, params, out)
    } else {
        forward_generic(conv, x, params, out)
    }
}

#[inline(always)]
fn forward_generic(conv: ScanConv, x: &[f32], params: [&[f32]; 4], out: &mut [f32]) {
    let [w1t, b1, w2t, b2] = params;
    let n2 = conv.l2() * conv.c2;
    let mut a1 = vec![0.0f32; conv.l1() * conv.c1];
    for (row, y) in x.chunks_exact(conv.sectors).zip(out.chunks_exact_mut(n2)) {
        conv.conv1_row(row, w1t, b1, &mut a1);
        conv.conv2_row(&a1, w2t, b2, y);
    }
}

/// The backward over all rows: data [x, y, g] (inputs, outputs, outputs'
/// gradient), parameters [w1t, b1, w2] (see `bwd`); the gradients summed
/// over the rows.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2"))]
fn backward_rows(conv: ScanConv, data: [&[f32]; 3], params: [&[f32]; 3]) -> Grads {
    if (conv.c1, conv.c2) == PAPER_CHANNELS {
        fixed::backward::<8, 16, 24>(conv, data, params)
    } else {
        backward_generic(conv, data, params)
    }
}

#[inline(always)]
fn backward_generic(conv: ScanConv, data: [&[f32]; 3], params: [&[f32]; 3]) -> Grads {
    let mut grads = Grads::zeros(conv);
    let [xv, y, g] = data;
    let [w1t, b1, w2] = params;
    let (c1, c2, l1, l2, s) = (conv.c1, conv.c2, conv.l1(), conv.l2(), conv.sectors);
    let (k2, n1, n2) = (K2 * c1, l1 * c1, l2 * c2);
    let Grads {
        w1t: gw1t,
        b1: gb1,
        w2: gw2,
        b2: gb2,
    } = &mut grads;
    let mut a1 = vec![0.0f32; n1];
    let mut da1 = vec![0.0f32; n1];
    for ((row, yr), gr) in xv
        .chunks_exact(s)
        .zip(y.chunks_exact(n2))
        .zip(g.chunks_exact(n2))
    {
        conv.conv1_row(row, w1t, b1, &mut a1);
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
    grads
}

/// The row loops with the channel counts C1, C2 (and K = 3*C1, conv2's
/// window) as constants.
mod fixed {
    use super::{Grads, K1, K2, ScanConv};

    fn lanes<const N: usize>(v: &[f32]) -> &[f32; N] {
        v.try_into().expect("a slice of the lane count")
    }

    /// One output position of either layer, N channels wide:
    /// out = relu(bias + sum_k inputs[k] w[k]), with w [inputs.len()][N]
    /// (the layer's weight transposed), summed in k's order.
    #[inline(always)]
    fn relu_position<const N: usize>(bias: &[f32; N], inputs: &[f32], w: &[f32], out: &mut [f32]) {
        let mut acc = *bias;
        for (k, &v) in inputs.iter().enumerate() {
            let w = lanes::<N>(&w[k * N..(k + 1) * N]);
            for o in 0..N {
                acc[o] += w[o] * v;
            }
        }
        for (o, a) in out.iter_mut().zip(acc) {
            *o = a.max(0.0);
        }
    }

    /// conv1 + ReLU for one scan, as `ScanConv::conv1_row`.
    #[inline(always)]
    fn conv1_row<const C1: usize>(
        l1: usize,
        x: &[f32],
        w1t: &[f32],
        b1: &[f32; C1],
        a1: &mut [f32],
    ) {
        for (q, out) in a1.chunks_exact_mut(C1).take(l1).enumerate() {
            relu_position::<C1>(b1, &x[2 * q..2 * q + K1], w1t, out);
        }
    }

    #[inline(always)]
    pub(super) fn forward<const C1: usize, const C2: usize, const K: usize>(
        conv: ScanConv,
        x: &[f32],
        params: [&[f32]; 4],
        out: &mut [f32],
    ) {
        debug_assert_eq!(K, K2 * C1);
        let [w1t, b1, w2t, b2] = params;
        let (b1, b2) = (lanes::<C1>(b1), lanes::<C2>(b2));
        let (l1, l2) = (conv.l1(), conv.l2());
        let mut a1 = vec![0.0f32; l1 * C1];
        for (row, y) in x
            .chunks_exact(conv.sectors)
            .zip(out.chunks_exact_mut(l2 * C2))
        {
            conv1_row::<C1>(l1, row, w1t, b1, &mut a1);
            for (p, out) in y.chunks_exact_mut(C2).enumerate() {
                let window = lanes::<K>(&a1[2 * p * C1..2 * p * C1 + K]);
                relu_position::<C2>(b2, window, w2t, out);
            }
        }
    }

    #[inline(always)]
    pub(super) fn backward<const C1: usize, const C2: usize, const K: usize>(
        conv: ScanConv,
        data: [&[f32]; 3],
        params: [&[f32]; 3],
    ) -> Grads {
        debug_assert_eq!(K, K2 * C1);
        let [xv, y, g] = data;
        let [w1t, b1, w2] = params;
        let b1 = lanes::<C1>(b1);
        let (l1, l2) = (conv.l1(), conv.l2());
        let mut gw1t = [[0.0f32; C1]; K1];
        let mut gb1 = [0.0f32; C1];
        let mut gb2 = [0.0f32; C2];
        let mut gw2 = [[0.0f32; K]; C2];
        let mut a1 = vec![0.0f32; l1 * C1];
        let mut da1 = vec![0.0f32; l1 * C1];
        for ((row, yr), gr) in xv
            .chunks_exact(conv.sectors)
            .zip(y.chunks_exact(l2 * C2))
            .zip(g.chunks_exact(l2 * C2))
        {
            conv1_row::<C1>(l1, row, w1t, b1, &mut a1);
            da1.iter_mut().for_each(|v| *v = 0.0);
            for p in 0..l2 {
                let base = 2 * p * C1;
                // Copies: the accumulations below then read registers the
                // compiler knows no store can touch, and vectorise.
                let window = *lanes::<K>(&a1[base..base + K]);
                // The window's gradient is accumulated in registers from its
                // current value (the previous position's overlap), in the
                // generic loop's order.
                let mut dwin = *lanes::<K>(&da1[base..base + K]);
                for o in 0..C2 {
                    let i = p * C2 + o;
                    let d = if yr[i] > 0.0 { gr[i] } else { 0.0 };
                    gb2[o] += d;
                    let gw = &mut gw2[o];
                    let mut acc = *gw;
                    for k in 0..K {
                        acc[k] += d * window[k];
                    }
                    *gw = acc;
                    let w = lanes::<K>(&w2[o * K..(o + 1) * K]);
                    for k in 0..K {
                        dwin[k] += d * w[k];
                    }
                }
                da1[base..base + K].copy_from_slice(&dwin);
            }
            for q in 0..l1 {
                let xs = *lanes::<K1>(&row[2 * q..2 * q + K1]);
                let a = *lanes::<C1>(&a1[q * C1..(q + 1) * C1]);
                let da = *lanes::<C1>(&da1[q * C1..(q + 1) * C1]);
                let mut dz = [0.0f32; C1];
                for c in 0..C1 {
                    dz[c] = if a[c] > 0.0 { da[c] } else { 0.0 };
                    gb1[c] += dz[c];
                }
                for j in 0..K1 {
                    for c in 0..C1 {
                        // A masked product is added as +0 even where the
                        // input is not finite, as the generic loop skips it.
                        gw1t[j][c] += if a[c] > 0.0 { dz[c] * xs[j] } else { 0.0 };
                    }
                }
            }
        }
        // The sums started at +0, as the generic loop's, and no sum of
        // floats from +0 is -0: they are the gradients as they stand.
        Grads {
            w1t: gw1t.concat(),
            b1: gb1.to_vec(),
            w2: gw2.concat(),
            b2: gb2.to_vec(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn uniform(rng: &mut ChaCha8Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The paper's channels take the constant-width loops, and those compute
    /// the generic loops' bits: outputs and every gradient, on scans with
    /// exact zeros, with ReLUs half off, and on a gradient with zeros.
    #[test]
    fn the_constant_width_loops_compute_the_generic_loops_bits() {
        let conv = ScanConv {
            sectors: 36,
            c1: PAPER_CHANNELS.0,
            c2: PAPER_CHANNELS.1,
        };
        let (c1, c2, k2) = (conv.c1, conv.c2, K2 * conv.c1);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let m = 64;
        let mut x = uniform(&mut rng, m * conv.sectors, 0.0, 3.5);
        for v in x.iter_mut().step_by(5) {
            *v = 0.0;
        }
        let (w1t, b1) = (
            uniform(&mut rng, K1 * c1, -0.6, 0.6),
            uniform(&mut rng, c1, -0.3, 0.3),
        );
        let (w2t, b2) = (
            uniform(&mut rng, k2 * c2, -0.4, 0.4),
            uniform(&mut rng, c2, -0.3, 0.3),
        );
        let n2 = conv.l2() * c2;
        let (mut fast, mut generic) = (vec![0.0; m * n2], vec![0.0; m * n2]);
        fixed::forward::<8, 16, 24>(conv, &x, [&w1t, &b1, &w2t, &b2], &mut fast);
        forward_generic(conv, &x, [&w1t, &b1, &w2t, &b2], &mut generic);
        assert_eq!(bits(&fast), bits(&generic), "forward");
        let active = fast.iter().filter(|v| **v > 0.0).count() as f64 / fast.len() as f64;
        assert!((0.1..0.9).contains(&active), "ReLU active on {active}");

        // conv2's weight in the backward's layout [c2, 3*c1].
        let w2: Vec<f32> = (0..c2 * k2).map(|i| w2t[(i % k2) * c2 + i / k2]).collect();
        let mut g = uniform(&mut rng, m * n2, -1.0, 1.0);
        for v in g.iter_mut().step_by(7) {
            *v = 0.0;
        }
        let data = [&x[..], &fast[..], &g[..]];
        let a = fixed::backward::<8, 16, 24>(conv, data, [&w1t, &b1, &w2]);
        let b = backward_generic(conv, data, [&w1t, &b1, &w2]);
        for (name, a, b) in [
            ("conv1 weight", &a.w1t, &b.w1t),
            ("conv1 bias", &a.b1, &b.b1),
            ("conv2 weight", &a.w2, &b.w2),
            ("conv2 bias", &a.b2, &b.b2),
        ] {
            assert!(b.iter().any(|v| *v != 0.0), "{name}: zero gradient");
            assert_eq!(bits(a), bits(b), "{name}");
        }
    }
}
