"""Training from Python (needs PyTorch and stable-baselines3, so it runs in the torch venv through
tests/python_package.rs): SB3's PPO learns on `RidematchVecEnv`, `export` writes its actor as a
ridematch checkpoint, ridematch's forward pass gives SB3's logits, and `simulate` runs it; the
CleanRL-style example trains and saves a checkpoint `simulate` runs.
"""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")
import torch  # noqa: E402  (after the skip: only where SB3 is)

import ridematch  # noqa: E402
from ridematch.sb3 import RidematchVecEnv, export  # noqa: E402


def binary():
    path = os.environ.get("RIDEMATCH_BIN") or shutil.which("ridematch")
    if not path:
        pytest.fail("no ridematch binary: set RIDEMATCH_BIN (tests/python_package.rs does)")
    return path


# Pooling's matching is slow: there the paper's observation without shaping (no batch solved on
# skipped ticks) keeps the test short.
@pytest.mark.parametrize("mode,observation,pbrs", [("hailing", "extended", True), ("pooling", "paper", False)])
def test_an_sb3_policy_exports_to_a_checkpoint_ridematch_runs(mode, observation, pbrs, tmp_path):
    torch.set_num_threads(1)
    envs = RidematchVecEnv(2, mode=mode, scenario="paper", observation=observation, pbrs=pbrs)
    model = sb3.PPO("MlpPolicy", envs, n_steps=128, batch_size=64, n_epochs=2, seed=1, device="cpu")
    model.learn(512)
    path = tmp_path / "actor.safetensors"
    export(model, envs, path)
    meta = json.loads(path.with_suffix(".json").read_text())
    assert (meta["mode"], meta["hidden"], meta["layers"]) == (mode, 64, 2)
    assert meta["scales"]["features"] == observation and meta["pbrs"] == pbrs and meta["global_step"] >= 512

    # ridematch's forward pass is SB3's, on the observations of an evaluation episode.
    eval_envs = ridematch.MatchTimingVectorEnv(1, mode=mode, scenario="paper", observation=observation, pbrs=pbrs, split="evaluation")
    obs, _ = eval_envs.reset(seed=3)
    rows = [obs[0]]
    for _ in range(200):
        action, _ = model.predict(obs, deterministic=True)
        obs, *_ = eval_envs.step(action)
        rows.append(obs[0])
    rows = np.stack(rows)
    with torch.no_grad():
        theirs = model.policy.get_distribution(torch.as_tensor(rows)).distribution.logits.numpy()
    ours = ridematch.policy.logits(path, rows)
    # Categorical logits are normalised by torch (log-softmax): compare the difference, which
    # decides (match when the second is larger).
    np.testing.assert_allclose(ours[:, 1] - ours[:, 0], theirs[:, 1] - theirs[:, 0], atol=1e-4)

    out = subprocess.run(
        [binary(), "simulate", "--scenario", "paper", "--mode", mode, "--policy", f"ppo:{path}",
         "--episodes", "2", "--seed", "3", "--json", "--per-episode"],
        check=True, capture_output=True, text=True).stdout
    metrics = json.loads(out)["results"][0]["episode_metrics"]
    assert len(metrics) == 2 and all(m["ticks"] == 600 and m["requests"] > 0 for m in metrics)


def test_the_adapter_reports_episodes_as_sb3_expects():
    envs = RidematchVecEnv(2, mode="hailing", scenario="paper")
    envs.seed(4)
    obs = envs.reset()
    assert obs.shape == (2, 6)
    for t in range(600):
        obs, rewards, dones, infos = envs.step(np.ones(2, dtype=np.int64))
        assert dones.all() == (t == 599)
    assert infos[0]["episode"]["l"] == 600 and "terminal_observation" in infos[0]
    assert infos[1]["episode_metrics"]["ticks"] == 600
    assert obs.shape == (2, 6), "auto-reset: the next episode's first observation"


def test_the_cleanrl_style_example_trains_and_saves_a_checkpoint_ridematch_runs(tmp_path):
    example = os.path.join(os.path.dirname(__file__), "..", "examples", "cleanrl_ppo.py")
    out = tmp_path / "run"
    subprocess.run([os.sys.executable, example, "--num-envs", "2", "--total-timesteps", "1280", "--out", str(out)],
                   check=True, capture_output=True, text=True)
    meta = json.loads((out / "actor.json").read_text())
    assert (meta["mode"], meta["hidden"], meta["layers"], meta["global_step"]) == ("hailing", 64, 2, 1280)
    result = subprocess.run(
        [binary(), "simulate", "--scenario", "paper", "--mode", "hailing", "--policy", f"ppo:{out / 'actor.safetensors'}",
         "--episodes", "1", "--json", "--per-episode"],
        check=True, capture_output=True, text=True).stdout
    assert json.loads(result)["results"][0]["episode_metrics"][0]["ticks"] == 600
