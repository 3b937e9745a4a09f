"""The Gymnasium environment against Gymnasium's checker, Tether's own
evaluation and bad input. Run by tests/python_env.rs (`bash scripts/test.sh`),
which runs `sim_worker eval --planner dwa --episodes 3 --seed 1` first and
names its directory in TETHER_EVAL_DIR."""

import json
import math
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tether_sim
from tether_sim import HospitalEnv, HospitalVectorEnv


def test_gymnasiums_checker_passes():
    env = HospitalEnv(seed=7, render_mode="rgb_array")
    check_env(env, skip_render_check=False)


def test_gymnasium_makes_it_by_its_id():
    env = gym.make(tether_sim.ENV_ID, expert="teb", seed=2)
    obs, info = env.reset()
    assert obs.shape == env.observation_space.shape and info["episode_seed"] == 2
    env.step(env.action_space.sample())


def test_spaces_are_the_worlds():
    env = HospitalEnv()
    assert env.observation_space.shape == (4 * 720 + 5,)
    assert env.observation_space.dtype == np.float32
    assert tether_sim.OBSERVATION_LAYOUT.startswith("float32[N, 2885]")
    np.testing.assert_array_equal(env.action_space.low, np.float32([-0.2, -1.5]))
    np.testing.assert_array_equal(env.action_space.high, np.float32([1.0, 1.5]))
    assert env.max_steps == 800
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"expert_action", "expert_valid", "episode_seed"}
    assert info["episode_seed"] == 3
    # The same seed, the same episode; another seed, another.
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)
    other, _ = env.reset(seed=4)
    assert not np.array_equal(obs, other)


def test_a_step_reports_the_expert_the_contacts_and_the_metrics():
    env = HospitalEnv(seed=5)
    _, info = env.reset()
    a_e = info["expert_action"]
    obs, reward, terminated, truncated, info = env.step(a_e)
    assert isinstance(reward, float) and math.isfinite(reward)
    assert not terminated and not truncated
    for key in [
        "expert_action", "expert_valid", "outcome", "min_range", "true_min_range",
        "clearance", "contacts", "command", "requested", "proximity", "stuck",
        "squared_deviation", "shield_changed",
    ]:
        assert key in info, key
    assert info["outcome"] == "running"
    assert isinstance(info["contacts"], list)
    # The expert's command asked for and executed: no deviation from a_e.
    np.testing.assert_allclose(info["requested"], a_e, atol=1e-6)
    # Any planner's command in this state.
    for planner in ["dwa", "teb"]:
        cmd, ok = env.expert_action(planner)
        assert cmd.shape == (2,) and isinstance(ok, bool)
    frame = HospitalEnv(seed=5, render_mode="rgb_array")
    frame.reset()
    rgb = frame.render()
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
    assert rgb.shape[0] > 50 and rgb.shape[1] > 50
    # The frame is the same size all episode long (video recorders need it).
    frame.step(frame.action_space.sample())
    assert frame.render().shape == rgb.shape


def test_an_expert_rollout_is_the_evaluations_episode_for_episode():
    """sim_worker eval --planner dwa --episodes 3 --seed 1: episodes 1-3."""
    directory = os.environ["TETHER_EVAL_DIR"]
    with open(os.path.join(directory, "episodes.jsonl"), encoding="utf-8") as f:
        episodes = [json.loads(line) for line in f if line.strip()]
    dwa = sorted((e for e in episodes if e["method"] == "dwa"), key=lambda e: e["seed"])
    assert [e["seed"] for e in dwa] == [1, 2, 3]
    env = HospitalEnv(expert="dwa")
    for e in dwa:
        env.reset(seed=e["seed"])
        steps, ret, close = 0, 0.0, 0
        while True:
            _, reward, terminated, truncated, info = env.step_expert()
            steps += 1
            ret += reward
            close += info["proximity"]
            if terminated or truncated:
                break
        assert steps == e["steps"], e
        assert info["outcome"] == e["outcome"], e
        assert ret == pytest.approx(e["episode_return"], abs=1e-9), e
        assert 100.0 * close / steps == pytest.approx(e["proximity_pct"], abs=1e-9), e


def test_the_vector_env_is_gymnasiums_sync_vector_env():
    n, steps = 3, 40
    ours = HospitalVectorEnv(n)
    theirs = gym.vector.SyncVectorEnv([lambda: HospitalEnv() for _ in range(n)])
    o1, _ = ours.reset(seed=11)
    o2, _ = theirs.reset(seed=11)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = rng.uniform([-0.2, -1.5], [1.0, 1.5], size=(n, 2)).astype(np.float32)
        r1 = ours.step(a)
        r2 = theirs.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(r1[4]["expert_action"], r2[4]["expert_action"])


def test_the_vector_env_autoresets_on_the_next_step():
    env = HospitalVectorEnv(2, config={"episode": {"max_steps": 3}})
    env.reset(seed=1)
    a = np.zeros((2, 2), np.float32)
    for _ in range(2):
        _, _, term, trunc, _ = env.step(a)
        assert not (term | trunc).any()
    _, _, term, trunc, _ = env.step(a)
    assert trunc.all() and not term.any()
    _, rewards, term, trunc, info = env.step(a)
    assert (rewards == 0).all() and not (term | trunc).any()
    assert "episode_seed" in info


@pytest.mark.parametrize(
    "action, error, words",
    [
        (np.zeros(3), ValueError, "shape (2,)"),
        (np.zeros((1, 2)), ValueError, "shape (2,)"),
        (np.array(["a", "b"]), TypeError, "dtype"),
        (np.array([True, False]), TypeError, "dtype"),
        (np.array([math.nan, 0.0]), ValueError, "finite"),
        (np.array([0.0, math.inf]), ValueError, "finite"),
    ],
)
def test_a_bad_action_raises_naming_the_problem(action, error, words):
    env = HospitalEnv(seed=1)
    env.reset()
    with pytest.raises(error, match=words.replace("(", r"\(").replace(")", r"\)")):
        env.step(action)
    # Nothing was lost: the episode goes on.
    env.step(np.zeros(2))


def test_bad_settings_raise_naming_them():
    with pytest.raises(ValueError, match="unknown preset"):
        HospitalEnv(preset="fog")
    with pytest.raises(ValueError, match="unknown planner"):
        HospitalEnv(expert="ppo")
    with pytest.raises(ValueError, match="not_a_key"):
        HospitalEnv(config={"robot": {"not_a_key": 1}})
    with pytest.raises(ValueError, match="preset"):
        HospitalEnv(preset="paper", config={"preset": "tether-v1"})
    with pytest.raises(ValueError, match="TOML"):
        HospitalEnv(config={"robot": {"radius": None}})
    with pytest.raises(FileNotFoundError):
        HospitalEnv(config="/nonexistent/world.toml")
    with pytest.raises(TypeError):
        HospitalEnv(config=3)
    with pytest.raises(ValueError, match="render_mode"):
        HospitalEnv(render_mode="human")
    with pytest.raises(ValueError, match="num_envs"):
        HospitalVectorEnv(0)


def test_stepping_outside_an_episode_raises():
    env = HospitalEnv(config={"episode": {"max_steps": 2}})
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=2)
    env.step(np.zeros(2))
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert truncated and not terminated and info["outcome"] == "timeout"
    with pytest.raises(RuntimeError, match="timeout"):
        env.step(np.zeros(2))
    with pytest.raises(RuntimeError, match="reset"):
        env.step_expert()
    env.reset(seed=2)
    env.step(np.zeros(2))
