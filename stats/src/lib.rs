//! Statistics for Tether's evaluation tables and user study.
//!
//! Everything here is built on `statrs` distributions; this crate only adds the
//! formulas the paper uses (mean with a Student-t 95% CI, Welch's t-test on two
//! independent samples, a paired t-test, the Wilcoxon signed-rank test) and the
//! error handling for degenerate inputs (too few samples, non-finite values).

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal, StudentsT};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum StatsError {
    #[error("need at least {needed} samples, got {got}")]
    TooFewSamples { needed: usize, got: usize },
    #[error("sample {index} is not finite ({value})")]
    NonFinite { index: usize, value: f64 },
    #[error("paired samples differ in length: {a} vs {b}")]
    LengthMismatch { a: usize, b: usize },
    #[error("confidence level must be in (0, 1), got {0}")]
    BadLevel(f64),
}

fn check_finite(xs: &[f64]) -> Result<(), StatsError> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(StatsError::NonFinite {
            index,
            value: xs[index],
        }),
        None => Ok(()),
    }
}

/// Mean, sample standard deviation and a two-sided Student-t confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    /// Sample standard deviation (n − 1 denominator); 0 when n = 1.
    pub sd: f64,
    /// Lower and upper bound of the CI; equal to the mean when n = 1 (no interval).
    pub ci_low: f64,
    pub ci_high: f64,
    pub level: f64,
}

impl Summary {
    pub fn half_width(&self) -> f64 {
        self.ci_high - self.mean
    }
}

/// Mean and sample variance (n − 1).
pub fn mean_var(xs: &[f64]) -> Result<(f64, f64), StatsError> {
    if xs.is_empty() {
        return Err(StatsError::TooFewSamples { needed: 1, got: 0 });
    }
    check_finite(xs)?;
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    Ok((mean, var))
}

/// Two-sided critical value t_{1-(1-level)/2, df}.
pub fn t_critical(level: f64, df: f64) -> Result<f64, StatsError> {
    if !(level > 0.0 && level < 1.0) {
        return Err(StatsError::BadLevel(level));
    }
    let t = StudentsT::new(0.0, 1.0, df).map_err(|_| StatsError::TooFewSamples {
        needed: 2,
        got: df as usize + 1,
    })?;
    Ok(t.inverse_cdf(1.0 - (1.0 - level) / 2.0))
}

/// Mean with a Student-t confidence interval: mean ± t_{df=n−1} · sd/√n.
pub fn summarize(xs: &[f64], level: f64) -> Result<Summary, StatsError> {
    let (mean, var) = mean_var(xs)?;
    let n = xs.len();
    let sd = var.sqrt();
    let (ci_low, ci_high) = if n > 1 {
        let h = t_critical(level, (n - 1) as f64)? * sd / (n as f64).sqrt();
        (mean - h, mean + h)
    } else {
        (mean, mean)
    };
    Ok(Summary {
        n,
        mean,
        sd,
        ci_low,
        ci_high,
        level,
    })
}

/// Mean with a 95% Student-t confidence interval.
pub fn summarize95(xs: &[f64]) -> Result<Summary, StatsError> {
    summarize(xs, 0.95)
}

/// Result of a t-test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TTest {
    pub t: f64,
    pub df: f64,
    /// Two-sided p-value.
    pub p: f64,
}

fn two_sided_p(t: f64, df: f64) -> f64 {
    if t.is_nan() {
        return f64::NAN;
    }
    let dist = StudentsT::new(0.0, 1.0, df).expect("df > 0 checked by callers");
    (2.0 * dist.cdf(-t.abs())).min(1.0)
}

/// Welch's unequal-variance t-test from summary statistics (mean, sample variance, n).
/// This is what the paper's footnote uses ("Welch's t-test on mean and variance").
pub fn welch_from_moments(
    (m1, v1, n1): (f64, f64, usize),
    (m2, v2, n2): (f64, f64, usize),
) -> Result<TTest, StatsError> {
    for (n, _) in [(n1, 0), (n2, 1)] {
        if n < 2 {
            return Err(StatsError::TooFewSamples { needed: 2, got: n });
        }
    }
    let (n1f, n2f) = (n1 as f64, n2 as f64);
    let s1 = v1 / n1f;
    let s2 = v2 / n2f;
    let se2 = s1 + s2;
    if se2 == 0.0 {
        // Both samples constant: no evidence of a difference unless the means differ,
        // in which case the difference is certain. scipy returns nan here; we make the
        // degenerate case explicit instead of propagating nan into a table.
        let p = if m1 == m2 { 1.0 } else { 0.0 };
        return Ok(TTest {
            t: if m1 == m2 { 0.0 } else { f64::INFINITY },
            df: n1f + n2f - 2.0,
            p,
        });
    }
    let t = (m1 - m2) / se2.sqrt();
    // Welch–Satterthwaite degrees of freedom.
    let df = se2 * se2 / (s1 * s1 / (n1f - 1.0) + s2 * s2 / (n2f - 1.0));
    Ok(TTest {
        t,
        df,
        p: two_sided_p(t, df),
    })
}

/// Welch's unequal-variance t-test on two independent samples
/// (scipy.stats.ttest_ind(a, b, equal_var=False)).
pub fn welch_t_test(a: &[f64], b: &[f64]) -> Result<TTest, StatsError> {
    let (m1, v1) = mean_var(a)?;
    let (m2, v2) = mean_var(b)?;
    welch_from_moments((m1, v1, a.len()), (m2, v2, b.len()))
}

/// Recover a sample variance from a reported mean's 95% CI half-width and n
/// (half = t · sd/√n), as needed to re-test a published table.
pub fn variance_from_ci95(half_width: f64, n: usize) -> Result<f64, StatsError> {
    if n < 2 {
        return Err(StatsError::TooFewSamples { needed: 2, got: n });
    }
    let t = t_critical(0.95, (n - 1) as f64)?;
    let sd = half_width / t * (n as f64).sqrt();
    Ok(sd * sd)
}

/// Paired t-test on differences a_i − b_i (scipy.stats.ttest_rel).
pub fn paired_t_test(a: &[f64], b: &[f64]) -> Result<TTest, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let (m, v) = mean_var(&d)?;
    if d.len() < 2 {
        return Err(StatsError::TooFewSamples {
            needed: 2,
            got: d.len(),
        });
    }
    let df = (d.len() - 1) as f64;
    if v == 0.0 {
        let p = if m == 0.0 { 1.0 } else { 0.0 };
        return Ok(TTest {
            t: if m == 0.0 { 0.0 } else { f64::INFINITY },
            df,
            p,
        });
    }
    let t = m / (v / d.len() as f64).sqrt();
    Ok(TTest {
        t,
        df,
        p: two_sided_p(t, df),
    })
}

/// Result of the Wilcoxon signed-rank test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Wilcoxon {
    /// min(W+, W−), as scipy reports it for the two-sided test.
    pub statistic: f64,
    /// Number of non-zero differences used.
    pub n: usize,
    /// Two-sided p-value, normal approximation with tie correction
    /// (scipy.stats.wilcoxon(..., zero_method="wilcox", correction=False, method="approx")).
    pub p: f64,
}

/// Wilcoxon signed-rank test on paired samples; zero differences are dropped
/// ("wilcox" zero method) and ties get average ranks with the variance correction.
pub fn wilcoxon_signed_rank(a: &[f64], b: &[f64]) -> Result<Wilcoxon, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    check_finite(a)?;
    check_finite(b)?;
    let mut d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| x - y)
        .filter(|v| *v != 0.0)
        .collect();
    let n = d.len();
    if n < 1 {
        return Err(StatsError::TooFewSamples { needed: 1, got: 0 });
    }
    d.sort_by(|x, y| x.abs().total_cmp(&y.abs()));
    // Average ranks over ties in |d|.
    let mut ranks = vec![0.0; n];
    let mut tie_term = 0.0;
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && d[j + 1].abs() == d[i].abs() {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for rank in ranks.iter_mut().take(j + 1).skip(i) {
            *rank = r;
        }
        let t = (j - i + 1) as f64;
        tie_term += t * t * t - t;
        i = j + 1;
    }
    let w_plus: f64 = d
        .iter()
        .zip(&ranks)
        .filter(|(v, _)| **v > 0.0)
        .map(|(_, r)| r)
        .sum();
    let w_minus: f64 = d
        .iter()
        .zip(&ranks)
        .filter(|(v, _)| **v < 0.0)
        .map(|(_, r)| r)
        .sum();
    let nf = n as f64;
    let mean = nf * (nf + 1.0) / 4.0;
    let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term / 48.0;
    let statistic = w_plus.min(w_minus);
    let p = if var <= 0.0 {
        1.0
    } else {
        let z = (statistic - mean) / var.sqrt();
        let normal = Normal::standard();
        (2.0 * normal.cdf(-z.abs())).min(1.0)
    };
    Ok(Wilcoxon { statistic, n, p })
}

/// The `q` quantile (0..=1) of an ascending slice, nearest rank (the
/// benchmarks' p50/p99); NaN for an empty slice.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}

/// Percentage change of `value` relative to `baseline` (the paper's Δ column).
pub fn delta_percent(value: f64, baseline: f64) -> f64 {
    if baseline == 0.0 {
        if value == 0.0 { 0.0 } else { f64::NAN }
    } else {
        100.0 * (value - baseline) / baseline
    }
}

/// Root mean squared error between paired vectors (rows of equal dimension).
pub fn rmse(a: &[[f64; 2]], b: &[[f64; 2]]) -> Result<f64, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    if a.is_empty() {
        return Err(StatsError::TooFewSamples { needed: 1, got: 0 });
    }
    let sq: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2))
        .sum();
    Ok((sq / a.len() as f64).sqrt())
}

#[cfg(test)]
mod tests;
