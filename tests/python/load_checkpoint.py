"""Load a ridematch PPO checkpoint in plain PyTorch (docs/TRAINING.md's snippet, tested by tests/ppo.rs).

Usage: python load_checkpoint.py CHECKPOINT.safetensors OBS0 … OBSn
Prints the actor's two logits [skip, match] for the given normalised observation (6 values for
the paper's observation, 13 for the extended one).
"""
import json
import sys

import torch
from safetensors.torch import load_file


def mlp(inputs, hidden, layers, outputs):
    mods, width = [], inputs
    for _ in range(layers):
        mods += [torch.nn.Linear(width, hidden), torch.nn.Tanh()]
        width = hidden
    return torch.nn.Sequential(*mods, torch.nn.Linear(width, outputs))


def obs_dim(meta):
    return 13 if meta["scales"].get("features") == "extended" else 6


def load_actor(path):
    meta = json.load(open(path.removesuffix(".safetensors") + ".json"))
    actor = mlp(obs_dim(meta), meta["hidden"], meta["layers"], 2)
    weights = load_file(path)
    actor.load_state_dict({k.removeprefix("actor."): v for k, v in weights.items() if k.startswith("actor.")})
    return actor, meta


if __name__ == "__main__":
    actor, meta = load_actor(sys.argv[1])
    obs = torch.tensor([[float(x) for x in sys.argv[2 : 2 + obs_dim(meta)]]])
    with torch.no_grad():
        print(json.dumps(actor(obs)[0].tolist()))
