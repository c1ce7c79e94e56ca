"""`datagen build --executor ray` on a two-node Ray cluster on this machine: the same shards
(sha256) as a local build, rows through the object store, and a worker node lost mid-build."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from datagen.build import build_dataset
from datagen.config import from_dict
from datagen.pipeline import object_datapoints
from datagen.schema import FIELDS
from datagen.shards import file_sha256, read_manifest

# processes compared with processes on one machine: .ci/run's second pass leaves these out
pytestmark = [pytest.mark.orchestration, pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="Ray is not installed (pip install 'graspforge[ray]')",
)]

REPO = Path(__file__).resolve().parents[1]
SMALL = {"render": {"images_per_pose": 3}, "grasps": {"target_num_grasps": 25},
         "shards": {"rows_per_shard": 150}}
# Enough objects that the build is still running when the driver or a node is killed.
EIGHT_MESHES = ("bread.stl", "can.stl", "domino.obj", "duck.obj", "jenga.obj", "lego.obj",
                    "bunny.obj", "bottle.stl")


@pytest.fixture(scope="module")
def cluster():
    """(address, [head node, worker node]) of a 1-CPU head and a 1-CPU worker on 127.0.0.1."""
    from ray_cluster import local_ray_nodes

    with local_ray_nodes(count=2, cpus_per_node=1, object_store_mb=100) as (address, nodes):
        yield address, nodes


def _shard_shas(folder: Path) -> list[str]:
    """sha256 of every shard file as it is on disk (not as the manifest claims)."""
    return [file_sha256(folder / entry["file"]) for entry in read_manifest(folder)["shards"]]


def _local_build(meshes: Path, out: Path) -> Path:
    build_dataset(meshes, out, from_dict(SMALL), workers=1, progress=False)
    return out


def test_ray_build_has_the_local_shards(cluster, meshes, tmp_path):
    from datagen.cli import main

    address, _ = cluster
    local = _local_build(meshes, tmp_path / "local")
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps(SMALL))
    out = tmp_path / "ray"
    assert main(["build", "--meshes", str(meshes), "--out", str(out), "--config", str(config),
                 "--executor", "ray", "--address", address, "--quiet"]) == 0
    shas = _shard_shas(out)
    assert len(shas) > 1 and shas == _shard_shas(local)
    ray_objects, local_objects = read_manifest(out)["objects"], read_manifest(local)["objects"]
    untimed = lambda objects: [{k: v for k, v in o.items() if "seconds" not in k}  # noqa: E731
                               for o in objects]
    assert untimed(ray_objects) == untimed(local_objects)  # names, files, ids, counts, reasons
    # Each object names the platform and node that computed it (here: one machine).
    platforms = read_manifest(out)["platforms"]
    assert all(o["platform"] in platforms and o["node"] for o in ray_objects)
    assert not (out / ".staging").exists()


def test_rows_come_back_through_the_object_store(cluster, meshes, tmp_path):
    """A task on a node that does not see the output folder returns its rows; the driver then
    writes the staging file (so that a killed build keeps the object)."""
    from datagen.executors import ObjectJob, RayTasks, results_in_order

    address, _ = cluster
    config = from_dict(SMALL)
    out = tmp_path / "out"
    (out / ".staging").mkdir(parents=True)
    mesh = meshes / "jenga.obj"
    runner = RayTasks(config, out, address, workers=None)
    try:
        runner.token.unlink()  # as on a node without the shared folder
        job = ObjectJob(mesh, out / ".staging" / "object-000000.h5")
        [(summary, rows)] = list(results_in_order(runner, [job]))
    finally:
        runner.close()
    expected_summary, expected = object_datapoints(mesh, config)
    assert summary.file == str(mesh) and summary.datapoints == expected_summary.datapoints > 0
    for name in FIELDS:
        np.testing.assert_array_equal(rows[name], expected[name], err_msg=name)
    assert job.staging.exists()


def _raylet_of(node: subprocess.Popen) -> int:
    """The pid of the raylet in the process group of `node` (a `ray start --block`)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            comm = Path(f"/proc/{entry}/comm").read_text().strip()
            if comm == "raylet" and os.getpgid(int(entry)) == node.pid:
                return int(entry)
        except (OSError, ProcessLookupError):
            continue
    raise AssertionError("the worker node has no raylet")


def _alive_nodes(address: str) -> int:
    check = ("import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); "
             "print('alive nodes:', sum(n['Alive'] for n in ray.nodes()))")
    done = subprocess.run([sys.executable, "-c", check, address], capture_output=True, text=True,
                          check=True)
    return int(done.stdout.split("alive nodes:")[-1].split()[0])


@pytest.fixture(scope="module")
def eight(tmp_path_factory) -> tuple[Path, Path]:
    """(folder of 8 bundled meshes, their local build)."""
    meshes = tmp_path_factory.mktemp("eight")
    for name in EIGHT_MESHES:
        (meshes / name).write_bytes((REPO / "meshes" / name).read_bytes())
    return meshes, _local_build(meshes, tmp_path_factory.mktemp("eight-local") / "data")


def _build_command(meshes: Path, out: Path, address: str, tmp_path: Path) -> list[str]:
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps(SMALL))
    return [sys.executable, "-m", "datagen.cli", "build", "--meshes", str(meshes), "--out",
            str(out), "--config", str(config), "--executor", "ray", "--address", address,
            "--quiet"]


def test_killed_ray_build_resumes_to_the_local_shards(cluster, eight, tmp_path):
    address, _ = cluster
    meshes, local = eight
    out = tmp_path / "ray"
    command = _build_command(meshes, out, address, tmp_path)
    build = subprocess.Popen(command, cwd=REPO)
    deadline = time.time() + 300
    while not (out / "shards" / "shard-00000.h5").exists() and build.poll() is None:
        assert time.time() < deadline
        time.sleep(0.01)
    build.kill()  # SIGKILL, mid-build: Ray cancels the dead driver's tasks
    build.wait()
    assert not read_manifest(out)["complete"]
    assert subprocess.run(command, cwd=REPO).returncode == 0
    assert _shard_shas(out) == _shard_shas(local)


def test_lost_worker_node_costs_only_its_objects(cluster, eight, tmp_path):
    """Kill the worker node's raylet once the build has finished its first object: the tasks it
    held are retried on the head, and the shards are those of a local build."""
    address, nodes = cluster
    meshes, local = eight
    out = tmp_path / "ray"
    build = subprocess.Popen(_build_command(meshes, out, address, tmp_path), cwd=REPO)
    try:
        deadline = time.time() + 300
        while not list((out / ".staging").glob("object-*.h5")) and build.poll() is None:
            assert time.time() < deadline, "no object finished"
            time.sleep(0.05)
        os.kill(_raylet_of(nodes[1]), signal.SIGKILL)
        assert build.poll() is None, "the build ended before the node was lost"
        assert build.wait(timeout=300) == 0
    finally:
        if build.poll() is None:
            build.kill()
    # The worker node is gone for good (once Ray's health checks have noticed).
    deadline = time.time() + 90
    while _alive_nodes(address) != 1:
        assert time.time() < deadline, "the killed node is still listed as alive"
        time.sleep(2)
    manifest = read_manifest(out)
    assert manifest["complete"] and manifest["totals"]["objects"] == len(EIGHT_MESHES)
    assert _shard_shas(out) == _shard_shas(local)


def test_workers_are_refused_with_a_cluster_address():
    from datagen.build import BuildError
    from datagen.executors import check_executor

    with pytest.raises(BuildError, match="--workers"):
        check_executor("ray", "127.0.0.1:6379", 2)
    check_executor("ray", None, 2)  # a Ray instance of 2 CPUs started here
    with socket.socket() as s:  # a port nothing listens on once it is closed
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    with pytest.raises(BuildError, match="no Ray head answers"):
        check_executor("ray", f"127.0.0.1:{closed}", None)
