"""A CleanRL-style single-file PPO on ridematch's native vector environment, saved as a checkpoint
ridematch runs (``ppo:<file>``): every detail of the algorithm in one place, each default next to
its flag, in the manner of CleanRL's ``ppo.py`` (written here for this environment, not copied).

    pip install ./python torch
    python python/examples/cleanrl_ppo.py --mode hailing --scenario day --total-timesteps 500000 --out runs/cleanrl-hailing
    ridematch simulate --scenario day --mode hailing --policy ppo:runs/cleanrl-hailing/actor.safetensors --policy fixed:30

The actor and the critic are separate tanh MLPs (2 × 64, orthogonal initialisation), as in
CleanRL and `ridematch train`. Rewards are normalised by a running estimate of the discounted
return's standard deviation (gym's NormalizeReward); observations come normalised from the
environment, and ridematch normalises them the same way when it runs the saved actor.
"""

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from gymnasium.vector import AutoresetMode
from torch.distributions.categorical import Categorical

import ridematch
from ridematch.policy import save_actor


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="hailing", choices=["hailing", "pooling"])
    ap.add_argument("--scenario", default="paper", help="a scenario name or .toml path")
    ap.add_argument("--observation", default="paper", choices=["paper", "extended"])
    ap.add_argument("--seed", type=int, default=1, help="seed of the episodes and of torch")
    ap.add_argument("--total-timesteps", type=int, default=200_000, help="environment steps in all")
    ap.add_argument("--learning-rate", type=float, default=2.5e-4, help="Adam's, annealed linearly to 0")
    ap.add_argument("--num-envs", type=int, default=8, help="environments stepped together (in Rust)")
    ap.add_argument("--num-steps", type=int, default=128, help="steps per environment per rollout")
    ap.add_argument("--gamma", type=float, default=0.99, help="discount")
    ap.add_argument("--gae-lambda", type=float, default=0.95, help="λ of generalised advantage estimation")
    ap.add_argument("--num-minibatches", type=int, default=4, help="minibatches per epoch")
    ap.add_argument("--update-epochs", type=int, default=4, help="epochs over each rollout")
    ap.add_argument("--clip-coef", type=float, default=0.2, help="PPO's surrogate clipping")
    ap.add_argument("--ent-coef", type=float, default=0.01, help="entropy bonus")
    ap.add_argument("--vf-coef", type=float, default=0.5, help="value loss weight")
    ap.add_argument("--max-grad-norm", type=float, default=0.5, help="gradient clipping")
    ap.add_argument("--out", type=Path, required=True, help="run directory (actor.safetensors, actor.json)")
    return ap.parse_args()


def layer(inputs, outputs, std=np.sqrt(2), bias=0.0):
    linear = nn.Linear(inputs, outputs)
    nn.init.orthogonal_(linear.weight, std)
    nn.init.constant_(linear.bias, bias)
    return linear


class Agent(nn.Module):
    def __init__(self, obs_dim, hidden=64):
        super().__init__()
        self.critic = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 1, std=1.0))
        self.actor = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 2, std=0.01))

    def value(self, x):
        return self.critic(x)

    def action_and_value(self, x, action=None):
        dist = Categorical(logits=self.actor(x))
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), self.critic(x)


class ReturnNormaliser:
    """Divides rewards by the running std of the discounted return (gym's NormalizeReward)."""

    def __init__(self, num_envs, gamma, epsilon=1e-8):
        self.returns = np.zeros(num_envs)
        self.gamma, self.epsilon = gamma, epsilon
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def __call__(self, rewards, dones):
        self.returns = self.returns * self.gamma + rewards
        batch_mean, batch_var, n = self.returns.mean(), self.returns.var(), len(self.returns)
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total
        self.returns[dones] = 0.0
        return rewards / np.sqrt(self.var + self.epsilon)


def main():
    args = parse_args()
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    iterations = max(1, args.total_timesteps // batch_size)
    torch.manual_seed(args.seed)
    # Same-step autoreset: the observation after a last step is the next episode's first, as
    # GAE below expects (a done cuts the bootstrap).
    envs = ridematch.MatchTimingVectorEnv(args.num_envs, mode=args.mode, scenario=args.scenario, observation=args.observation,
                                          split="training", autoreset_mode=AutoresetMode.SAME_STEP)
    obs_dim = envs.single_observation_space.shape[0]
    agent = Agent(obs_dim)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    normalise = ReturnNormaliser(args.num_envs, args.gamma)

    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim))
    actions = torch.zeros((args.num_steps, args.num_envs))
    logprobs = torch.zeros((args.num_steps, args.num_envs))
    rewards = torch.zeros((args.num_steps, args.num_envs))
    dones = torch.zeros((args.num_steps, args.num_envs))
    values = torch.zeros((args.num_steps, args.num_envs))

    next_obs, _ = envs.reset(seed=args.seed)
    next_obs, next_done = torch.as_tensor(next_obs), torch.zeros(args.num_envs)
    global_step, episodes, started = 0, 0, time.time()
    for iteration in range(1, iterations + 1):
        optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / iterations) * args.learning_rate
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.action_and_value(next_obs)
            values[step], actions[step], logprobs[step] = value.flatten(), action, logprob
            o, r, terminated, truncated, info = envs.step(action.numpy())
            done = np.logical_or(terminated, truncated)
            rewards[step] = torch.as_tensor(normalise(r, done), dtype=torch.float32)
            next_obs, next_done = torch.as_tensor(o), torch.as_tensor(done, dtype=torch.float32)
            for m in info["episode_metrics"][info["_episode_metrics"]] if "episode_metrics" in info else []:
                episodes += 1
                served = max(1, m["served"])
                print(f"step {global_step} episode {episodes}: served {m['served']}, cancelled {m['cancelled']}, "
                      f"avg total wait {(m['total_matching_s'] + m['total_pickup_s']) / served:.1f} s")

        # Generalised advantage estimation, bootstrapping from the value after the rollout.
        with torch.no_grad():
            next_value = agent.value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards)
            last = 0
            for t in reversed(range(args.num_steps)):
                not_done = 1.0 - (next_done if t == args.num_steps - 1 else dones[t + 1])
                following = next_value if t == args.num_steps - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * following * not_done - values[t]
                advantages[t] = last = delta + args.gamma * args.gae_lambda * not_done * last
            returns = advantages + values

        b_obs, b_logprobs, b_actions = obs.reshape(-1, obs_dim), logprobs.reshape(-1), actions.reshape(-1)
        b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
        indices = np.arange(batch_size)
        for _ in range(args.update_epochs):
            np.random.default_rng(args.seed + iteration).shuffle(indices)
            for start in range(0, batch_size, minibatch_size):
                mb = indices[start:start + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.action_and_value(b_obs[mb], b_actions.long()[mb])
                ratio = (newlogprob - b_logprobs[mb]).exp()
                adv = b_advantages[mb]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                policy_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                newvalue = newvalue.view(-1)
                clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -args.clip_coef, args.clip_coef)
                value_loss = 0.5 * torch.max((newvalue - b_returns[mb]) ** 2, (clipped - b_returns[mb]) ** 2).mean()
                loss = policy_loss - args.ent_coef * entropy.mean() + args.vf_coef * value_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        print(f"iteration {iteration}/{iterations}: {global_step / (time.time() - started):.0f} steps/s")

    args.out.mkdir(parents=True, exist_ok=True)
    linear = [m for m in agent.actor if isinstance(m, nn.Linear)]
    save_actor(args.out / "actor.safetensors", [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in linear], envs,
               seed=args.seed, episodes=episodes, global_step=global_step)
    print(f"wrote {args.out / 'actor.safetensors'}: ridematch simulate --policy ppo:{args.out / 'actor.safetensors'}")


if __name__ == "__main__":
    main()
