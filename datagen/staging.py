"""Staging files (`OUT/.staging/`): one finished object's summary and rows, before its shard.

A worker (or the driver, for rows that came back through Ray's object store) writes each
object's staging file, renamed into place when whole (datagen/atomic.py), and the driver reads
them back in mesh order. A killed build, run again, reuses every staging file that exists; the
folder is removed when the build is complete.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from .atomic import atomic_write
from .manifest import ObjectSummary, mesh_name
from .schema import FIELDS

STAGING = ".staging"


def staging_file(out: Path, index: int, object_id: int) -> Path:
    """The staging file of the object at `index` in the build's mesh list."""
    return out / STAGING / f"object-{index:06d}-{object_id}.h5"


def write_staged(staging: str | Path, summary: ObjectSummary,
                 rows: dict[str, np.ndarray] | None) -> None:
    """Write the object's summary and rows (None: a skipped object, the summary only)."""
    with atomic_write(staging) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["summary"] = json.dumps(summary.to_dict())
        if rows is not None:
            for name in FIELDS:
                f.create_dataset(name, data=rows[name])


def read_staged(path: Path) -> tuple[ObjectSummary, dict[str, np.ndarray] | None]:
    """(summary, rows or None) as `write_staged` wrote them."""
    with h5py.File(path, "r") as f:
        summary = ObjectSummary.from_dict(json.loads(f.attrs["summary"]))
        rows = {name: f[name][()] for name in FIELDS} if "label" in f else None
    summary.file = mesh_name(summary.file)  # relative to --meshes, as the manifest records it
    return summary, rows
