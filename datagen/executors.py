"""Where `datagen build` runs its per-object work: local worker processes, or Ray tasks.

The build hands an executor its objects in mesh order and reads each object's (summary, rows)
back in the same order (`results_in_order`), with at most `executor.window` objects submitted
and not yet read, so the driver holds one object's rows at a time and the staging folder stays
small whatever the number of objects. An object's rows depend only on its mesh file, the config
and the seed, never on the process or node that computed them, so the shards are byte-identical
to a one-process build.

Every finished object ends up as a staging file (`OUT/.staging/`) before its rows go into a
shard, so a killed build, run again, reuses it. Local workers write it themselves. A Ray task
writes it too when its node sees the output folder (a file system shared with the driver: the
driver's token file is there), and the driver only reads it; on a node that does not see it the
task returns the rows through Ray's object store, where they wait on the node that made them
until the driver fetches them, one object at a time, and writes the staging file itself.
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import uuid
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol

import numpy as np

from . import __version__
from .config import BuildConfig
from .manifest import ObjectSummary
from .pipeline import BuildError, library_versions, object_datapoints
from .staging import STAGING, read_staged, write_staged

# A Ray task whose worker process or node dies is run again, up to this many times, on any node.
# Errors raised by the pipeline itself are not retried: they would fail again the same way.
RAY_MAX_RETRIES = 3
# Objects submitted ahead per worker process or Ray CPU: enough that a worker never waits while
# the driver writes a shard, few enough that finished objects do not pile up.
WINDOW_PER_WORKER = 2

Rows = dict[str, np.ndarray]


@dataclass(frozen=True)
class ObjectJob:
    """One object of the build: its mesh file (the driver's path) and its staging file."""

    mesh: Path
    staging: Path


class Executor(Protocol):
    """What the build needs of an executor (LocalProcesses, RayTasks; listed in EXECUTORS).

    `results_in_order` submits jobs and reads their results in job order, at most `window`
    submitted and not yet read; `datagen build` opens an executor from its flags and closes it
    when the build ends, also after an error.
    """

    window: int  # jobs in flight at most

    @classmethod
    def check_flags(cls, address: str | None, workers: int | None) -> None:
        """Raise BuildError unless --address and --workers fit this executor (before `open`)."""

    @classmethod
    def open(cls, config: BuildConfig, out: Path, workers: int,
             address: str | None) -> Executor:
        """The executor of a build into `out` with `workers` (and the Ray `address`)."""

    def submit(self, job: ObjectJob) -> Any:
        """Start the job; returns the handle `result` takes."""

    def result(self, job: ObjectJob, handle: Any) -> tuple[ObjectSummary, Rows | None] | None:
        """Wait for the job: its (summary, rows), or None when they are in its staging file."""

    def close(self) -> None:
        """Stop the workers this executor started."""


def results_in_order(executor: Executor,
                     jobs: Iterable[ObjectJob]) -> Iterator[tuple[ObjectSummary, Rows | None]]:
    """(summary, rows or None) of each job, in the order of `jobs`.

    A job whose staging file exists already (from an interrupted build) is read, not computed.
    At most `executor.window` jobs are in flight: the next one is submitted as each is read.
    """
    jobs = iter(jobs)
    pending: deque = deque()

    def submit_next() -> None:
        job = next(jobs, None)
        if job is not None:
            pending.append((job, None if job.staging.exists() else executor.submit(job)))

    for _ in range(executor.window):
        submit_next()
    while pending:
        job, handle = pending.popleft()
        result = None if handle is None else executor.result(job, handle)
        submit_next()
        yield result if result is not None else read_staged(job.staging)


def stage_object(path: str, config: BuildConfig, staging: str) -> None:
    """Local worker: process one object and write its summary and rows to the staging file."""
    write_staged(staging, *object_datapoints(path, config))


class LocalProcesses:
    """Objects run in `workers` local processes (in the driver itself when workers == 1); each
    writes its object's staging file."""

    def __init__(self, config, workers: int):
        self.config = config
        self.window = WINDOW_PER_WORKER * workers
        self.pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None

    @classmethod
    def check_flags(cls, address: str | None, workers: int | None) -> None:
        if address is not None:
            raise BuildError("--address is the Ray cluster to run on; give it with "
                             "--executor ray.")

    @classmethod
    def open(cls, config, out: Path, workers: int, address: str | None) -> LocalProcesses:
        return cls(config, workers)

    def submit(self, job: ObjectJob):
        if self.pool is None:
            return job  # computed in result(), in this process
        return self.pool.submit(stage_object, str(job.mesh), self.config, str(job.staging))

    def result(self, job: ObjectJob, handle) -> None:
        """Wait for the job; its rows are then in its staging file (returns None)."""
        if self.pool is None:
            stage_object(str(job.mesh), self.config, str(job.staging))
        else:
            handle.result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BuildError("--executor ray needs Ray, which is not installed; run "
                         "pip install 'graspforge[ray]' on the driver and on every node.") from None
    return ray


@cache
def _software() -> dict:
    """graspforge's version and those of the libraries the rows depend on (as in the manifest;
    not Python's, whose minor version Ray itself requires to be the same on every node)."""
    libraries = {k: v for k, v in library_versions().items() if k != "python"}
    return {"graspforge": __version__, **libraries}


def _ray_object(mesh_name: str, mesh_bytes: bytes, driver_path: str, config, staging: str,
                token: str, software: dict) -> tuple[dict, Rows | None] | None:
    """Ray task: one object from its mesh file's bytes (so the meshes need not be on the nodes).

    Writes the staging file and returns None when this node sees the driver's output folder
    (`token` exists); returns (summary as a dict, rows or None) otherwise.
    """
    here = _software()
    different = {k: (v, here.get(k)) for k, v in software.items() if here.get(k) != v}
    if different:
        listed = ", ".join(f"{k} {mine} (driver {theirs})" for k, (theirs, mine) in different.items())
        raise BuildError(f"the Ray node {socket.gethostname()} has {listed}; install the "
                         "driver's versions on every node, or the rows would depend on the node.")
    with tempfile.TemporaryDirectory(prefix="graspforge-mesh-") as folder:
        path = Path(folder) / mesh_name  # same name: same suffix for trimesh, same object name
        path.write_bytes(mesh_bytes)
        summary, rows = object_datapoints(path, config)
    summary.file = driver_path
    if summary.reason:  # a reader's error message may quote the path it read
        summary.reason = summary.reason.replace(str(path), driver_path)
    if os.path.exists(token):
        write_staged(staging, summary, rows)
        return None
    return summary.to_dict(), rows


class RayTasks:
    """Objects run as Ray tasks, one CPU each, on the cluster at `address` (or on a Ray
    instance started here with `workers` CPUs when address is None)."""

    def __init__(self, config, out: Path, address: str | None, workers: int):
        ray = self.ray = _import_ray()
        # The workers' output goes to the Ray logs of their node, not over the progress bar.
        quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
        self.owns_ray = not ray.is_initialized()  # else: the caller's Ray connection, kept open
        if self.owns_ray and address is None:
            ray.init(num_cpus=workers, include_dashboard=False, **quiet)
        elif self.owns_ray:
            ray.init(address=address, **quiet)
        self.config = config
        self.window = WINDOW_PER_WORKER * max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.task = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES,
                               retry_exceptions=False)(_ray_object)
        self.token = out / STAGING / f"shared-{uuid.uuid4().hex}"
        self.token.write_text("a node that sees this file writes its staging files here\n")

    @classmethod
    def check_flags(cls, address: str | None, workers: int | None) -> None:
        _import_ray()
        if address is not None and workers is not None:
            raise BuildError("--workers is for a build on this machine; a Ray cluster (--address) "
                             "runs one object per CPU of its nodes (ray start --num-cpus N).")
        if address is not None:
            _check_reachable(address)

    @classmethod
    def open(cls, config, out: Path, workers: int, address: str | None) -> RayTasks:
        return cls(config, out, address, workers)

    def submit(self, job: ObjectJob):
        return self.task.remote(job.mesh.name, job.mesh.read_bytes(), str(job.mesh),
                                self.config, str(job.staging), str(self.token), _software())

    def result(self, job: ObjectJob, handle) -> tuple[ObjectSummary, Rows | None] | None:
        """The object's (summary, rows), or None when the task wrote its staging file."""
        ray = self.ray
        try:
            returned = ray.get(handle)
        except ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, BuildError):
                raise BuildError(str(exc.cause)) from None
            raise
        except ray.exceptions.RayError as exc:
            raise BuildError(
                f"{job.mesh.name} was lost with its Ray worker or node {RAY_MAX_RETRIES + 1} "
                f"times ({type(exc).__name__}); check the cluster (ray status) and run the same "
                "command again to resume."
            ) from None
        if returned is None:
            return None
        summary, rows = ObjectSummary.from_dict(returned[0]), returned[1]
        write_staged(job.staging, summary, rows)
        return summary, rows

    def close(self) -> None:
        self.token.unlink(missing_ok=True)
        if self.owns_ray:
            self.ray.shutdown()


def _check_reachable(address: str) -> None:
    """Raise BuildError unless something listens at HOST:PORT (ray.init would wait for minutes)."""
    host, _, port = address.rpartition(":")
    if not (host and port.isdigit()):
        raise BuildError(f"--address {address}: give the head node's HOST:PORT, as printed by "
                         "ray start --head (e.g. 10.0.0.1:6379).")
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as exc:
        raise BuildError(f"--address {address}: no Ray head answers there ({exc.strerror or exc}); "
                         "start one with ray start --head, or fix the address.") from None


# `datagen build --executor KIND`: the one list of executors, read by the CLI's choices,
# check_executor and open_executor. A new executor is a class with the Executor methods and a
# line here.
EXECUTORS: dict[str, type[Executor]] = {"local": LocalProcesses, "ray": RayTasks}


def check_executor(kind: str, address: str | None, workers: int | None) -> None:
    """Raise BuildError unless the executor flags fit together (and Ray is there for "ray")."""
    if kind not in EXECUTORS:
        raise BuildError(f"--executor {kind}: give {' or '.join(EXECUTORS)}.")
    EXECUTORS[kind].check_flags(address, workers)


def open_executor(kind: str, config, out: Path, workers: int,
                  address: str | None = None) -> Executor:
    """The executor for `datagen build --executor KIND` (checked by check_executor); the caller
    closes it."""
    return EXECUTORS[kind].open(config, out, workers, address)
