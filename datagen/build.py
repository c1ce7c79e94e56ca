"""`datagen build`: every object through the pipeline, in parallel, into resumable shards.

This module orchestrates: it opens (or resumes) the output folder, repairs damaged shards, hands
the objects to an executor (datagen/executors.py), which runs each through the pipeline
(datagen/pipeline.py) and leaves its datapoints in a staging file (`OUT/.staging/`,
datagen/staging.py), and appends the staged objects to the shards in the order of the sorted
mesh files, so the dataset depends only on the seed and config, not on the worker count or on
which object finishes first. After every shard the manifest records the cursor (next object,
rows of it already written; `ShardCursor`); a killed build, run again, restarts from that cursor
and reuses whatever staging files are whole, and the result equals an uninterrupted build.
A resumed build first checks the size and sha256 of every shard the manifest lists and rebuilds
the missing or damaged ones from the objects whose rows they hold (`_repair_shards`).

A build may be one part of a dataset spread over several machines (`part=(I, N)`: the objects
whose index in the mesh list is I modulo N); `datagen merge` (datagen/merge.py) joins the parts.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .config import BuildConfig, validate
from .executors import Executor, ObjectJob, check_executor, open_executor, results_in_order
from .ingest import MESH_SUFFIXES, list_meshes, object_id_for
from .machine import describe, node_name, platform_key, platform_record
from .manifest import Manifest, ObjectSummary, ShardEntry, mesh_name
from .pipeline import BuildError, library_versions
from .schema import FIELDS, MANIFEST_NAME, SCHEMA_VERSION, SHARD_DIR
from .shards import ShardWriter, write_shard
from .staging import STAGING, staging_file
from .verify import shard_damage


@dataclass
class BuildRun:
    """What one call of `build_dataset` did, filled in when one is passed to it."""

    objects_built: int = 0  # objects taken past the cursor (computed, or read back from staging)
    datapoints_written: int = 0  # rows added to the dataset (not counting repaired shards)
    shards_repaired: list[str] = field(default_factory=list)  # rewritten from rebuilt objects
    # of those, the ones rewritten with this platform's bytes (--repair-on-this-platform)
    shards_rewritten_here: list[str] = field(default_factory=list)
    check_seconds: float = 0.0  # size and sha256 of the shards already written


def _new_manifest(config: BuildConfig, meshes: list[Path],
                  part: tuple[int, int] | None = None) -> Manifest:
    return Manifest(
        schema_version=SCHEMA_VERSION, graspforge_version=__version__,
        versions=library_versions(),
        config=config.to_dict(), config_hash=config.content_hash(), seed=config.seed,
        label_threshold=config.quality.label_threshold, out_size=config.crops.out_size,
        meshes=[mesh_name(p) for p in meshes], part=part,
    )


def _part_text(part) -> str:
    return "no --part" if part is None else f"--part {part[0]}/{part[1]}"


def _open_output(out: Path, config: BuildConfig, meshes: list[Path],
                 part: tuple[int, int] | None = None) -> Manifest:
    """The manifest to continue from: new, or an earlier interrupted build with this config.

    `meshes` is the whole mesh list (of every part); a part build also has to match `part`.
    """
    if (out / MANIFEST_NAME).exists():
        manifest = Manifest.read(out)
        if manifest.config_hash != config.content_hash():
            raise BuildError(
                f"--out {out} holds a dataset built with another config or seed; "
                "use a new --out folder, or the same arguments to resume it."
            )
        if manifest.mesh_names() != [mesh_name(p) for p in meshes]:
            raise BuildError(
                f"--out {out} was built from another set of meshes; use a new --out folder, "
                "or the same --meshes and --max-objects to resume it."
            )
        if manifest.part != (None if part is None else tuple(part)):
            raise BuildError(
                f"--out {out} holds a build with {_part_text(manifest.part)}, not "
                f"{_part_text(part)}; use a new --out folder for each part, or the same --part "
                "to resume it."
            )
        # Manifests before relative mesh paths held them as given: record them relative now.
        manifest.meshes = manifest.mesh_names()
        for summary in manifest.objects:
            summary.file = mesh_name(summary.file)
        # Anything beyond the recorded shards is from the interrupted run: drop it.
        listed = {entry.file for entry in manifest.shards}
        for path in (out / SHARD_DIR).glob("*"):
            if f"{SHARD_DIR}/{path.name}" not in listed:
                path.unlink()
        return manifest
    if out.exists() and any(out.iterdir()):
        raise BuildError(
            f"--out {out} exists and is not a graspforge dataset; give an empty or new folder."
        )
    out.mkdir(parents=True, exist_ok=True)
    manifest = _new_manifest(config, meshes, part)
    manifest.write(out)
    return manifest


def _repair_shards(out: Path, manifest: Manifest, meshes: list[Path], config: BuildConfig,
                   runner: Executor, progress: bool, run: BuildRun,
                   repair_platform: bool = False) -> None:
    """Rewrite every shard the manifest lists that is missing or not the file it records.

    The shards are the objects' rows in mesh order cut every rows_per_shard rows, so shard k holds
    a known row range, and the objects whose rows overlap it are known from their datapoints
    (and, in an unfinished build, the cursor's rows of the next object). Those objects run
    through the pipeline again on the build's executor `runner` (deterministic: the same rows),
    the shard is written under a new name and replaces the damaged one only if its sha256 is the
    manifest's. Where it is not because the objects were computed on another platform,
    `repair_platform` rewrites their shards with this platform's rows (`_repair_on_this_platform`);
    otherwise BuildError says so and what to do.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    damaged = _damaged_shards(out, manifest, progress)
    run.check_seconds = time.perf_counter() - start
    if not damaged:
        return

    counts, object_start, shard_start = _row_ranges(out, manifest)
    holders = {k: _holders(k, counts, object_start, shard_start) for k in damaged}
    indices = sorted(set().union(*holders.values()))
    _check_unchanged(out, manifest, meshes, config, indices)
    staged = {i: staging_file(out, i, object_id_for(meshes[i], config.ingest)) for i in indices}
    say = (lambda text: tqdm.write(text, file=sys.stderr)) if progress else (lambda text: None)
    for k, reason in damaged.items():
        names = ", ".join(meshes[i].name for i in holders[k])
        say(f"{manifest.shards[k].file}: {reason}; rebuilding it from {names}")

    rows_of = _rerun_objects(out, meshes, staged, indices, counts, runner, progress)
    rebuilt = {k: _write_rebuilt(out, manifest.shards[k],
                                 _shard_block(k, holders[k], rows_of, object_start, shard_start),
                                 config) for k in sorted(damaged)}
    differ = [k for k, (_, sha) in rebuilt.items() if sha != manifest.shards[k].sha256]
    if differ:
        for path, _ in rebuilt.values():
            path.unlink()
        _refuse_other_bytes(out, manifest, [manifest.shards[k].file for k in differ],
                            sorted({i for k in differ for i in holders[k]}), repair_platform)
        _repair_on_this_platform(out, manifest, indices, rows_of, counts, object_start,
                                 shard_start, config, say, run)
    else:
        for k, (path, _) in rebuilt.items():
            os.replace(path, out / manifest.shards[k].file)
            run.shards_repaired.append(manifest.shards[k].file)
            say(f"{manifest.shards[k].file}: rebuilt, sha256 matches the manifest")
    for i in indices:
        if i < manifest.cursor[0]:  # wholly in shards: the build does not read it again
            staged[i].unlink(missing_ok=True)


def _holders(k: int, counts: list[int], object_start: np.ndarray,
             shard_start: np.ndarray) -> list[int]:
    """The objects (indices into `counts`) whose rows shard k holds, in order."""
    return [i for i, n in enumerate(counts)
            if n and object_start[i] < shard_start[k + 1] and object_start[i + 1] > shard_start[k]]


def _origins(manifest: Manifest, objects: list[int]) -> list[str]:
    """The platform keys that computed the manifest's objects at `objects`, sorted."""
    return sorted({manifest.objects[i].platform or "unrecorded" for i in objects
                   if i < len(manifest.objects)})


def _shard_block(k: int, holders: list[int], rows_of: dict, object_start: np.ndarray,
                 shard_start: np.ndarray, old: Path | None = None) -> dict[str, np.ndarray]:
    """The rows of shard k: each holder's slice of its rows in `rows_of`, or, for a holder not
    in `rows_of`, its slice of the existing shard file `old`."""
    pieces = []
    for i in holders:
        lo = max(shard_start[k], object_start[i]) - object_start[i]
        hi = min(shard_start[k + 1], object_start[i + 1]) - object_start[i]
        if i in rows_of:
            pieces.append({name: arr[lo:hi] for name, arr in rows_of[i].items()})
        else:
            at = object_start[i] + lo - shard_start[k]  # where the slice lies in the shard
            with h5py.File(old, "r") as f:
                pieces.append({name: f[name][at:at + hi - lo] for name in FIELDS})
    return {name: np.concatenate([p[name] for p in pieces]) for name in FIELDS}


def _refuse_other_bytes(out: Path, manifest: Manifest, files: list[str], objects: list[int],
                        repair_platform: bool) -> None:
    """BuildError when rebuilt shards have other bytes than the manifest records, unless they
    were computed on another platform and `repair_platform` says to rewrite them here."""
    here = platform_key()
    origins = _origins(manifest, objects)
    names = ", ".join(files)
    if origins == [here]:
        raise BuildError(f"--out {out}: {names} rebuilt on the platform that built it with other "
                         "bytes than the manifest records (have the packages changed since? "
                         "compare the manifest's `versions`); the damaged files are left as they "
                         "were: build into a new --out folder.")
    if not repair_platform:
        where = "; ".join(f"{key} ({describe(manifest.platforms[key])})"
                          if key in manifest.platforms else key for key in origins)
        raise BuildError(f"--out {out}: {names} rebuilt here with other bytes than the manifest "
                         f"records, because its objects were computed on another platform ({where}) "
                         f"than this one ({here}: {describe(platform_record())}), whose "
                         "floating-point kernels differ in the last bits; rerun the same command "
                         "with --repair-on-this-platform to rebuild those objects' rows here and "
                         "rewrite their shards (the old sha256 stays in the manifest's history), "
                         "or repair on a machine like the one that built it. The damaged files "
                         "are left as they were.")


def _repair_on_this_platform(out: Path, manifest: Manifest, indices: list[int], rows_of: dict,
                             counts: list[int], object_start: np.ndarray, shard_start: np.ndarray,
                             config: BuildConfig, say, run: BuildRun) -> None:
    """Rewrite every shard holding rows of the objects at `indices` with their rows computed
    here, so each object's rows come from one platform; the entries' old sha256 and size go to
    their `history`, the objects' summaries and the totals follow the new labels."""
    for i in indices:
        if i < len(manifest.objects) and len(rows_of[i]["label"]) != counts[i]:
            raise BuildError(f"--out {out}: {manifest.objects[i].file} gives "
                             f"{len(rows_of[i]['label'])} datapoints on this platform where the "
                             f"dataset holds {counts[i]}, so every shard after it would move; "
                             "build into a new --out folder.")
    rerun = set(indices)
    here = platform_key()
    for k, entry in enumerate(manifest.shards):
        holders = _holders(k, counts, object_start, shard_start)
        if rerun.isdisjoint(holders):
            continue
        block = _shard_block(k, holders, {i: rows_of[i] for i in holders if i in rerun},
                             object_start, shard_start, old=out / entry.file)
        path, sha = _write_rebuilt(out, entry, block, config)
        if sha != entry.sha256:
            entry.history.append({"sha256": entry.sha256, "bytes": entry.bytes,
                                  "platform": ", ".join(_origins(manifest, holders))})
            entry.sha256, entry.bytes = sha, path.stat().st_size
        os.replace(path, out / entry.file)
        run.shards_repaired.append(entry.file)
        run.shards_rewritten_here.append(entry.file)
        say(f"{entry.file}: rewritten with rows computed on this platform ({here})")
    manifest.platforms.setdefault(here, platform_record())
    for i in indices:
        if i < len(manifest.objects):
            summary, labels = manifest.objects[i], rows_of[i]["label"]
            summary.positives = int(labels.sum())
            summary.positive_rate = summary.positives / len(labels)
            summary.platform, summary.node = here, node_name()
    manifest.update_totals()
    manifest.write(out)


def _damaged_shards(out: Path, manifest: Manifest, progress: bool) -> dict[int, str]:
    """{index in manifest.shards: what is wrong} of the shards whose size or sha256 is not the
    manifest's; records the size of sound shards in a manifest from before sizes were kept."""
    from tqdm import tqdm

    damaged = {}
    for k, entry in enumerate(tqdm(manifest.shards, desc="check shards", unit="shard",
                                   disable=not progress or not manifest.shards,
                                   dynamic_ncols=True, leave=False)):
        reason = shard_damage(out, entry)
        if reason is not None:
            damaged[k] = reason
        elif entry.bytes is None:  # a manifest from before sizes were recorded
            entry.bytes = (out / entry.file).stat().st_size
    return damaged


def _row_ranges(out: Path, manifest: Manifest) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(rows of each object in shards, first row of each object, first row of each shard), the
    last two with the total row count appended; BuildError if the totals disagree."""
    counts = [o.datapoints for o in manifest.objects]
    if manifest.cursor[1]:
        counts.append(manifest.cursor[1])  # the first rows of the next object are in shards too
    object_start = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
    shard_start = np.concatenate([[0], np.cumsum([e.rows for e in manifest.shards],
                                                  dtype=np.int64)])
    if object_start[-1] != shard_start[-1]:
        raise BuildError(f"--out {out}: its manifest lists {shard_start[-1]} rows in shards but "
                         f"{object_start[-1]} in objects, so damaged shards cannot be rebuilt; "
                         "build into a new --out folder.")
    return counts, object_start, shard_start


def _check_unchanged(out: Path, manifest: Manifest, meshes: list[Path], config: BuildConfig,
                     indices: list[int]) -> None:
    """BuildError unless each mesh at `indices` that the manifest has a summary of still has
    the object_id it records (the same file content)."""
    for i in indices:
        recorded = manifest.objects[i].object_id if i < len(manifest.objects) else None
        if recorded is not None and object_id_for(meshes[i], config.ingest) != recorded:
            raise BuildError(f"--meshes: {meshes[i].name} is not the file the dataset in {out} "
                             "was built from (its content changed), so its shards cannot be "
                             "rebuilt; restore the file or build into a new --out folder.")


def _rerun_objects(out: Path, meshes: list[Path], staged: dict[int, Path], indices: list[int],
                   counts: list[int], runner: Executor,
                   progress: bool) -> dict[int, dict[str, np.ndarray]]:
    """{index: rows} of the objects at `indices`, on the build's executor (staged objects are
    read, the others computed); BuildError if one now yields fewer rows than the shards hold."""
    from tqdm import tqdm

    jobs = [ObjectJob(meshes[i], staged[i]) for i in indices]
    bar = tqdm(total=len(jobs), desc="repair", unit="obj", disable=not progress,
               dynamic_ncols=True)
    rows_of = {}
    try:
        for i, (_, rows) in zip(indices, results_in_order(runner, jobs)):
            rows_of[i] = rows
            bar.update(1)
    finally:
        bar.close()
    for i in indices:
        if rows_of[i] is None or len(rows_of[i]["label"]) < counts[i]:
            raise BuildError(f"--meshes: {meshes[i].name} now yields fewer datapoints than the "
                             f"dataset in {out} holds of it (did it change?), so its shards "
                             "cannot be rebuilt; restore the file or build into a new --out.")
    return rows_of


def _write_rebuilt(out: Path, entry: ShardEntry, block: dict[str, np.ndarray],
                   config: BuildConfig) -> tuple[Path, str]:
    """Write `block` as shard `entry` under a new name beside it; (that path, its sha256)."""
    target = out / entry.file
    rebuilt = target.with_name(target.name + ".rebuilt")
    sha = write_shard(rebuilt, block, config.crops.out_size, config.quality.label_threshold,
                      config.shards.compression)
    return rebuilt, sha


def check_part(part: tuple[int, int] | None, num_meshes: int | None = None) -> None:
    """Raise BuildError unless `part` is None or (I, N) with 0 <= I < N (and N <= num_meshes)."""
    if part is None:
        return
    index, count = part
    if count < 1 or not 0 <= index < count:
        raise BuildError(f"--part {index}/{count}: give I/N with N >= 1 and 0 <= I < N, "
                         "e.g. --part 0/4.")
    if num_meshes is not None and count > num_meshes:
        raise BuildError(f"--part {index}/{count}: only {num_meshes} meshes, so some parts would "
                         f"be empty; split into at most {num_meshes} parts.")


def build_dataset(meshes_dir: str | Path, out: str | Path, config: BuildConfig,
                  workers: int | None = None, progress: bool = True,
                  part: tuple[int, int] | None = None, executor: str = "local",
                  address: str | None = None, run: BuildRun | None = None,
                  repair_platform: bool = False) -> dict:
    """Build (or resume) the dataset in `out` from the meshes in `meshes_dir`; returns the manifest.

    A resumed build first checks the size and sha256 of every shard the manifest lists and
    rebuilds those that are missing or damaged from their objects, byte-identical (see
    `_repair_shards`). run : a BuildRun to fill in with what this call did, or None.

    part : (I, N) or None. With a part, only the meshes whose index in the (sorted,
    max_objects-limited) list is I modulo N are built; the manifest keeps the whole list in
    `meshes`, records `part`, and its `objects` and `cursor` count this part's meshes only.
    executor : "local" (`workers` processes) or "ray" (Ray tasks on the cluster at `address`, or
    on a Ray instance with `workers` CPUs started here): datagen/executors.py. The shards do not
    depend on it.
    repair_platform : let a repair whose rebuilt shards differ because this machine is another
    platform than the one that built them rewrite those objects' shards here
    (`datagen build --repair-on-this-platform`).
    """
    validate(config)  # before anything in `out` is touched
    check_executor(executor, address, workers)
    out = Path(out)
    meshes = list_meshes(meshes_dir)
    if config.max_objects:
        meshes = meshes[: config.max_objects]
    if not meshes:
        raise BuildError(f"--meshes {meshes_dir}: no mesh files "
                         f"({' '.join(MESH_SUFFIXES)}) in it.")
    check_part(part, len(meshes))
    manifest = _open_output(out, config, meshes, part)
    if part is not None:
        meshes = meshes[part[0]::part[1]]
    staging_dir = out / STAGING
    staging_dir.mkdir(exist_ok=True)
    for stale in staging_dir.glob("*.tmp"):
        stale.unlink()
    run = run if run is not None else BuildRun()
    workers = workers or os.cpu_count() or 1
    runner = open_executor(executor, config, out, workers, address)  # before the bars: Ray logs
    try:
        return _build_objects(out, manifest, meshes, config, runner, progress, run,
                              repair_platform)
    finally:
        runner.close()


class ShardCursor:
    """The manifest's cursor kept in step with the shards as the objects' rows go in.

    `add` appends one object's rows (after its summary) to the shard writer; each shard the
    writer completes moves the cursor past that shard's rows and saves the manifest, and the
    staging files of the objects then wholly in shards are removed. Its state is what a resumed
    build would find: `summaries` of the objects taken so far (those before the cursor are the
    manifest's), `unwritten` [object index, its rows, rows not yet in a shard] in mesh order,
    and `consumed`, the index after the last object taken.
    """

    def __init__(self, out: Path, manifest: Manifest, config: BuildConfig,
                 staged: dict[int, Path]):
        self.out, self.manifest, self.staged = out, manifest, staged
        self.first = manifest.cursor[0]
        # Objects before the cursor's are in the shards already, their summaries in the manifest.
        self.summaries: list[ObjectSummary] = manifest.objects[:self.first]
        self.unwritten: list[list[int]] = []
        self.consumed = self.first  # objects before this one are read from staging
        self.writer = ShardWriter(out, config.shards.rows_per_shard, config.crops.out_size,
                                  config.quality.label_threshold, config.shards.compression,
                                  entries=manifest.shards, on_shard=self.shard_written)

    def add(self, index: int, summary: ObjectSummary, rows: dict[str, np.ndarray] | None,
            start_row: int = 0) -> None:
        """Take the object at `index` (the next in mesh order): its summary, and its rows from
        `start_row` on (the earlier ones are in shards already)."""
        if summary.platform_record is not None:  # where the rows were computed
            self.manifest.platforms.setdefault(summary.platform, summary.platform_record)
            summary.platform_record = None
        self.summaries.append(summary)
        self.consumed = index + 1
        if rows is not None and len(rows["label"]) > start_row:
            n = len(rows["label"])
            self.unwritten.append([index, n, n - start_row])
            self.writer.append({name: arr[start_row:] for name, arr in rows.items()})

    def shard_written(self, entry: ShardEntry) -> None:
        """After every shard: move the cursor past its rows and save the manifest."""
        manifest, unwritten = self.manifest, self.unwritten
        written = entry.rows
        while written:
            step = min(written, unwritten[0][2])
            unwritten[0][2] -= step
            written -= step
            if unwritten[0][2] == 0:
                unwritten.pop(0)
        manifest.cursor = ((unwritten[0][0], unwritten[0][1] - unwritten[0][2]) if unwritten
                           else (self.consumed, 0))
        manifest.objects = self.summaries[: manifest.cursor[0]]
        manifest.shards = list(self.writer.entries)
        manifest.update_totals()
        manifest.write(self.out)
        for done in range(self.first, manifest.cursor[0]):  # wholly in shards: staging not needed
            self.staged[done].unlink(missing_ok=True)

    def finish(self) -> None:
        """Write the remaining rows as the last, shorter shard and save the complete manifest."""
        self.writer.close()
        manifest = self.manifest
        manifest.objects = self.summaries
        manifest.cursor = (self.consumed, 0)
        manifest.shards = list(self.writer.entries)
        manifest.update_totals()
        manifest.complete = True
        manifest.write(self.out)


def _build_objects(out: Path, manifest: Manifest, meshes: list[Path], config: BuildConfig,
                   runner: Executor, progress: bool, run: BuildRun,
                   repair_platform: bool = False) -> dict:
    """Repair damaged shards, then run the objects after the manifest's cursor through `runner`
    and append their rows to the shards in mesh order; returns the finished manifest."""
    from tqdm import tqdm

    _repair_shards(out, manifest, meshes, config, runner, progress, run, repair_platform)

    first, skip_rows = manifest.cursor
    ids = [object_id_for(p, config.ingest) for p in meshes]
    staged = {i: staging_file(out, i, ids[i]) for i in range(first, len(meshes))}
    cursor = ShardCursor(out, manifest, config, staged)
    produced = 0
    started = time.perf_counter()
    bar = tqdm(total=len(meshes), initial=first, unit="obj", disable=not progress,
               desc="objects", dynamic_ncols=True)
    jobs = [ObjectJob(meshes[i], staged[i]) for i in range(first, len(meshes))]
    try:
        for i, (summary, rows) in enumerate(results_in_order(runner, jobs), start=first):
            start_row = skip_rows if i == first else 0
            cursor.add(i, summary, rows, start_row)
            if rows is not None:
                produced += len(rows["label"]) - start_row
            bar.update(1)
            elapsed = max(time.perf_counter() - started, 1e-9)
            bar.set_postfix(datapoints=produced, dps=f"{produced / elapsed:.0f}/s")
        cursor.finish()
    finally:
        bar.close()

    shutil.rmtree(out / STAGING, ignore_errors=True)
    run.objects_built, run.datapoints_written = len(meshes) - first, produced
    return manifest.to_dict()


def format_summary(manifest: dict, seconds: float | None = None,
                   datapoints: int | None = None) -> str:
    """The end-of-build table: one line per object, then the totals; the rate counts
    `datapoints` (those written by this run) if given, else every datapoint."""
    lines = [f"{'object':<22} {'status':<8} {'poses':>5} {'grasps':>6} {'datapoints':>10} "
             f"{'positive':>8}  reason"]
    for o in manifest["objects"]:
        rate = "" if o["positive_rate"] is None else f"{100 * o['positive_rate']:.1f}%"
        lines.append(f"{o['name'][:22]:<22} {o['status']:<8} {o['poses']:>5} {o['grasps']:>6} "
                     f"{o['datapoints']:>10} {rate:>8}  {o['reason'] or ''}")
    t = manifest["totals"]
    rate = "no" if t["positive_rate"] is None else f"{100 * t['positive_rate']:.1f}%"
    lines.append(f"{t['objects']} objects with data, {t['objects_skipped']} skipped; "
                 f"{t['datapoints']} datapoints ({rate} positive) in {t['shards']} shards"
                 + (f"; {seconds:.1f} s, "
                    f"{(t['datapoints'] if datapoints is None else datapoints) / seconds:.0f} "
                    "datapoints/s" if seconds else ""))
    return "\n".join(lines)
