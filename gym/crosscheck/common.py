"""What the cross-check's two Python learners share with each other and with
Tether's `server train`: the paper preset's settings (each with the Rust
source it is read from), the wrappers that make `tether_sim.HospitalEnv`
present the world as Tether's training collector does, the paper networks in
PyTorch, and the per-episode log in the layout of Tether's `episodes.jsonl`.

Nothing here is imported by Tether; `compare.py` does not import it either
(it needs neither torch nor numpy).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

import tether_sim


# ---------------------------------------------------------------------------
# Settings: Tether's paper preset, one field per setting, with its source.
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PaperSettings:
    """`TrainConfig::preset(Preset::Paper)` (learner/src/config.rs), its
    `Td3OeConfig::paper()` (learner/src/agent.rs) and `NetConfig::paper()`
    (learner/src/nets.rs). README.md's table gives each field's source line."""

    # learner/src/config.rs, TrainConfig::preset(Preset::Paper)
    warmup_steps: int = 5000
    warmup_noise: float = 0.1  # std as a fraction of a_max, on the expert's command
    exploration_noise: float = 0.1  # std as a fraction of a_max, on the actor's action
    buffer: int = 200_000
    # learner/src/agent.rs, Td3OeConfig::paper()
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    batch: int = 256
    gamma: float = 0.95
    tau: float = 0.005
    policy_noise: float = 0.2  # target smoothing std, fraction of a_max
    noise_clip: float = 0.5  # its clip, fraction of a_max
    policy_delay: int = 2
    alpha: float = 2.5
    eps_max: float = 1.0
    g_max: float = 10.0
    beta_gp: float = 1e-2
    grad_clip: float = 10.0  # global gradient-norm clip of each optimiser (learner/src/adam.rs)
    imitation: str = "mean_squared_error"  # F.mse_loss(pi, a_e): kappa = 1/d
    penalty_on: str = "q1"  # the hinge penalty caps ||grad_a Q1|| only
    # learner/src/nets.rs, NetConfig::paper() (sizes from NetConfig::tether_v1())
    beams: int = 720
    history: int = 4
    max_range: float = 3.5
    sectors: int = 36
    conv_channels: tuple[int, int] = (8, 16)
    scan_features: int = 64
    gru_hidden: int = 32
    embed: int = 16
    hidden: tuple[int, int] = (128, 128)
    # NetConfig::paper(): command_box = Symmetric(2.0); TrainConfig::net_for
    # (learner/src/method.rs) makes td3/td3oe's actor box [-2, 2] x [-2, 2].
    max_action: float = 2.0

    @property
    def kappa(self) -> float:
        """Per-sample weight of ||pi - a_e||^2 (learner/src/td3oe.rs, Imitation::kappa)."""
        return 0.5 if self.imitation == "mean_squared_error" else 1.0

    @property
    def lambda0(self) -> float:
        """Cap on lambda for the certified radius eps_max: 2 kappa eps_max / g_max
        (learner/src/td3oe.rs, lambda0; Eq. 12 with kappa = 1)."""
        return 2.0 * self.kappa * self.eps_max / self.g_max

    @property
    def pooled_dim(self) -> int:
        """What the replay buffer stores: sectors of every scan, then 5 scalars."""
        return self.history * self.sectors + 5


PAPER = PaperSettings()

# sim_worker/src/collector.rs: training episode k of a run with seed s is the
# episode seed TRAIN_SEED_BASE + s * EPISODES_PER_SEED + k.
TRAIN_SEED_BASE = 1_000_000
EPISODES_PER_SEED = 100_000


# ---------------------------------------------------------------------------
# The environment as Tether's collector presents it.
# ---------------------------------------------------------------------------


class TrainingEpisodes(gym.Wrapper):
    """Starts the episodes Tether's collector starts for a run's seed, in its
    order, and keeps a_e for the current state at hand.

    - `reset()` ignores any seed it is given (SB3 passes its own) and starts
      training episode k = 0, 1, 2, ... of run seed s: episode seed
      1e6 + s * 1e5 + k. An episode the simulator cannot place (reset raises
      ValueError) is skipped and its k used up, as the collector does.
    - `expert_action_now`: a_e in the state the last observation shows (from
      reset's or step's info), which the warm-up acts on and TD3+OE stores.
    - A step the simulator refuses (RuntimeError from the world) ends the
      episode, as the collector does; here it is reported as a truncation with
      outcome "sim_error" (the collector drops that transition instead).
    """

    def __init__(self, env: gym.Env, run_seed: int):
        super().__init__(env)
        self.run_seed = run_seed
        self.next_episode = 0
        self.expert_action_now = np.zeros(2, dtype=np.float32)
        self._last_obs: Optional[np.ndarray] = None

    def reset(self, *, seed=None, options=None):
        while True:
            k = self.next_episode
            self.next_episode += 1
            episode_seed = TRAIN_SEED_BASE + self.run_seed * EPISODES_PER_SEED + k
            try:
                obs, info = self.env.reset(seed=episode_seed, options=options)
            except ValueError as e:
                warnings.warn(f"training episode {episode_seed} cannot start ({e}); skipped")
                continue
            info = dict(info, episode_index=k, episode_seed=episode_seed)
            self.expert_action_now = np.asarray(info["expert_action"], dtype=np.float32)
            self._last_obs = obs
            return obs, info

    def step(self, action):
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        except RuntimeError as e:
            warnings.warn(f"the simulator refused a step ({e}); the episode ends")
            return self._last_obs, 0.0, False, True, {"outcome": "sim_error", "collision": False,
                                                      "expert_action": self.expert_action_now}
        self.expert_action_now = np.asarray(info["expert_action"], dtype=np.float32)
        self._last_obs = obs
        return obs, reward, terminated, truncated, info


class EpisodeLog(gym.Wrapper):
    """Appends one line per finished episode to a JSONL file, in the fields of
    Tether's `episodes.jsonl` (learner/src/run.rs, EpisodeLine): episode, seed,
    env_step (the run's step count at the episode's end), outcome, steps,
    episode_return (undiscounted), collisions; plus `success` (outcome ==
    "reached_goal") and the wall time since the log opened."""

    def __init__(self, env: gym.Env, path: Path):
        super().__init__(env)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "w", encoding="utf-8")
        self.env_step = 0
        self.episodes = 0
        self._t0 = time.monotonic()
        self._start_episode({})

    def _start_episode(self, info: dict) -> None:
        self._return, self._steps, self._collisions = 0.0, 0, 0
        self._episode_index = info.get("episode_index")
        self._episode_seed = info.get("episode_seed")

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._start_episode(info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.env_step += 1
        self._steps += 1
        self._return += float(reward)
        self._collisions += int(bool(info.get("collision", False)))
        if terminated or truncated:
            outcome = info.get("outcome", "unknown")
            line = {
                "episode": self._episode_index,
                "seed": self._episode_seed,
                "env_step": self.env_step,
                "outcome": outcome,
                "success": outcome == "reached_goal",
                "steps": self._steps,
                "episode_return": self._return,
                "collisions": self._collisions,
                "wall_s": round(time.monotonic() - self._t0, 3),
            }
            self._file.write(json.dumps(line) + "\n")
            self._file.flush()
            self.episodes += 1
        return obs, reward, terminated, truncated, info

    def close(self):
        self._file.close()
        super().close()


def pool_scans(obs: np.ndarray, s: PaperSettings = PAPER) -> np.ndarray:
    """learner/src/nets.rs `pool_observation`: each scan min-pooled into
    `sectors` sectors and scaled by 1/max_range, then v, w, sin, cos, distance
    unchanged. [..., H*beams + 5] -> [..., H*sectors + 5], float32."""
    n = s.history * s.beams
    scans = obs[..., :n].reshape(obs.shape[:-1] + (s.history * s.sectors, s.beams // s.sectors))
    pooled = scans.min(axis=-1) * np.float32(1.0 / s.max_range)
    return np.concatenate([pooled, obs[..., n : n + 5]], axis=-1).astype(np.float32)


class PooledObservation(gym.ObservationWrapper):
    """The observation min-pooled as Tether's encoder does it first
    (parameter-free, so pooling here rather than inside the network is the
    same function); Tether's replay buffer stores the pooled form too."""

    def __init__(self, env: gym.Env, s: PaperSettings = PAPER):
        super().__init__(env)
        self.settings = s
        full = env.observation_space
        n = s.history * s.beams
        low = np.concatenate([np.zeros(s.history * s.sectors, np.float32), full.low[n : n + 5]])
        high = np.concatenate([np.ones(s.history * s.sectors, np.float32), full.high[n : n + 5]])
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)

    def observation(self, observation):
        return pool_scans(np.asarray(observation, dtype=np.float32), self.settings)


class CommandBox(gym.ActionWrapper):
    """Declares the actor's box of Tether's paper preset, [-2, 2] x [-2, 2]
    (`NetConfig::paper()`'s Symmetric(2.0) command box), so that a_max and
    every noise measured in it are Tether's. The action is passed on as it is:
    the world clamps it into the robot's velocity box ([-0.2, 1] x [-1.5, 1.5]),
    as Tether's collector does with `robot.clamp`."""

    def __init__(self, env: gym.Env, max_action: float = PAPER.max_action):
        super().__init__(env)
        self.action_space = spaces.Box(-max_action, max_action, shape=(2,), dtype=np.float32)

    def action(self, action):
        return np.asarray(action, dtype=np.float64)


def make_env(run_seed: int, expert: str, episode_log: Path, s: PaperSettings = PAPER) -> gym.Env:
    """HospitalEnv as `server train` trains in it: the paper world and expert,
    no safety layer (`TrainConfig::preset(Paper).shield` is None, while
    HospitalEnv's default is on), the run's training episodes, pooled
    observations, the paper actor's box, and the episode log."""
    env = tether_sim.HospitalEnv(preset="paper", expert=expert, shield=False)
    env = TrainingEpisodes(env, run_seed)
    env = EpisodeLog(env, episode_log)
    env = PooledObservation(env, s)
    env = CommandBox(env, s.max_action)
    return env


# ---------------------------------------------------------------------------
# The paper networks (learner/src/nets.rs) in PyTorch.
# ---------------------------------------------------------------------------


class ScanEncoder(nn.Module):
    """Tether's `Encoder` on a pooled observation [B, H*S + 5] -> [B, G + 2E]:
    per scan conv1 (kernel 5, stride 2) and conv2 (kernel 3, stride 2) with
    ReLUs, a linear projection with ReLU, a GRU over the H scans (oldest
    first, h_0 = 0) whose last state is h_t; ReLU embeddings of (v, w) and of
    (sin, cos, distance); features = [h_t, v-embedding, waypoint-embedding]."""

    def __init__(self, s: PaperSettings = PAPER):
        super().__init__()
        self.s = s
        c1, c2 = s.conv_channels
        l1 = (s.sectors - 5) // 2 + 1
        self.l2 = (l1 - 3) // 2 + 1
        self.conv1 = nn.Conv1d(1, c1, kernel_size=5, stride=2)
        self.conv2 = nn.Conv1d(c1, c2, kernel_size=3, stride=2)
        self.proj = nn.Linear(c2 * self.l2, s.scan_features)
        self.gru = nn.GRU(s.scan_features, s.gru_hidden, batch_first=True)
        self.vel = nn.Linear(2, s.embed)
        self.wp = nn.Linear(3, s.embed)
        self.features_dim = s.gru_hidden + 2 * s.embed
        # Tether's `seeded_init` (learner/src/agent.rs) draws every tensor from
        # U(+-1/sqrt(fan_in)), a bias with its weight's fan-in. PyTorch's
        # defaults already do that for Conv1d and Linear; its GRU uses
        # 1/sqrt(hidden) for all four, so the input-side pair is redrawn.
        with torch.no_grad():
            bound_ih = 1.0 / math.sqrt(s.scan_features)
            self.gru.weight_ih_l0.uniform_(-bound_ih, bound_ih)
            self.gru.bias_ih_l0.uniform_(-bound_ih, bound_ih)
            bound_hh = 1.0 / math.sqrt(s.gru_hidden)
            self.gru.weight_hh_l0.uniform_(-bound_hh, bound_hh)
            self.gru.bias_hh_l0.uniform_(-bound_hh, bound_hh)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        s = self.s
        b = pooled.shape[0]
        n = s.history * s.sectors
        x = pooled[:, :n].reshape(b * s.history, 1, s.sectors)
        x = torch.relu(self.conv2(torch.relu(self.conv1(x))))  # [B*H, c2, L2]
        # Tether flattens position-major (positions outer, channels inner).
        x = x.transpose(1, 2).reshape(b * s.history, -1)
        x = torch.relu(self.proj(x)).reshape(b, s.history, s.scan_features)
        _, h = self.gru(x)  # h [1, B, G]
        v = torch.relu(self.vel(pooled[:, n : n + 2]))
        w = torch.relu(self.wp(pooled[:, n + 2 : n + 5]))
        return torch.cat([h[0], v, w], dim=1)


def mlp(inputs: int, hidden: tuple[int, int], outputs: int) -> nn.Sequential:
    """Tether's `Mlp`: two ReLU layers and a linear output."""
    return nn.Sequential(
        nn.Linear(inputs, hidden[0]),
        nn.ReLU(),
        nn.Linear(hidden[0], hidden[1]),
        nn.ReLU(),
        nn.Linear(hidden[1], outputs),
    )


# ---------------------------------------------------------------------------
# Run bookkeeping.
# ---------------------------------------------------------------------------


def write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(value, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def manifest(learner: str, method: str, args: Any, settings: PaperSettings) -> dict:
    """run.json of a Python run: what ran, with which settings and versions."""
    versions = {"python": sys.version.split()[0], "torch": torch.__version__,
                "numpy": np.__version__, "gymnasium": gym.__version__}
    try:
        import stable_baselines3

        versions["stable_baselines3"] = stable_baselines3.__version__
    except ImportError:
        pass
    return {
        "learner": learner,
        "method": method,
        "args": vars(args),
        "settings": asdict(settings),
        "lambda0": settings.lambda0,
        "versions": versions,
        "machine": platform.platform(),
        "torch_threads": torch.get_num_threads(),
        "created_unix": time.time(),
    }


def run_arguments(description: str, out_help: str) -> argparse.ArgumentParser:
    """The arguments both Python learners take: run seed, budget, run
    directory, expert, warm-up and torch threads."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=1, help="run seed (training episodes, networks, noise)")
    p.add_argument("--steps", type=int, default=20_000, help="environment steps")
    p.add_argument("--out", type=Path, required=True, help=out_help)
    p.add_argument("--expert", default="dwa", choices=["dwa", "teb"], help="the online expert")
    p.add_argument("--warmup-steps", type=int, default=PAPER.warmup_steps,
                   help="noisy-expert steps before the actor acts and updates start")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (1: on 2 shared cores more threads were slower, README.md)")
    return p
