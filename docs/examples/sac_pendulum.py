"""Soft Actor-Critic on Gymnasium's Pendulum-v1 in one file, with FGSF added in the five lines
marked ``# FGSF``: delete them and this is plain SAC (Haarnoja et al. 2018, in CleanRL's
single-file layout).

    pip install fgsf gymnasium
    python docs/examples/sac_pendulum.py --steps 20000

Each network is scrubbed right after its own optimiser step, while ``.grad`` holds its own
loss's gradient (the actor's loss also leaves gradients in the critics). The target critics
are not scrubbed: they take the noise in slowly through Polyak averaging. ``tests/test_docs.py``
runs this file for a few hundred steps; ``benches/bench_own_loop.py`` times it with and
without its FGSF lines.
"""

import argparse

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import fgsf  # FGSF

parser = argparse.ArgumentParser()
parser.add_argument("--steps", type=int, default=20_000)
parser.add_argument("--learning-starts", type=int, default=1_000)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(1)

env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), np.float32(-1), np.float32(1))
obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]


def mlp(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inputs, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, outputs)
    )


class Actor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A squashed Gaussian's sample and its log-probability."""
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        std = log_std.clamp(-5, 2).exp()
        u = mean + std * torch.randn_like(mean)
        action = torch.tanh(u)
        log_prob = torch.distributions.Normal(mean, std).log_prob(u)
        log_prob = (log_prob - torch.log(1 - action.square() + 1e-6)).sum(-1)
        return action, log_prob


actor, q1, q2 = Actor(), mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)
q1_target, q2_target = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)
q1_target.load_state_dict(q1.state_dict())
q2_target.load_state_dict(q2.state_dict())
critic_optimiser = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4)
actor_optimiser = torch.optim.Adam(actor.parameters(), lr=3e-4)
log_alpha = torch.zeros(1, requires_grad=True)
alpha_optimiser = torch.optim.Adam([log_alpha], lr=3e-4)
critic_scrubber = fgsf.Scrubber([q1, q2], lam=5e-7, every=10, seed=args.seed)  # FGSF
actor_scrubber = fgsf.Scrubber(actor, lam=5e-7, every=10, seed=args.seed + 1)  # FGSF

buffer = {
    "obs": np.zeros((args.steps, obs_dim), np.float32),
    "action": np.zeros((args.steps, act_dim), np.float32),
    "reward": np.zeros(args.steps, np.float32),
    "next_obs": np.zeros((args.steps, obs_dim), np.float32),
    "terminated": np.zeros(args.steps, np.float32),
}
rng = np.random.default_rng(args.seed)
obs, _ = env.reset(seed=args.seed)
episode_return, returns = 0.0, []
for step in range(args.steps):
    if step < args.learning_starts:
        action = rng.uniform(-1, 1, act_dim).astype(np.float32)
    else:
        with torch.no_grad():
            action = actor(torch.from_numpy(obs).float())[0].numpy()
    next_obs, reward, terminated, truncated, _ = env.step(action)
    for key, value in zip(buffer, (obs, action, reward, next_obs, terminated)):
        buffer[key][step] = value
    obs, episode_return = next_obs, episode_return + float(reward)
    if terminated or truncated:
        returns.append(episode_return)
        obs, episode_return = env.reset()[0], 0.0
    if step < args.learning_starts:
        continue

    idx = rng.integers(0, step + 1, 256)
    b = {k: torch.from_numpy(v[idx]) for k, v in buffer.items()}
    alpha = log_alpha.exp().detach()
    with torch.no_grad():
        next_action, next_log_prob = actor(b["next_obs"])
        sa = torch.cat([b["next_obs"], next_action], -1)
        next_q = torch.min(q1_target(sa), q2_target(sa)).squeeze(-1) - alpha * next_log_prob
        target = b["reward"] + 0.99 * (1 - b["terminated"]) * next_q
    sa = torch.cat([b["obs"], b["action"]], -1)
    critic_loss = F.mse_loss(q1(sa).squeeze(-1), target) + F.mse_loss(q2(sa).squeeze(-1), target)
    critic_optimiser.zero_grad()
    critic_loss.backward()
    critic_optimiser.step()
    critic_scrubber.step()  # FGSF

    action, log_prob = actor(b["obs"])
    sa = torch.cat([b["obs"], action], -1)
    actor_loss = (alpha * log_prob - torch.min(q1(sa), q2(sa)).squeeze(-1)).mean()
    actor_optimiser.zero_grad()
    actor_loss.backward()
    actor_optimiser.step()
    actor_scrubber.step()  # FGSF
    alpha_loss = -(log_alpha * (log_prob.detach() - act_dim).mean())
    alpha_optimiser.zero_grad()
    alpha_loss.backward()
    alpha_optimiser.step()

    with torch.no_grad():
        for net, target_net in ((q1, q1_target), (q2, q2_target)):
            for p, tp in zip(net.parameters(), target_net.parameters()):
                tp.lerp_(p, 0.005)

    if (step + 1) % 1_000 == 0:
        print(f"step {step + 1}: mean return of the last 5 episodes {np.mean(returns[-5:]):.1f}")
