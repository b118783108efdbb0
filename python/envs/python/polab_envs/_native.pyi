"""The native module: polab's environments, built in Rust (see src/lib.rs)."""

import numpy as np
from numpy.typing import NDArray

# The buffers are float32 NumPy arrays (any float32 buffer works).
Floats = NDArray[np.float32]

def ids() -> list[str]:
    """Every native id of polab's registry, in registration order."""

def spec_json(id: str) -> str:
    """The spec of the native id `id` as JSON, every parameter of its kind filled in."""

def heuristic_episodes(
    id: str, episodes: int, seed: int, params_json: str = "{}"
) -> list[tuple[float, float, int]]:
    """Return, cost and length of `episodes` episodes of the heuristic, run in Rust."""

class Env:
    """A polab environment; `polab_envs.PolabEnv` is the Gymnasium environment around it."""

    def __init__(self, id: str, params_json: str = "{}", window: int | None = 1) -> None:
        """Builds `id` with the overrides `params_json`; `window=None` means L frames."""

    @property
    def id(self) -> str:
        """The registered id."""

    @property
    def seq_length(self) -> int:
        """L, the id's window length (its `seq_length`, after overrides)."""

    @property
    def max_episode_steps(self) -> int | None:
        """polab's own time limit, or None."""

    @property
    def frame_low(self) -> list[float]:
        """Lower bounds of one frame."""

    @property
    def frame_high(self) -> list[float]:
        """Upper bounds of one frame."""

    @property
    def action_dim(self) -> int:
        """Number of action components (each in [-1, 1])."""

    @property
    def window(self) -> int:
        """Frames per observation (1: single frames)."""

    def reset(self, seed: int | None, out: Floats) -> None:
        """Starts an episode and writes its first observation into the float32 buffer `out`."""

    def step(self, action: Floats, out: Floats) -> tuple[float, float, bool, bool]:
        """Applies `action`, writes the observation into `out`; reward, cost, ends."""

    def heuristic_action(self, out: Floats) -> None:
        """Writes the heuristic controller's action for the current observation into `out`."""

    def render_svg(self) -> str:
        """The current state drawn as a standalone SVG document."""
