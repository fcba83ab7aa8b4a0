"""Draw one sample as a PNG so a person can check it by eye: channels, counts, trajectories.

Input is a codec-encoded `Sample` file (e.g. `sample.bin` written by tools/bench_slam.py).
Usage: python tools/show_sample.py SAMPLE.bin [--out sample.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from replay.codec import decode  # noqa: E402
from replay.schema import Sample  # noqa: E402


def to_pixels(xy_m: np.ndarray, n: int, res_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample metric frame (x right, y up) -> image (col, row) of a side-n canvas (docs/method.md §1)."""
    return xy_m[:, 0] / res_m + n / 2, n / 2 - xy_m[:, 1] / res_m


def draw(sample: Sample, out: Path) -> None:
    """Write the figure: present and full (road, intensity, RGB), counts, static layer."""
    n = sample.present.shape[1]
    panels = [("present r", sample.present[0], "gray"), ("present eps", sample.present[1], "magma"),
              ("present RGB", np.moveaxis(sample.present[2:5], 0, -1), None),
              ("full r + trajectories", sample.full[0], "gray"), ("full eps", sample.full[1], "magma"),
              ("full RGB", np.moveaxis(sample.full[2:5], 0, -1), None),
              ("present count", np.log1p(sample.present_count.astype(np.float32)), "viridis"),
              ("full count", np.log1p(sample.full_count.astype(np.float32)), "viridis"),
              ("static vehicles", sample.static_vehicles, "Reds")]
    fig, axes = plt.subplots(3, 3, figsize=(15, 15))
    for ax, (title, img, cmap) in zip(axes.ravel(), panels, strict=True):
        ax.imshow(np.asarray(img, np.float32), cmap=cmap, vmin=0, vmax=None if cmap == "viridis" else 1)
        ax.set_title(title)
        ax.set_axis_off()
    ax = axes[1, 0]
    for t in sample.trajectories:
        col, row = to_pixels(t.xy_m, n, sample.resolution_m)
        colour = "cyan" if t.track_id < 0 else "orange"
        ax.plot(col, row, "-", color=colour, lw=1)
        step = max(len(col) // 6, 1)
        for k in range(0, len(col), step):  # arrows along the per-vertex heading
            ax.arrow(col[k], row[k], 6 * np.cos(t.heading_rad[k]), -6 * np.sin(t.heading_rad[k]),
                     color=colour, head_width=4, length_includes_head=True)
    fig.suptitle(f"{sample.robot_id} #{sample.seq}  region {sample.region}  "
                 f"t={sample.stamp_ns * 1e-9:.1f} s  "
                 f"{len(sample.trajectories)} trajectories (cyan: ego)")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main() -> None:
    """Read the sample file and write the PNG."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sample", type=Path)
    ap.add_argument("--out", type=Path, default=Path("sample.png"))
    args = ap.parse_args()
    draw(decode(args.sample.read_bytes(), expect=Sample), args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
