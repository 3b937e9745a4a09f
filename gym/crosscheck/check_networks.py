"""Checks that the cross-check's PyTorch networks are Tether's: loads the
actor of a Tether training run (checkpoint/weights.safetensors) into
td3oe.Actor (common.ScanEncoder and its head, fed the observation pooled by
common.pool_scans) and compares its actions with the run's exported
model.onnx on observations from HospitalEnv (the expert driving).

A difference at float rounding (~1e-6) means pooling, encoder, GRU, head
and output scaling match Tether's, layer for layer; the critics are built
from the same ScanEncoder and Tether's Mlp.

    python gym/crosscheck/check_networks.py --run runs/crosscheck/tether/td3oe/seed1
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from pathlib import Path

import numpy as np
import onnxruntime
import torch

import tether_sim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import PAPER, pool_scans  # noqa: E402
from td3oe import Actor  # noqa: E402


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    """The F32 tensors of a safetensors file (8-byte header length, JSON
    header, then the data), without the safetensors package."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, spec in header.items():
        if name == "__metadata__":
            continue
        if spec["dtype"] != "F32":
            raise ValueError(f"{name}: dtype {spec['dtype']}, expected F32")
        start, end = spec["data_offsets"]
        out[name] = np.frombuffer(data[start:end], "<f4").reshape(spec["shape"]).copy()
    return out


def actor_state_dict(weights: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Tether's actor variables under td3oe.Actor's names and layouts."""
    c1, c2 = PAPER.conv_channels
    head = {"head.l1": "head.0", "head.l2": "head.2", "head.l3": "head.4"}  # nn.Sequential indices
    state = {}
    for name, value in weights.items():
        if not name.startswith("actor."):
            continue
        key = name.removeprefix("actor.")
        for tether, torch_name in head.items():
            key = key.replace(tether, torch_name)
        t = torch.from_numpy(value)
        # Tether's convolutions are linear maps over unfolded windows,
        # weights [c_out, taps * c_in] with the taps outer; Conv1d's are
        # [c_out, c_in, taps].
        if key == "encoder.conv1.weight":
            t = t.reshape(c1, 5, 1).permute(0, 2, 1)
        elif key == "encoder.conv2.weight":
            t = t.reshape(c2, 3, c1).permute(0, 2, 1)
        state[key] = t.contiguous()
    return state


def observations(count: int, seed: int) -> np.ndarray:
    """`count` observations of episodes the expert drives (a_e held per step)."""
    env = tether_sim.HospitalEnv(preset="paper", expert="dwa", shield=False)
    obs, info = env.reset(seed=seed)
    out = [obs]
    episode = seed
    while len(out) < count:
        obs, _, terminated, truncated, info = env.step(info["expert_action"])
        if terminated or truncated:
            episode += 1
            obs, info = env.reset(seed=episode)
        out.append(obs)
    return np.stack(out).astype(np.float32)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a Tether td3 or td3oe run directory (paper preset)")
    p.add_argument("--count", type=int, default=64, help="observations to compare on")
    p.add_argument("--tolerance", type=float, default=1e-4, help="largest accepted |difference|")
    args = p.parse_args(argv)

    actor = Actor(PAPER)
    actor.load_state_dict(actor_state_dict(read_safetensors(args.run / "checkpoint" / "weights.safetensors")))
    obs = observations(args.count, seed=7)
    with torch.no_grad():
        ours = actor(torch.from_numpy(pool_scans(obs))).numpy()
    session = onnxruntime.InferenceSession(str(args.run / "model.onnx"))
    theirs = session.run(None, {session.get_inputs()[0].name: obs})[0]
    diff = float(np.abs(ours - theirs).max())
    print(json.dumps({"run": str(args.run), "observations": len(obs), "max_abs_difference": diff,
                      "tolerance": args.tolerance}))
    if diff > args.tolerance:
        print("the PyTorch actor does not compute Tether's", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
