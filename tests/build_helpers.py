"""Helpers the tests share: a dataset's rows, a build killed mid-way, a benchmark script as a
module."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from datagen.schema import FIELDS
from datagen.shards import iter_shards, read_manifest

REPO = Path(__file__).resolve().parents[1]


def benchmark_module(name: str):
    """benchmarks/NAME.py loaded as a module (the folder is not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def shard_contents(folder: Path) -> dict[str, np.ndarray]:
    """Every field of the dataset at `folder`, its shards concatenated."""
    parts = list(iter_shards(folder))
    return {name: np.concatenate([p[name] for p in parts]) for name in FIELDS}


def kill_after_first_shard(command: list[str], out: Path) -> None:
    """Run the build `command` (writing `out`) and SIGKILL it as soon as its first shard
    exists, mid-build; the killed build's manifest says it is incomplete."""
    process = subprocess.Popen(command, cwd=REPO)
    deadline = time.time() + 120
    while not (out / "shards" / "shard-00000.h5").exists() and process.poll() is None:
        assert time.time() < deadline
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not read_manifest(out)["complete"]
