"""TD3+OE in plain PyTorch, written from the paper's Algorithm 1 and the
authors' published objective (the facts Tether's learner/src/td3oe.rs and
learner/src/agent.rs document; none of their code), on tether_sim's
HospitalEnv with Tether's paper-preset settings.

Algorithm 1 as implemented here (`Td3Oe.update`):

- line 6: a minibatch (s, a, a_e, r, s', d) from the replay buffer, where a_e
  is the expert's command in s, stored with the transition;
- line 7: a~ = clip(pi'(s') + clip(N(0, sigma~), -c, c), low, high);
- line 8: y = r + gamma (1 - d) min(Q1'(s', a~), Q2'(s', a~)), d = 1 only for
  terminal transitions (a step-cap truncation bootstraps);
- line 9 / Eq. (6): L_critic = mean((y - Q1)^2 + (y - Q2)^2)
  + beta_gp mean(relu(||grad_a Q1(s, a)|| - g_max)^2) at the buffer's actions
  (Eq. 5/11; the authors penalise Q1's gradient, Tether's `penalty_on = q1`);
- line 10 / Eq. (4), every `policy_delay` updates:
  L_actor = -lambda~ mean Q1(s, pi(s)) + mean over batch and dimensions of
  (pi(s) - a_e)^2 (the authors' F.mse_loss, kappa = 1/2), with
  lambda = alpha / mean|Q1(s, pi(s))| (detached, as TD3+BC) and
  lambda~ = min(lambda, lambda0), lambda0 = 2 kappa eps_max / g_max = 0.1:
  the cap for which Theorem 1 bounds ||pi - a_e|| by eps_max = 1.0;
- lines 11-12: soft target updates with tau, on the delayed steps.

`--method td3` drops the expert term (L_actor = -mean Q1, no cap) and keeps
the gradient penalty, as Tether's `--method td3` does: a plain-PyTorch TD3
with Tether's exact objective, beside SB3's.

    python gym/crosscheck/td3oe.py --seed 1 --steps 20000 --out runs/crosscheck/python/td3oe/seed1
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import PAPER, PaperSettings, ScanEncoder, make_env, manifest, mlp, run_arguments, write_json  # noqa: E402


class Actor(nn.Module):
    """pi(s): its own scan encoder, an MLP head, a_max tanh(.) (the paper
    preset's symmetric command box, learner/src/nets.rs `Actor`)."""

    def __init__(self, s: PaperSettings):
        super().__init__()
        self.encoder = ScanEncoder(s)
        self.head = mlp(self.encoder.features_dim, s.hidden, 2)
        self.max_action = s.max_action

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.head(self.encoder(obs)))


class TwinCritic(nn.Module):
    """Q1 and Q2, each over its own scan encoder (`Encoders::Separate`)."""

    def __init__(self, s: PaperSettings):
        super().__init__()
        self.encoder1, self.encoder2 = ScanEncoder(s), ScanEncoder(s)
        f = self.encoder1.features_dim
        self.q1_head = mlp(f + 2, s.hidden, 1)
        self.q2_head = mlp(f + 2, s.hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q1 = self.q1_head(torch.cat([self.encoder1(obs), action], dim=1))
        q2 = self.q2_head(torch.cat([self.encoder2(obs), action], dim=1))
        return q1, q2

    def q1_from_features(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.q1_head(torch.cat([features, action], dim=1))


class ReplayBuffer:
    """Pooled transitions (s, a, a_e(s), r, s', terminal), uniformly sampled."""

    def __init__(self, capacity: int, obs_dim: int, rng: np.random.Generator):
        self.capacity, self.size, self.next = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, 2), np.float32)
        self.expert = np.zeros((capacity, 2), np.float32)
        self.reward = np.zeros((capacity, 1), np.float32)
        self.done = np.zeros((capacity, 1), np.float32)
        self.rng = rng

    def push(self, obs, action, expert, reward, next_obs, terminal: bool) -> None:
        i = self.next
        self.obs[i], self.action[i], self.expert[i] = obs, action, expert
        self.reward[i], self.next_obs[i], self.done[i] = reward, next_obs, float(terminal)
        self.next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int) -> dict[str, torch.Tensor]:
        idx = self.rng.integers(0, self.size, size=n)
        return {k: torch.from_numpy(getattr(self, k)[idx])
                for k in ("obs", "action", "expert", "reward", "next_obs", "done")}


class Td3Oe:
    """The learner of Algorithm 1 (see the module doc)."""

    def __init__(self, s: PaperSettings, expert_term: bool, seed: int):
        torch.manual_seed(seed)
        self.s, self.expert_term = s, expert_term
        self.actor, self.critic = Actor(s), TwinCritic(s)
        # Algorithm 1 line 2: the targets start as copies.
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=s.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=s.critic_lr)
        self.updates = 0
        self.generator = torch.Generator().manual_seed(seed ^ 0x7D30E)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.actor(torch.from_numpy(obs[None]))[0].numpy()

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        s = self.s
        a_max = s.max_action
        # Lines 7-8: the smoothed target action and the TD target.
        with torch.no_grad():
            noise = torch.randn(b["action"].shape, generator=self.generator) * (s.policy_noise * a_max)
            noise = noise.clamp(-s.noise_clip * a_max, s.noise_clip * a_max)
            next_action = (self.actor_target(b["next_obs"]) + noise).clamp(-a_max, a_max)
            q1_next, q2_next = self.critic_target(b["next_obs"], next_action)
            y = b["reward"] + s.gamma * (1.0 - b["done"]) * torch.min(q1_next, q2_next)
        # Line 9: TD loss plus the hinge penalty on ||grad_a Q1|| at the buffer's actions.
        action = b["action"].clone().requires_grad_(True)
        q1, q2 = self.critic(b["obs"], action)
        td = ((q1 - y).pow(2) + (q2 - y).pow(2)).mean()
        (grad_a,) = torch.autograd.grad(q1.sum(), action, create_graph=True)  # [B, 2]
        grad_norm = grad_a.norm(dim=1)
        gp = s.beta_gp * F.relu(grad_norm - s.g_max).pow(2).mean()
        critic_loss = td + gp
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_grad_norm = clip_gradients(self.critic, s.grad_clip)
        self.critic_opt.step()
        self.updates += 1
        stats = {"critic_loss": critic_loss.item(), "td_loss": td.item(), "gradient_penalty": gp.item(),
                 "action_grad_mean": grad_norm.mean().item(), "action_grad_max": grad_norm.max().item(),
                 "critic_grad_norm": critic_grad_norm}

        # Lines 10-12: the delayed actor step and the soft target update.
        if self.updates % s.policy_delay == 0:
            # Q1 reads the critic's features of s detached: the actor's loss
            # trains the actor only (its own encoder and head).
            with torch.no_grad():
                features = self.critic.encoder1(b["obs"])
            pi = self.actor(b["obs"])
            q_pi = self.critic.q1_from_features(features, pi)
            if self.expert_term:
                lam = s.alpha / max(q_pi.detach().abs().mean().item(), 1e-8)
                lam_tilde = min(lam, s.lambda0)
                # F.mse_loss: the mean over the batch and both dimensions (kappa = 1/2).
                actor_loss = -lam_tilde * q_pi.mean() + F.mse_loss(pi, b["expert"])
            else:
                lam = lam_tilde = 1.0
                actor_loss = -q_pi.mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_grad_norm = clip_gradients(self.actor, s.grad_clip)
            self.actor_opt.step()
            # The critic's heads got gradients from the actor's loss: not its to use.
            self.critic_opt.zero_grad(set_to_none=True)
            soft_update(self.actor, self.actor_target, s.tau)
            soft_update(self.critic, self.critic_target, s.tau)
            deviation = (pi.detach() - b["expert"]).norm(dim=1)
            stats.update(actor_loss=actor_loss.item(), lambda_=lam, lambda_tilde=lam_tilde,
                         deviation_mean=deviation.mean().item(), deviation_max=deviation.max().item(),
                         fraction_above_eps_max=(deviation > s.eps_max).float().mean().item(),
                         actor_grad_norm=actor_grad_norm)
        return stats


def clip_gradients(module: nn.Module, max_norm: float) -> float:
    """Tether's Adam: the gradients scaled to a global norm of at most
    `max_norm` (learner/src/adam.rs). Returns the norm before clipping."""
    params = [p for p in module.parameters() if p.grad is not None]
    if max_norm <= 0:
        return float(torch.norm(torch.stack([p.grad.norm() for p in params])))
    return float(nn.utils.clip_grad_norm_(params, max_norm))


@torch.no_grad()
def soft_update(online: nn.Module, target: nn.Module, tau: float) -> None:
    for p, t in zip(online.parameters(), target.parameters()):
        t.mul_(1.0 - tau).add_(p, alpha=tau)


class MetricsWindow:
    """The update figures over `every` updates, written as metrics.jsonl lines
    named as Tether's (learner/src/run.rs `Window`): the window's mean of each
    figure, and its maximum for the `*_max` ones."""

    def __init__(self, path: Path, every: int, s: PaperSettings):
        self.file = open(path, "w", encoding="utf-8")
        self.every, self.s = every, s
        self._clear()

    def _clear(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.maxima: dict[str, float] = {}

    def add(self, stats: dict[str, float], updates: int, env_steps: int) -> None:
        for k, v in stats.items():
            k = "lambda" if k == "lambda_" else k
            if k.endswith("_max"):
                self.maxima[k] = max(self.maxima.get(k, -np.inf), v)
            else:
                self.sums[k] = self.sums.get(k, 0.0) + v
                self.counts[k] = self.counts.get(k, 0) + 1
        if updates % self.every == 0:
            line = {k: self.sums[k] / self.counts[k] for k in self.sums}
            line.update(self.maxima)
            line.update(updates=updates, env_steps=env_steps, eps_max=self.s.eps_max,
                        g_max=self.s.g_max, lambda0=self.s.lambda0)
            self.file.write(json.dumps(line) + "\n")
            self.file.flush()
            self._clear()

    def close(self) -> None:
        self.file.close()


def parse_args(argv=None) -> argparse.Namespace:
    p = run_arguments(__doc__, "run directory (episodes.jsonl, metrics.jsonl, ...)")
    p.add_argument("--method", default="td3oe", choices=["td3oe", "td3"],
                   help="td3: no expert term (Tether's RL baseline, gradient penalty kept)")
    p.add_argument("--log-every", type=int, default=500, help="updates per metrics.jsonl line (Tether: 500)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    s = replace(PAPER, warmup_steps=args.warmup_steps)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "run.json", manifest("python", args.method, args, s))

    env = make_env(args.seed, args.expert, args.out / "episodes.jsonl", s)
    rng = np.random.default_rng(args.seed)
    buffer = ReplayBuffer(s.buffer, s.pooled_dim, np.random.default_rng(args.seed + 1))
    learner = Td3Oe(s, expert_term=args.method == "td3oe", seed=args.seed)
    metrics = MetricsWindow(args.out / "metrics.jsonl", args.log_every, s)
    a_max = s.max_action

    t0 = time.monotonic()
    obs, _ = env.reset()
    for step in range(args.steps):
        a_e = env.get_wrapper_attr("expert_action_now").copy()  # a_e(s), Algorithm 1's expert query
        # Warm-up: the noisy expert; then the actor with exploration noise
        # (sim_worker/src/collector.rs `Noise::gaussian`: std a fraction of
        # a_max, clipped to the actor's box).
        if step < s.warmup_steps:
            base, frac = a_e, s.warmup_noise
        else:
            base, frac = learner.act(obs), s.exploration_noise
        action = np.clip(base + rng.normal(0.0, frac * a_max, size=2), -a_max, a_max).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.push(obs, action, a_e, reward, next_obs, terminated)
        # One update per transition after the warm-up, once a batch is stored
        # (learner/src/learner_loop.rs `store`).
        if step + 1 > s.warmup_steps and buffer.size >= s.batch:
            metrics.add(learner.update(buffer.sample(s.batch)), learner.updates, step + 1)
        if terminated or truncated:
            obs, _ = env.reset()
        else:
            obs = next_obs
    wall = time.monotonic() - t0

    episodes = env.get_wrapper_attr("episodes")
    torch.save({"actor": learner.actor.state_dict(), "critic": learner.critic.state_dict()},
               args.out / "model.pt")
    write_json(args.out / "summary.json", {
        "learner": "python", "method": args.method, "seed": args.seed, "env_steps": args.steps,
        "updates": learner.updates, "episodes": episodes, "wall_s": wall,
        "steps_per_s": args.steps / max(wall, 1e-9),
    })
    metrics.close()
    env.close()
    print(json.dumps({"out": str(args.out), "env_steps": args.steps, "updates": learner.updates,
                      "episodes": episodes, "wall_s": round(wall, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
