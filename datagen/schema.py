"""The dataset schema: the contract between `datagen` (writer) and `train` (reader).

A dataset folder holds `manifest.json` and `shards/shard-NNNNN.h5`. Every shard has one HDF5
dataset per field below, all of the same length N (one row per datapoint: one grasp seen in one
rendered image). Shard attrs: `schema_version`, `label_threshold`. docs/schema.md explains each
field; this module is the only place the field list is defined.
"""

from __future__ import annotations

import numpy as np

SCHEMA_VERSION = 3  # 2 added robust_samples and robust_std_err; 3 derives grasp_id from the candidate
READABLE_VERSIONS = (1, 2, 3)  # train and the inspection commands read these
MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
SHARD_PATTERN = "shard-{:05d}.h5"

# name -> (dtype, shape after the row axis; "H"/"W" stand for the crop's output size)
FIELDS: dict[str, tuple[np.dtype, tuple]] = {
    "depth_ims": (np.dtype("float32"), ("H", "W")),  # metres, grasp centre mid-image, jaw horizontal
    "grasp_depth": (np.dtype("float32"), ()),  # z of the grasp centre in the camera frame, metres
    "robust_quality": (np.dtype("float32"), ()),  # robust Ferrari-Canny epsilon, 0 if colliding
    "robust_samples": (np.dtype("int32"), ()),  # perturbation samples drawn (schema 2)
    "robust_std_err": (np.dtype("float32"), ()),  # standard error of the robust mean (schema 2)
    "quality": (np.dtype("float32"), ()),  # Ferrari-Canny epsilon without perturbation
    "label": (np.dtype("uint8"), ()),  # robust_quality > label_threshold
    "collision_free": (np.dtype("bool"), ()),  # gripper clears object and table at this pose
    "object_id": (np.dtype("int64"), ()),
    "pose_id": (np.dtype("int64"), ()),  # unique across the dataset
    "image_id": (np.dtype("int64"), ()),  # unique across the dataset
    "grasp_id": (np.dtype("int64"), ()),  # the 3-D grasp, shared by its views
    "hand_pose": (np.dtype("float32"), (7,)),  # row, col, z, angle, row-cy, col-cx, width_px
    "camera_intr": (np.dtype("float32"), (4,)),  # fx, fy, cx, cy of the full image
    "camera_pose": (np.dtype("float32"), (4, 4)),  # camera-to-table transform
}

ID_FIELDS = ("object_id", "pose_id", "image_id", "grasp_id")
# Fields absent from shards of an earlier schema version, by the version that added them.
ADDED_IN = {"robust_samples": 2, "robust_std_err": 2}


def fields_of(version: int) -> tuple[str, ...]:
    """The fields a shard of schema `version` holds."""
    return tuple(name for name in FIELDS if ADDED_IN.get(name, 1) <= version)


def field_shape(name: str, out_size: int) -> tuple[int, ...]:
    """The per-row shape of `name` for crops of out_size x out_size pixels."""
    _, tail = FIELDS[name]
    return tuple(out_size if dim in ("H", "W") else dim for dim in tail)


def empty_rows(out_size: int, n: int = 0) -> dict[str, np.ndarray]:
    """Zero-filled arrays of every field for n rows."""
    return {
        name: np.zeros((n,) + field_shape(name, out_size), dtype=dtype)
        for name, (dtype, _) in FIELDS.items()
    }


def check_rows(rows: dict[str, np.ndarray], out_size: int) -> int:
    """Raise ValueError unless `rows` has every field with the right dtype and shape; return N."""
    missing = set(FIELDS) - set(rows)
    extra = set(rows) - set(FIELDS)
    if missing or extra:
        raise ValueError(f"rows: missing fields {sorted(missing)}, unknown fields {sorted(extra)}")
    lengths = {name: len(arr) for name, arr in rows.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"rows: fields differ in length: {lengths}")
    for name, (dtype, _) in FIELDS.items():
        arr = rows[name]
        if arr.dtype != dtype or arr.shape[1:] != field_shape(name, out_size):
            raise ValueError(
                f"rows[{name}]: expected {dtype} {field_shape(name, out_size)}, "
                f"got {arr.dtype} {arr.shape[1:]}"
            )
    return next(iter(lengths.values()))
