"""`[agent.inference]` and `[agent.world_model]`: online inference and the optional completion before it.

Its own module so that config loads without torch. The world model is off by default until the learner has
published world-model weights; off, DSLP runs on the partial observation (docs/method.md §12).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from core.config import Section


class InferenceConfig(Section):
    """`[agent.inference]`."""

    rate_hz: float = Field(2.0, gt=0)  # inferences per second of sensor time
    grid_px: int = Field(128, ge=16)  # N of the net's crop (docs/method.md §1): the learner's [learner.labels] grid
    resolution_m: float = Field(0.4, gt=0)
    torch_threads: int = Field(1, ge=1)
    device: Literal["cpu", "cuda"] = "cpu"  # where the DSLP net runs; cuda fails at start where there is none
    lane_map_update_s: float = Field(2.0, gt=0)  # wall seconds between lane-map refits
    lane_map_max_refits: int = Field(2, ge=1)  # tiles refitted per lane-map update at most (bounds its cost)
    thread_nice: int = Field(2, ge=0, le=19)  # the inference thread's own nice (Linux nice is per thread)
    lanes_nice: int = Field(2, ge=0, le=19)  # the lane fit and lane map run in a child process at this nice
    fetch_timeout_s: float = Field(5.0, gt=0)  # a weights query gives up after this
    hmac_key_env: str = "DSLP_WEIGHTS_KEY"  # env var with the weights HMAC key; unset = unsigned weights


class WorldModelConfig(Section):
    """`[agent.world_model]`: whether and how inference completes x before DSLP."""

    enabled: bool = False
    tries: int = Field(10, ge=1, le=100)  # rejection-sampling top-down passes per completion
    trajectory_past_s: float = Field(10.0, gt=0)  # live conditioning: tracks of this long before now
