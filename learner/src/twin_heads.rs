//! The critic's twin Q heads — and, for the gradient penalty of Eq. (5)/(11),
//! their action-gradients — as one candle custom op with a hand-written backward.
//!
//! Why by hand: written with candle ops, the two heads, their differentiable
//! action-gradients (`Mlp::input_gradient`) and the backward of both were ~60
//! candle ops per critic step, each allocating, zero-filling its gradient and
//! accumulating it; the arithmetic is a dozen small matrix products per head.
//! Here they are those products (the `gemm` crate, the kernels candle calls) on
//! plain slices. Candle has no double backward, so the action-gradient's own
//! derivative with respect to the weights is written out below, as it was in
//! the candle formulation (`TwinCritic::eval_with_gradients_unfused`, the test
//! reference): the ReLU masks are constants (their derivative is zero almost
//! everywhere), so the action-gradient depends on the weights only.
//!
//! One head, x [B, D] (features then the action's A columns), masks
//! m1 = [z1 > 0], m2 = [z2 > 0]:
//!   z1 = x W1^T + b1 [B, H1],  z2 = relu(z1) W2^T + b2 [B, H2],  q = relu(z2) w3 + b3 [B]
//!   g2 = m2 * w3 [B, H2],  g1 = (g2 W2) * m1 [B, H1],  grad_a q = g1 W1[:, D-A..] [B, A]
//! Parameters of both heads are packed [2, P], per head W1 [H1, D], b1 [H1],
//! W2 [H2, H1], b2 [H2], w3 [H2], b3 [1] flattened in that order (candle's `cat`
//! of the `Linear` layers' tensors, whose backward splits the gradient again).
//! Output [B, 2] = (q1, q2), or with action-gradients [B, 2 + 2A] =
//! (q1, q2, grad_a q1, grad_a q2).
//!
//! With `per_head_inputs` each head reads its own input, x [B, 2D] = (x1 | x2):
//! the critics with an encoder each read their own features (and the action).

use super::kernels::{Mat, MatMut, f32_slice, gemm_into, repeat_rows};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

/// Sizes of the heads and whether the action-gradients are produced.
pub struct TwinHeads {
    /// Input width D (features + action) and action width A (the last columns).
    pub input: usize,
    pub action: usize,
    pub hidden: [usize; 2],
    pub action_gradients: bool,
    /// x is [B, 2D]: head h reads columns h*D..(h+1)*D.
    pub per_head_inputs: bool,
    /// The forward's activations, kept for the backward (one op per forward).
    trace: Mutex<Option<Vec<HeadTrace>>>,
}

/// One head's forward intermediates, all row-major over the batch.
struct HeadTrace {
    a1: Vec<f32>, // relu(z1) [B, H1]
    a2: Vec<f32>, // relu(z2) [B, H2]
    g1: Vec<f32>, // [B, H1], with action-gradients only
    g2: Vec<f32>, // [B, H2], with action-gradients only
}

/// One head's parameters, views into the packed row.
struct HeadParams<'a> {
    w1: &'a [f32],
    b1: &'a [f32],
    w2: &'a [f32],
    b2: &'a [f32],
    w3: &'a [f32],
    b3: f32,
}

impl TwinHeads {
    pub fn new(input: usize, action: usize, hidden: [usize; 2], action_gradients: bool) -> Self {
        TwinHeads {
            input,
            action,
            hidden,
            action_gradients,
            per_head_inputs: false,
            trace: Mutex::new(None),
        }
    }

    /// Each head reads its own D columns of x [B, 2D].
    pub fn with_per_head_inputs(mut self) -> Self {
        self.per_head_inputs = true;
        self
    }

    /// Width of x: D, or 2D with per-head inputs.
    fn x_width(&self) -> usize {
        if self.per_head_inputs {
            2 * self.input
        } else {
            self.input
        }
    }

    /// The first column of head `head`'s input in x [B, x_width].
    fn x_offset(&self, head: usize) -> usize {
        if self.per_head_inputs {
            head * self.input
        } else {
            0
        }
    }

    /// Head `head`'s input columns of x [B, x_width].
    fn x_of<'a>(&self, x: &'a [f32], b: usize, head: usize) -> Mat<'a> {
        Mat::rows(x, b, self.x_width()).columns(self.x_offset(head), self.input)
    }

    /// Length P of one head's packed parameters.
    pub fn param_len(&self) -> usize {
        let [h1, h2] = self.hidden;
        h1 * self.input + h1 + h2 * h1 + 2 * h2 + 1
    }

    fn out_width(&self) -> usize {
        if self.action_gradients {
            2 + 2 * self.action
        } else {
            2
        }
    }

    /// x [B, D], packed [2, P] -> [B, 2] or [B, 2 + 2A] (see the module doc).
    pub fn forward(self, x: &Tensor, packed: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op2(&packed.contiguous()?, self)
    }

    fn split<'a>(&self, p: &'a [f32]) -> HeadParams<'a> {
        let [h1, h2] = self.hidden;
        let (w1, p) = p.split_at(h1 * self.input);
        let (b1, p) = p.split_at(h1);
        let (w2, p) = p.split_at(h2 * h1);
        let (b2, p) = p.split_at(h2);
        let (w3, p) = p.split_at(h2);
        HeadParams {
            w1,
            b1,
            w2,
            b2,
            w3,
            b3: p[0],
        }
    }

    /// The forward of both heads on B rows: the output and the intermediates.
    fn run(&self, x: &[f32], packed: &[f32], b: usize) -> (Vec<f32>, Vec<HeadTrace>) {
        let ([h1, h2], d, a) = (self.hidden, self.input, self.action);
        let width = self.out_width();
        let mut out = vec![0.0f32; b * width];
        let mut traces = Vec::with_capacity(2);
        for (head, p) in packed.chunks_exact(self.param_len()).enumerate() {
            let p = self.split(p);
            let xm = self.x_of(x, b, head);
            let mut a1 = repeat_rows(p.b1, b);
            gemm_into(
                MatMut::rows(&mut a1, b, h1),
                xm,
                Mat::rows(p.w1, h1, d).t(),
                true,
            );
            relu(&mut a1);
            let mut a2 = repeat_rows(p.b2, b);
            gemm_into(
                MatMut::rows(&mut a2, b, h2),
                Mat::rows(&a1, b, h1),
                Mat::rows(p.w2, h2, h1).t(),
                true,
            );
            relu(&mut a2);
            for (r, a2r) in a2.chunks_exact(h2).enumerate() {
                out[r * width + head] = p.b3 + dot(a2r, p.w3);
            }
            let (mut g1, mut g2) = (Vec::new(), Vec::new());
            if self.action_gradients {
                g2 = masked_rows(&a2, p.w3, h2); // m2 * w3
                g1 = vec![0.0f32; b * h1];
                gemm_into(
                    MatMut::rows(&mut g1, b, h1),
                    Mat::rows(&g2, b, h2),
                    Mat::rows(p.w2, h2, h1),
                    false,
                );
                mask_by(&mut g1, &a1);
                let mut ga = vec![0.0f32; b * a];
                gemm_into(
                    MatMut::rows(&mut ga, b, a),
                    Mat::rows(&g1, b, h1),
                    Mat::rows(p.w1, h1, d).columns(d - a, a),
                    false,
                );
                for (r, g) in ga.chunks_exact(a).enumerate() {
                    let o = r * width + 2 + head * a;
                    out[o..o + a].copy_from_slice(g);
                }
            }
            traces.push(HeadTrace { a1, a2, g1, g2 });
        }
        (out, traces)
    }

    fn check(&self, x: (usize, usize), p: (usize, usize)) -> Result<()> {
        if x.1 != self.x_width() || self.action > self.input || p != (2, self.param_len()) {
            candle_core::bail!(
                "twin-heads: expected x [B, {}] and parameters [2, {}], got {x:?} and {p:?}",
                self.x_width(),
                self.param_len()
            );
        }
        Ok(())
    }
}

impl CustomOp2 for TwinHeads {
    fn name(&self) -> &'static str {
        "twin-heads"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, d) = l1.shape().dims2()?;
        self.check((b, d), l2.shape().dims2()?)?;
        let (out, traces) = self.run(f32_slice(s1, l1)?, f32_slice(s2, l2)?, b);
        *self.trace.lock().expect("twin-heads trace lock") = Some(traces);
        Ok((CpuStorage::F32(out), Shape::from((b, self.out_width()))))
    }

    /// Gradients of x and of the packed parameters. Per head, with upstream dq [B]
    /// and (with action-gradients) dga [B, A]:
    ///   q path:  dz2 = (dq w3) * m2,  dz1 = (dz2 W2) * m1,
    ///            dw3 = dq^T a2, db3 = sum dq, dW2 = dz2^T a1, db2 = sum dz2,
    ///            dW1 = dz1^T x, db1 = sum dz1, dx = dz1 W1
    ///   grad_a path (no x or bias terms: the masks are constants):
    ///            dW1[:, D-A..] += g1^T dga,  u = (dga W1[:, D-A..]^T) * m1,
    ///            dW2 += g2^T u,  dw3 += sum_rows((u W2^T) * m2)
    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let ([h1, h2], d, a) = (self.hidden, self.input, self.action);
        let (b, _) = x.dims2()?;
        let width = self.out_width();
        let xv = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let pv = packed.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let gout = grad_res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let kept = self.trace.lock().expect("twin-heads trace lock").take();
        let traces = match kept {
            Some(t) => t,
            None => self.run(&xv, &pv, b).1,
        };
        let plen = self.param_len();
        let xw = self.x_width();
        let mut dx = vec![0.0f32; b * xw];
        let mut dp = vec![0.0f32; 2 * plen];
        for (head, ((p, dp), t)) in pv
            .chunks_exact(plen)
            .zip(dp.chunks_exact_mut(plen))
            .zip(&traces)
            .enumerate()
        {
            let p = self.split(p);
            let (dw1, rest) = dp.split_at_mut(h1 * d);
            let (db1, rest) = rest.split_at_mut(h1);
            let (dw2, rest) = rest.split_at_mut(h2 * h1);
            let (db2, rest) = rest.split_at_mut(h2);
            let (dw3, db3) = rest.split_at_mut(h2);
            let dq: Vec<f32> = (0..b).map(|r| gout[r * width + head]).collect();
            db3[0] = dq.iter().sum();
            for (r, a2r) in t.a2.chunks_exact(h2).enumerate() {
                for (g, v) in dw3.iter_mut().zip(a2r) {
                    *g += dq[r] * v;
                }
            }
            let mut dz2 = masked_rows(&t.a2, p.w3, h2);
            for (row, g) in dz2.chunks_exact_mut(h2).zip(&dq) {
                row.iter_mut().for_each(|v| *v *= g);
            }
            if self.action_gradients {
                let dga: Vec<f32> = (0..b)
                    .flat_map(|r| {
                        let o = r * width + 2 + head * a;
                        gout[o..o + a].iter().copied()
                    })
                    .collect();
                gemm_into(
                    MatMut::rows(dw1, h1, d).columns(d - a, a),
                    Mat::rows(&t.g1, b, h1).t(),
                    Mat::rows(&dga, b, a),
                    true,
                );
                let mut u = vec![0.0f32; b * h1];
                gemm_into(
                    MatMut::rows(&mut u, b, h1),
                    Mat::rows(&dga, b, a),
                    Mat::rows(p.w1, h1, d).columns(d - a, a).t(),
                    false,
                );
                mask_by(&mut u, &t.a1);
                gemm_into(
                    MatMut::rows(dw2, h2, h1),
                    Mat::rows(&t.g2, b, h2).t(),
                    Mat::rows(&u, b, h1),
                    true,
                );
                let mut dg2 = vec![0.0f32; b * h2];
                gemm_into(
                    MatMut::rows(&mut dg2, b, h2),
                    Mat::rows(&u, b, h1),
                    Mat::rows(p.w2, h2, h1).t(),
                    false,
                );
                mask_by(&mut dg2, &t.a2);
                for row in dg2.chunks_exact(h2) {
                    for (g, v) in dw3.iter_mut().zip(row) {
                        *g += v;
                    }
                }
            }
            gemm_into(
                MatMut::rows(dw2, h2, h1),
                Mat::rows(&dz2, b, h2).t(),
                Mat::rows(&t.a1, b, h1),
                true,
            );
            column_sums(&dz2, h2, db2);
            let mut dz1 = vec![0.0f32; b * h1];
            gemm_into(
                MatMut::rows(&mut dz1, b, h1),
                Mat::rows(&dz2, b, h2),
                Mat::rows(p.w2, h2, h1),
                false,
            );
            mask_by(&mut dz1, &t.a1);
            gemm_into(
                MatMut::rows(dw1, h1, d),
                Mat::rows(&dz1, b, h1).t(),
                self.x_of(&xv, b, head),
                true,
            );
            column_sums(&dz1, h1, db1);
            gemm_into(
                MatMut::rows(&mut dx, b, xw).columns(self.x_offset(head), d),
                Mat::rows(&dz1, b, h1),
                Mat::rows(p.w1, h1, d),
                true,
            );
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (b, xw), dev)?),
            Some(Tensor::from_vec(dp, (2, plen), dev)?),
        ))
    }
}

fn relu(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.max(0.0));
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// [act > 0] * w per row: act [B, n], w [n] -> [B, n].
fn masked_rows(act: &[f32], w: &[f32], n: usize) -> Vec<f32> {
    act.chunks_exact(n)
        .flat_map(|row| {
            row.iter()
                .zip(w)
                .map(|(a, w)| if *a > 0.0 { *w } else { 0.0 })
        })
        .collect()
}

/// v *= [act > 0], elementwise.
fn mask_by(v: &mut [f32], act: &[f32]) {
    for (x, a) in v.iter_mut().zip(act) {
        if *a <= 0.0 {
            *x = 0.0;
        }
    }
}

/// out[j] = sum_r m[r, j] for a row-major [_, n] matrix.
fn column_sums(m: &[f32], n: usize, out: &mut [f32]) {
    out.fill(0.0);
    for row in m.chunks_exact(n) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
}
