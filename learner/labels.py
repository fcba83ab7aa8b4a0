"""From a stored `Sample` to one training example on the output grid: input, SLP label, DP target and masks.

The thin assembly of docs/method.md §3, 4, 6 and 8: draw T (training) or take the centred crop,
remap the input BEV and the counts, jitter photometrically, carry the trajectories through the
same T, and only then rasterise the labels with the shared rasteriser (agent/lanes/raster.py).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from agent.lanes.raster import Grid, direction_target, metric_to_pixel, pixel_to_metric, slp_label
from agent.perception.bev.input import UNOBSERVED, road_evidence, stored_bev
from core.errors import DslpError
from learner.augment import Transform, camera_dropped, draw_transform, drop_camera, identity, jitter
from learner.config import AugmentConfig, LabelConfig
from replay.schema import Sample
from replay.validate import Refusal, refusal

log = logging.getLogger(__name__)

__all__ = ["Example", "LabelMaker", "stored_bev"]


@dataclass(frozen=True, slots=True)
class Example:
    """One training or evaluation example, all on the output grid (heading-up unless augmented)."""

    bev: np.ndarray  # (9, N, N) float32 in [0, 1], docs/method.md §2; the model sees network_input(bev)
    slp_label: np.ndarray  # (N, N) uint8 {0, 1}, Y of docs/method.md §3
    dp_target: np.ndarray  # (M, N, N) float32 pmf w on L, 0 elsewhere (docs/method.md §4)
    dp_mask: np.ndarray  # (N, N) bool L, cells with at least one trajectory angle
    drivable: np.ndarray  # (N, N) bool D = {m = 1 and r > 0.5}; N_obs = D.sum() (docs/method.md §6)


class LabelMaker:
    """Turns samples into examples; `train` draws augmentation, otherwise the centred crop."""

    def __init__(
        self,
        labels: LabelConfig,
        augment: AugmentConfig,
        *,
        train: bool,
        crop: Literal["present", "full"] | None = None,
    ) -> None:
        self._labels = labels
        self._augment = augment
        self._train = train
        self._crop = crop or labels.input_crop
        self.grid = Grid(size_px=labels.size_px, resolution_m=labels.resolution_m)
        # label widths come from metres, so the fast profile keeps the method (docs/method.md §13)
        self._width_px = max(1, round(labels.direction_width_m / labels.resolution_m))
        self._disc_px = max(1, round(labels.direction_disc_m / labels.resolution_m))
        self.skipped: Counter[str] = Counter()  # samples no example was made of, by reason

    def make_or_skip(self, sample: Sample, rng: np.random.Generator) -> Example | None:
        """`make`, or None (logged and counted in `skipped`) for a sample the daemon's rules refuse or whose labels
        cannot be made: a poisoned store costs its bad samples, never the learner (replay/validate.py)."""
        why = refusal(sample)
        if why is None:
            try:
                return self.make(sample, rng)
            except (DslpError, ValueError, IndexError, ArithmeticError, cv2.error) as e:
                why = Refusal("label_error", f"{type(e).__name__}: {e}")
        self.skipped[why.reason] += 1
        log.warning("sample (%s, %s) skipped (%s): %s; %d skipped so far", sample.robot_id, sample.seq, why.reason,
                    why.detail, sum(self.skipped.values()))
        return None

    def transform(self, sample: Sample, rng: np.random.Generator) -> Transform:
        """The geometric draw for `sample` (identity crop unless training with geometric augmentation)."""
        src = (sample.present.shape[-1], sample.resolution_m, self.grid.size_px, self.grid.resolution_m)
        if self._train and self._augment.geometric:
            return draw_transform(rng, self._augment, *src)
        return identity(*src)

    def make(self, sample: Sample, rng: np.random.Generator) -> Example:
        """The example of `sample` under a fresh draw from `rng`."""
        t = self.transform(sample, rng)
        maps = sample.present if self._crop == "present" else sample.full
        counts = sample.present_count if self._crop == "present" else sample.full_count
        at = t.sampling()  # only the window of the canvas that the draw reads is decoded
        hits = at.crop(counts)
        bev = at.remap(stored_bev(at.crop(maps), hits), UNOBSERVED)
        observed = at.remap(hits[None], 0.0, nearest=True)[0] > 0  # m from the counts (docs/method.md §2, ours)
        if self._train and self._augment.photometric:
            bev = jitter(bev, observed, rng, self._augment)
        if self._train and camera_dropped(rng, self._augment):
            bev = drop_camera(bev)
        src_grid = Grid(size_px=sample.present.shape[-1], resolution_m=sample.resolution_m)
        polylines = [
            pixel_to_metric(rc, self.grid)
            for rc in t.polylines([metric_to_pixel(xy_m.astype(np.float64), src_grid)
                                   for xy_m in self._label_polylines(sample) if len(xy_m) >= 2])
        ]
        target, mask = direction_target(
            polylines, self.grid, width_px=self._width_px, disc_px=self._disc_px,
            kappa=self._labels.kappa, bins=self._labels.bins,
        )
        return Example(
            bev=bev,
            slp_label=slp_label(polylines, self.grid),
            dp_target=target.astype(np.float32, copy=False),
            dp_mask=mask,
            drivable=observed & (road_evidence(bev) > 0.5),
        )

    def _label_polylines(self, sample: Sample) -> list[np.ndarray]:
        """(K, 2) metric polylines the labels are drawn from: tracked trajectories, or GT lanes for the
        supervised twin (docs/method.md §3 keeps GT lanes for evaluation everywhere else)."""
        if self._labels.target == "gt_lanes":
            return [lane.xy_m for lane in sample.gt_lanes]
        return [tr.xy_m for tr in sample.trajectories]
