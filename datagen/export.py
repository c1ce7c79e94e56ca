"""Export a graspforge dataset to the Dex-Net 2.0 `tensors/` layout read by the original gqcnn trainer.

The output folder holds `config.json` (autolab_core TensorDataset style: datapoints_per_file and
per-field dtype / height / width / channels), `tensors/<field>_NNNNN.npz` (np.savez_compressed,
key arr_0, `rows_per_file` rows each, the last file shorter), `id_maps.json` (our 63-bit ids
behind the consecutive Dex-Net labels) and `metadata.json` (provenance). The field mapping is in
`EXPORT_FIELDS` and docs/schema.md. Shards are streamed one at a time, so memory stays flat.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write, write_json_atomic
from .schema import FIELDS
from .shards import DatasetError, listed_rows, read_manifest, read_shard, rows_mismatch, shard_files

# Dex-Net field -> (our field, dtype written). Dex-Net's names first, then our extras.
EXPORT_FIELDS: dict[str, tuple[str, np.dtype]] = {
    "depth_ims_tf_table": ("depth_ims", np.dtype("float32")),  # (N, H, W, 1) metres
    "hand_poses": ("hand_pose", np.dtype("float32")),
    "robust_ferrari_canny": ("robust_quality", np.dtype("float32")),
    "ferrari_canny": ("quality", np.dtype("float32")),
    # 0.0 / 1.0 as float32: gqcnn treats every metric as a float compared with a threshold.
    "force_closure": ("quality", np.dtype("float32")),
    "object_labels": ("object_id", np.dtype("int32")),
    "pose_labels": ("pose_id", np.dtype("int32")),
    "image_labels": ("image_id", np.dtype("int32")),
    "grasp_labels": ("grasp_id", np.dtype("int32")),
    "collision_free": ("collision_free", np.dtype("bool")),
    "camera_intrs": ("camera_intr", np.dtype("float32")),
    "camera_poses": ("camera_pose", np.dtype("float32")),
}
# label field -> id field it numbers consecutively (in order of first appearance)
LABEL_FIELDS = {"object_labels": "object_id", "pose_labels": "pose_id",
                "image_labels": "image_id", "grasp_labels": "grasp_id"}
TENSOR_PATTERN = "{}_{:05d}.npz"
SOURCE_FIELDS = tuple(dict.fromkeys(["label", *(source for source, _ in EXPORT_FIELDS.values())]))
# Dex-Net's generator multiplied every quality metric by the collision-free flag.
QUALITY_FIELDS = ("robust_ferrari_canny", "ferrari_canny", "force_closure")


def export_dexnet(dataset_dir: str | Path, out_dir: str | Path, rows_per_file: int = 1000) -> dict:
    """Write the dataset at `dataset_dir` as a Dex-Net 2.0 tensor dataset in `out_dir`.

    dataset_dir : a folder written by `datagen build` (manifest.json + shards/); out_dir : a
    folder that does not exist or is empty; rows_per_file : datapoints per npz file (Dex-Net:
    1000). Ids become int32 labels 0, 1, 2, ... in order of first appearance (row order of the
    shards as listed in the manifest); id_maps.json gives, per label field, the id of each label.
    config.json is written last, so a folder without it is an interrupted export.

    Returns a summary: {"out_dir", "datapoints", "files", "rows_per_file", "fields",
    "labels": {label field: number of distinct ids}}.
    """
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    if rows_per_file < 1:
        raise ValueError(f"rows_per_file {rows_per_file}: must be at least 1 (Dex-Net uses 1000).")
    manifest = read_manifest(dataset_dir)
    if not manifest.get("complete", False):
        raise DatasetError(f"{dataset_dir}: the build is incomplete (manifest complete is false); "
                           "rerun `datagen build` to finish it before exporting.")
    paths = shard_files(dataset_dir, manifest)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise DatasetError(f"--out {out_dir}: exists and is not an empty folder; give a new or "
                           "empty folder so nothing there is overwritten.")
    tensors = out_dir / "tensors"
    tensors.mkdir(parents=True, exist_ok=True)

    label_maps: dict[str, dict[int, int]] = {name: {} for name in LABEL_FIELDS}
    datapoints, file_number, out_size = _write_tensors(
        paths, listed_rows(dataset_dir, manifest), tensors, rows_per_file, label_maps)
    if out_size is None:
        out_size = int(manifest.get("out_size", manifest.get("config", {})
                                    .get("crops", {}).get("out_size", 32)))
    fields = _field_specs(out_size)
    write_json_atomic(out_dir / "id_maps.json", _id_maps(label_maps, manifest))
    write_json_atomic(out_dir / "metadata.json", {
        "exported_from": str(dataset_dir.resolve()),
        "schema_version": manifest.get("schema_version"),
        "config_hash": manifest.get("config_hash"),
        "seed": manifest.get("seed"),
        "label_threshold": manifest.get("label_threshold"),
        "label_metric": "robust_ferrari_canny",
        "num_datapoints": datapoints,
        "field_sources": {name: source for name, (source, _) in EXPORT_FIELDS.items()},
    })
    write_json_atomic(out_dir / "config.json",
                      {"datapoints_per_file": rows_per_file, "fields": fields})
    return {
        "out_dir": str(out_dir),
        "datapoints": datapoints,
        "files": file_number,
        "rows_per_file": rows_per_file,
        "fields": list(fields),
        "labels": {name: len(m) for name, m in label_maps.items()},
    }


def _write_tensors(paths: list[Path], listed: dict, tensors: Path, rows_per_file: int,
                   label_maps: dict[str, dict[int, int]]) -> tuple[int, int, int | None]:
    """Stream the shards at `paths` into tensors/ files of rows_per_file rows (the last
    shorter), extending `label_maps`; returns (datapoints, files, crop size or None)."""
    pending: list[dict[str, np.ndarray]] = []  # converted rows not yet written, < rows_per_file
    pending_rows = file_number = datapoints = 0
    out_size = None
    for path in paths:
        rows = read_shard(path, SOURCE_FIELDS)
        n = len(rows["label"])
        mismatch = rows_mismatch(path, n, listed)
        if mismatch:
            raise DatasetError(f"{mismatch}; rebuild the dataset.")
        if n == 0:
            continue
        size = rows["depth_ims"].shape[1]
        if out_size is None:
            out_size = size
        elif size != out_size:
            raise DatasetError(f"{path}: {size} px crops, earlier shards have {out_size} px; "
                               "rebuild the dataset with one crops.out_size.")
        pending.append(_to_dexnet(rows, label_maps))
        pending_rows += n
        datapoints += n
        while pending_rows >= rows_per_file:
            block = _concat(pending)
            _write_tensor_file(tensors, file_number, {k: v[:rows_per_file] for k, v in block.items()})
            file_number += 1
            pending = [{k: v[rows_per_file:] for k, v in block.items()}]
            pending_rows -= rows_per_file
        del rows
    if pending_rows:
        _write_tensor_file(tensors, file_number, _concat(pending))
        file_number += 1
    return datapoints, file_number, out_size


def _id_maps(label_maps: dict[str, dict[int, int]], manifest: dict) -> dict:
    """id_maps.json: per label field, its id field, the id of each label and (objects) names."""
    names = {obj.get("object_id"): obj.get("name") for obj in manifest.get("objects", [])}
    id_maps = {}
    for label_field, id_field in LABEL_FIELDS.items():
        ids = list(label_maps[label_field])  # dicts keep insertion order: index = label
        id_maps[label_field] = {"id_field": id_field, "ids": ids}
        if id_field == "object_id":
            id_maps[label_field]["names"] = [names.get(i) for i in ids]
    return id_maps


def _to_dexnet(rows: dict[str, np.ndarray], label_maps: dict[str, dict[int, int]]) -> dict:
    """One shard's rows renamed, reshaped and relabelled to the Dex-Net fields, as Dex-Net's
    generator wrote them: every quality metric 0 where the grasp collides, the hand_poses angle
    in [0, 2 pi)."""
    out = {}
    free = rows["collision_free"].astype(bool)
    for name, (source, dtype) in EXPORT_FIELDS.items():
        if name in LABEL_FIELDS:
            out[name] = _consecutive_labels(rows[source], label_maps[name])
        elif name == "force_closure":
            out[name] = (rows[source] > 0).astype(dtype)
        elif name == "depth_ims_tf_table":
            out[name] = rows[source].astype(dtype, copy=False)[..., None]
        elif name == "hand_poses":
            poses = rows[source].astype(dtype)  # a copy: the angle column is rewritten
            poses[:, 3] = np.mod(poses[:, 3], np.float32(2.0 * np.pi))
            poses[:, 3] = np.where(poses[:, 3] >= np.float32(2.0 * np.pi), 0.0, poses[:, 3])
            out[name] = poses
        else:
            out[name] = rows[source].astype(dtype, copy=False)
        if name in QUALITY_FIELDS:
            out[name] = np.where(free, out[name], 0).astype(dtype)
    return out


def _consecutive_labels(ids: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    """int32 labels for `ids`, extending `mapping` (id -> label) in order of first appearance."""
    uniques, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    for value in uniques[np.argsort(first, kind="stable")]:
        mapping.setdefault(int(value), len(mapping))
    if len(mapping) > np.iinfo(np.int32).max:
        raise DatasetError("the dataset has more distinct ids than int32 labels can number.")
    unique_labels = np.array([mapping[int(v)] for v in uniques], dtype=np.int32)
    return unique_labels[inverse.reshape(-1)]


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if len(parts) == 1:
        return parts[0]
    return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}


def _write_tensor_file(tensors: Path, number: int, block: dict[str, np.ndarray]) -> None:
    for name, arr in block.items():
        # A file object, not a path: np.savez_compressed would append .npz to the temporary name.
        with atomic_write(tensors / TENSOR_PATTERN.format(name, number)) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, arr)


def _field_specs(out_size: int) -> dict[str, dict]:
    """config.json "fields": dtype plus height / width / channels, as TensorDataset reads them."""
    specs = {}
    for name, (source, dtype) in EXPORT_FIELDS.items():
        shape = tuple(out_size if d in ("H", "W") else d for d in FIELDS[source][1])
        if name == "depth_ims_tf_table":
            shape = shape + (1,)
        spec: dict = {"dtype": dtype.name}
        for key, dim in zip(("height", "width", "channels"), shape):
            spec[key] = int(dim)
        specs[name] = spec
    return specs
