"""Type stubs of the Rust extension module (python/src/lib.rs)."""

from os import PathLike
import numpy as np
import numpy.typing as npt

RAW_FIELDS: list[str]

def core_version() -> str: ...
def rust_vec_env_steps_per_s(
    num_envs: int,
    vec_steps: int,
    *,
    mode: str | None = None,
    scenario: str = "paper",
    seed: int = 1,
    data: str | PathLike[str] | None = None,
) -> float:
    """Environment steps/s of ridematch's Rust VecEnv (random actions): the yardstick."""
def evaluate_bag(
    bag: str | PathLike[str],
    replay_policies: list[str] = ...,
    allow_partial: bool = False,
    data: str | PathLike[str] | None = None,
) -> str:
    """What `ridematch evaluate --json` prints for the bag, as a JSON string."""

def save_actor(
    path: str | PathLike[str],
    layers: list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]],
    meta: str,
) -> None:
    """Writes an actor as a ridematch checkpoint (see `ridematch.policy.save_actor`)."""

def actor_logits(path: str | PathLike[str], obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """ridematch's logits [wait, match now] of a checkpoint for each observation row."""

class VecEnv:
    def __init__(
        self,
        num_envs: int,
        *,
        mode: str | None = None,
        scenario: str = "paper",
        observation: str = "paper",
        observe_time: bool = True,
        pbrs: bool = True,
        reward_target: str | None = None,
        split: str = "training",
        autoreset: str = "next_step",
        data: str | PathLike[str] | None = None,
    ) -> None: ...
    @property
    def num_envs(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def mode(self) -> str: ...
    @property
    def scenario(self) -> str: ...
    @property
    def duration_s(self) -> int: ...
    @property
    def raw_fields(self) -> list[str]: ...
    @property
    def obs_scales_json(self) -> str: ...
    @property
    def pbrs(self) -> bool: ...
    def episode_seed(self, env: int, episode: int) -> int: ...
    def reset(
        self, seed: int | None = None, mask: list[bool] | None = None
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]: ...
    def step(
        self, actions: npt.NDArray[np.int64]
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        list[str | None],
        list[npt.NDArray[np.float32] | None] | None,
    ]: ...
