"""Policies trained in Python, saved so that ridematch runs them: ``simulate --policy ppo:<file>``,
``headroom``, the match-maker node (``node match-maker --policy ppo:<file>``) and replays in
``evaluate`` all load the checkpoint this writes, and decide with the same forward pass in Rust.

    ridematch.policy.save_actor("runs/mine/actor.safetensors", layers, envs)

The actor is a multilayer perceptron: hidden layers of one width with tanh after each, then two
logits [wait, match now]; ridematch decides greedily (match when the second is larger), or samples
with ``--sample``. ``ridematch.sb3.export`` writes a Stable-Baselines3 PPO policy this way.
"""

from __future__ import annotations

import json
import os
from typing import Sequence

import numpy as np

from . import _native


def save_actor(
    path: str | os.PathLike,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    envs,
    *,
    seed: int = 0,
    episodes: int = 0,
    global_step: int = 0,
) -> None:
    """Writes ``path`` (``.safetensors``) and its ``.json`` description.

    Args:
        layers: (weight ``out × in``, bias ``out``) per layer, hidden layers first, the output
            layer (2 logits) last; any float arrays (stored as float32).
        envs: the ridematch environment (vector or single) the policy was trained on: its mode,
            observation scales and reward shaping go into the description, so that ridematch
            normalises observations exactly as the environment did.
        seed, episodes, global_step: training facts recorded in the description.
    """
    native = _native_of(envs)
    layers = [(np.ascontiguousarray(w, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32)) for w, b in layers]
    if len(layers) < 2:
        raise ValueError("an actor has at least one hidden layer and the output layer")
    widths = {w.shape[0] for w, _ in layers[:-1]}
    if len(widths) != 1:
        raise ValueError(f"hidden layers of different widths {sorted(widths)}: ridematch's actors have one width")
    if layers[-1][0].shape[0] != 2:
        raise ValueError(f"the output layer has {layers[-1][0].shape[0]} outputs, not 2 logits [wait, match now]")
    meta = {
        "mode": native.mode,
        "scales": json.loads(native.obs_scales_json),
        "hidden": int(widths.pop()),
        "layers": len(layers) - 1,
        "pbrs": bool(native.pbrs),
        "seed": int(seed),
        "episodes": int(episodes),
        "global_step": int(global_step),
    }
    _native.save_actor(os.fspath(path), layers, json.dumps(meta))


def _native_of(envs):
    """The native vector environment behind a ridematch environment (or a wrapper of one)."""
    seen = envs
    for _ in range(16):
        if isinstance(seen, _native.VecEnv):
            return seen
        for attr in ("_native", "_vec", "venv", "env", "unwrapped"):
            inner = getattr(seen, attr, None)
            if inner is not None and inner is not seen:
                seen = inner
                break
        else:
            break
    raise TypeError(f"{type(envs).__name__} is not a ridematch environment (or a wrapper of one)")


def logits(path: str | os.PathLike, obs: np.ndarray) -> np.ndarray:
    """ridematch's logits [wait, match now] of the checkpoint at ``path`` for each row of ``obs``
    (normalised observations as the environments return them): the forward pass ``simulate`` and
    the nodes decide with (match when the second is larger)."""
    return _native.actor_logits(os.fspath(path), np.ascontiguousarray(obs, dtype=np.float32))

