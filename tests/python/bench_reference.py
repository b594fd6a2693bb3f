"""Reference solvers on the instances written by `ridematch bench`.

Usage: python bench_reference.py INSTANCE_DIR REPEATS
Prints a JSON list of {instance, solver, median_ms, objective}. Assignment instances are
row-major float64 cost matrices (SciPy's linear_sum_assignment); pairing instances are
(first, second, integer weight) float64 triples (networkx's max_weight_matching, exact on
integer weights).
"""
import json
import pathlib
import statistics
import sys
import time

import networkx as nx
import numpy as np
from scipy.optimize import linear_sum_assignment


def timed(fn, repeats):
    samples, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median_low(samples), result


def main():
    root = pathlib.Path(sys.argv[1])
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    out = []
    for inst in json.loads((root / "index.json").read_text()):
        data = np.fromfile(root / f"{inst['name']}.f64", dtype="<f8")
        if inst["kind"] == "assignment":
            cost = data.reshape(inst["rows"], inst["cols"])
            ms, (r, c) = timed(lambda: linear_sum_assignment(cost), repeats)
            out.append({"instance": inst["name"], "solver": "scipy linear_sum_assignment",
                        "median_ms": ms, "objective": float(cost[r, c].sum())})
        else:
            edges = data.reshape(-1, 3)
            graph = nx.Graph()
            graph.add_weighted_edges_from((int(a), int(b), int(w)) for a, b, w in edges)
            # networkx is pure Python: time the big instance once.
            reps = repeats if inst["vertices"] <= 200 else 1
            ms, matching = timed(lambda: nx.max_weight_matching(graph), reps)
            weight = sum(graph[a][b]["weight"] for a, b in matching)
            out.append({"instance": inst["name"], "solver": "networkx max_weight_matching",
                        "median_ms": ms, "objective": float(weight)})
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
