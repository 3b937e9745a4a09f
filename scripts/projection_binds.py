"""How often the trust region's projection binds, per method, in an evaluation.

`sim_worker eval` runs ONNX actors without the trust region (the world knows
no model's eps_max); the server projects every reply onto the ball of radius
eps_max around the expert's command. This reads an evaluation's
signals.jsonl and counts the control steps where the driver's command (the
one it asked for, before the safety layer, when the layer changed it) lies
farther than eps_max from the expert's: the steps where the served command
would differ.

    python3 scripts/projection_binds.py EVAL_DIR [--eps-max 1.0] [--json OUT]
"""

import argparse
import collections
import json
import math
import pathlib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dir", type=pathlib.Path)
    ap.add_argument("--eps-max", type=float, default=1.0)
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    steps = collections.Counter()
    outside = collections.Counter()
    farthest = collections.defaultdict(float)
    total = collections.defaultdict(float)
    with open(args.eval_dir / "signals.jsonl") as f:
        for line in f:
            s = json.loads(line)
            v = s.get("requested_v", s["cmd_v"])
            w = s.get("requested_w", s["cmd_w"])
            d = math.hypot(v - s["expert_v"], w - s["expert_w"])
            m = s["method"]
            steps[m] += 1
            outside[m] += d > args.eps_max
            total[m] += d
            farthest[m] = max(farthest[m], d)
    rows = [
        {
            "method": m,
            "steps": steps[m],
            "outside": outside[m],
            "outside_pct": 100.0 * outside[m] / steps[m],
            "deviation_mean": total[m] / steps[m],
            "deviation_max": farthest[m],
        }
        for m in sorted(steps)
    ]
    print(f"{'method':<24} {'steps':>7} {'> eps_max':>10} {'%':>7} {'mean':>6} {'max':>6}")
    for r in rows:
        print(
            f"{r['method']:<24} {r['steps']:>7} {r['outside']:>10} {r['outside_pct']:>7.2f}"
            f" {r['deviation_mean']:>6.3f} {r['deviation_max']:>6.3f}"
        )
    if args.json:
        args.json.write_text(json.dumps({"eps_max": args.eps_max, "methods": rows}, indent=1))


if __name__ == "__main__":
    main()
