"""`[agent.world_model]`: completing the present crop with the predictive world model (METHOD.md 12).

Off by default until the learner has published world-model weights; off, DSLP runs on the partial
observation with D and F as in METHOD.md 6 and 9 (the ablation of the paper's ablation row 2).
"""

from __future__ import annotations

from pydantic import Field

from replay.config import Section


class WorldModelConfig(Section):
    """`[agent.world_model]`: whether and how inference completes x before DSLP."""

    enabled: bool = False
    tries: int = Field(10, ge=1, le=100)  # rejection-sampling top-down passes per completion
    trajectory_past_s: float = Field(10.0, gt=0)  # live conditioning: tracks of this long before now
