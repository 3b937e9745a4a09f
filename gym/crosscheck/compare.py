"""The cross-check's learning curves as markdown tables.

Reads every ROOT/LEARNER/METHOD/seedN/episodes.jsonl (LEARNER: tether, sb3,
python; METHOD: td3, td3oe), each line one finished training episode with
`env_step` (the run's step count at its end), `outcome` and
`episode_return` (Tether's run directories write these, learner/src/run.rs
`EpisodeLine`; the Python learners write the same fields). Prints:

- per method, the learners' curves side by side;
- one table per (method, learner): per bin of `--bin` environment steps
  (an episode belongs to the bin its last step is in), the episodes that
  ended there (over all seeds), and over the seeds the mean and 95%
  t-interval of each seed's mean return and of its success rate (the share
  of its episodes in the bin with outcome "reached_goal");
- per method, the final bin of each other learner against Tether's: the
  difference of the seed means, its 95% Welch interval and Welch's t-test
  p-value (two-sided).

Only the standard library: Student's t distribution is computed here from
the regularised incomplete beta function (continued fraction), since scipy
is not assumed; `--self-test` checks it against tabulated values.

    python gym/crosscheck/compare.py --root runs/crosscheck [--bin 2000] [--steps 20000]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Optional

LEARNERS = {
    "tether": "Tether (`server train`)",
    "sb3": "Stable-Baselines3 (sb3_td3.py)",
    "python": "plain PyTorch (td3oe.py)",
}
METHODS = {"td3": "TD3 (the paper's RL baseline)", "td3oe": "TD3+OE"}
# The reference every other learner of a method is held against.
REFERENCE = "tether"


# ---------------------------------------------------------------------------
# Student's t, from the regularised incomplete beta function.
# ---------------------------------------------------------------------------


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz's method)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                   -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            step = d * c
            h *= step
        if abs(step - 1.0) < eps:
            break
    return h


def incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b), the regularised incomplete beta function."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    # The fraction converges fast on this side of the mean; use symmetry on the other.
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with df degrees of freedom."""
    return incomplete_beta(df / 2.0, 0.5, df / (df + t * t))


def t_quantile(q: float, df: float) -> float:
    """The q-quantile (q > 0.5) of Student's t, by bisection on the CDF."""
    target = 2.0 * (1.0 - q)  # the two-sided tail mass beyond the quantile
    lo, hi = 0.0, 1.0
    while t_two_sided_p(hi, df) > target:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_two_sided_p(mid, df) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def mean_interval(values: list[float]) -> tuple[float, Optional[float]]:
    """Mean and the half-width of its 95% t-interval (None for one value)."""
    m = statistics.fmean(values)
    if len(values) < 2:
        return m, None
    se = statistics.stdev(values) / math.sqrt(len(values))
    return m, t_quantile(0.975, len(values) - 1) * se


def welch(a: list[float], b: list[float]) -> Optional[dict]:
    """Welch's t-test of mean(b) - mean(a): difference, 95% interval
    half-width, t, Welch-Satterthwaite df, two-sided p. None when either
    side has fewer than two values or neither has any spread."""
    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    diff = statistics.fmean(b) - statistics.fmean(a)
    se2 = va + vb
    if se2 == 0.0:
        return None
    df = se2 ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    t = diff / math.sqrt(se2)
    return {"diff": diff, "half_width": t_quantile(0.975, df) * math.sqrt(se2),
            "t": t, "df": df, "p": t_two_sided_p(t, df)}


def self_test() -> None:
    """t quantiles and p-values against printed tables."""
    for q, df, expected in [(0.975, 2, 4.302653), (0.975, 1, 12.706205), (0.975, 10, 2.228139),
                            (0.975, 30, 2.042272), (0.95, 4, 2.131847)]:
        got = t_quantile(q, df)
        assert abs(got - expected) < 1e-5, (q, df, got, expected)
    for t, df, expected in [(2.0, 10, 0.073388), (1.0, 3, 0.390901), (2.776445, 4, 0.05), (1.812461, 10, 0.10)]:
        got = t_two_sided_p(t, df)
        assert abs(got - expected) < 2e-4, (t, df, got, expected)
    print("compare.py self-test: t quantiles and p-values match the tables")


# ---------------------------------------------------------------------------
# Runs and curves.
# ---------------------------------------------------------------------------


def read_runs(root: Path) -> dict[tuple[str, str], dict[int, list[dict]]]:
    """(learner, method) -> seed -> its episodes, from ROOT/L/M/seedN/episodes.jsonl."""
    runs: dict[tuple[str, str], dict[int, list[dict]]] = {}
    for path in sorted(root.glob("*/*/seed*/episodes.jsonl")):
        learner, method, seed_dir = path.parts[-4], path.parts[-3], path.parts[-2]
        try:
            seed = int(seed_dir.removeprefix("seed"))
        except ValueError:
            continue
        episodes = []
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    e = json.loads(line)
                    e["success"] = e.get("success", e["outcome"] == "reached_goal")
                    episodes.append(e)
        runs.setdefault((learner, method), {})[seed] = episodes
    return runs


def per_seed_bins(episodes: list[dict], bin_steps: int, bins: int) -> list[Optional[tuple[float, float, int]]]:
    """Per bin: (mean return, success rate, episodes) of one run, None if no
    episode ended in the bin."""
    grouped: list[list[dict]] = [[] for _ in range(bins)]
    for e in episodes:
        k = (int(e["env_step"]) - 1) // bin_steps
        if 0 <= k < bins:
            grouped[k].append(e)
    return [
        (statistics.fmean(e["episode_return"] for e in g),
         sum(e["success"] for e in g) / len(g), len(g)) if g else None
        for g in grouped
    ]


def curve(seeds: dict[int, list[dict]], bin_steps: int, bins: int) -> list[dict]:
    """Per bin over the seeds: the seed values of return and success, and episode count."""
    per_seed = {s: per_seed_bins(eps, bin_steps, bins) for s, eps in seeds.items()}
    rows = []
    for k in range(bins):
        present = [v[k] for v in per_seed.values() if v[k] is not None]
        rows.append({
            "returns": [p[0] for p in present],
            "successes": [p[1] for p in present],
            "episodes": sum(p[2] for p in present),
        })
    return rows


def fmt_interval(values: list[float], scale: float = 1.0, digits: int = 1) -> str:
    if not values:
        return "–"
    m, h = mean_interval([v * scale for v in values])
    if h is None:
        return f"{m:.{digits}f} (n=1)"
    return f"{m:.{digits}f} [{m - h:.{digits}f}, {m + h:.{digits}f}]"


def phase(k: int, bin_steps: int, warmup: int) -> str:
    start, end = k * bin_steps, (k + 1) * bin_steps
    if end <= warmup:
        return "warm-up"
    if start < warmup:
        return "warm-up / learning"
    return "learning"


def bin_label(k: int, bin_steps: int) -> str:
    return f"{k * bin_steps}–{(k + 1) * bin_steps}"


def report(root: Path, bin_steps: int, steps: Optional[int], warmup: int) -> str:
    runs = read_runs(root)
    if not runs:
        raise SystemExit(f"no ROOT/LEARNER/METHOD/seedN/episodes.jsonl under {root}")
    if steps is None:
        steps = max(int(e["env_step"]) for seeds in runs.values() for eps in seeds.values() for e in eps)
    bins = max(1, math.ceil(steps / bin_steps))
    curves = {key: curve(seeds, bin_steps, bins) for key, seeds in runs.items()}
    out: list[str] = [
        f"# Cross-check learning curves ({root})",
        "",
        f"Bins of {bin_steps} environment steps; an episode counts in the bin of its last step. "
        "Each cell: the mean over seeds of each seed's mean, and the 95% t-interval "
        f"over seeds in brackets. Steps below {warmup} are the noisy-expert warm-up.",
        "",
    ]
    methods = sorted({m for _, m in runs}, key=lambda m: list(METHODS).index(m) if m in METHODS else 99)
    for method in methods:
        learners = sorted((l for l, m in runs if m == method),
                          key=lambda l: list(LEARNERS).index(l) if l in LEARNERS else 99)
        out += [f"## {METHODS.get(method, method)}: side by side", ""]
        header = ["steps"]
        for l in learners:
            header += [f"{LEARNERS.get(l, l)}: return", f"{LEARNERS.get(l, l)}: success %"]
        out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for k in range(bins):
            cells = [bin_label(k, bin_steps)]
            for l in learners:
                row = curves[(l, method)][k]
                cells += [fmt_interval(row["returns"]), fmt_interval(row["successes"], 100.0, 0)]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        for learner in learners:
            seeds = sorted(runs[(learner, method)])
            out += [f"### {METHODS.get(method, method)}, {LEARNERS.get(learner, learner)} "
                    f"(seeds {', '.join(map(str, seeds))})", "",
                    "| steps | phase | episodes | seeds | return | success % |", "|---|---|---|---|---|---|"]
            for k, row in enumerate(curves[(learner, method)]):
                out.append(f"| {bin_label(k, bin_steps)} | {phase(k, bin_steps, warmup)} | {row['episodes']} | "
                           f"{len(row['returns'])} | {fmt_interval(row['returns'])} | "
                           f"{fmt_interval(row['successes'], 100.0, 0)} |")
            out.append("")
        if REFERENCE in learners:
            out += [f"### {METHODS.get(method, method)}: final bin ({bin_label(bins - 1, bin_steps)}) against Tether", "",
                    "| learner | measure | Tether | learner | learner − Tether [95% Welch] | t | df | p (Welch) |",
                    "|---|---|---|---|---|---|---|---|"]
            ref = curves[(REFERENCE, method)][bins - 1]
            for learner in learners:
                if learner == REFERENCE:
                    continue
                row = curves[(learner, method)][bins - 1]
                for name, key, scale, digits in (("return", "returns", 1.0, 1), ("success %", "successes", 100.0, 0)):
                    a = [v * scale for v in ref[key]]
                    b = [v * scale for v in row[key]]
                    w = welch(a, b)
                    if w is None:
                        test = ["n/a (fewer than 2 seeds a side, or no spread)", "–", "–", "–"]
                    else:
                        d, h = w["diff"], w["half_width"]
                        test = [f"{d:.{digits}f} [{d - h:.{digits}f}, {d + h:.{digits}f}]",
                                f"{w['t']:.2f}", f"{w['df']:.1f}", f"{w['p']:.3f}"]
                    out.append("| " + " | ".join([LEARNERS.get(learner, learner), name,
                                                  fmt_interval(a, 1.0, digits), fmt_interval(b, 1.0, digits)] + test) + " |")
            out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("runs/crosscheck"), help="the experiment's directory")
    p.add_argument("--bin", type=int, default=2000, help="environment steps per bin")
    p.add_argument("--steps", type=int, default=None, help="the runs' budget (default: the last episode's step)")
    p.add_argument("--warmup", type=int, default=5000, help="warm-up steps, to mark the bins")
    p.add_argument("--self-test", action="store_true", help="check the t distribution and exit")
    args = p.parse_args(argv)
    if args.self_test:
        self_test()
        return 0
    print(report(args.root, args.bin, args.steps, args.warmup))
    return 0


if __name__ == "__main__":
    sys.exit(main())
