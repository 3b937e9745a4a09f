"""Steps per second from Python: one HospitalEnv, and n worlds stepped by
HospitalVectorEnv (Rust threads) beside Gymnasium's SyncVectorEnv of the same
HospitalEnvs, on seeded episodes, each world holding the expert's a_e for the
step as `sim_worker bench` does (and with random actions, and the expert
driving at 20 Hz). Print the figures beside `sim_worker bench`'s (same world,
same machine, same run) with:

    bash gym/bench.sh          # builds the release wheel and sim_worker, runs both

or, with a wheel installed: .venv/bin/python gym/bench.py --steps 2000 --n 2
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np

from tether_sim import HospitalEnv, HospitalVectorEnv


def single(steps: int, policy: str, shield: bool) -> float:
    """`policy`: "expert" (a_e held for the step, as `sim_worker bench`'s
    control steps drive), "random" (uniform in the box) or "drive" (the
    expert at 20 Hz, `step_expert`)."""
    env = HospitalEnv(seed=1, shield=shield)
    rng = np.random.default_rng(0)
    _, info = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        if policy == "drive":
            r = env.step_expert()
        elif policy == "random":
            r = env.step(rng.uniform([-0.2, -1.5], [1.0, 1.5]))
        else:
            r = env.step(info["expert_action"])
        info = r[4]
        if r[2] or r[3]:
            _, info = env.reset()
    return steps / (time.perf_counter() - t0)


def vector(env, steps: int) -> float:
    """Env steps per second, each world holding its a_e."""
    _, info = env.reset(seed=1)
    t0 = time.perf_counter()
    for _ in range(steps):
        info = env.step(info["expert_action"])[4]
    return env.num_envs * steps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--n", type=int, default=2)
    a = p.parse_args()
    n = a.n
    rows = [
        ("HospitalEnv.step(a_e) (as sim_worker bench's control steps)", single(a.steps, "expert", False)),
        ("HospitalEnv.step(a_e), the safety layer on", single(a.steps, "expert", True)),
        ("HospitalEnv.step(random action) (short episodes: resets)", single(a.steps, "random", False)),
        ("HospitalEnv.step_expert() (DWA at 20 Hz, and a_e)", single(a.steps, "drive", False)),
        (f"HospitalVectorEnv({n}).step(a_e), env steps/s", vector(HospitalVectorEnv(n, shield=False), a.steps // n)),
        (
            f"SyncVectorEnv of {n} HospitalEnv, step(a_e), env steps/s",
            vector(gym.vector.SyncVectorEnv([lambda: HospitalEnv(shield=False)] * n), a.steps // n),
        ),
    ]
    for name, rate in rows:
        print(f"{rate:9.1f} steps/s  {name}")
    print(json.dumps({name: round(rate, 1) for name, rate in rows}))


if __name__ == "__main__":
    main()
