"""Stable-Baselines3's TD3 on tether_sim's HospitalEnv with the settings of
Tether's RL baseline (`server train --method td3`, the paper preset).

SB3's own TD3 update (`TD3.train`) is used unchanged. What is set or hooked
to carry Tether's settings over (README.md lists each with its source):

- the hyper-parameters: batch, gamma, tau, target smoothing and its clip
  (SB3 measures both in its [-1, 1] action scale, i.e. as fractions of a_max,
  as Tether does), policy delay, buffer, learning starts = warm-up steps,
  exploration noise std 0.1 in SB3's [-1, 1] scale = 0.1 a_max;
- separate actor and critic learning rates (SB3 has one: `_update_learning_rate`);
- the global gradient-norm clip of Tether's Adam (an Adam whose step clips first);
- the warm-up: Tether acts with the expert's command plus Gaussian noise,
  SB3 with uniform random actions; `_sample_action` is overridden for the
  warm-up steps to take a_e (`info["expert_action"]`) plus that noise;
- the networks: Tether's scan encoder as SB3 features extractors, one for the
  actor and one per Q head (a critic class whose heads read their own half).

Not carried over (README.md, "Deviations"): the critic's gradient penalty
(SB3's TD3 has none), the collector's policy lag, and the action scale the
critic reads (SB3 stores actions in [-1, 1], Tether in [-2, 2]).

    python gym/crosscheck/sb3_td3.py --seed 1 --steps 20000 --out runs/crosscheck/sb3/td3/seed1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.utils import update_learning_rate
from stable_baselines3.td3.policies import TD3Policy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import PAPER, PaperSettings, ScanEncoder, make_env, manifest, run_arguments, write_json  # noqa: E402


class ScanEncoderExtractor(BaseFeaturesExtractor):
    """Tether's scan encoder (common.ScanEncoder) as an SB3 features extractor."""

    def __init__(self, observation_space: spaces.Box, settings: PaperSettings = PAPER):
        encoder = ScanEncoder(settings)
        super().__init__(observation_space, encoder.features_dim)
        self.encoder = encoder

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.encoder(observations)


class TwinScanEncoderExtractor(BaseFeaturesExtractor):
    """Two scan encoders, Q1's and Q2's features side by side: Tether's paper
    networks (`Encoders::Separate`) give each critic its own encoder, where
    SB3's ContinuousCritic has one for all its heads."""

    def __init__(self, observation_space: spaces.Box, settings: PaperSettings = PAPER):
        first, second = ScanEncoder(settings), ScanEncoder(settings)
        super().__init__(observation_space, first.features_dim + second.features_dim)
        self.encoders = th.nn.ModuleList([first, second])

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return th.cat([e(observations) for e in self.encoders], dim=1)


class TwinEncoderCritic(ContinuousCritic):
    """SB3's ContinuousCritic whose head i reads the i-th encoder's features."""

    def __init__(self, *args, features_dim: int, n_critics: int = 2, **kwargs):
        per_head = features_dim // n_critics
        # The heads are built for one encoder's features plus the action.
        super().__init__(*args, features_dim=per_head, n_critics=n_critics, **kwargs)
        self.per_head = per_head

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        halves = th.split(features, self.per_head, dim=1)
        return tuple(q(th.cat([f, actions], dim=1)) for q, f in zip(self.q_networks, halves))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        # As SB3's: the actor's loss does not train the critic's encoder.
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)[:, : self.per_head]
        return self.q_networks[0](th.cat([features, actions], dim=1))


class TetherTD3Policy(TD3Policy):
    """TD3Policy with the twin-encoder critic (the actor keeps SB3's Actor
    over its own ScanEncoderExtractor)."""

    def make_critic(self, features_extractor=None) -> ContinuousCritic:
        if features_extractor is not None:
            raise ValueError("the paper networks give the critic encoders of its own")
        extractor = TwinScanEncoderExtractor(self.observation_space, **self.features_extractor_kwargs)
        kwargs = self._update_features_extractor(self.critic_kwargs, extractor)
        return TwinEncoderCritic(**kwargs).to(self.device)


class ClippedAdam(th.optim.Adam):
    """Adam that first scales its gradients to a global norm of at most
    `max_grad_norm`, as Tether's Adam does (learner/src/adam.rs, `step`)."""

    def __init__(self, params, max_grad_norm: float = PAPER.grad_clip, **kwargs):
        super().__init__(params, **kwargs)
        self.max_grad_norm = max_grad_norm

    def step(self, closure=None):
        if self.max_grad_norm > 0:
            grads = [p for g in self.param_groups for p in g["params"] if p.grad is not None]
            th.nn.utils.clip_grad_norm_(grads, self.max_grad_norm)
        return super().step(closure)


class TetherTD3(TD3):
    """SB3's TD3 with Tether's two learning rates and its noisy-expert warm-up."""

    def __init__(self, *args, actor_lr: float, critic_lr: float, warmup_noise: NormalActionNoise,
                 **kwargs):
        self.actor_lr, self.critic_lr = actor_lr, critic_lr
        self.warmup_noise = warmup_noise
        super().__init__(*args, learning_rate=critic_lr, **kwargs)

    def _update_learning_rate(self, optimizers) -> None:
        # Called by TD3.train before every update: constant rates, one per network.
        self.logger.record("train/actor_learning_rate", self.actor_lr)
        self.logger.record("train/critic_learning_rate", self.critic_lr)
        update_learning_rate(self.actor.optimizer, self.actor_lr)
        update_learning_rate(self.critic.optimizer, self.critic_lr)

    def _sample_action(self, learning_starts, action_noise=None, n_envs=1):
        if self.num_timesteps >= learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        # Tether's warm-up (sim_worker/src/collector.rs `Noise::gaussian`,
        # learner/src/local.rs Phase::Warmup): a_e + N(0, (0.1 a_max)^2),
        # clipped to the actor's box. SB3's [-1, 1] scale is units of a_max.
        a_e = np.asarray(self.env.get_attr("expert_action_now"), dtype=np.float32)  # [n_envs, 2]
        scaled = np.clip(self.policy.scale_action(a_e) + self.warmup_noise(), -1.0, 1.0)
        return self.policy.unscale_action(scaled), scaled


def parse_args(argv=None) -> argparse.Namespace:
    p = run_arguments(__doc__, "run directory (episodes.jsonl, run.json, ...)")
    p.add_argument("--grad-clip", type=float, default=PAPER.grad_clip,
                   help="global gradient-norm clip of each optimiser (0: none, stock SB3)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    s = replace(PAPER, warmup_steps=args.warmup_steps, grad_clip=args.grad_clip)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "run.json", manifest("sb3", "td3", args, s))

    env = make_env(args.seed, args.expert, args.out / "episodes.jsonl", s)
    # SB3's [-1, 1] action scale is units of a_max: a std of 0.1 there is 0.1 a_max.
    exploration = NormalActionNoise(mean=np.zeros(2), sigma=np.full(2, s.exploration_noise))
    warmup = NormalActionNoise(mean=np.zeros(2), sigma=np.full(2, s.warmup_noise))
    model = TetherTD3(
        TetherTD3Policy,
        env,
        actor_lr=s.actor_lr,
        critic_lr=s.critic_lr,
        warmup_noise=warmup,
        buffer_size=s.buffer,
        learning_starts=s.warmup_steps,
        batch_size=s.batch,
        tau=s.tau,
        gamma=s.gamma,
        train_freq=1,
        gradient_steps=1,  # one update per step after the warm-up: Algorithm 1's ratio
        action_noise=exploration,
        policy_delay=s.policy_delay,
        target_policy_noise=s.policy_noise,
        target_noise_clip=s.noise_clip,
        policy_kwargs=dict(
            net_arch=list(s.hidden),
            features_extractor_class=ScanEncoderExtractor,
            features_extractor_kwargs=dict(settings=s),
            share_features_extractor=False,
            optimizer_class=ClippedAdam,
            optimizer_kwargs=dict(max_grad_norm=s.grad_clip),
        ),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    model.set_logger(configure(str(args.out / "sb3_log"), ["csv"]))
    t0 = time.monotonic()
    model.learn(total_timesteps=args.steps, log_interval=1)
    wall = time.monotonic() - t0
    model.save(args.out / "model.zip")
    log = env.get_wrapper_attr("episodes")
    write_json(args.out / "summary.json", {
        "learner": "sb3", "method": "td3", "seed": args.seed, "env_steps": int(model.num_timesteps),
        "updates": int(model._n_updates), "episodes": int(log), "wall_s": wall,
        "steps_per_s": model.num_timesteps / max(wall, 1e-9),
    })
    env.close()
    print(json.dumps({"out": str(args.out), "env_steps": int(model.num_timesteps),
                      "updates": int(model._n_updates), "episodes": int(log), "wall_s": round(wall, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
