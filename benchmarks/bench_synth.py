"""Procedural objects: time to synthesise N, share watertight and read by the build's ingest,
complexity score by level and by family.

Run: .venv/bin/python benchmarks/bench_synth.py [--count 100] [--seed 0] [--compare DIR]
Writes the objects to a temporary folder (removed afterwards) exactly as
`datagen meshes synth --count N --seed S` does, then reloads every file. --compare DIR also
scores up to 100 meshes spread over DIR (after ingest), e.g. an imported pybullet folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import trimesh

from datagen.config import IngestConfig
from datagen.ingest import MeshRejected, list_meshes, prepare_mesh
from datagen.meshes.show import pick
from datagen.meshes.synth import complexity_score, synth_meshes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compare", help="mesh folder to score beside the synthetic objects")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        records = synth_meshes(tmp, args.count, seed=args.seed, progress=False)
        wall = time.perf_counter() - start
        watertight = ingested = 0
        for r in records:
            mesh = trimesh.load(Path(tmp) / f"{r['name']}.obj", process=False)
            watertight += bool(mesh.is_watertight and mesh.is_volume)
            try:
                prepare_mesh(Path(tmp) / f"{r['name']}.obj", IngestConfig())
                ingested += 1
            except MeshRejected:
                pass
        size = sum(p.stat().st_size for p in Path(tmp).iterdir())
    n = len(records)
    print(f"{n} objects (seed {args.seed}) in {wall:.1f} s wall ({n / wall:.1f} objects/s), "
          f"{size / 1e6:.1f} MB; watertight and a volume: {watertight}/{n}; "
          f"read by ingest: {ingested}/{n}")
    faces = [r["faces"] for r in records]
    print(f"faces per object: median {int(np.median(faces))}, max {max(faces)}")
    by_level, by_family = defaultdict(list), defaultdict(lambda: defaultdict(list))
    for r in records:
        by_level[r["level"]].append(r["complexity"])
        by_family[r["family"]][r["level"]].append(r["complexity"])
    levels = sorted(by_level)
    print("complexity (bits), mean +- sd by level:")
    for level in levels:
        s = np.array(by_level[level])
        print(f"  level {level}: {s.mean():.2f} +- {s.std():.2f} ({len(s)} objects)")
    print("by family, mean per level " + " ".join(f"{lv:>5d}" for lv in levels))
    for family, scores in sorted(by_family.items()):
        cells = " ".join(f"{np.mean(scores[lv]):5.2f}" if scores[lv] else "    -" for lv in levels)
        print(f"  {family:<10s}                  {cells}")
    if args.compare:
        scores = []
        for path in pick(list_meshes(args.compare), 100):
            try:
                scores.append(complexity_score(prepare_mesh(path, IngestConfig()).mesh))
            except MeshRejected:
                pass
        q = np.percentile(scores, [5, 50, 95])
        print(f"{args.compare}: {len(scores)} meshes, complexity median {q[1]:.2f}, 5% {q[0]:.2f}, "
              f"95% {q[2]:.2f} bits")


if __name__ == "__main__":
    main()
