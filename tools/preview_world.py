"""Pictures of a simulated world: the town map, and a BEV of sweeps accumulated on ground-truth poses.

    python tools/preview_world.py --world grid --seed 1 --out docs/world_grid.png [--frames 150]

Writes OUT (the map: roads, markings, buildings, trees, parked cars, the ego's loop) and
OUT with a `_bev` suffix (lidar returns of the first FRAMES sweeps in the world frame, coloured by
intensity, with the ground-truth lanes on top).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from agent.sources.sim import materials as mat  # noqa: E402
from agent.sources.sim.config import SimConfig, default_cache_dir  # noqa: E402
from agent.sources.sim.source import SimSource  # noqa: E402


def _polys(geoms, holes: bool = False) -> list[np.ndarray]:
    """Exterior rings of (multi)polygons, or their holes."""
    out = []
    for g in geoms:
        for p in getattr(g, "geoms", [g]):
            if p.geom_type == "Polygon":
                rings = p.interiors if holes else [p.exterior]
                out += [np.asarray(r.coords) for r in rings]
    return out


def draw_map(src: SimSource, ego_xy: np.ndarray, path: Path) -> None:
    """The whole town in the network frame."""
    scene = src.scene
    fig, ax = plt.subplots(figsize=(12, 12), dpi=110)
    ax.set_facecolor(np.array(mat.MATERIALS[mat.ID["terrain"]].rgb) / 255)
    terrain = np.array(mat.MATERIALS[mat.ID["terrain"]].rgb) / 255
    ax.add_collection(PolyCollection(_polys([scene.ground.sidewalk_zone]), facecolor="#aca8a0", edgecolor="none"))
    ax.add_collection(PolyCollection(_polys([scene.ground.sidewalk_zone], holes=True), facecolor=terrain,
                                     edgecolor="none"))
    ax.add_collection(PolyCollection(_polys(scene.ground.road_parts), facecolor="#404042", edgecolor="none"))
    ax.add_collection(PolyCollection(_polys(scene.ground.paint_white), facecolor="white", edgecolor="none"))
    ax.add_collection(PolyCollection(_polys(scene.ground.paint_yellow), facecolor="#e8be2e", edgecolor="none"))
    walls = scene.walls
    colours = mat.RGB[walls.material] / 255
    ax.add_collection(LineCollection(np.stack([walls.p0, walls.p1], axis=1), colors=colours, linewidths=0.6))
    loop = [src.net.lanes[src.net.edges[e].lane_ids[0]].shape for e in src.ego_edges]
    ax.add_collection(LineCollection(loop, colors="magenta", linewidths=2.0, alpha=0.7, label="ego loop"))
    ax.plot(ego_xy[:, 0], ego_xy[:, 1], color="yellow", lw=2.0, label="ego, previewed frames")
    x0, y0, x1, y1 = src.net.bounds
    ax.set_xlim(x0 - 60, x1 + 60)
    ax.set_ylim(y0 - 60, y1 + 60)
    ax.set_aspect("equal")
    ax.set_title(f"{src.world.name} (seed {src._cfg.seed}): {len(src.net.lanes)} lanes, "
                 f"{scene.building_count} buildings, {len(scene.parked.owner)} parked cars")
    ax.legend(loc="upper right")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def draw_bev(points_world: np.ndarray, intensity: np.ndarray, lanes: list[np.ndarray], path: Path) -> None:
    """Accumulated returns in the run's world frame."""
    fig, ax = plt.subplots(figsize=(12, 12), dpi=110, facecolor="black")
    low = points_world[:, 2] < 2.5  # ground, curbs, cars: what a BEV map keeps
    ax.scatter(points_world[low, 0], points_world[low, 1], c=intensity[low], s=0.05, cmap="gray", vmin=0, vmax=0.5)
    ax.add_collection(LineCollection(lanes, colors="cyan", linewidths=0.4, alpha=0.6))
    pad = 40
    ax.set_xlim(points_world[:, 0].min() + pad, points_world[:, 0].max() - pad)
    ax.set_ylim(points_world[:, 1].min() + pad, points_world[:, 1].max() - pad)
    ax.set_aspect("equal")
    ax.set_facecolor("black")
    ax.set_title("accumulated sweeps on ground-truth poses, intensity (GT lanes in cyan)", color="white")
    fig.savefig(path, bbox_inches="tight", facecolor="black")
    plt.close(fig)


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="grid")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--out", type=Path, default=Path("docs/world_grid.png"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    cfg = SimConfig(world=args.world, seed=args.seed, pace="lockstep")
    with tempfile.TemporaryDirectory() as tmp:
        src = SimSource(cfg, default_cache_dir(cfg.cache_dir), gt_dir=Path(tmp) / "gt")
        clouds, values, ego = [], [], []
        T_net_world = np.linalg.inv(src.T_world_net)
        for _, frame in zip(range(args.frames), src, strict=False):
            T_world_lidar = frame.truth.T_world_base @ frame.T_base_lidar
            pts = frame.sweep.points @ T_world_lidar[:3, :3].T + T_world_lidar[:3, 3]
            clouds.append(pts[::2])
            values.append(frame.sweep.intensity[::2])
            ego.append((T_net_world @ frame.truth.T_world_base)[:2, 3])
        lanes = [ln.shape @ src.T_world_net[:2, :2].T + src.T_world_net[:2, 3] for ln in src.net.lanes.values()]
        src.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    draw_map(src, np.array(ego), args.out)
    draw_bev(np.concatenate(clouds), np.concatenate(values), lanes, args.out.with_name(args.out.stem + "_bev.png"))
    print(f"wrote {args.out} and {args.out.with_name(args.out.stem + '_bev.png')}")


if __name__ == "__main__":
    main()
