"""Benchmark: environment steps/s through the Python vector environment against ridematch's own
Rust VecEnv (what `ridematch train` steps), on the same machine, scenario and mode, random
actions, in one process, one after the other.

    python python/benches/env_steps.py [--num-envs 8] [--vec-steps 3000] [--scenario paper] [--json FILE]

Prints one row per mode: the medians of alternating runs, and their ratio (Python / Rust; the
goal is ≥ 0.7).
"""

import argparse
import json
import time

import gymnasium
import numpy as np

import ridematch
from ridematch import _native


def python_steps_per_s(mode, scenario, num_envs, vec_steps, seed):
    envs = gymnasium.make_vec(ridematch.ENV_ID, num_envs=num_envs, mode=mode, scenario=scenario, split="training")
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 2, size=(vec_steps, num_envs))
    envs.reset(seed=seed)
    start = time.perf_counter()
    for a in actions:
        envs.step(a)
    secs = time.perf_counter() - start
    envs.close()
    return vec_steps * num_envs / secs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--vec-steps", type=int, default=3000)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5, help="runs of each, alternating; medians are reported")
    ap.add_argument("--json", help="also write the measurements here")
    args = ap.parse_args()
    rows = []
    print(f"{'mode':<8} {'python vector env':>18} {'rust VecEnv':>14} {'ratio':>7}   ({args.num_envs} envs, {args.vec_steps} vector steps, {args.scenario}, random actions; env steps/s)")
    for mode in ["hailing", "pooling"]:
        # Warm both up once (the distance table is read from the disk cache the first time).
        python_steps_per_s(mode, args.scenario, args.num_envs, 10, args.seed)
        # Alternating runs, the median of each: the two share the machine's ups and downs.
        pys, rusts = [], []
        for _ in range(args.repeats):
            pys.append(python_steps_per_s(mode, args.scenario, args.num_envs, args.vec_steps, args.seed))
            rusts.append(_native.rust_vec_env_steps_per_s(args.num_envs, args.vec_steps, mode=mode, scenario=args.scenario, seed=args.seed))
        py, rust = float(np.median(pys)), float(np.median(rusts))
        rows.append({"mode": mode, "python_steps_per_s": py, "rust_steps_per_s": rust, "ratio": py / rust,
                     "num_envs": args.num_envs, "vec_steps": args.vec_steps, "scenario": args.scenario})
        print(f"{mode:<8} {py:>18.0f} {rust:>14.0f} {py / rust:>7.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
