"""Sharded HDF5 storage and the manifest (layout and fields: datagen/schema.py, docs/schema.md).

A shard is written under a temporary name and renamed when whole, so a shard file that exists
is complete; the manifest is replaced atomically the same way.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from .schema import FIELDS, MANIFEST_NAME, SCHEMA_VERSION, SHARD_DIR, SHARD_PATTERN, check_rows


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete or not a graspforge dataset; str says which."""


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_json_atomic(path: str | Path, payload: Any) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def shard_path(out: str | Path, index: int) -> Path:
    return Path(out) / SHARD_DIR / SHARD_PATTERN.format(index)


def write_shard(
    path: str | Path,
    rows: dict[str, np.ndarray],
    out_size: int,
    label_threshold: float,
    compression: str = "lzf",
) -> str:
    """Write `rows` (every schema field, equal lengths) to `path`; returns the file's sha256."""
    check_rows(rows, out_size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    options: dict[str, Any] = {}
    if compression == "gzip":
        options = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    elif compression == "lzf":
        options = {"compression": "lzf", "shuffle": True}
    elif compression != "none":
        raise ValueError(f"shards.compression '{compression}' is unknown; use lzf, gzip or none")
    n = len(rows["label"])
    # track_times=False keeps identical content byte-identical across builds.
    with h5py.File(tmp, "w", track_order=True) as f:
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["label_threshold"] = float(label_threshold)
        for name in FIELDS:
            arr = rows[name]
            chunk_rows = max(1, min(n, 256 if arr.ndim > 1 else 4096))
            f.create_dataset(
                name, data=arr, chunks=(chunk_rows,) + arr.shape[1:] if n else None,
                track_times=False, **(options if n else {}),
            )
    os.replace(tmp, path)
    return file_sha256(path)


def read_manifest(folder: str | Path) -> dict:
    folder = Path(folder)
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(
            f"{folder}: no {MANIFEST_NAME}; give a folder written by `datagen build`."
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc}); rebuild the dataset.") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {manifest.get('schema_version')} is not {SCHEMA_VERSION}; "
            "rebuild it with this version of graspforge."
        )
    return manifest


def shard_files(folder: str | Path, manifest: dict | None = None) -> list[Path]:
    """The shard files listed in the manifest, checked to exist."""
    folder = Path(folder)
    manifest = manifest or read_manifest(folder)
    paths = [folder / entry["file"] for entry in manifest.get("shards", [])]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"{folder}: shard files missing: {', '.join(missing[:3])}; rebuild.")
    return paths


def iter_shards(folder: str | Path, fields: tuple[str, ...] | None = None) -> Iterator[dict]:
    """Each shard of the dataset as a dict of numpy arrays (all fields or `fields`)."""
    for path in shard_files(folder):
        with h5py.File(path, "r") as f:
            names = fields or tuple(FIELDS)
            yield {name: f[name][()] for name in names}


def read_fields(folder: str | Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The given fields of every shard, concatenated (for ids and labels; not for images)."""
    parts = list(iter_shards(folder, fields))
    if not parts:
        return {name: np.zeros((0,) + (), dtype=FIELDS[name][0]) for name in fields}
    return {name: np.concatenate([p[name] for p in parts]) for name in fields}
