"""Scene types of GT lanes for per-type evaluation (agent/eval/scenes.py)."""

import numpy as np
import pytest

from agent.eval import synthetic
from agent.eval.scenes import Scene, classify

EXTENT_M = 51.2


@pytest.mark.parametrize(
    ("lanes", "want"),
    [
        (synthetic.straight(), Scene("straight", 2, False)),
        (synthetic.straight(lanes_per_dir=2), Scene("straight", 2, True)),
        (synthetic.straight(angle_deg=30.0), Scene("straight", 2, False)),
        # through the frame's corners: the arm at (-h, -h) straddles the start of the perimeter
        (synthetic.straight(angle_deg=45.0, lanes_per_dir=2), Scene("straight", 2, True)),
        (synthetic.curve(), Scene("curve", 2, False)),  # oblique at the border: 3.2 m lanes 6 m apart along it
        (synthetic.curve(lanes_per_dir=2), Scene("curve", 2, True)),
        (synthetic.junction((0.0, 90.0)), Scene("curve", 2, False)),  # a corner of two roads
        (synthetic.t_junction(), Scene("t_junction", 3, False)),
        (synthetic.four_way(), Scene("four_way", 4, False)),
        (synthetic.four_way(lanes_per_dir=2), Scene("four_way", 4, True)),
        (synthetic.junction((0.0, 45.0, 90.0, 180.0, 270.0)), Scene("other", 5, False)),
    ],
)
def test_synthetic_scenes_are_classified(lanes, want) -> None:
    assert classify(lanes.xy_m, EXTENT_M) == want


def test_lanes_that_never_reach_the_border_make_no_arm() -> None:
    stub = np.array([[-5.0, 0.0], [5.0, 0.0]])  # e.g. a junction's connection lane alone in view
    assert classify([stub], EXTENT_M) == Scene("other", 0, False)
    assert classify([], EXTENT_M) == Scene("other", 0, False)


def test_only_the_part_inside_the_frame_counts() -> None:
    # a four-way junction 40 m east of the ego: only its west arm's road reaches into the frame
    lanes = synthetic.four_way()
    shifted = [p + [40.0, 0.0] for p in lanes.xy_m]
    assert classify(shifted, EXTENT_M) == Scene("other", 1, False)
