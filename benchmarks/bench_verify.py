"""How long `datagen verify` takes, and a resumed `datagen build` that checks or repairs shards.

On a copy of the dataset DATA (in a temporary folder; DATA itself is only read), prints the
seconds of: `verify_dataset` with the contents checks and with sizes and sha256s only (what a
resumed build does), a resume of the complete dataset (nothing left to do), and the repair of
one truncated shard (the objects it spans built again), checked to be byte-identical.

    python benchmarks/bench_verify.py --data DATA --meshes MESHES [--shard 3] [--workers 2]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from datagen.build import BuildRun, build_dataset
from datagen.config import from_dict
from datagen.manifest import Manifest
from datagen.shards import file_sha256
from datagen.verify import verify_dataset

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a complete dataset folder (only read)")
    parser.add_argument("--meshes", default=str(REPO / "meshes"), help="its --meshes folder")
    parser.add_argument("--shard", type=int, default=3, help="the shard to truncate and repair")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    data = Path(tempfile.mkdtemp()) / "data"
    shutil.copytree(args.data, data)
    manifest = Manifest.read(data)
    config = from_dict(manifest.config)
    size = sum((data / e.file).stat().st_size for e in manifest.shards)
    print(f"dataset: {len(manifest.objects)} objects, {manifest.totals['datapoints']} datapoints "
          f"in {len(manifest.shards)} shards, {size / 2**20:.0f} MiB")

    for contents in (True, False):
        report = verify_dataset(data, contents=contents)
        assert report.ok, report.to_dict()
        what = "contents, sizes and sha256" if contents else "sizes and sha256 only"
        print(f"verify ({what}): {report.seconds:.2f} s")

    run = BuildRun()
    start = time.perf_counter()
    build_dataset(args.meshes, data, config, workers=args.workers, progress=False, run=run)
    assert run.objects_built == 0 and not run.shards_repaired
    print(f"resume of the complete dataset: {time.perf_counter() - start:.2f} s "
          f"(shard check {run.check_seconds:.2f} s)")

    entry = manifest.shards[args.shard]
    path = data / entry.file
    path.write_bytes(path.read_bytes()[: entry.rows])  # truncated to a few bytes per row
    run = BuildRun()
    start = time.perf_counter()
    build_dataset(args.meshes, data, config, workers=args.workers, progress=False, run=run)
    seconds = time.perf_counter() - start
    assert run.shards_repaired == [entry.file] and file_sha256(path) == entry.sha256
    print(f"repair of {entry.file} ({entry.rows} rows), {args.workers} workers: {seconds:.1f} s, "
          "byte-identical")
    shutil.rmtree(data.parent)


if __name__ == "__main__":
    main()
