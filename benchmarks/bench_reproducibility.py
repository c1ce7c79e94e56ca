"""The same `datagen build` with numpy's AVX2/AVX-512 kernels on and off: how much of the dataset
is the same row for row.

A CPU with other SIMD kernels (an older Xeon, another vendor) computes sin, exp, sorts and sums
with other last bits. This benchmark stands in for that second machine on one machine: it builds
the meshes twice, once as is and once with `NPY_DISABLE_CPU_FEATURES` (numpy's AVX2 and
AVX-512 dispatch off) and `ONEDNN_MAX_CPU_ISA` (torch's oneDNN capped at SSE4.1), then matches
rows by (object_id, pose_id, image_id, grasp_id) and prints, overall and per object:
rows in both builds, labels equal, robust quality within 1e-6 relative, and the largest
difference of crop pixels.

    python benchmarks/bench_reproducibility.py [--meshes meshes] [--objects N] [--workers 2]
        [--images-per-pose 50] [--config FILE.yaml] [--work DIR] [--disable "X86_V4 X86_V3"]

With --work the two builds are kept in DIR/as-is and DIR/kernels-off, and a rerun resumes or
reuses them (they are ordinary `datagen build` outputs); without it they go to a temp folder.
The goal figure is `same`: rows present in both builds with equal labels, over the rows of
either build (the union), >= 99% at the default settings on the 58 bundled meshes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEY_FIELDS = ("object_id", "pose_id", "image_id", "grasp_id")
COLUMNS = KEY_FIELDS + ("label", "robust_quality")


def build(meshes: str, out: Path, args, env_extra: dict[str, str]) -> float:
    """Run `datagen build` in a fresh process with env_extra set; wall seconds."""
    command = [sys.executable, "-c", "from datagen.cli import main; main()", "build",
               "--meshes", meshes, "--out", str(out), "--workers", str(args.workers), "--quiet"]
    if args.objects:
        command += ["--max-objects", str(args.objects)]
    if args.images_per_pose:
        command += ["--images-per-pose", str(args.images_per_pose)]
    if args.config:
        command += ["--config", args.config]
    env = {**os.environ, **env_extra}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env)
    return time.perf_counter() - start


def read_columns(folder: Path) -> dict[str, np.ndarray]:
    """The id, label and robust-quality columns of every row, with each row's shard and place."""
    manifest = json.loads((folder / "manifest.json").read_text())
    parts: dict[str, list[np.ndarray]] = {name: [] for name in COLUMNS + ("shard", "place")}
    for index, entry in enumerate(manifest["shards"]):
        with h5py.File(folder / entry["file"], "r") as f:
            for name in COLUMNS:
                parts[name].append(f[name][()])
            n = len(f["label"])
        parts["shard"].append(np.full(n, index))
        parts["place"].append(np.arange(n))
    columns = {name: np.concatenate(p) if p else np.zeros(0) for name, p in parts.items()}
    columns["files"] = [folder / entry["file"] for entry in manifest["shards"]]
    columns["names"] = {o["object_id"]: o["name"] for o in manifest["objects"]
                        if o.get("object_id") is not None}
    return columns


def match(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of the rows whose four ids agree."""
    keys_a = np.stack([a[k] for k in KEY_FIELDS], axis=1).view([("", np.int64)] * 4).ravel()
    keys_b = np.stack([b[k] for k in KEY_FIELDS], axis=1).view([("", np.int64)] * 4).ravel()
    _, ia, ib = np.intersect1d(keys_a, keys_b, assume_unique=True, return_indices=True)
    return ia, ib


def largest_pixel_difference(a: dict, b: dict, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """(len(ia),) largest absolute difference of each matched row pair's crop pixels, metres."""
    out = np.zeros(len(ia), dtype=np.float32)
    for shard in np.unique(a["shard"][ia]):
        sel = np.flatnonzero(a["shard"][ia] == shard)
        with h5py.File(a["files"][shard], "r") as f:
            crops_a = f["depth_ims"][()][a["place"][ia[sel]]]
        crops_b = np.empty_like(crops_a)
        for other in np.unique(b["shard"][ib[sel]]):
            inner = np.flatnonzero(b["shard"][ib[sel]] == other)
            with h5py.File(b["files"][other], "r") as f:
                crops_b[inner] = f["depth_ims"][()][b["place"][ib[sel][inner]]]
        out[sel] = np.abs(crops_a - crops_b).reshape(len(sel), -1).max(axis=1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default=str(REPO / "meshes"))
    parser.add_argument("--objects", type=int, help="first N meshes only (default: all)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--images-per-pose", type=int, help="default: the config's (50)")
    parser.add_argument("--config", help="YAML build config (as datagen build --config)")
    parser.add_argument("--work", help="keep (and on a rerun reuse) the two builds here")
    parser.add_argument("--disable", default="X86_V4 X86_V3",
                        help="NPY_DISABLE_CPU_FEATURES of the second build")
    parser.add_argument("--onednn", default="SSE41", help="ONEDNN_MAX_CPU_ISA of the second build")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="repro-"))
    try:
        seconds = {
            "as-is": build(args.meshes, work / "as-is", args, {}),
            "kernels-off": build(args.meshes, work / "kernels-off", args,
                                 {"NPY_DISABLE_CPU_FEATURES": args.disable,
                                  "ONEDNN_MAX_CPU_ISA": args.onednn}),
        }
        report(read_columns(work / "as-is"), read_columns(work / "kernels-off"), seconds, args)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


def report(a: dict, b: dict, seconds: dict, args) -> None:
    ia, ib = match(a, b)
    union = len(a["label"]) + len(b["label"]) - len(ia)
    same_label = a["label"][ia] == b["label"][ib]
    qa = a["robust_quality"][ia].astype(np.float64)
    qb = b["robust_quality"][ib].astype(np.float64)
    close = np.abs(qa - qb) <= 1e-6 * np.maximum(np.abs(qa), np.abs(qb))
    pixels = largest_pixel_difference(a, b, ia, ib)
    figures = {
        "rows_as_is": int(len(a["label"])), "rows_kernels_off": int(len(b["label"])),
        "rows_in_both": int(len(ia)), "union": int(union),
        "same": float(same_label.sum() / max(union, 1)),
        "labels_equal_of_common": float(same_label.mean()) if len(ia) else 1.0,
        "robust_quality_within_1e-6": float(close.mean()) if len(ia) else 1.0,
        "largest_pixel_difference_m": float(pixels.max()) if len(ia) else 0.0,
        "rows_with_any_pixel_difference": float((pixels > 0).mean()) if len(ia) else 0.0,
        "build_seconds": seconds, "disabled": args.disable,
    }
    print(f"builds: as is {seconds['as-is']:.0f} s, with NPY_DISABLE_CPU_FEATURES="
          f"\"{args.disable}\" {seconds['kernels-off']:.0f} s")
    print(f"{'object':<14}{'rows':>8}{'rows off':>9}{'pos %':>7}{'pos % off':>10}"
          f"{'in both':>9}{'same label':>11}")
    objects = []
    for oid in sorted(set(a["names"]) | set(b["names"]), key=lambda o: a["names"].get(o, "")):
        ra, rb = a["object_id"] == oid, b["object_id"] == oid
        common = a["object_id"][ia] == oid
        row = {"object": a["names"].get(oid) or b["names"].get(oid),
               "rows": int(ra.sum()), "rows_off": int(rb.sum()),
               "positive_rate": float(a["label"][ra].mean()) if ra.any() else None,
               "positive_rate_off": float(b["label"][rb].mean()) if rb.any() else None,
               "in_both": int(common.sum()), "same_label": int(same_label[common].sum())}
        objects.append(row)
        pct = lambda v: f"{100 * v:.1f}" if v is not None else "-"  # noqa: E731
        print(f"{row['object']:<14}{row['rows']:>8}{row['rows_off']:>9}"
              f"{pct(row['positive_rate']):>7}{pct(row['positive_rate_off']):>10}"
              f"{row['in_both']:>9}{row['same_label']:>11}")
    print(f"rows: {figures['rows_as_is']} as is, {figures['rows_kernels_off']} kernels off, "
          f"{figures['rows_in_both']} in both")
    print(f"same (in both, equal label, over the union): {100 * figures['same']:.2f}%  "
          "(goal >= 99%)")
    print(f"labels equal among rows in both: {100 * figures['labels_equal_of_common']:.2f}%; "
          f"robust quality within 1e-6 relative: "
          f"{100 * figures['robust_quality_within_1e-6']:.2f}%")
    print(f"crop pixels: largest difference {figures['largest_pixel_difference_m']:.3g} m; "
          f"{100 * figures['rows_with_any_pixel_difference']:.1f}% of rows differ anywhere")
    if args.json:
        Path(args.json).write_text(json.dumps({**figures, "objects": objects}, indent=1))


if __name__ == "__main__":
    main()
