"""The Python package against the command line: the environments are the MDP of `ridematch
train`, their episodes those of `ridematch simulate`, and `ridematch.bag` evaluates like
`ridematch evaluate`.

Needs the `ridematch` binary (RIDEMATCH_BIN, else on PATH); `test_a_recorded_bag_*` also needs a
bag (RIDEMATCH_TEST_BAG). tests/python_package.rs runs this file with both.
"""

import json
import os
import shutil
import subprocess

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import ridematch

# Short episodes keep the suite quick; `paper` is 600 s and not drained (one step per second).
SCENARIO = "paper"


def binary():
    path = os.environ.get("RIDEMATCH_BIN") or shutil.which("ridematch")
    if not path:
        pytest.fail("no ridematch binary: set RIDEMATCH_BIN (tests/python_package.rs does)")
    return path


def simulate(mode, policy, episodes, seed, split="evaluation"):
    out = subprocess.run(
        [binary(), "simulate", "--scenario", SCENARIO, "--mode", mode, "--policy", policy,
         "--episodes", str(episodes), "--seed", str(seed), "--split", split, "--json", "--per-episode"],
        check=True, capture_output=True, text=True).stdout
    return json.loads(out)["results"][0]["episode_metrics"]


def run_fixed(envs, k, seed):
    """Drives every environment through one episode with fixed:k (match when ΔT ≥ k, as
    `policy::baseline` decides) and returns each one's episode metrics."""
    _, info = envs.reset(seed=seed)
    metrics = [None] * envs.num_envs
    while any(m is None for m in metrics):
        actions = (info["since_last_match_s"] >= k).astype(np.int64)
        _, _, terminated, truncated, info = envs.step(actions)
        assert not truncated.any()
        for i in np.flatnonzero(terminated):
            if metrics[i] is None:
                assert info["_episode_metrics"][i]
                metrics[i] = info["episode_metrics"][i]
    return metrics


@pytest.mark.parametrize("mode,k", [("hailing", 30), ("pooling", 40)])
def test_fixed_k_from_python_gives_exactly_the_metrics_of_simulate(mode, k):
    envs = gymnasium.make_vec(ridematch.ENV_ID, num_envs=3, mode=mode, scenario=SCENARIO, split="evaluation")
    assert envs.unwrapped.mode == mode
    ours = run_fixed(envs, k, seed=7)
    theirs = simulate(mode, f"fixed:{k}", episodes=3, seed=7)
    assert ours == theirs


def test_after_an_autoreset_the_next_episodes_of_the_family_follow():
    # Environment i's second episode is episode N + i of simulate.
    envs = ridematch.MatchTimingVectorEnv(2, mode="hailing", scenario=SCENARIO, split="validation")
    first = run_fixed(envs, 20, seed=3)
    # With next-step autoreset the step after the last one starts the next episode.
    _, _, terminated, _, info = envs.step(np.zeros(2, dtype=np.int64))
    assert not terminated.any() and (info["t"] == 0).all()
    second = [None, None]
    while any(m is None for m in second):
        actions = (info["since_last_match_s"] >= 20).astype(np.int64)
        _, _, terminated, _, info = envs.step(actions)
        for i in np.flatnonzero(terminated):
            second[i] = second[i] or info["episode_metrics"][i]
    assert first + second == simulate("hailing", "fixed:20", episodes=4, seed=3, split="validation")
    assert envs.episode_seed(1, 1) != envs.episode_seed(0, 1)


def test_make_vec_in_both_modes_and_both_observations():
    for mode in ["hailing", "pooling"]:
        for observation, dim in [("paper", 6), ("extended", 13)]:
            envs = gymnasium.make_vec(ridematch.ENV_ID, num_envs=4, mode=mode, scenario="day", observation=observation)
            obs, info = envs.reset(seed=1)
            assert obs.shape == (4, dim) and obs.dtype == np.float32
            assert envs.single_observation_space.contains(obs[0])
            obs, rewards, terminated, truncated, info = envs.step(np.ones(4, dtype=np.int64))
            assert rewards.shape == (4,) and np.isfinite(rewards).all()
            assert set(ridematch._native.RAW_FIELDS) <= set(info)
            envs.close()


def test_the_single_environment_passes_gymnasiums_checker_and_is_deterministic():
    env = gymnasium.make(ridematch.ENV_ID, mode="pooling", scenario=SCENARIO)
    check_env(env.unwrapped, skip_render_check=True)
    seed_of = env.unwrapped._vec.episode_seed
    a, _ = env.reset(seed=11)
    world_11 = seed_of(0, 0)
    b, _ = env.reset(seed=11)
    assert (a == b).all() and seed_of(0, 0) == world_11
    env.reset(seed=12)
    assert seed_of(0, 0) != world_11, "another seed, another episode"
    # One episode through, with the metrics on its last step.
    env.reset(seed=11)
    steps, done, info = 0, False, {}
    while not done:
        _, reward, done, truncated, info = env.step(1)
        assert isinstance(reward, float) and not truncated
        steps += 1
    assert steps == 600 and info["episode_metrics"]["ticks"] == 600


def test_same_step_and_disabled_autoreset():
    envs = ridematch.MatchTimingVectorEnv(2, mode="hailing", scenario=SCENARIO, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=5)
    for _ in range(599):
        _, _, terminated, _, info = envs.step(np.ones(2, dtype=np.int64))
        assert not terminated.any()
    obs, _, terminated, _, info = envs.step(np.ones(2, dtype=np.int64))
    assert terminated.all() and info["_final_obs"].all() and info["_episode_metrics"].all()
    assert (info["t"] == 0).all(), "the returned observation is the next episode's first"
    assert info["final_obs"][0].shape == obs[0].shape

    envs = ridematch.MatchTimingVectorEnv(2, mode="hailing", scenario=SCENARIO, autoreset_mode="disabled")
    envs.reset(seed=5)
    for _ in range(600):
        _, _, terminated, _, _ = envs.step(np.ones(2, dtype=np.int64))
    assert terminated.all()
    with pytest.raises(RuntimeError, match="has ended: reset it first"):
        envs.step(np.ones(2, dtype=np.int64))
    _, info = envs.reset(options={"reset_mask": np.array([True, True])})
    assert (info["t"] == 0).all()


def test_bad_arguments_are_clear_python_exceptions():
    with pytest.raises(ValueError, match="mode `flying` is none of hailing, pooling"):
        ridematch.MatchTimingVectorEnv(1, mode="flying")
    with pytest.raises(ValueError, match="observation `full` is none of"):
        ridematch.MatchTimingVectorEnv(1, observation="full")
    with pytest.raises(ValueError, match="split `test` is none of"):
        ridematch.MatchTimingVectorEnv(1, split="test")
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        ridematch.MatchTimingVectorEnv(0)
    with pytest.raises(RuntimeError, match="nowhere"):
        ridematch.MatchTimingVectorEnv(1, scenario="nowhere")
    envs = ridematch.MatchTimingVectorEnv(2, scenario=SCENARIO)
    with pytest.raises(RuntimeError, match="before reset"):
        envs.step(np.zeros(2, dtype=np.int64))
    envs.reset(seed=1)
    with pytest.raises(ValueError, match="neither 0 \\(wait\\) nor 1"):
        envs.step(np.array([0, 2]))
    with pytest.raises(ValueError, match="1 actions for 2 environments"):
        envs._native.step(np.array([0], dtype=np.int64))
    with pytest.raises(ValueError, match="one seed"):
        envs.reset(seed=[1, 2])


def test_a_recorded_bag_evaluates_as_the_command_line_does():
    bag = os.environ.get("RIDEMATCH_TEST_BAG")
    if not bag:
        pytest.fail("no bag: set RIDEMATCH_TEST_BAG (tests/python_package.rs does)")
    ours = ridematch.bag.evaluate(bag, replay_policies=["fixed:30", "first-dispatch"])
    cli = json.loads(subprocess.run(
        [binary(), "evaluate", "--bag", bag, "--json", "--replay-policy", "fixed:30", "--replay-policy", "first-dispatch"],
        check=True, capture_output=True, text=True).stdout)
    assert ours == cli
    assert [r["policy"] for r in ours["results"]][1:] == ["fixed:30 (replay)", "first-dispatch (replay)"]
    with pytest.raises(RuntimeError, match="neither a bag directory nor an .mcap"):
        ridematch.bag.evaluate("/nonexistent")
