//! Cholesky factorisation of a symmetric positive-definite banded matrix.
//!
//! TEB's normal matrix is banded (each edge couples neighbouring poses and time
//! intervals), so the factorisation costs O(n b^2) instead of O(n^3): a band of
//! 100 poses (~400 unknowns, bandwidth 11) factors in microseconds. nalgebra has
//! dense and sparse-free decompositions only, hence this small routine; it is
//! tested against nalgebra's dense Cholesky.

#[derive(Debug, Clone)]
pub struct BandedSpd {
    n: usize,
    b: usize,
    /// Row i holds entries (i, i-b..=i), left to right: entry (i, j) sits at
    /// i*(b+1) + (j + b - i), the diagonal last. The slots of columns before
    /// 0 (rows i < b) stay zero, so every dot product below runs over whole,
    /// contiguous slices without bounds to clip.
    data: Vec<f64>,
}

/// Sum of the products of two slices of the same length.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl BandedSpd {
    pub fn zeros(n: usize, b: usize) -> Self {
        BandedSpd {
            n,
            b,
            data: vec![0.0; n * (b + 1)],
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn bandwidth(&self) -> usize {
        self.b
    }

    fn idx(&self, i: usize, j: usize) -> usize {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        debug_assert!(i - j <= self.b, "({i}, {j}) outside bandwidth {}", self.b);
        i * (self.b + 1) + (j + self.b - i)
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (hi, lo) = if i >= j { (i, j) } else { (j, i) };
        if hi - lo > self.b {
            0.0
        } else {
            self.data[self.idx(i, j)]
        }
    }

    /// Add `v` to entry (i, j) (and, by symmetry, (j, i)). Call once per unordered pair.
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        let k = self.idx(i, j);
        self.data[k] += v;
    }

    pub fn fill(&mut self, v: f64) {
        self.data.iter_mut().for_each(|x| *x = v);
        // The slots before column 0 stay zero (see `data`).
        let w = self.b + 1;
        for i in 0..self.b.min(self.n) {
            self.data[i * w..i * w + (self.b - i)].fill(0.0);
        }
    }

    /// This matrix's entries into `out` (same size), reusing its storage.
    pub fn copy_into(&self, out: &mut BandedSpd) {
        out.n = self.n;
        out.b = self.b;
        out.data.clear();
        out.data.extend_from_slice(&self.data);
    }

    /// Factor in place into L; false (and the entries spoilt) if the matrix
    /// is not positive definite.
    pub fn factor(&mut self) -> bool {
        let (n, b) = (self.n, self.b);
        let w = b + 1;
        for j in 0..n {
            // Row j's slots k = j-b..j (zero before column 0), then the diagonal.
            let (head, tail) = self.data.split_at_mut(j * w + w);
            let row_j = &mut head[j * w..];
            let d = row_j[b] - dot(&row_j[..b], &row_j[..b]);
            if d.is_nan() || d <= 0.0 || !d.is_finite() {
                return false;
            }
            let d = d.sqrt();
            row_j[b] = d;
            let row_j = &head[j * w..j * w + b];
            for i in j + 1..(j + b + 1).min(n) {
                // L[i][j] = (A[i][j] - sum_k L[i][k] L[j][k]) / d over
                // k = i-b..j: row i's first j+b-i slots, row j's last ones.
                let off = i - j;
                let row_i = &mut tail[(i - j - 1) * w..(i - j) * w];
                let len = b - off;
                let s = row_i[len] - dot(&row_i[..len], &row_j[off..]);
                row_i[len] = s / d;
            }
        }
        true
    }
}

/// Solve L L^T x = y in place, `l` holding the factor [`BandedSpd::factor`]
/// left.
pub fn solve_factored(l: &BandedSpd, y: &mut [f64]) {
    let (n, b) = (l.n, l.b);
    let w = b + 1;
    let d = &l.data;
    for i in 0..n {
        // y[k] for k = i-b..i against row i's slots (zero before column 0).
        let k0 = i.saturating_sub(b);
        let row = &d[i * w + (k0 + b - i)..i * w + b];
        y[i] = (y[i] - dot(row, &y[k0..i])) / d[i * w + b];
    }
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..(i + b + 1).min(n) {
            s -= d[k * w + (i + b - k)] * y[k];
        }
        y[i] = s / d[i * w + b];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    #[test]
    fn matches_nalgebra_dense_cholesky() {
        let (n, b) = (37, 5);
        let mut band = BandedSpd::zeros(n, b);
        let mut dense = DMatrix::<f64>::zeros(n, n);
        // A = B^T B + I with B banded: SPD and banded with bandwidth b.
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        let mut bm = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in i..(i + b / 2 + 1).min(n) {
                bm[(i, j)] = rnd();
            }
        }
        let a = bm.transpose() * &bm + DMatrix::identity(n, n);
        for i in 0..n {
            for j in 0..=i {
                if i - j <= b {
                    band.add(i, j, a[(i, j)]);
                    dense[(i, j)] = a[(i, j)];
                    dense[(j, i)] = a[(i, j)];
                } else {
                    assert!(a[(i, j)].abs() < 1e-12, "test matrix must be banded");
                }
            }
        }
        let rhs: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        assert!(band.factor(), "SPD");
        let mut x = rhs.clone();
        solve_factored(&band, &mut x);
        let xd = dense.cholesky().unwrap().solve(&DVector::from_vec(rhs));
        for i in 0..n {
            assert!((x[i] - xd[i]).abs() < 1e-10, "{i}: {} vs {}", x[i], xd[i]);
        }
    }

    #[test]
    fn indefinite_is_refused() {
        let mut a = BandedSpd::zeros(2, 1);
        a.add(0, 0, 1.0);
        a.add(1, 0, 2.0);
        a.add(1, 1, 1.0);
        assert!(!a.factor());
    }
}
