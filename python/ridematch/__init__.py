"""ridematch from Python: the match-timing MDP as Gymnasium environments stepped in Rust
(`ridematch.gym`), and the evaluation of recorded bags (`ridematch.bag`).

Importing ridematch registers ``ridematch/MatchTiming-v0`` with Gymnasium::

    import gymnasium, ridematch
    envs = gymnasium.make_vec("ridematch/MatchTiming-v0", num_envs=4, mode="hailing", scenario="day")

The package never loads libtorch: it builds on ridematch's core (no ROS, no torch), so it lives
happily next to PyTorch, Stable-Baselines3 or RLlib in one process.
"""

from . import _native
from .gym import ENV_ID, MatchTimingEnv, MatchTimingVectorEnv, register_envs
from . import bag

__version__ = _native.core_version()
__all__ = ["ENV_ID", "MatchTimingEnv", "MatchTimingVectorEnv", "bag", "register_envs"]

register_envs()
