"""Sharded HDF5 storage (layout and fields: datagen/schema.py, docs/schema.md).

`ShardWriter` cuts a stream of rows into shards of a fixed number of rows; `write_shard` writes
one shard deterministically (identical rows give identical bytes). Every shard is written under
a temporary name and renamed when whole (datagen/atomic.py), so a shard file that exists is
complete. Readers: `shard_files`, `iter_shards`, `read_fields`, `read_shard`, with the checks
every reader of a shard shares (`require_fields`, `rows_mismatch` against the manifest). The
manifest lives in datagen/manifest.py; its reader and DatasetError are imported here, the
public home of the dataset readers (docs/api.md).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import h5py
import numpy as np

from .atomic import atomic_write
from .manifest import DatasetError, ShardEntry, read_manifest
from .schema import FIELDS, SCHEMA_VERSION, SHARD_DIR, SHARD_PATTERN, check_rows

# shards.compression -> h5py dataset options (the shuffle filter helps both compressors).
COMPRESSION_OPTIONS: dict[str, dict[str, Any]] = {
    "lzf": {"compression": "lzf", "shuffle": True},
    "gzip": {"compression": "gzip", "compression_opts": 4, "shuffle": True},
    "none": {},
}


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def shard_path(out: str | Path, index: int) -> Path:
    return Path(out) / SHARD_DIR / SHARD_PATTERN.format(index)


def write_shard(
    path: str | Path,
    rows: dict[str, np.ndarray],
    out_size: int,
    label_threshold: float,
    compression: str = "lzf",
) -> str:
    """Write `rows` (every schema field, equal lengths) to `path`; returns the file's sha256.

    compression : a key of COMPRESSION_OPTIONS (datagen.config checks it before a build starts).
    """
    check_rows(rows, out_size)
    options = COMPRESSION_OPTIONS[compression]
    n = len(rows["label"])
    with atomic_write(path) as tmp:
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
    return file_sha256(path)


class ShardWriter:
    """Rows appended in order, cut into `out`/shards/shard-NNNNN.h5 of `rows_per_shard` rows each.

    Every full shard is written as soon as its rows are in; `close()` writes the remaining rows as
    the last, shorter shard. `entries` lists the shards written (after `entries` given at the
    start, the shards of an interrupted build that this one continues). `on_shard`, if given, is
    called with each new entry right after its file is complete.
    """

    def __init__(self, out: str | Path, rows_per_shard: int, out_size: int,
                 label_threshold: float, compression: str = "lzf",
                 entries: Iterable[ShardEntry] = (),
                 on_shard: Callable[[ShardEntry], None] | None = None):
        self.out = Path(out)
        self.rows_per_shard = rows_per_shard
        self.out_size = out_size
        self.label_threshold = label_threshold
        self.compression = compression
        self.entries: list[ShardEntry] = list(entries)
        self.on_shard = on_shard
        self._pending: list[dict[str, np.ndarray]] = []  # rows not yet in a shard, in order
        self._pending_rows = 0

    def append(self, rows: dict[str, np.ndarray]) -> None:
        """Add rows (every schema field, equal lengths) and write every shard they complete."""
        n = len(rows["label"])
        if n == 0:
            return
        self._pending.append(rows)
        self._pending_rows += n
        while self._pending_rows >= self.rows_per_shard:
            self._write(self.rows_per_shard)

    def close(self) -> None:
        """Write the rows still pending as the last shard (none if there are none)."""
        if self._pending_rows:
            self._write(self._pending_rows)

    def _write(self, n: int) -> None:
        """Write the first n pending rows as the next shard."""
        if len(self._pending) == 1:
            block = self._pending[0]
        else:
            block = {name: np.concatenate([p[name] for p in self._pending]) for name in FIELDS}
        rest = {name: arr[n:] for name, arr in block.items()}
        target = shard_path(self.out, len(self.entries))
        sha = write_shard(target, {name: arr[:n] for name, arr in block.items()}, self.out_size,
                          self.label_threshold, self.compression)
        entry = ShardEntry(file=f"{SHARD_DIR}/{target.name}", rows=int(n), sha256=sha,
                           bytes=target.stat().st_size)
        self.entries.append(entry)
        self._pending = [rest] if len(rest["label"]) else []
        self._pending_rows -= n
        if self.on_shard is not None:
            self.on_shard(entry)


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


def require_fields(shard: h5py.File, path: str | Path, fields: Iterable[str]) -> None:
    """DatasetError naming the shard at `path` and the `fields` its open file lacks, if any."""
    missing = [name for name in fields if name not in shard]
    if missing:
        raise DatasetError(f"{path}: missing fields {', '.join(missing)}; rebuild the dataset.")


def read_shard(path: Path, fields: tuple[str, ...], rows: np.ndarray | None = None) -> dict:
    """`fields` of one shard (all rows, or the increasing row indices `rows`) as numpy arrays;
    a damaged or foreign file raises DatasetError naming it."""
    try:
        with h5py.File(path, "r") as shard:
            require_fields(shard, path, fields)
            return {name: shard[name][()] if rows is None else shard[name][rows] for name in fields}
    except OSError:
        raise DatasetError(f"{path}: not a readable HDF5 shard; rebuild the dataset.") from None


def listed_rows(folder: str | Path, manifest: dict) -> dict[Path, int | None]:
    """Each shard file the manifest lists -> the rows it lists for it (None: no count)."""
    return {Path(folder) / entry["file"]: entry.get("rows") for entry in manifest.get("shards", [])}


def rows_mismatch(path: Path, rows: int, listed: dict[Path, int | None]) -> str | None:
    """None when the shard at `path`, holding `rows` rows, has the count `listed`
    (`listed_rows`) gives it, or none; else the words saying both counts (no full stop), for a
    warning or a DatasetError."""
    expected = listed.get(path)
    if expected is None or expected == rows:
        return None
    return f"{path}: holds {rows} rows but the manifest lists {expected}"
