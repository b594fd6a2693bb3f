"""Start-up benchmark: how long until a command answers or a node is ready (median of N runs).

usage: bench_startup.py RIDEMATCH_BIN [N]

Commands: `topics`, `--version`, `match` of an empty road batch (distance table from the cache;
the first, uncached run is reported apart). Nodes: time from spawn until the node logs
`ready as …` (its DDS entities exist and its spinner runs); run inside a private network
namespace (launch_scripts/bench.sh does that). Prints a Markdown table.
"""
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

BIN = sys.argv[1]
N = int(sys.argv[2]) if len(sys.argv) > 2 else 5


def timed(args, **kw):
    t0 = time.perf_counter()
    subprocess.run([BIN, *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **kw)
    return time.perf_counter() - t0


def until_ready(args):
    t0 = time.perf_counter()
    p = subprocess.Popen([BIN, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:
            if "ready as" in line:
                return time.perf_counter() - t0
        raise SystemExit(f"{args} exited without getting ready")
    finally:
        p.kill()
        p.wait()


def main():
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        batch = os.path.join(tmp, "empty.json")
        with open(batch, "w") as f:
            json.dump({"mode": "hailing", "distance": "road", "requests": [], "drivers": []}, f)
        cold_env = dict(os.environ, RIDEMATCH_CACHE=os.path.join(tmp, "cache"))
        rows.append(("`match` (road, empty batch, no cache yet: builds the table)", timed(["match", batch], env=cold_env)))
        for label, args in [
            ("`--version`", ["--version"]),
            ("`topics`", ["topics"]),
            ("`match` (road, empty batch, cached table)", ["match", batch]),
        ]:
            timed(args)  # warm the cache and the page cache
            rows.append((label, statistics.median(timed(args) for _ in range(N))))
        for node, extra in [
            ("matcher", ["--once"]),
            ("match-maker", []),
            ("recorder", ["--out", os.path.join(tmp, "bag")]),
            ("demand-generator", []),
        ]:
            until_ready(["node", node, *extra])
            rows.append((f"node `{node}` until ready", statistics.median(until_ready(["node", node, *extra]) for _ in range(N))))
    print("| what | median wall time |\n|---|---|")
    for label, s in rows:
        print(f"| {label} | {s * 1000:.1f} ms |")


if __name__ == "__main__":
    main()
