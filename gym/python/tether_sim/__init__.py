"""Tether's hospital world as a Gymnasium environment.

The world, its experts (DWA and TEB under move_base), the paper's reward and
terminations are Tether's own Rust simulator (``sim_worker``), reached through
``tether_sim._core``; this module only translates to Gymnasium's terms:

- ``HospitalEnv(preset="paper", expert="dwa", seed=None, config=None,
  map=None, shield=True, render_mode=None)``: one world. The observation is
  ``protocol::observation``'s layout (``OBSERVATION_LAYOUT``), float32; the
  action is (v, w) in the robot's velocity box (the paper's: v in [-0.2, 1.0]
  m/s, w in [-1.5, 1.5] rad/s), held for one control period (0.5 s), clamped
  into the box as the simulator clamps every command. ``terminated`` is the
  goal reached or the episode aborted; ``truncated`` the step cap (800 steps).
- ``info`` carries a_e for the next step (``expert_action``, ``expert_valid``:
  the expert's command in the new state, as Algorithm 1 uses it), the
  outcome, the distances (``min_range``, ``true_min_range``, ``clearance``),
  the contacts that began (kind, at fault, speeds, where), the command the
  base executed and the one asked for (they differ when the safety layer
  acted), and the paper's per-step metrics (``proximity``, ``stuck``,
  ``squared_deviation`` from a_e).
- ``reset(seed=S)`` starts the episode ``sim_worker eval --seed S`` starts;
  without a seed the episode seed is drawn from the environment's
  ``np_random``.
- ``step_expert()`` lets the expert drive the period as move_base runs it (its
  controller at 20 Hz, its recoveries): the rollout ``sim_worker eval
  --planner E`` makes. ``expert_action(planner=None)`` is a planner's command
  in the current state, for any planner.
- ``HospitalVectorEnv(num_envs, ...)``: the same worlds stepped together on
  Rust threads with the GIL released, autoresetting as Gymnasium's
  ``SyncVectorEnv`` does (next step), with the same episode seeds: the
  two give the same rollouts.

The safety layer (``shield=True``, as ``sim_worker eval`` and the server run
by default) stands between every command and the base.
"""

from __future__ import annotations

import json
import os
from typing import Any, Optional, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _core

__all__ = ["HospitalEnv", "HospitalVectorEnv", "OBSERVATION_LAYOUT", "ENV_ID"]

# gymnasium.make(ENV_ID, expert="teb", ...): the environment truncates at its
# own step cap, so no TimeLimit is added.
ENV_ID = "tether_sim/Hospital-v0"

OBSERVATION_LAYOUT: str = _core.OBSERVATION_LAYOUT

# Episode seeds drawn from np_random lie in [0, 2**63).
_SEED_HIGH = 2**63 - 1


def _config_args(config: Any) -> tuple[Optional[str], Optional[str]]:
    """(TOML text, JSON text) for the simulator from a config argument: None,
    a dict (JSON, merged over the preset), or the path of a TOML file."""
    if config is None:
        return None, None
    if isinstance(config, dict):
        try:
            return None, json.dumps(config, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"the configuration is not a table of TOML values: {e}") from e
    if isinstance(config, (str, os.PathLike)):
        path = os.fspath(config)
        with open(path, encoding="utf-8") as f:
            return f.read(), None
    raise TypeError(
        f"config must be a dict or the path of a TOML file, not {type(config).__name__}"
    )


def _array(buf: bytearray) -> np.ndarray:
    return np.frombuffer(buf, dtype="<f4")


def _checked_action(action: Any, shape: tuple[int, ...] = (2,)) -> np.ndarray:
    """The action as float64, or the exception naming what is wrong with it."""
    a = np.asarray(action)
    if a.dtype == np.bool_ or not (
        np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
    ):
        raise TypeError(f"the action must be a float array (v, w), not of dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"the action must have shape {shape} (v, w), not {a.shape}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"the action must be finite, got {a.tolist()}")
    return a


def _info(raw: dict) -> dict:
    info = dict(raw)
    info["expert_action"] = np.asarray(raw["expert_action"], dtype=np.float32)
    if "command" in raw:
        info["command"] = np.asarray(raw["command"], dtype=np.float32)
        info["requested"] = np.asarray(raw["requested"], dtype=np.float32)
    return info


def _spaces(sim) -> tuple[spaces.Box, spaces.Box]:
    low, high, (vl, wl), (vh, wh) = sim.spaces()
    obs = spaces.Box(low=_array(low).copy(), high=_array(high).copy(), dtype=np.float32)
    act = spaces.Box(
        low=np.array([vl, wl], dtype=np.float32),
        high=np.array([vh, wh], dtype=np.float32),
        dtype=np.float32,
    )
    return obs, act


class HospitalEnv(gym.Env):
    """One world of Tether's hospital (see the module's doc)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        preset: str = "paper",
        expert: str = "dwa",
        seed: Optional[int] = None,
        config: Any = None,
        map: Optional[str] = None,
        shield: bool = True,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}: the modes are {self.metadata['render_modes']}"
            )
        toml_text, json_text = _config_args(config)
        self._sim = _core.Sim(
            preset, expert, toml_text, json_text, None if map is None else os.fspath(map), shield
        )
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self._sim)
        self.metadata = dict(self.metadata, render_fps=round(1.0 / self._sim.control_period()))
        self.preset, self.expert = preset, expert
        self.max_steps = self._sim.max_steps()
        self._first_seed = seed

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[dict] = None
    ) -> tuple[np.ndarray, dict]:
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        episode_seed = seed if seed is not None else int(self.np_random.integers(_SEED_HIGH))
        if episode_seed < 0:
            raise ValueError(f"the seed must be >= 0, got {episode_seed}")
        obs, info = self._sim.reset(episode_seed)
        return _array(obs), _info(info)

    def _out(self, t) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = t
        return _array(obs), float(reward), bool(terminated), bool(truncated), _info(info)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        v, w = _checked_action(action)
        return self._out(self._sim.step(float(v), float(w)))

    def step_expert(self) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        """The expert drives one control period, as move_base runs it."""
        return self._out(self._sim.step_expert())

    def expert_action(self, planner: Optional[str] = None) -> tuple[np.ndarray, bool]:
        """A planner's command in the current state (default: the expert's),
        and whether it found a valid one."""
        (v, w), ok = self._sim.expert_action(planner)
        return np.array([v, w], dtype=np.float32), bool(ok)

    def robot_state(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        """The robot's true pose (x, y, theta) and velocity (v, w)."""
        return self._sim.state()

    def render(self) -> Optional[np.ndarray]:
        if self.render_mode is None:
            gym.logger.warn(
                "render() without a render_mode: make the environment with render_mode='rgb_array'"
            )
            return None
        rgb, h, w = self._sim.render()
        return np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3)


class HospitalVectorEnv(VectorEnv):
    """``num_envs`` worlds stepped together on Rust threads (see the module's doc)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        preset: str = "paper",
        expert: str = "dwa",
        config: Any = None,
        map: Optional[str] = None,
        shield: bool = True,
    ):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        toml_text, json_text = _config_args(config)
        self._sims = _core.VecSim(
            num_envs,
            preset,
            expert,
            toml_text,
            json_text,
            None if map is None else os.fspath(map),
            shield,
        )
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self._sims)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self._ended = np.zeros(num_envs, dtype=bool)
        self._started = False

    def _reset_one(self, i: int, seed: Optional[int]) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self._rngs[i], _ = seeding.np_random(seed)
        episode_seed = seed if seed is not None else int(self._rngs[i].integers(_SEED_HIGH))
        obs, info = self._sims.reset_one(i, episode_seed)
        return _array(obs), _info(info)

    def reset(
        self, *, seed: Optional[int | list[int]] = None, options: Optional[dict] = None
    ) -> tuple[np.ndarray, dict]:
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} environments")
        obs = np.empty((self.num_envs,) + self.single_observation_space.shape, np.float32)
        infos: dict = {}
        for i, s in enumerate(seeds):
            obs[i], info = self._reset_one(i, s)
            infos = self._add_info(infos, info, i)
        self._ended[:] = False
        self._started = True
        return obs, infos

    def step(self, actions: Any, expert: bool = False):
        if not self._started:
            raise RuntimeError("no episode has started: call reset() first")
        if expert:
            pairs = [(0.0, 0.0)] * self.num_envs
        else:
            a = _checked_action(actions, (self.num_envs, 2))
            pairs = [(float(v), float(w)) for v, w in a]
        # An environment whose episode ended last step is reset instead
        # (Gymnasium's next-step autoreset): its action is ignored.
        asked = [None if self._ended[i] else pairs[i] for i in range(self.num_envs)]
        results = self._sims.step(asked, expert)
        obs = np.empty((self.num_envs,) + self.single_observation_space.shape, np.float32)
        rewards = np.zeros(self.num_envs, np.float64)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        infos: dict = {}
        for i, r in enumerate(results):
            if r is None:
                obs[i], info = self._reset_one(i, None)
            else:
                o, rewards[i], terminated[i], truncated[i], raw = r
                obs[i], info = _array(o), _info(raw)
            infos = self._add_info(infos, info, i)
        self._ended = terminated | truncated
        return obs, rewards, terminated, truncated, infos

    def step_expert(self):
        """Every expert drives one control period, as move_base runs it."""
        return self.step(None, expert=True)


gym.register(id=ENV_ID, entry_point="tether_sim:HospitalEnv")
