"""End-to-end `datagen build` throughput at Dex-Net 2.0 settings, with the time split by stage.

Default settings: sequential robust labels (32 to 256 samples, Sobol variates), 50 images per stable pose,
96 -> 32 crops, 100 grasps per object (`--config configs/dexnet2.yaml` for fixed 25 samples).
Prints datapoints/s for the whole build (wall clock, all workers), the per-stage
CPU seconds summed over objects, and the peak memory of the main process and of one worker, so
that a growing dataset can be seen to keep memory flat.

    python benchmarks/bench_build.py [--objects 12] [--workers 2] [--images-per-pose 50]
        [--config FILE.yaml] [--executor local|ray] [--ray-nodes 2 | --address HOST:PORT]
        [--worker-sessions] [--vs-fixed]

With `--vs-fixed` the same build runs again with fixed-25 labels (Dex-Net's) and the ratio of
the two wall times is printed: measured in one run, it holds on any machine.

With `--executor ray` the objects run as Ray tasks: on the cluster at `--address`, or on
`--ray-nodes` one-CPU Ray nodes started on this machine for the run (the default, 2 nodes).
Worker memory is then sampled (from /proc, every 0.2 s) over the Ray worker processes, whose peak
RUSAGE_CHILDREN does not see.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from functools import partial
from pathlib import Path

from datagen import executors
from datagen.build import build_dataset
from datagen.config import load_config

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default=str(REPO / "meshes"))
    parser.add_argument("--objects", type=int, default=12, help="first N bundled meshes")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--images-per-pose", type=int, default=50)
    parser.add_argument("--keep", help="keep the dataset in this folder instead of a temp dir")
    parser.add_argument("--config", help="YAML build config (as datagen build --config)")
    parser.add_argument("--executor", choices=list(executors.EXECUTORS), default="local")
    parser.add_argument("--address", help="with --executor ray: an existing Ray cluster")
    parser.add_argument("--ray-nodes", type=int, default=2,
                        help="with --executor ray and no --address: one-CPU nodes to start here")
    parser.add_argument("--vs-fixed", action="store_true",
                        help="then the same build with fixed-25 labels, and the wall-time ratio")
    parser.add_argument("--worker-sessions", action="store_true",
                        help="start each local worker in a session of its own, as Ray's are")
    args = parser.parse_args()
    if args.worker_sessions:
        # With the kernel's autogroup scheduling (sched_autogroup_enabled) a busy machine shares
        # its CPUs equally between sessions, not processes: Ray's workers, each in a session of
        # its own, then get more CPU than local workers sharing the build's session.
        executors.ProcessPoolExecutor = partial(ProcessPoolExecutor, initializer=os.setsid)
    if args.executor == "ray":
        with _ray_cluster(args) as (address, groups), _PeakRSS(groups) as ray_workers:
            run(args, address, ray_workers)
    else:
        run(args)


@contextmanager
def _ray_cluster(args):
    """(address, process groups of the nodes started here, or None for --address)."""
    if args.address:
        yield args.address, None
        return
    sys.path.insert(0, str(REPO / "tests"))  # the local Ray cluster of tests/test_ray.py
    from ray_cluster import local_ray_nodes

    with local_ray_nodes(count=args.ray_nodes, cpus_per_node=1) as (address, nodes):
        yield address, {node.pid for node in nodes}


class _PeakRSS:
    """Largest resident set of a Ray worker process (named ray::IDLE, or ray::_ray_object while
    it runs an object; Linux truncates names to 15 characters) of the nodes whose process groups
    are `groups` (None: any), sampled from /proc in a thread."""

    def __init__(self, groups: set[int] | None, every: float = 0.2):
        self.groups, self.every, self.peak = groups, every, 0
        self._stop = threading.Event()

    def _worker_rss(self, pid: int) -> int:
        """Resident bytes of `pid` if it is a Ray worker of ours, else 0."""
        try:
            name = Path(f"/proc/{pid}/comm").read_text().strip()
            if not (name == "ray::IDLE" or name.startswith("ray::_ray_obj")):
                return 0
            # A worker has a process group of its own; its parent, the raylet, is in its node's.
            parent = int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])
            if self.groups is not None and os.getpgid(parent) not in self.groups:
                return 0
            return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ProcessLookupError):
            return 0  # the process ended meanwhile

    def __enter__(self):
        def sample():
            while not self._stop.wait(self.every):
                pids = [int(entry) for entry in os.listdir("/proc") if entry.isdigit()]
                self.peak = max([self.peak] + [self._worker_rss(pid) for pid in pids])

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def run(args, address: str | None = None, ray_workers: _PeakRSS | None = None) -> None:
    overrides = {"max_objects": args.objects, "render": {"images_per_pose": args.images_per_pose}}
    wall = build_once(args, load_config(args.config, overrides), address, ray_workers, args.keep)
    if args.vs_fixed:
        print("\nthe same build with fixed-25 labels (quality.sampling fixed, 25 samples, "
              "grip_draws 1):")
        fixed = {**overrides, "quality": {"sampling": "fixed", "num_samples": 25, "grip_draws": 1}}
        fixed_wall = build_once(args, load_config(args.config, fixed), address, ray_workers,
                                args.keep and f"{args.keep}-fixed25")
        print(f"\nwall time against fixed-25 labels: {wall / fixed_wall:.2f}x (goal <= 1.3x)")


def build_once(args, config, address, ray_workers, keep: str | None) -> float:
    """One build with `config`, its figures printed; returns its wall seconds."""
    out = Path(keep) if keep else Path(tempfile.mkdtemp()) / "data"
    start = time.perf_counter()
    manifest = build_dataset(args.meshes, out, config, progress=False,
                             workers=None if address else args.workers,
                             executor=args.executor, address=address)
    wall = time.perf_counter() - start
    totals = manifest["totals"]
    stages = totals["stage_seconds"]
    cpu = sum(stages.values())
    main_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    worker_rss = (ray_workers.peak / 2**20 if ray_workers is not None else
                  resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)
    size = sum(f.stat().st_size for f in (out / "shards").glob("*.h5")) / 2**20

    print(f"objects: {totals['objects']} with data, {totals['objects_skipped']} skipped "
          f"(first {args.objects} bundled meshes), "
          + (f"Ray at {address} ({args.ray_nodes} local one-CPU nodes)"
             if address and not args.address else f"Ray at {address}" if address
             else f"workers: {args.workers}"))
    q = config.quality
    sampling = (f"{q.num_samples} robust samples" if q.sampling == "fixed" else
                f"sequential robust labels ({q.min_samples} to {q.max_samples} samples, "
                f"grip_draws {q.grip_draws})")
    print(f"settings: {sampling}, "
          f"{config.render.images_per_pose} images/pose, "
          f"{config.crops.crop_size}->{config.crops.out_size} crops, "
          f"{config.grasps.target_num_grasps} grasps/object")
    print(f"datapoints: {totals['datapoints']} ({100 * (totals['positive_rate'] or 0):.1f}% "
          f"positive) in {totals['shards']} shards, {size:.1f} MiB")
    print(f"wall: {wall:.1f} s -> {totals['datapoints'] / wall:.0f} datapoints/s")
    print("stage CPU seconds (summed over objects):")
    for stage, seconds in stages.items():
        print(f"  {stage:<10} {seconds:8.2f} s  {100 * seconds / cpu:5.1f}%")
    print(f"peak RSS: main {main_rss:.0f} MiB, largest "
          f"{'Ray worker' if ray_workers is not None else 'worker'} {worker_rss:.0f} MiB")
    if not keep:
        shutil.rmtree(out.parent, ignore_errors=True)
    return wall


if __name__ == "__main__":
    main()
