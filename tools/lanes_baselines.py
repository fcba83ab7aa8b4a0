"""Sanity baselines of the lane graph fit on synthetic scenes: GT field (upper bound) and uninformed field.

For each scene: IoU, F1 and paper-protocol F1 (docs/method.md §10) and GEO/TOPO F1 (map_metrics) of the
graph fitted to the field rendered from the scene's ground-truth lanes, beside the protocol's own
ceiling (the GT lanes drawn as the prediction) and the uninformed field's graph (lower bound).
`python tools/lanes_baselines.py [--tau 1.5]`
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from agent.eval import synthetic  # noqa: E402
from agent.eval.baselines import gt_field, uninformed_field  # noqa: E402
from agent.eval.field_metrics import graph_scores  # noqa: E402
from agent.eval.map_metrics import crop_lanes, map_scores  # noqa: E402
from agent.lanes.config import LaneGraphConfig  # noqa: E402
from agent.lanes.fit import LaneGraphFitter  # noqa: E402
from agent.lanes.raster import Grid  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tau", type=float, default=LaneGraphConfig().max_nll_per_m, help="max_nll_per_m")
    args = parser.parse_args()
    grid = Grid()
    fitter = LaneGraphFitter(LaneGraphConfig(max_nll_per_m=args.tau), grid)
    half = grid.extent_m / 2
    flat = uninformed_field(grid)
    lower = fitter.fit(flat.slp, flat.dp, flat.feasible)
    print(f"tau_m = {args.tau} nats/m; uninformed field: {len(lower.paths)} paths")
    print(
        f"{'scene':16s} {'IoU':>6s} {'F1':>6s} {'F1pap':>6s} {'GEO':>6s} {'TOPO':>6s} | ceiling IoU  F1"
        f" | uninformed IoU  F1  F1pap"
    )
    for name, make in synthetic.SCENES.items():
        lanes = make()
        f = gt_field(lanes, grid)
        graph = fitter.fit(f.slp, f.dp, f.feasible)
        s = graph_scores(graph.edge_polylines_m(), lanes.xy_m, f.feasible, grid)
        m = map_scores(graph.lanes(), crop_lanes(lanes, np.array([-half, -half]), np.array([half, half])))
        c = graph_scores(lanes.xy_m, lanes.xy_m, f.feasible, grid)
        u = graph_scores(lower.edge_polylines_m(), lanes.xy_m, f.feasible, grid)
        print(
            f"{name:16s} {s.iou:6.3f} {s.f1:6.3f} {s.f1_paper:6.3f} {m.geo_f1:6.3f} {m.topo_f1:6.3f} |"
            f"      {c.iou:5.3f} {c.f1:5.3f} |      {u.iou:8.3f} {u.f1:5.3f} {u.f1_paper:5.3f}"
        )


if __name__ == "__main__":
    main()
