"""Small synthetic datasets for the train tests, written with h5py / numpy per datagen/schema.py.

Rows are ordered object -> pose -> image -> grasp, like a real build. Each depth crop is a
table plane at ~0.7 m; a robust grasp (label 1) has a 2 cm high box centred in the crop and a
grasp depth at the box top, a failed one has the box shifted off-centre. The rule is learnable
from the crop alone, so the overfit tests have a known answer.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np

from datagen.schema import FIELDS, SCHEMA_VERSION, SHARD_DIR, SHARD_PATTERN, empty_rows


def make_rows(n_objects=4, poses_per_object=2, images_per_pose=2, grasps_per_image=8,
              size=16, positive_rate=0.2, seed=0) -> dict[str, np.ndarray]:
    """Every schema field for n_objects * poses * images * grasps rows."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.arange(n_objects), np.arange(poses_per_object),
                                np.arange(images_per_pose), np.arange(grasps_per_image),
                                indexing="ij"), -1).reshape(-1, 4)
    n = len(grid)
    rows = empty_rows(size, n)
    rows["object_id"] = grid[:, 0].astype(np.int64) + 100  # ids need not start at 0
    rows["pose_id"] = (grid[:, 0] * poses_per_object + grid[:, 1]).astype(np.int64)
    rows["image_id"] = (rows["pose_id"] * images_per_pose + grid[:, 2]).astype(np.int64)
    rows["grasp_id"] = (grid[:, 0] * grasps_per_image + grid[:, 3]).astype(np.int64)
    label = np.zeros(n, dtype=np.uint8)
    label[rng.permutation(n)[: int(round(positive_rate * n))]] = 1
    table = rng.uniform(0.68, 0.72, n).astype(np.float32)
    depth = np.repeat(table[:, None, None], size, 1).repeat(size, 2)
    half = max(size // 8, 1)
    centre = np.full((n, 2), size // 2)
    off = rng.integers(size // 4, size // 2 - half, (n, 2)) * rng.choice([-1, 1], (n, 2))
    centre[label == 0] += off[label == 0]
    for i in range(n):
        r, c = centre[i]
        depth[i, max(r - half, 0):r + half, max(c - half, 0):c + half] -= 0.02
    depth += rng.normal(0, 0.0005, depth.shape).astype(np.float32)
    rows["depth_ims"] = depth.astype(np.float32)
    rows["grasp_depth"] = (table - 0.02 + rng.normal(0, 0.002, n)).astype(np.float32)
    rows["robust_quality"] = np.where(label == 1, rng.uniform(0.003, 0.01, n),
                                      rng.uniform(0.0, 0.0019, n)).astype(np.float32)
    rows["quality"] = rows["robust_quality"]
    rows["label"] = label
    rows["collision_free"][:] = True
    rows["hand_pose"][:, 2] = rows["grasp_depth"]
    rows["camera_intr"][:] = [525.0, 525.0, 300.0, 300.0]
    rows["camera_pose"][:] = np.eye(4, dtype=np.float32)
    return rows


def write_shards(root: Path, rows: dict[str, np.ndarray], rows_per_shard: int = 40,
                 threshold: float = 0.002) -> Path:
    """A graspforge dataset folder (manifest.json + shards/) holding `rows`."""
    root = Path(root)
    (root / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    n = len(rows["label"])
    size = rows["depth_ims"].shape[1]
    shards = []
    for k, start in enumerate(range(0, n, rows_per_shard)):
        name = f"{SHARD_DIR}/{SHARD_PATTERN.format(k)}"
        with h5py.File(root / name, "w") as handle:
            for field in FIELDS:
                handle.create_dataset(field, data=rows[field][start:start + rows_per_shard])
            handle.attrs["schema_version"] = SCHEMA_VERSION
            handle.attrs["label_threshold"] = threshold
        digest = hashlib.sha256((root / name).read_bytes()).hexdigest()
        shards.append({"file": name, "rows": min(rows_per_shard, n - start), "sha256": digest})
    manifest = {"schema_version": SCHEMA_VERSION, "config": {"crops": {"out_size": size}},
                "label_threshold": threshold, "shards": shards,
                "totals": {"rows": n, "positive": int(rows["label"].sum())}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def write_dexnet(root: Path, rows: dict[str, np.ndarray], per_file: int = 30,
                 object_key: str = "object_labels") -> Path:
    """A Dex-Net 2.0 folder (config.json + tensors/<field>_NNNNN.npz, key arr_0) of `rows`."""
    root = Path(root)
    (root / "tensors").mkdir(parents=True, exist_ok=True)
    n = len(rows["label"])
    fields = {"depth_ims_tf_table": rows["depth_ims"][..., None], "hand_poses": rows["hand_pose"],
              "robust_ferrari_canny": rows["robust_quality"], "ferrari_canny": rows["quality"],
              object_key: rows["object_id"], "pose_labels": rows["pose_id"],
              "image_labels": rows["image_id"]}
    for k, start in enumerate(range(0, n, per_file)):
        for name, arr in fields.items():
            np.savez_compressed(root / "tensors" / f"{name}_{k:05d}.npz", arr[start:start + per_file])
    config = {"datapoints_per_file": per_file,
              "fields": {name: {"dtype": str(arr.dtype)} for name, arr in fields.items()}}
    (root / "config.json").write_text(json.dumps(config))
    return root


def one_torch_thread():
    """Generator for an autouse fixture: run a test with one torch thread, then restore.

    The tests' tensors are tiny, and on a loaded 2-core machine two spinning OpenMP threads
    make them several times slower than one."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def cli_error(capsys, argv):
    """Run `train ARGV`, which must fail with exit status 2 and one line on stderr (no
    traceback); returns that line."""
    from train.cli import main

    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1
    return err
