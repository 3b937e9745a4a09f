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
    /// Row i holds entries (i, i-b..=i); entry (i, j) sits at i*(b+1) + (i-j).
    data: Vec<f64>,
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
        i * (self.b + 1) + (i - j)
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
    }

    /// Factor in place into L (lower, same band). None if not positive definite.
    pub fn cholesky(mut self) -> Option<BandedCholesky> {
        let (n, b) = (self.n, self.b);
        let w = b + 1;
        for j in 0..n {
            let k0 = j.saturating_sub(b);
            let mut d = self.data[j * w];
            for k in k0..j {
                let l = self.data[j * w + (j - k)];
                d -= l * l;
            }
            if d.is_nan() || d <= 0.0 || !d.is_finite() {
                return None;
            }
            let d = d.sqrt();
            self.data[j * w] = d;
            for i in j + 1..(j + b + 1).min(n) {
                let k0 = i.saturating_sub(b);
                let mut s = self.data[i * w + (i - j)];
                for k in k0..j {
                    s -= self.data[i * w + (i - k)] * self.data[j * w + (j - k)];
                }
                self.data[i * w + (i - j)] = s / d;
            }
        }
        Some(BandedCholesky { l: self })
    }
}

#[derive(Debug, Clone)]
pub struct BandedCholesky {
    l: BandedSpd,
}

impl BandedCholesky {
    /// Solve A x = rhs.
    pub fn solve(&self, rhs: &[f64]) -> Vec<f64> {
        let (n, b) = (self.l.n, self.l.b);
        let w = b + 1;
        let d = &self.l.data;
        let mut y = rhs.to_vec();
        for i in 0..n {
            let mut s = y[i];
            for k in i.saturating_sub(b)..i {
                s -= d[i * w + (i - k)] * y[k];
            }
            y[i] = s / d[i * w];
        }
        for i in (0..n).rev() {
            let mut s = y[i];
            for k in i + 1..(i + b + 1).min(n) {
                s -= d[k * w + (k - i)] * y[k];
            }
            y[i] = s / d[i * w];
        }
        y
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
        let x = band.cholesky().expect("SPD").solve(&rhs);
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
        assert!(a.cholesky().is_none());
    }
}
