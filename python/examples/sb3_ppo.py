"""Stable-Baselines3's PPO on ridematch, exported as a checkpoint ridematch runs.

    pip install ./python stable-baselines3
    python python/examples/sb3_ppo.py --mode hailing --scenario day --timesteps 500000 --out runs/sb3-hailing
    ridematch simulate --scenario day --mode hailing --policy ppo:runs/sb3-hailing/actor.safetensors --policy fixed:30

The defaults follow `ridematch train`'s where SB3 has the same knob (8 environments, 2 hidden
layers of 64 with tanh, γ = 0.99, GAE λ = 0.95, clip 0.2); PBRS is on as in `train`. Returns are
in the thousands of seconds, far beyond what a value network fits: rewards are normalised by
SB3's VecNormalize (running return scale, as gym's NormalizeReward; observations are already
normalised by the environment, and ridematch applies the same normalisation when it runs the
exported actor).
"""

import argparse
from pathlib import Path

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from ridematch.sb3 import RidematchVecEnv, export


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="hailing", choices=["hailing", "pooling"])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--observation", default="paper", choices=["paper", "extended"])
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--timesteps", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True, help="run directory (actor.safetensors, actor.json, sb3.zip)")
    args = ap.parse_args()
    envs = RidematchVecEnv(args.num_envs, mode=args.mode, scenario=args.scenario, observation=args.observation, split="training")
    # Rewards only: the actor must see the environment's observations as they are.
    learner_envs = VecNormalize(envs, norm_obs=False, norm_reward=True, gamma=0.99)
    model = PPO("MlpPolicy", learner_envs, n_steps=128, gamma=0.99, gae_lambda=0.95, clip_range=0.2, seed=args.seed, device="cpu", verbose=1)
    model.learn(args.timesteps)
    args.out.mkdir(parents=True, exist_ok=True)
    model.save(args.out / "sb3.zip")
    export(model, envs, args.out / "actor.safetensors")
    print(f"wrote {args.out / 'actor.safetensors'}: ridematch simulate --policy ppo:{args.out / 'actor.safetensors'}")


if __name__ == "__main__":
    main()
