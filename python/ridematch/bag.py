"""Evaluating recorded bags from Python: the same numbers as ``ridematch evaluate --json``.

    import ridematch
    result = ridematch.bag.evaluate("bags/<run-id>", replay_policies=["fixed:30", "rule"])
    result["results"][0]["metrics"]["avg_wait_drained_s"]
"""

from __future__ import annotations

import json
import os
from typing import Any

from . import _native


def evaluate(
    bag: str | os.PathLike,
    replay_policies: list[str] | tuple[str, ...] = (),
    *,
    allow_partial: bool = False,
    data: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Metrics of the recorded policy from the bag alone, and of each replay policy on the bag's
    recorded demand (``ridematch evaluate --json --bag BAG --replay-policy P …``).

    Raises RuntimeError with the reason when the bag is not a complete, intact recording (unless
    ``allow_partial``: then what it holds is evaluated), is not a bag, or a policy is unknown.
    """
    text = _native.evaluate_bag(
        os.fspath(bag),
        list(replay_policies),
        allow_partial=allow_partial,
        data=None if data is None else os.fspath(data),
    )
    return json.loads(text)
