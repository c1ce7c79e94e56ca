"""A Ray cluster of local nodes on 127.0.0.1, for tests/test_ray.py and benchmarks/bench_build.py.

`local_ray_nodes` starts each node with `ray start --block` in a process group and a temporary
folder of its own, and removes both when the block ends, without touching other Ray instances
on the machine (which `ray stop` would).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def _client_server_port() -> list[str]:
    """`--ray-client-server-port` on a free port where the Ray Client server can start at all:
    plain `pip install ray` lacks its dependencies, and `ray start` then refuses the flag."""
    try:  # a private helper of Ray's, the check `ray start` itself makes (Ray 2.61)
        from ray._private.utils import get_ray_client_dependency_error
    except ImportError:
        return []  # without the flag, a Ray that can run the client server uses its port 10001
    if get_ray_client_dependency_error() is not None:
        return []
    return ["--ray-client-server-port", str(_free_port())]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def local_ray_nodes(count: int = 2, cpus_per_node: int = 1,
                    object_store_mb: int = 100) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """A Ray cluster of `count` nodes on 127.0.0.1 (for tests and benchmarks); yields its
    address and the `ray start --block` process of each node (head first).

    Each node's processes form a process group of their own, in a temporary folder of their own;
    both are removed when the block ends, also after an error, without touching other Ray
    instances on the machine (which `ray stop` would).
    """
    temp_dir = tempfile.mkdtemp(prefix="gf-ray-", dir="/tmp")  # short: Ray's socket paths
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--num-cpus", str(cpus_per_node), "--object-store-memory",
              str(object_store_mb * 2**20), "--disable-usage-stats", "--block",
              "--node-ip-address", "127.0.0.1", "--temp-dir", temp_dir]
    # Ray's token authentication: a token of this cluster's own, for its nodes and for the
    # drivers started in the block (they inherit this process's environment).
    saved = {name: os.environ.get(name) for name in ("RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED")}
    os.environ.update(RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    ray_cli = [sys.executable, "-m", "ray.scripts.scripts", "start"]
    nodes: list[subprocess.Popen] = []
    try:
        # Free ports for what would otherwise take a fixed one, which another Ray instance on
        # the machine may hold.
        head = ray_cli + ["--head", "--port", str(port), "--include-dashboard", "false",
                          "--dashboard-port", str(_free_port()), *_client_server_port()]
        for index in range(count):
            command = (head if index == 0 else ray_cli + ["--address", address]) + common + [
                "--dashboard-agent-listen-port", str(_free_port())]
            log = Path(temp_dir) / f"ray-start-{index}.log"
            with open(log, "wb") as handle:
                nodes.append(subprocess.Popen(command, start_new_session=True, stdout=handle,
                                              stderr=subprocess.STDOUT))
            _wait_for_nodes(address, len(nodes), nodes[-1], log)
        yield address, nodes
    finally:
        for node in reversed(nodes):
            _stop_group(node)
        shutil.rmtree(temp_dir, ignore_errors=True)
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _wait_for_nodes(address: str, count: int, starting: subprocess.Popen, log: Path,
                    timeout: float = 120.0) -> None:
    """Block until the cluster at `address` has `count` live nodes; the error of a node that
    does not come up ends with the last lines of its `ray start` output (`log`)."""
    check = ("import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); "
             "print('alive nodes:', sum(n['Alive'] for n in ray.nodes()))")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if starting.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-15:]
            raise RuntimeError(f"ray start exited with status {starting.returncode}:\n"
                               + "\n".join(tail))
        try:  # ray.init can wait minutes for a head that is still starting: bound each try
            done = subprocess.run([sys.executable, "-c", check, address], capture_output=True,
                                  text=True, timeout=min(max(deadline - time.monotonic(), 1.0), 30.0))
        except subprocess.TimeoutExpired:
            continue
        if done.returncode == 0 and int(done.stdout.split("alive nodes:")[-1].split()[0]) >= count:
            return
        time.sleep(1.0)
    tail = log.read_text(errors="replace").strip().splitlines()[-15:]
    raise RuntimeError(f"the Ray cluster at {address} did not reach {count} nodes in {timeout} s:\n"
                       + "\n".join(tail))


def _stop_group(node: subprocess.Popen, grace: float = 5.0) -> None:
    """SIGTERM the node's process group (`ray start --block` then stops its processes), then
    SIGKILL whatever of the group is left."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(node.pid, sig)
        except ProcessLookupError:
            return
        try:
            node.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            pass
