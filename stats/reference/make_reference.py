"""Reference values for stats/src/tests.rs, computed independently with scipy.

Run: python3 -m venv /tmp/v && /tmp/v/bin/pip install scipy && /tmp/v/bin/python stats/reference/make_reference.py
The printed numbers are pasted into stats/src/tests.rs.
"""
import numpy as np
from scipy import stats

a = [110.0, 98.0, 131.0, 87.0, 120.0, 104.0, 142.0, 95.0, 101.0, 118.0, 99.0, 126.0]
b = [92.0, 101.0, 88.0, 97.0, 105.0, 90.0, 99.0, 94.0, 110.0, 85.0]
print("mean_a", repr(float(np.mean(a))))
print("sd_a", repr(float(np.std(a, ddof=1))))
lo, hi = stats.t.interval(0.95, len(a) - 1, loc=np.mean(a), scale=stats.sem(a))
print("ci_a", repr(float(lo)), repr(float(hi)))
w = stats.ttest_ind(a, b, equal_var=False)
print("welch_t", repr(float(w.statistic)), "p", repr(float(w.pvalue)), "df", repr(float(w.df)))
pa = [3.0, 4.0, 2.0, 5.0, 4.0, 3.0, 4.0, 5.0, 2.0, 3.0, 4.0, 4.0]
pb = [2.0, 4.0, 3.0, 3.0, 2.0, 2.0, 4.0, 3.0, 1.0, 3.0, 2.0, 5.0]
r = stats.ttest_rel(pa, pb)
print("paired_t", repr(float(r.statistic)), "p", repr(float(r.pvalue)))
x = stats.wilcoxon(pa, pb, zero_method="wilcox", correction=False, method="approx")
print("wilcoxon", repr(float(x.statistic)), "p", repr(float(x.pvalue)))
# The paper's Table I (DWA block), n = 50: mean and 95% CI -> variance -> Welch p.
def var_from_ci(lo, hi, n=50):
    half = (hi - lo) / 2
    t = stats.t.ppf(0.975, n - 1)
    return (half / t * np.sqrt(n)) ** 2
for name, m, lo, hi in [("rl_oe_steps", 101.98, 95, 109), ("rl_steps", 123.68, 109, 138)]:
    v0 = var_from_ci(101, 119)
    v1 = var_from_ci(lo, hi)
    res = stats.ttest_ind_from_stats(m, np.sqrt(v1), 50, 110.19, np.sqrt(v0), 50, equal_var=False)
    print(name, "p", repr(float(res.pvalue)))
