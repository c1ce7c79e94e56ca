"""`datagen merge`: the parts of a build split over machines (`build --part I/N`) as one dataset.

Part I of N holds the objects at indices I, I + N, I + 2N, ... of the mesh list, in that order,
and their rows in its shards. The merge walks the objects in global order, takes each one's rows
from its part (every part is read front to back, one shard open at a time) and cuts them into
shards of the config's rows_per_shard as a single build does, so the shards are byte-identical to
those of a single-machine build with the same config and seed. Shards are written under temporary
names and renamed; the manifest is written last, so a folder without one is an unfinished merge.

A merge is resumable: after every shard `OUT/.merge.json` records the parts being merged (their
config hash and shard sha256s) and the shards written. The same command run again keeps the
recorded shards that are whole, skips their rows in the parts without reading them, and writes
the rest; the result equals an uninterrupted merge. The record is removed once the manifest is
written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import h5py
import numpy as np

from .atomic import write_json_atomic
from .manifest import DatasetError, Manifest, ShardEntry, mesh_name
from .schema import FIELDS, SHARD_DIR
from .shards import ShardWriter, file_sha256, shard_files
from .verify import shard_damage

PROGRESS_NAME = ".merge.json"  # an unfinished merge: its inputs and the shards written so far


@dataclass
class _Part:
    folder: Path
    manifest: Manifest
    index: int  # I of --part I/N
    count: int  # N
    shards: list[Path] = field(default_factory=list)


def _mesh_names(manifest: Manifest) -> list[str]:
    # Nodes may mount the mesh folder at different paths; object ids hash file content anyway.
    return manifest.mesh_names()


def _open_part(folder: Path) -> _Part:
    """A part folder's manifest, checked to be a whole part build whose shards all exist."""
    if not folder.is_dir():
        raise DatasetError(f"PART_DIR {folder}: no such folder; give the --out folder of a "
                           "`datagen build --part I/N`.")
    manifest = Manifest.read(folder)
    if manifest.part is None:
        raise DatasetError(f"PART_DIR {folder} is a whole dataset, not a part; merge folders "
                           "built with `datagen build --part I/N`.")
    index, count = manifest.part
    if not manifest.complete:
        raise DatasetError(f"PART_DIR {folder} (part {index}/{count}) is an unfinished build; run "
                           f"its `datagen build ... --part {index}/{count}` again to finish it.")
    files = manifest.meshes[index::count]
    names = [mesh_name(o.file) for o in manifest.objects]
    rows = sum(entry.rows for entry in manifest.shards)
    if names != [mesh_name(f) for f in files] or rows != sum(
            o.datapoints for o in manifest.objects):
        raise DatasetError(f"PART_DIR {folder}: its manifest's objects or shard rows do not match "
                           f"part {index}/{count} of its mesh list; rebuild that part.")
    return _Part(folder, manifest, index, count, shard_files(folder, manifest.to_dict()))


def check_parts(part_dirs: list[str | Path]) -> tuple[list[_Part], list[int]]:
    """The parts in part order and the indices I missing from 0..N-1; DatasetError if they are
    not parts of one build (another config, schema version, mesh list or N, or a part twice)."""
    if not part_dirs:
        raise DatasetError("no PART_DIR given; name the --out folder of every part.")
    parts = [_open_part(Path(folder)) for folder in part_dirs]
    first = parts[0]
    seen: dict[int, Path] = {}
    for part in parts:
        if part.manifest.config_hash != first.manifest.config_hash:
            raise DatasetError(f"PART_DIR {part.folder} was built with another config or seed "
                               f"than {first.folder}; merge only the parts of one build.")
        if part.manifest.schema_version != first.manifest.schema_version:
            raise DatasetError(f"PART_DIR {part.folder} has schema version "
                               f"{part.manifest.schema_version}, {first.folder} has "
                               f"{first.manifest.schema_version}; rebuild it with one version.")
        if _mesh_names(part.manifest) != _mesh_names(first.manifest):
            raise DatasetError(f"PART_DIR {part.folder} was built from another mesh list than "
                               f"{first.folder}; build every part with the same --meshes files "
                               "and --max-objects.")
        if part.count != first.count:
            raise DatasetError(f"PART_DIR {part.folder} is part {part.index}/{part.count} but "
                               f"{first.folder} is part {first.index}/{first.count}; merge the "
                               "parts of one split.")
        if part.index in seen:
            raise DatasetError(f"PART_DIR {part.folder} and {seen[part.index]} are both part "
                               f"{part.index}/{part.count}; give each part once.")
        seen[part.index] = part.folder
    missing = sorted(set(range(first.count)) - set(seen))
    return sorted(parts, key=lambda p: p.index), missing


class _PartRows:
    """The rows of one part, read front to back; only the current shard is open."""

    def __init__(self, part: _Part):
        self.part = part
        self.entries = part.manifest.shards
        self.shard = -1
        self.handle = None
        self.at = 0  # next row of the open shard

    def take(self, n: int) -> Iterator[dict[str, np.ndarray]]:
        """The next n rows, as slices that each lie within one shard."""
        while n > 0:
            if self.shard < 0 or self.at == self.entries[self.shard].rows:
                self._next_shard()
            if self.handle is None:
                self._open()
            stop = min(self.at + n, self.entries[self.shard].rows)
            yield {name: self.handle[name][self.at:stop] for name in FIELDS}
            n -= stop - self.at
            self.at = stop

    def skip(self, n: int) -> None:
        """Move past the next n rows without reading them (already in the merged shards)."""
        while n > 0:
            if self.shard < 0 or self.at == self.entries[self.shard].rows:
                self._next_shard()
            step = min(n, self.entries[self.shard].rows - self.at)
            self.at += step
            n -= step

    def _next_shard(self) -> None:
        self.close()
        self.shard += 1
        self.at = 0

    def _open(self) -> None:
        path, entry = self.part.shards[self.shard], self.entries[self.shard]
        if file_sha256(path) != entry.sha256:
            raise DatasetError(f"PART_DIR {self.part.folder}: {entry.file} does not match its "
                               "sha256 in the manifest (a damaged or partial copy); copy or "
                               "rebuild that part.")
        self.handle = h5py.File(path, "r")

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None


def merge_parts(out: str | Path, part_dirs: list[str | Path], allow_partial: bool = False,
                warn: Callable[[str], None] | None = None) -> dict:
    """Merge the part folders of one split build into the new dataset `out`; returns its manifest.

    Every part of 0..N-1 must be given, unless `allow_partial` (then `warn` hears which are
    missing and the dataset holds the objects of the parts given, in global order).
    """
    out = Path(out)
    parts, missing = check_parts(part_dirs)
    count = parts[0].count
    if missing:
        names = ", ".join(f"{i}/{count}" for i in missing)
        if not allow_partial:
            raise DatasetError(f"part {names} missing: give the folder of every part, or "
                               "--allow-partial to merge only the parts given.")
        if warn is not None:
            warn(f"part {names} missing; merging only the {len(parts)} parts given.")
    if warn is not None and len({(p.manifest.graspforge_version, str(p.manifest.versions))
                                 for p in parts}) > 1:
        warn("the parts were built with different package versions; the manifest records "
             f"those of {parts[0].folder}.")
    inputs = {"config_hash": parts[0].manifest.config_hash, "count": count,
              "parts": {str(p.index): [e.sha256 for e in p.manifest.shards] for p in parts}}
    done = _resume_point(out, inputs)

    base = parts[0].manifest
    progress = out / PROGRESS_NAME

    def record() -> None:
        write_json_atomic(progress, {"inputs": inputs,
                                     "shards": [e.to_dict() for e in writer.entries]})

    writer = ShardWriter(out, base.config["shards"]["rows_per_shard"], base.out_size,
                         base.label_threshold, base.config["shards"]["compression"],
                         entries=done, on_shard=lambda _entry: record())
    by_index = {part.index: part for part in parts}
    readers = {part.index: _PartRows(part) for part in parts}
    meshes, objects = [], []
    out.mkdir(parents=True, exist_ok=True)
    record()
    skip = sum(entry.rows for entry in done)  # rows, in global order, merged by an earlier run
    try:
        for global_index, mesh in enumerate(base.meshes):
            part = by_index.get(global_index % count)
            if part is None:
                continue
            summary = part.manifest.objects[global_index // count]
            skipped = min(skip, summary.datapoints)
            readers[part.index].skip(skipped)
            skip -= skipped
            for chunk in readers[part.index].take(summary.datapoints - skipped):
                if np.any(chunk["object_id"] != summary.object_id):
                    raise DatasetError(f"PART_DIR {part.folder}: the rows of {summary.name} "
                                       "in its shards carry another object_id; rebuild that part.")
                writer.append(chunk)
            meshes.append(mesh_name(mesh))  # older parts hold the paths as given
            objects.append(replace(summary, file=mesh_name(summary.file)))
        writer.close()  # the last, shorter shard
    finally:
        for reader in readers.values():
            reader.close()

    platforms = {key: record for p in parts for key, record in p.manifest.platforms.items()}
    manifest = replace(base, part=None, meshes=meshes, complete=True, cursor=(len(meshes), 0),
                       objects=objects, shards=writer.entries, platforms=platforms)
    manifest.update_totals()
    manifest.write(out)
    progress.unlink()
    return manifest.to_dict()


def _resume_point(out: Path, inputs: dict) -> list[ShardEntry]:
    """The whole shards of an unfinished merge of the same parts in `out` (a new merge: none);
    DatasetError if `out` holds anything else."""
    progress = out / PROGRESS_NAME
    if not progress.is_file():
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise DatasetError(f"OUT {out} exists and is not empty; give a new or empty folder.")
        return []
    try:
        record = json.loads(progress.read_text())
        recorded_inputs = record["inputs"]
        done = [ShardEntry(**entry) for entry in record["shards"]]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DatasetError(f"{progress}: not a whole merge record ({exc}); delete OUT {out} "
                           "and merge again.") from None
    if recorded_inputs != inputs:
        raise DatasetError(f"OUT {out} holds an unfinished merge of other parts (or of parts "
                           "rebuilt since); give the same PART_DIRs to finish it, or a new "
                           "folder.")
    for k, entry in enumerate(done):  # from the first shard that is not whole, write again
        if shard_damage(out, entry) is not None:
            done = done[:k]
            break
    listed = {entry.file for entry in done}
    for path in (out / SHARD_DIR).glob("*"):  # a shard renamed after the last record, temporaries
        if f"{SHARD_DIR}/{path.name}" not in listed:
            path.unlink()
    return done
