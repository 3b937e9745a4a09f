//! Reference values come from `stats/reference/make_reference.py` (scipy 1.x), or from
//! the paper's Table I; nothing here is computed by this crate's own formulas.

use super::*;

const A: [f64; 12] = [
    110.0, 98.0, 131.0, 87.0, 120.0, 104.0, 142.0, 95.0, 101.0, 118.0, 99.0, 126.0,
];
const B: [f64; 10] = [
    92.0, 101.0, 88.0, 97.0, 105.0, 90.0, 99.0, 94.0, 110.0, 85.0,
];
const PA: [f64; 12] = [3.0, 4.0, 2.0, 5.0, 4.0, 3.0, 4.0, 5.0, 2.0, 3.0, 4.0, 4.0];
const PB: [f64; 12] = [2.0, 4.0, 3.0, 3.0, 2.0, 2.0, 4.0, 3.0, 1.0, 3.0, 2.0, 5.0];

fn close(a: f64, b: f64, tol: f64) {
    assert!((a - b).abs() <= tol, "{a} vs {b} (tol {tol})");
}

#[test]
fn summary_matches_scipy_t_interval() {
    let s = summarize95(&A).unwrap();
    close(s.mean, 110.91666666666667, 1e-12);
    close(s.sd, 16.544476328058767, 1e-10);
    close(s.ci_low, 100.4048079150588, 1e-8);
    close(s.ci_high, 121.42852541827455, 1e-8);
    assert_eq!(s.n, 12);
}

#[test]
fn welch_matches_scipy_ttest_ind_unequal_var() {
    let w = welch_t_test(&A, &B).unwrap();
    close(w.t, 2.75360356230074, 1e-10);
    close(w.df, 16.279787821472482, 1e-9);
    close(w.p, 0.01396333654131717, 1e-8);
    // Symmetric in its arguments up to the sign of t.
    let w2 = welch_t_test(&B, &A).unwrap();
    close(w2.t, -w.t, 1e-12);
    close(w2.p, w.p, 1e-12);
}

#[test]
fn paired_t_matches_scipy_ttest_rel() {
    let r = paired_t_test(&PA, &PB).unwrap();
    close(r.t, 2.2826577307580465, 1e-10);
    close(r.p, 0.043333321439309326, 1e-8);
}

#[test]
fn wilcoxon_matches_scipy_with_ties_and_zeros() {
    let w = wilcoxon_signed_rank(&PA, &PB).unwrap();
    assert_eq!(w.statistic, 6.0);
    assert_eq!(w.n, 9, "three zero differences are dropped");
    close(w.p, 0.044609718024939606, 1e-8);
}

/// The paper's footnote: p-values from Welch's test on mean and variance. Table I's
/// means and 95% CIs at n = 50 give back its p-values (0.15 for RL+OE, 0.12 for RL).
#[test]
fn paper_table_one_p_values_reproduce() {
    let v_dwa = variance_from_ci95((119.0 - 101.0) / 2.0, 50).unwrap();
    let v_oe = variance_from_ci95((109.0 - 95.0) / 2.0, 50).unwrap();
    let v_rl = variance_from_ci95((138.0 - 109.0) / 2.0, 50).unwrap();
    let oe = welch_from_moments((101.98, v_oe, 50), (110.19, v_dwa, 50)).unwrap();
    let rl = welch_from_moments((123.68, v_rl, 50), (110.19, v_dwa, 50)).unwrap();
    close(oe.p, 0.15127427415251193, 1e-7);
    close(rl.p, 0.11603102810031438, 1e-7);
    assert_eq!(format!("{:.2}", oe.p), "0.15");
    assert_eq!(format!("{:.2}", rl.p), "0.12");
    close(delta_percent(101.98, 110.19), -7.45, 0.01);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    assert_eq!(
        summarize95(&[]).unwrap_err(),
        StatsError::TooFewSamples { needed: 1, got: 0 }
    );
    assert!(matches!(
        summarize95(&[1.0, f64::NAN]),
        Err(StatsError::NonFinite { index: 1, .. })
    ));
    assert!(welch_t_test(&[1.0], &[1.0, 2.0]).is_err());
    assert!(paired_t_test(&[1.0, 2.0], &[1.0]).is_err());
    assert!(summarize(&A, 1.5).is_err());
    let one = summarize95(&[4.0]).unwrap();
    assert_eq!((one.ci_low, one.ci_high), (4.0, 4.0));
}

#[test]
fn constant_samples_are_explicit() {
    let same = welch_t_test(&[1.0, 1.0, 1.0], &[1.0, 1.0]).unwrap();
    assert_eq!(same.p, 1.0);
    let diff = welch_t_test(&[1.0, 1.0, 1.0], &[2.0, 2.0]).unwrap();
    assert_eq!(diff.p, 0.0);
}

#[test]
fn rmse_of_known_vectors() {
    let a = [[1.0, 0.0], [0.0, 0.0]];
    let b = [[0.0, 0.0], [0.0, 1.0]];
    close(rmse(&a, &b).unwrap(), 1.0, 1e-15);
    assert!(rmse(&a, &b[..1]).is_err());
}

#[test]
fn quantiles_are_nearest_rank() {
    let xs = [1.0, 2.0, 3.0, 4.0, 5.0];
    assert_eq!(quantile_sorted(&xs, 0.0), 1.0);
    assert_eq!(quantile_sorted(&xs, 0.5), 3.0);
    assert_eq!(quantile_sorted(&xs, 0.99), 5.0);
    assert_eq!(quantile_sorted(&xs, 0.6), 3.0);
    assert_eq!(quantile_sorted(&xs, 2.0), 5.0, "clamped");
    assert!(quantile_sorted(&[], 0.5).is_nan());
}
