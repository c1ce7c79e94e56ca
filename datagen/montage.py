"""`datagen show`: a montage of a dataset's crops with label, robust quality and grasp depth.

It reads the label column of every shard, then only the rows it draws.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .shards import DatasetError, read_manifest, read_shard, shard_files


def show_montage(dataset_dir: str | Path, out_png: str | Path, n: int = 64, seed: int = 0) -> dict:
    """Draw n crops sampled across the dataset into a PNG montage at `out_png`.

    Half the crops are positives and half negatives when both exist (the rest from the other
    class when one runs short); the choice depends only on `seed`. Each tile is titled with its
    label, robust quality and z (metres); the grasp centre is marked at the crop's middle and the
    jaw axis drawn along the row through it, as wide as the gripper opening (hand_pose column 6,
    rescaled from full-image to crop pixels). All tiles share one depth colour scale.
    Returns {"path", "shown", "positives", "negatives", "depth_range": [lo, hi] metres}.
    """
    if n < 1:
        raise ValueError(f"n {n}: the montage needs at least one crop.")
    dataset_dir, out_png = Path(dataset_dir), Path(out_png)
    manifest = read_manifest(dataset_dir)
    paths = shard_files(dataset_dir, manifest)
    labels = []
    for path in paths:
        labels.append(read_shard(path, ("label",))["label"])
    lengths = np.array([len(part) for part in labels], dtype=np.int64)
    labels = np.concatenate(labels) if labels else np.zeros(0, np.uint8)
    if len(labels) == 0:
        raise DatasetError(f"{dataset_dir}: has no datapoints to show; build it with some objects.")

    chosen = _balanced_sample(labels, n, np.random.default_rng(seed))
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    shard_of = np.searchsorted(offsets, chosen, side="right") - 1
    fields = ("depth_ims", "robust_quality", "grasp_depth", "label", "hand_pose")
    tiles = {name: [] for name in fields}
    for index in np.unique(shard_of):
        local = chosen[shard_of == index] - offsets[index]  # sorted: h5py needs increasing indices
        for name, values in read_shard(paths[index], fields, local).items():
            tiles[name].append(values)
    tiles = {name: np.concatenate(parts) for name, parts in tiles.items()}

    crop_size = manifest.get("config", {}).get("crops", {}).get("crop_size", 96)
    _draw_montage(tiles, crop_size, out_png)
    depth = tiles["depth_ims"]
    lo, hi = _depth_range(depth)
    positives = int(np.count_nonzero(tiles["label"]))
    return {"path": str(out_png), "shown": len(chosen), "positives": positives,
            "negatives": len(chosen) - positives, "depth_range": [lo, hi]}


def _balanced_sample(labels: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted row indices: n // 2 positives and the rest negatives, topped up from either class."""
    pos = np.flatnonzero(labels > 0)
    neg = np.flatnonzero(labels == 0)
    n = min(n, len(labels))
    n_pos = min(len(pos), n // 2)
    n_neg = min(len(neg), n - n_pos)
    n_pos = min(len(pos), n - n_neg)
    picked = np.concatenate([rng.choice(pos, n_pos, replace=False),
                             rng.choice(neg, n_neg, replace=False)])
    return np.sort(picked)


def _depth_range(depth: np.ndarray) -> tuple[float, float]:
    # percentiles keep one far background pixel from washing out every tile
    lo, hi = (float(v) for v in np.percentile(depth, [1, 99]))
    if not hi > lo:
        lo, hi = lo - 1e-3, hi + 1e-3
    return lo, hi


def _draw_montage(tiles: dict[str, np.ndarray], crop_size: int, out_png: Path) -> None:
    from matplotlib.figure import Figure  # Figure renders with Agg; no pyplot global state

    depth = tiles["depth_ims"]
    k, size = len(depth), depth.shape[1]
    cols = int(np.ceil(np.sqrt(k)))
    rows = int(np.ceil(k / cols))
    lo, hi = _depth_range(depth)
    fig = Figure(figsize=(1.6 * cols + 1.0, 1.75 * rows + 0.3), dpi=100)
    axes = fig.subplots(rows, cols, squeeze=False)
    centre = (size - 1) / 2  # crops.py: the grasp centre lies at the middle of the crop
    image = None
    for i, ax in enumerate(axes.ravel()):
        ax.set_axis_off()
        if i >= k:
            continue
        image = ax.imshow(depth[i], cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
        half = 0.5 * float(tiles["hand_pose"][i, 6]) * size / crop_size
        color = "tab:green" if tiles["label"][i] else "tab:red"
        ax.plot([centre - half, centre + half], [centre, centre], color=color, linewidth=1.2)
        ax.plot([centre - half, centre + half], [centre, centre], "|", color=color, markersize=6)
        ax.plot([centre], [centre], "+", color="tab:orange", markersize=6)
        ax.set_xlim(-0.5, size - 0.5)
        ax.set_ylim(size - 0.5, -0.5)
        ax.set_title(f"{'+' if tiles['label'][i] else '-'} q={tiles['robust_quality'][i]:.4f}\n"
                     f"z={tiles['grasp_depth'][i]:.3f} m", fontsize=7, color=color)
    fig.subplots_adjust(left=0.02, right=0.86, bottom=0.02, top=0.95, wspace=0.1, hspace=0.45)
    bar_axes = fig.add_axes((0.89, 0.1, 0.025, 0.8))
    fig.colorbar(image, cax=bar_axes, label="depth (m)")
    with atomic_write(out_png) as tmp:
        fig.savefig(tmp, format="png")
