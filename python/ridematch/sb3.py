"""Stable-Baselines3 on ridematch: a `VecEnv` over the native vector environment (SB3 has no
adapter for Gymnasium's `VectorEnv`), and the export of a trained PPO policy as a ridematch
checkpoint (``ppo:<file>``).

    from stable_baselines3 import PPO
    from ridematch.sb3 import RidematchVecEnv, export

    envs = RidematchVecEnv(8, mode="hailing", scenario="day")
    model = PPO("MlpPolicy", envs, seed=1).learn(200_000)
    export(model, envs, "runs/sb3/actor.safetensors")     # then: simulate --policy ppo:runs/sb3/actor.safetensors

Needs ``pip install stable-baselines3`` (and so PyTorch); ridematch itself never loads torch.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from .gym import MatchTimingVectorEnv
from .policy import save_actor


class RidematchVecEnv(VecEnv):
    """N ridematch environments as an SB3 `VecEnv` (stepped in Rust; auto-resetting as SB3
    expects, the last observation in ``info["terminal_observation"]``).

    Takes the arguments of `ridematch.MatchTimingVectorEnv` (but the autoreset mode). Each
    info dict also carries ``episode`` (``r``: the episode's return in the shaped reward the
    learner sees, ``l``: its length; what SB3's logger shows) and, on the last step of an episode,
    ``episode_metrics``.
    """

    def __init__(self, num_envs: int, **kwargs):
        self.venv = MatchTimingVectorEnv(num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None
        self._returns = np.zeros(num_envs)
        self._lengths = np.zeros(num_envs, dtype=np.int64)
        self._next_seed: int | None = None

    def seed(self, seed: int | None = None):
        """The next `reset` starts the episodes of this seed (env i: episode i of it)."""
        self._next_seed = seed
        return [seed] * self.num_envs

    def reset(self):
        obs, _ = self.venv.reset(seed=self._next_seed)
        self._next_seed = None
        self._returns[:] = 0
        self._lengths[:] = 0
        return obs

    def step_async(self, actions):
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._returns += rewards
        self._lengths += 1
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            infos[i]["episode"] = {"r": float(self._returns[i]), "l": int(self._lengths[i])}
            infos[i]["episode_metrics"] = info["episode_metrics"][i]
            self._returns[i] = 0
            self._lengths[i] = 0
        return obs, rewards.astype(np.float32), dones, infos

    def close(self):
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        raise AttributeError("ridematch environments have no attributes to set")

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise AttributeError(f"ridematch environments have no method {method_name!r} to call")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices


def export(model, envs, path: str | os.PathLike) -> None:
    """Writes the actor of a trained SB3 PPO (``MlpPolicy`` with tanh, the default) as a ridematch
    checkpoint: ``path`` (``.safetensors``) and its ``.json``; ``envs`` is the ridematch
    environment it was trained on (its mode and observation scales go into the description)."""
    import torch

    policy = model.policy
    net = policy.mlp_extractor.policy_net
    layers, activations = [], set()
    for module in net:
        if isinstance(module, torch.nn.Linear):
            layers.append((module.weight.detach().cpu().numpy(), module.bias.detach().cpu().numpy()))
        else:
            activations.add(type(module).__name__)
    if activations - {"Tanh"}:
        raise ValueError(f"the policy network uses {sorted(activations)}: ridematch's actors use tanh (SB3's default activation_fn=nn.Tanh)")
    if type(policy.features_extractor).__name__ != "FlattenExtractor":
        raise ValueError("only SB3's default FlattenExtractor is exported (the observation goes in as it is)")
    action = policy.action_net
    layers.append((action.weight.detach().cpu().numpy(), action.bias.detach().cpu().numpy()))
    save_actor(path, layers, envs, seed=int(model.seed or 0), episodes=0, global_step=int(model.num_timesteps))
