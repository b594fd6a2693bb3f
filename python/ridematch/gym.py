"""The match-timing MDP as Gymnasium environments, stepped in Rust.

`MatchTimingVectorEnv` is a native `gymnasium.vector.VectorEnv`: N worlds step in parallel in Rust
(threads, the GIL released), numpy in and out. `MatchTimingEnv` is the single-environment
`gymnasium.Env`. Both are registered as ``ridematch/MatchTiming-v0``::

    import gymnasium, ridematch
    envs = gymnasium.make_vec("ridematch/MatchTiming-v0", num_envs=8, mode="hailing", scenario="day")
    env = gymnasium.make("ridematch/MatchTiming-v0", mode="pooling", scenario="paper")

The MDP is the one ``ridematch train`` learns on: one step per tick of the decision window (a
drained scenario's episode runs on until every scored request has ended), the first step deciding
the first tick; action 1 = match now, 0 = wait; the reward is the paper's (or the headline's, for
a drained scenario), potential-shaped when ``pbrs=True``; episodes end by terminating, never by
truncation.

Episodes, the contract that makes results comparable with the command line: after
``reset(seed=S)``, environment ``i``'s ``k``-th episode is episode ``k·N + i`` of
``ridematch simulate --seed S --split SPLIT`` (N environments, the same scenario and mode), and
the step that ends an episode carries its metrics (the fields of ``simulate --json
--per-episode``) in ``info["episode_metrics"]``. ``split`` defaults to ``"training"``: train on
training episodes, choose on ``"validation"``, report on ``"evaluation"`` (``simulate``'s default).

``info`` also holds the raw (unnormalised) observation: ``t``, ``since_last_match_s``,
``unmatched``, ``mean_wait_s``, ``max_wait_s``, ``idle_drivers`` (what the baselines decide on),
and ``natural_reward`` (the reward before shaping).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import gymnasium
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _native

ENV_ID = "ridematch/MatchTiming-v0"

_AUTORESET = {
    AutoresetMode.NEXT_STEP: "next_step",
    AutoresetMode.SAME_STEP: "same_step",
    AutoresetMode.DISABLED: "disabled",
}


def _autoreset_mode(mode) -> AutoresetMode:
    """An `AutoresetMode`, or its value in any spelling ("NextStep", "next_step", "same-step")."""
    if isinstance(mode, AutoresetMode):
        return mode
    key = str(mode).replace("_", "").replace("-", "").lower()
    for m in AutoresetMode:
        if m.value.lower() == key:
            return m
    raise ValueError(f"autoreset_mode {mode!r} is none of {[m.value for m in AutoresetMode]}")


def _refuse_render(render_mode) -> None:
    if render_mode is not None:
        raise ValueError("ridematch environments do not render (record a bag and open it in Foxglove)")


def _seed(seed) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, (list, tuple, np.ndarray)):
        raise ValueError("pass one seed: environment i then runs episode i of that seed (see the module doc)")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed {seed} is negative")
    return seed


class MatchTimingVectorEnv(VectorEnv):
    """N match-timing environments of one scenario and mode, stepped together in Rust.

    Args:
        num_envs: how many environments.
        mode: ``"hailing"`` or ``"pooling"`` (default: the scenario's, else hailing).
        scenario: a scenario name of the data directory (``paper``, ``day``, ``shock``) or a path
            to a scenario ``.toml`` file.
        observation: ``"paper"`` (the paper's six features) or ``"extended"`` (adds time of day,
            recent arrivals, idle-driver trend, time since the last dispatch and the quality of the
            batch a match now would make), normalised as ``ridematch train`` does.
        observe_time: show T_t to the policy (``train --observe-time``).
        pbrs: potential-based reward shaping (``train --pbrs``).
        reward_target: ``"paper"`` or ``"scored"`` (default: scored when the scenario drains).
        split: the seed family of the episodes: ``"training"``, ``"validation"`` or
            ``"evaluation"``.
        autoreset_mode: Gymnasium's ``AutoresetMode`` (or its value): next step (default), same
            step (the final observation goes to ``info["final_obs"]``) or disabled (reset with
            ``options={"reset_mask": mask}``).
        data: a data directory (default: ``$RIDEMATCH_DATA``, else the copy built into the module).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        *,
        mode: str | None = None,
        scenario: str = "paper",
        observation: str = "paper",
        observe_time: bool = True,
        pbrs: bool = True,
        reward_target: str | None = None,
        split: str = "training",
        autoreset_mode=AutoresetMode.NEXT_STEP,
        data: str | None = None,
        render_mode: str | None = None,
    ):
        _refuse_render(render_mode)
        mode_ = _autoreset_mode(autoreset_mode)
        self._native = _native.VecEnv(
            int(num_envs),
            mode=mode,
            scenario=scenario,
            observation=observation,
            observe_time=observe_time,
            pbrs=pbrs,
            reward_target=reward_target,
            split=split,
            autoreset=_AUTORESET[mode_],
            data=None if data is None else str(data),
        )
        self.num_envs = self._native.num_envs
        self.metadata = {**self.metadata, "autoreset_mode": mode_}
        self.render_mode = None
        dim = self._native.obs_dim
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.single_action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(self.num_envs, dim), dtype=np.float32)
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, 2))
        self.spec = None
        self._every = np.ones(self.num_envs, dtype=bool)
        self._every.flags.writeable = False

    @property
    def mode(self) -> str:
        return self._native.mode

    @property
    def scenario(self) -> str:
        return self._native.scenario

    def episode_seed(self, env: int, episode: int) -> int:
        """The world seed of environment ``env``'s ``episode``-th episode since ``reset(seed)``."""
        return self._native.episode_seed(env, episode)

    def _raw_info(self, raw: np.ndarray) -> dict[str, Any]:
        # Views into the fresh array of this step (nothing else holds it), with one shared mask.
        info: dict[str, Any] = {}
        for j, name in enumerate(_native.RAW_FIELDS):
            info[name] = raw[:, j]
            info["_" + name] = self._every
        return info

    def reset(self, *, seed=None, options: dict | None = None):
        seed = _seed(seed)
        super().reset(seed=seed)
        mask = None
        if options and "reset_mask" in options:
            mask = [bool(m) for m in np.asarray(options["reset_mask"], dtype=bool)]
        obs, raw = self._native.reset(seed=seed, mask=mask)
        return obs, self._raw_info(raw)

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        obs, raw, rewards, natural, terminated, metrics, final_obs = self._native.step(actions)
        info = self._raw_info(raw)
        info["natural_reward"] = natural
        info["_natural_reward"] = self._every
        if any(m is not None for m in metrics):
            info["episode_metrics"] = np.array([None if m is None else json.loads(m) for m in metrics], dtype=object)
            info["_episode_metrics"] = np.array([m is not None for m in metrics], dtype=bool)
        if final_obs is not None and any(f is not None for f in final_obs):
            info["final_obs"] = np.array(final_obs, dtype=object)
            info["_final_obs"] = np.array([f is not None for f in final_obs], dtype=bool)
            info["final_info"] = {}
        truncated = np.zeros(self.num_envs, dtype=bool)
        return obs, rewards, terminated, truncated, info


class MatchTimingEnv(gymnasium.Env):
    """One match-timing environment (``gymnasium.make("ridematch/MatchTiming-v0", …)``).

    The arguments are those of `MatchTimingVectorEnv` (without ``num_envs`` and the autoreset
    mode). ``reset(seed=S)`` starts episode 0 of ``simulate --seed S --split SPLIT``; ``reset()``
    without a seed starts the next episode of that family.
    """

    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None, **kwargs):
        _refuse_render(render_mode)
        self._vec = MatchTimingVectorEnv(1, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space
        self.render_mode = None
        self._started = False

    @property
    def mode(self) -> str:
        return self._vec.mode

    @property
    def scenario(self) -> str:
        return self._vec.scenario

    def _one(self, info: dict) -> dict:
        return {k: v[0] for k, v in info.items() if not k.startswith("_") and k not in ("final_info",)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None or not self._started:
            obs, info = self._vec.reset(seed=0 if seed is None else seed)
        else:
            obs, info = self._vec.reset(options={"reset_mask": [True]})
        self._started = True
        return obs[0], self._one(info)

    def step(self, action):
        obs, rewards, terminated, truncated, info = self._vec.step(np.array([int(action)]))
        one = self._one(info)
        if "episode_metrics" in one and one["episode_metrics"] is None:
            del one["episode_metrics"]
        return obs[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), one


def register_envs() -> None:
    """Registers ``ridematch/MatchTiming-v0`` with Gymnasium (done on ``import ridematch``)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="ridematch.gym:MatchTimingEnv",
            vector_entry_point="ridematch.gym:MatchTimingVectorEnv",
            disable_env_checker=False,
        )
