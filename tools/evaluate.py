"""Evaluate a run against simulation ground truth: DSLP fields and graphs per sample, and the lane map.

Per sample (docs/method.md §6 and 10; samples of the run's replay store, unaugmented, heading-up, at
least --spacing-m apart, docs/method.md §13): NLL_SLP (over N_obs and over all cells), NLL_DP,
directional accuracy, IoU, F1 and paper-protocol F1 of the graph fitted to
  model       the field predicted from the present crop by the weights given with --weights,
  gt_field    a field rendered from the sample's GT lanes (upper bound of the fitting alone, every cell feasible),
  uninformed  SLP 0.5 and a uniform DP (lower bound),
  model_wm    with --world-model: the same DSLP weights on a world-model completion x_hat of the present
              crop, with F = {r_hat = 1} (docs/method.md §9 and 12; the ablation of docs/method.md §11, row 2),
the model and the uninformed field with the sample's feasible set F = {r >= 0.5} (docs/method.md §9, no world model),
and the protocol's own ceiling (the GT lanes drawn as the prediction). The same per scene type of the
sample's GT lanes (agent/eval/scenes.py: straight, curve, t_junction, four_way, other; multi_lane on top).
Map level (agent/eval/map_metrics.py GEO/TOPO, agent/eval/apls.py APLS): the run's lane_map.geojson, and lane maps
fused here from the evaluated samples' fields, against gt/lanes.geojson inside the area the
evaluated samples' frames cover.

`PYTHONPATH=. python tools/evaluate.py RUN_DIR [--weights W] [--replay PATH] [--out DIR] [--worst]` writes
evaluation.json and evaluation.png (input | SLP | DP wheel | graph over GT, one row per sample; with
--worst the samples where the first source's graph has the lowest IoU).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
from dataclasses import asdict, replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import shapely  # noqa: E402
import torch  # noqa: E402

from agent.eval.apls import apls  # noqa: E402
from agent.eval.baselines import LaneField, gt_field  # noqa: E402
from agent.eval.field_metrics import graph_scores  # noqa: E402
from agent.eval.map_metrics import lanes_within, map_scores  # noqa: E402
from agent.eval.panel import panel_row, write_panel  # noqa: E402
from agent.eval.per_sample import (  # noqa: E402
    SampleEvaluator,
    WorldTruth,
    sample_truth,
    summarise,
    summarise_by,
)
from agent.eval.scenes import KINDS, classify  # noqa: E402
from agent.lanes.config import LaneGraphConfig, LaneMapConfig  # noqa: E402
from agent.lanes.fit import LaneGraphFitter  # noqa: E402
from agent.lanes.geojson import geojson_to_lanes  # noqa: E402
from agent.lanes.graph import Lanes  # noqa: E402
from agent.lanes.lane_map import LaneMap  # noqa: E402
from agent.lanes.raster import T_world_grid  # noqa: E402
from agent.models.dslp import DslpNet, network_input  # noqa: E402
from agent.models.world_model.net import ROAD_ONE, WorldModelNet, complete, grid_mismatch  # noqa: E402
from agent.perception.bev.input import road_evidence
from agent.run_dir import read_run_geojson  # noqa: E402
from agent.weights.manifest import Manifest  # noqa: E402
from core.cli_support import setup_logging  # noqa: E402
from core.errors import DslpError, WeightsError  # noqa: E402
from learner.config import AugmentConfig, LabelConfig, LearnerConfig  # noqa: E402
from learner.labels import LabelMaker  # noqa: E402
from learner.split import split_keys  # noqa: E402
from learner.weights import WeightsDir  # noqa: E402
from learner.world_model.data import PairMaker  # noqa: E402
from replay.schema import Sample  # noqa: E402
from replay.store import ReplayReader  # noqa: E402

log = logging.getLogger("evaluate")

MISPLACED_M = 0.5  # median distance of a sample's GT lanes from the run's world GT beyond which it is skipped
_VERSION_FILE = re.compile(r"^v(\d{6})\.(json|safetensors)$")


def load_weights(path: Path) -> tuple[DslpNet, Manifest]:
    """A verified model from a weights directory (newest version) or one of its vNNNNNN files."""
    m = _VERSION_FILE.match(path.name)
    if path.is_file() and m:
        return WeightsDir(path.parent).load(int(m.group(1)))
    if path.is_dir():
        return WeightsDir(path).load()
    raise DslpError(f"--weights {path}: give a learner weights directory or one of its vNNNNNN.json files")


def load_world_model(path: Path) -> WorldModelNet:
    """Verified world-model weights from one wm-vNNNNNN.json (or .safetensors) of a weights directory."""
    m = re.match(r"^wm-v(\d{6})\.(json|safetensors)$", path.name)
    if not (path.is_file() and m):
        raise DslpError(f"--world-model {path}: give one wm-vNNNNNN.json of a learner's weights directory")
    return WeightsDir(path.parent, kind="world_model").load(int(m.group(1)))[0]


def predict(model: DslpNet, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(SLP (N, N), DP (M, N, N)) float32 probabilities of the model on one BEV (9, N, N) in [0, 1]."""
    with torch.inference_mode():
        out = model(network_input(torch.from_numpy(np.ascontiguousarray(bev, np.float32))[None]))
        return torch.sigmoid(out.slp)[0, 0].numpy(), torch.softmax(out.dp, dim=1)[0].numpy()


def spaced_samples(reader: ReplayReader, spacing_m: float, limit: int, held_out_share: float | None) -> list[Sample]:
    """Stored samples in insertion order, each at least `spacing_m` from every one taken before.

    With `held_out_share`, only samples of the places a learner with [learner] val_region_share =
    `held_out_share` (and the other keys at their defaults) holds out (learner/split.py): no training
    crop of that learner overlaps their crops.
    """
    keys = list(reversed(reader.newest_keys(len(reader))))
    if held_out_share is not None:
        held = set(split_keys(reader, LearnerConfig(val_region_share=held_out_share)).held_out)
        keys = [k for k in keys if k in held]
    taken: list[Sample] = []
    for robot_id, seq in keys:
        s = reader.load(robot_id, seq)
        xy = s.T_world_sample[:2, 3]
        if all(np.linalg.norm(xy - t.T_world_sample[:2, 3]) >= spacing_m for t in taken):
            taken.append(s)
        if len(taken) >= limit:
            break
    return taken


def frame_polygon(T_world_sample: np.ndarray, extent_m: float) -> shapely.Polygon:
    """The sample's square heading-up frame in the world (T_world_sample is the ego pose, x ahead)."""
    h = extent_m / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    T = T_world_grid(T_world_sample)
    return shapely.Polygon(corners @ T[:2, :2].T + T[:2, 3])


def clean(value):
    """JSON-ready: NaN and inf as None, numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    if isinstance(value, float | np.floating):
        return None if not math.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


class RunEvaluation:
    """Scores the sources of every evaluated sample and fuses their fields into offline lane maps."""

    def __init__(self, model: DslpNet | None, panels: int, worst: bool = False, world: WorldTruth | None = None,
                 world_model: WorldModelNet | None = None, *, baselines: bool = True,
                 input_crop: str = "present") -> None:
        labels = LabelConfig(size_px=256, resolution_m=0.2)  # docs/method.md §10: always the 256 px, 0.2 m/px grid
        self.maker = LabelMaker(labels, AugmentConfig(), train=False)
        self.grid = self.maker.grid
        self.fitter = LaneGraphFitter(LaneGraphConfig(), self.grid)
        self.evaluator = SampleEvaluator(self.fitter)
        self.model = model
        # the model sees, and its graph is fitted on, the grid it was trained on, as in the agent (fast
        # profile: 128 px, 0.4 m/px); its edges are polylines in metres, scored on the 256 px grid (docs/method.md §10)
        # input_crop "full": the full-observation row of docs/method.md §11 sees past + future at test time too
        net_grid = LabelConfig(size_px=model.args.grid_px if model else labels.size_px,
                               resolution_m=model.args.resolution_m if model else labels.resolution_m,
                               input_crop=input_crop)
        self.net_maker = LabelMaker(net_grid, AugmentConfig(), train=False)
        self.net_fitter = LaneGraphFitter(LaneGraphConfig(), self.net_maker.grid)
        self.net_evaluator = SampleEvaluator(self.net_fitter)
        self.world_model = world_model  # completes the model's input on the model's grid, as in the agent
        g = self.net_maker.grid
        if world_model is not None and (problem := grid_mismatch(world_model.args, g.size_px, g.resolution_m)):
            raise WeightsError(f"--world-model refused: {problem}")
        self.pairs = PairMaker(self.net_maker.grid, AugmentConfig(), train=False, condition="present")
        with_wm = ["model_wm"] if model is not None and world_model is not None else []
        self.sources = ((["model"] if model is not None else []) + with_wm
                        + (["gt_field", "uninformed"] if baselines else []))  # fmt: skip
        self.maps = {s: LaneMap(LaneMapConfig(), self.net_fitter if s.startswith("model") else self.fitter)
                     for s in self.sources if s != "uninformed"}
        self.scores: dict[str, list] = {s: [] for s in self.sources}
        self.per_sample: list[dict] = []
        self.rows: list[tuple[float, np.ndarray]] = []  # (IoU of the first source, panel row)
        self.groups: list[list[str]] = []  # per sample: its scene type, "multi_lane", "all"
        self.ceiling: list[float] = []  # per sample: IoU of the GT lanes drawn as the prediction
        self._panels, self._worst, self._world = panels, worst, world
        self.without_gt = 0
        self.misplaced = 0  # GT lanes not where gt/lanes.geojson has them: another run's samples in the store
        self.poses: list[np.ndarray] = []  # (4, 4) ego poses of the evaluated samples

    def add(self, sample: Sample) -> None:
        """Score one sample under every source (samples without GT lanes are counted and skipped)."""
        gt = [lane.xy_m.astype(np.float64) for lane in sample.gt_lanes]
        if not gt:
            self.without_gt += 1
            return
        if self._world is not None and self._world.misplacement_m(gt, sample.T_world_sample) > MISPLACED_M:
            self.misplaced += 1
            return
        self.poses.append(sample.T_world_sample)
        ex = self.maker.make(sample, np.random.default_rng(0))
        feasible = road_evidence(ex.bev) >= 0.5  # F: observed road or unobserved (docs/method.md §9, no world model)
        truth = sample_truth(gt, ex.drivable, self.grid)
        scene = classify(truth.gt_xy_m, self.grid.extent_m)
        self.groups.append([scene.kind, "all"] + (["multi_lane"] if scene.multi_lane else []))
        self.ceiling.append(graph_scores(truth.gt_xy_m, truth.gt_xy_m, truth.drivable, self.grid).iou)
        record = {"robot_id": sample.robot_id, "seq": sample.seq, "stamp_ns": sample.stamp_ns,
                  "scene": asdict(scene), "ceiling_iou": self.ceiling[-1], "sources": {}}  # fmt: skip
        for source in self.sources:
            bev, grid = ex.bev, self.grid
            if source.startswith("model"):
                scores, graph, field, seen, bev = self._score_model(sample, gt, truth, source == "model_wm")
                grid = self.net_maker.grid
            else:
                field = self._field(source, ex.bev, gt, feasible)
                scores, graph = self.evaluator.score(field, truth)
                seen = ex.drivable | ~feasible  # observed: road seen (D) or non-road seen (r < 0.5)
            self.scores[source].append(scores)
            record["sources"][source] = scores.as_dict()
            if source in self.maps:
                self.maps[source].accumulate(field.slp, field.dp, field.feasible, sample.T_world_sample, observed=seen)
            if source == self.sources[0] and (self._worst or len(self.rows) < self._panels):
                self.rows.append((scores.iou, panel_row(bev, field.slp, field.dp, graph, truth.gt_xy_m, grid)))
                if self._worst:  # keep the lowest IoU (NaN: empty union, last)
                    self.rows = sorted(self.rows, key=lambda r: np.nan_to_num(r[0], nan=2.0))[: self._panels]
        self.per_sample.append(record)

    def by_scene(self) -> dict:
        """Per scene type: every source's summary and the protocol's ceiling IoU."""
        ceiling = {g: [c for c, gs in zip(self.ceiling, self.groups, strict=True) if g in gs]
                   for g in sorted({g for gs in self.groups for g in gs})}  # fmt: skip
        return {
            "sources": {s: summarise_by(v, self.groups) for s, v in self.scores.items()},
            "ceiling_iou": {g: float(np.nanmean(v)) if np.isfinite(v).any() else None for g, v in ceiling.items()},
        }

    def _score_model(self, sample: Sample, gt: list[np.ndarray], truth, completed: bool) -> tuple:
        """(scores, graph, field, observed, input BEV) of the model on its own grid; graph scores on the 256 px grid.

        `completed`: DSLP on a world-model completion x_hat of the present crop, with F = {r_hat = 1}
        (docs/method.md §9 and 12; the ablation of docs/method.md §11), seeded per sample.
        """
        ex = self.net_maker.make(sample, np.random.default_rng(0))
        bev, feasible = ex.bev, road_evidence(ex.bev) >= 0.5
        if completed:
            pair = self.pairs.make(sample, np.random.default_rng(0))
            bev = complete(self.world_model, pair.present, pair.observed, pair.traj,
                           generator=torch.Generator().manual_seed(sample.seq)).bev
            feasible = bev[0] >= ROAD_ONE
        field = LaneField(*predict(self.model, bev), feasible)
        scores, graph = self.net_evaluator.score(field, sample_truth(gt, ex.drivable, self.net_maker.grid))
        if self.net_maker.grid != self.grid:
            raster = graph_scores(graph.edge_polylines_m(), truth.gt_xy_m, truth.drivable, self.grid)
            scores = replace(scores, iou=raster.iou, f1=raster.f1, f1_paper=raster.f1_paper)
        return scores, graph, field, ex.drivable | ~feasible, bev

    def _field(self, source: str, bev: np.ndarray, gt: list[np.ndarray], feasible: np.ndarray) -> LaneField:
        if source == "gt_field":
            # the fitting alone: no observation-based F, which on sim crops cuts GT lanes where the segmenter's
            # noisy road posterior dips below 0.5 (IoU 0.30 with F = {r >= 0.5}, about 0.8 without)
            everywhere = np.ones_like(feasible)
            return gt_field(Lanes(tuple(gt), tuple(() for _ in gt)), self.grid, drivable=everywhere)
        n = self.grid.size_px
        return LaneField(np.full((n, n), 0.5, np.float32), np.full((36, n, n), 1 / 36, np.float32), feasible)


def map_section(run_dir: Path, evaluation: RunEvaluation, area: shapely.Geometry) -> dict:
    """GEO/TOPO of the run's lane map and of the offline maps against GT inside `area`."""
    gt_path = run_dir / "gt" / "lanes.geojson"
    if not gt_path.exists():
        return {"missing": str(gt_path)}
    gt = lanes_within(geojson_to_lanes(read_run_geojson(gt_path)), area)
    out: dict = {"area_m2": float(area.area), "gt_lanes": len(gt.xy_m)}
    run_map = run_dir / "lane_map.geojson"
    if run_map.exists():
        pred = lanes_within(geojson_to_lanes(read_run_geojson(run_map)), area)
        out["run_lane_map"] = map_entry(pred, gt)
    else:
        out["run_lane_map"] = {"missing": str(run_map)}
    for source, lane_map in evaluation.maps.items():
        lane_map.update()
        pred = lanes_within(lane_map.as_lanes(), area)
        out[f"offline_{source}"] = map_entry(pred, gt)
    return out


def map_entry(pred: Lanes, gt: Lanes) -> dict:
    """GEO/TOPO (map_metrics.py) and APLS (apls.py) of one lane map, and its lane count."""
    a = apls(pred, gt)
    return asdict(map_scores(pred, gt)) | {"apls": a.apls, "apls_gt_to_pred": a.gt_to_pred,
                                           "apls_pred_to_gt": a.pred_to_gt, "lanes": len(pred.xy_m)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="the run directory (config.toml, gt/, replay/, lane_map.geojson)")
    parser.add_argument("--weights", type=Path, help="learner weights directory or one vNNNNNN.json in it")
    parser.add_argument("--world-model", type=Path, help="world-model weights wm-vNNNNNN.json: adds model_wm")
    parser.add_argument("--replay", type=Path, help="replay store (default: RUN_DIR/replay)")
    parser.add_argument("--out", type=Path, help="where evaluation.json and .png go (default: RUN_DIR)")
    parser.add_argument("--spacing-m", type=float, default=10.0, help="min distance between evaluated samples")
    parser.add_argument("--limit", type=int, default=200, help="evaluate at most this many samples")
    parser.add_argument("--panels", type=int, default=4, help="samples drawn in the PNG panel")
    parser.add_argument("--worst", action="store_true", help="panel the samples with the lowest IoU")
    parser.add_argument("--held-out", type=float, metavar="SHARE",
                        help="only the regions a learner with [learner] val_region_share = SHARE holds out")
    parser.add_argument("--input", choices=("present", "full"), default="present",
                        help="the model's input crop ([learner.labels] input_crop it was trained with)")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    torch.set_num_threads(1)
    replay = args.replay or args.run_dir / "replay"
    out_dir = args.out or args.run_dir
    try:
        model, manifest = load_weights(args.weights) if args.weights else (None, None)
        reader = ReplayReader(replay)
        samples = spaced_samples(reader, args.spacing_m, args.limit, args.held_out)
        gt_path = args.run_dir / "gt" / "lanes.geojson"
        world = WorldTruth(geojson_to_lanes(read_run_geojson(gt_path)).xy_m) if gt_path.exists() else None
        world_model = load_world_model(args.world_model) if args.world_model else None
        evaluation = RunEvaluation(model, args.panels, args.worst, world, world_model, input_crop=args.input)
        for sample in samples:
            evaluation.add(sample)
        if not evaluation.per_sample:
            raise DslpError(f"none of the {len(samples)} samples of {replay} carries GT lanes (simulation only)")
        area = shapely.union_all([frame_polygon(T, evaluation.grid.extent_m) for T in evaluation.poses])
        report = {
            "run_dir": str(args.run_dir),
            "replay": str(replay),
            "weights": None if manifest is None else {"version": manifest.version, "sha256": manifest.sha256,
                                                        "step": manifest.step, "path": str(args.weights)},
            "grid": {"size_px": evaluation.grid.size_px, "resolution_m": evaluation.grid.resolution_m},
            "spacing_m": args.spacing_m,
            "held_out_share": args.held_out,
            "input_crop": args.input,
            "samples": {"stored": len(reader), "evaluated": len(evaluation.per_sample),
                        "without_gt": evaluation.without_gt, "misplaced": evaluation.misplaced},
            "fields": {s: summarise(v) for s, v in evaluation.scores.items()},
            "by_scene": evaluation.by_scene(),
            "map": map_section(args.run_dir, evaluation, area),
            "per_sample": evaluation.per_sample,
            "panel": "evaluation.png",
        }  # fmt: skip
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "evaluation.json").write_text(json.dumps(clean(report), indent=1))
        if evaluation.rows:
            write_panel([row for _, row in evaluation.rows], out_dir / "evaluation.png")
    except DslpError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 1
    means = {s: {k: v["mean"] for k, v in m.items() if k in ("iou", "f1", "nll_slp", "nll_dp")}
             for s, m in report["fields"].items()}  # fmt: skip
    print(f"evaluated {len(evaluation.per_sample)} samples -> {out_dir / 'evaluation.json'}"
          f" ({evaluation.misplaced} skipped: their GT lanes are not this run's)")
    for source, m in means.items():
        print(f"  {source:10s} " + "  ".join(f"{k} {v:.3f}" if v is not None else f"{k} -" for k, v in m.items()))
    print_scene_table(report["by_scene"])
    print_map(report["map"])
    return 0


def print_scene_table(by_scene: dict) -> None:
    """Mean IoU / F1 / paper F1 per scene type and source, with counts and the protocol's ceiling IoU."""
    groups = [g for g in (*KINDS, "multi_lane", "all") if g in by_scene["ceiling_iou"]]
    for source, table in by_scene["sources"].items():
        print(f"{source}: {'scene':11s} {'n':>4s} {'IoU':>6s} {'F1':>6s} {'F1pap':>6s} | ceiling IoU")
        for g in groups:
            row = table[g]
            cells = " ".join(_num(row[k]["mean"]) for k in ("iou", "f1", "f1_paper"))
            ceiling = _num(by_scene["ceiling_iou"][g])
            print(f"{'':{len(source) + 2}s}{g:11s} {row['iou']['samples']:4d} {cells} | {ceiling}")


def print_map(section: dict) -> None:
    """GEO / TOPO F1 and APLS of each lane map against the GT lanes in the evaluated area."""
    for name, m in section.items():
        if isinstance(m, dict) and "geo_f1" in m:
            print(f"  map {name:18s} GEO F1 {_num(m['geo_f1'])}  TOPO F1 {_num(m['topo_f1'])}  APLS {_num(m['apls'])}"
                  f"  ({m['lanes']} lanes)")


def _num(v: float | None) -> str:
    return f"{v:6.3f}" if v is not None and math.isfinite(v) else "     -"


if __name__ == "__main__":
    sys.exit(main())
