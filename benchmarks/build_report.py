"""Per-object statistics of a finished `datagen build`: the figures a large build is judged by.

Reads the dataset's manifest (through `datagen.stats.dataset_stats`) and prints the size on
disk, the datapoint count and positive rate, the spread of datapoints, poses and positive rate
over objects, the worker seconds per stage summed over objects, and why objects were skipped.
The build's wall time is not in the manifest; measure it around the build command
(docs/performance.md shows how).

    python benchmarks/build_report.py DATASET [DATASET ...] [--group REGEX]

--group prints the same figures per group of objects, the group being the first match of REGEX
in the object's name, e.g. `--group '_c[0-9]'` for the complexity level of
`datagen meshes synth` objects or `--group '[a-z]+$'` for their shape family.
"""

from __future__ import annotations

import argparse
import re
from collections import Counter
from pathlib import Path

import numpy as np

from datagen.stats import dataset_stats


def _spread(values: list[float], fmt: str = "{:.0f}") -> str:
    q = np.percentile(values, [5, 50, 95])
    return f"median {fmt.format(q[1])} (5%: {fmt.format(q[0])}, 95%: {fmt.format(q[2])})"


def report(folder: Path, group: str | None = None) -> None:
    stats = dataset_stats(folder)
    counts, objects = stats["counts"], stats["objects"]
    ok = [o for o in objects if o["datapoints"]]
    size = sum(f.stat().st_size for f in (folder / "shards").glob("*.h5"))
    stages: Counter = Counter()
    for o in objects:
        stages.update(o.get("stage_seconds") or {})
    cpu = sum(stages.values())
    print(f"{folder}: {counts['objects_with_data']} objects with data of {counts['objects']} "
          f"({counts['objects_skipped']} skipped), {counts['datapoints']:,} datapoints "
          f"({stats['labels']['positive_rate']:.1%} positive) in {counts['shards']} shards, "
          f"{size / 2**30:.2f} GiB on disk ({size / max(counts['datapoints'], 1):.0f} bytes per datapoint)")
    print(f"  per object: datapoints {_spread([o['datapoints'] for o in ok])}, "
          f"stable poses {_spread([o['poses'] for o in ok])}, "
          f"grasps {_spread([o['grasps'] for o in ok])}")
    rates = [o["positive_rate"] for o in ok]
    print(f"  positive rate per object: {_spread(rates, '{:.1%}')}; "
          f"{sum(r == 0 for r in rates)} objects without a positive, "
          f"{sum(r == 1 for r in rates)} without a negative")
    print(f"  worker seconds (wall clock in the worker, so inflated on a shared machine) summed over objects: {cpu:,.0f} "
          f"({cpu / max(len(objects), 1):.2f} per object)")
    for stage, seconds in stages.most_common():
        print(f"    {stage:10s} {seconds:10,.0f} s  {seconds / cpu:6.1%}")
    reasons = Counter(o["reason"] for o in objects if o["status"] != "ok")
    for reason, n in reasons.most_common():
        print(f"  skipped x{n}: {reason}")
    if group:
        _groups(objects, re.compile(group))


def _groups(objects: list[dict], pattern: re.Pattern) -> None:
    groups: dict[str, list[dict]] = {}
    for o in objects:
        match = pattern.search(o["name"])
        groups.setdefault(match.group(0) if match else "(no match)", []).append(o)
    print(f"  {'group':12s} {'objects':>7s} {'skipped':>7s} {'datapoints':>10s} {'positive':>8s} "
          f"{'median object positive':>22s}")
    for name, members in sorted(groups.items()):
        ok = [o for o in members if o["datapoints"]]
        points = sum(o["datapoints"] for o in ok)
        positives = sum(o["positives"] for o in ok)
        median = np.median([o["positive_rate"] for o in ok]) if ok else float("nan")
        print(f"  {name:12s} {len(members):7d} {len(members) - len(ok):7d} {points:10,d} "
              f"{positives / max(points, 1):8.1%} {median:22.1%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--group", help="regular expression: figures per group of object names")
    args = parser.parse_args()
    for folder in args.datasets:
        report(folder, args.group)


if __name__ == "__main__":
    main()
