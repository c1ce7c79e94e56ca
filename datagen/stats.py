"""`datagen stats`: counts, label balance and distributions of a built dataset.

It streams the shards and reads only their per-row scalar columns (datagen/montage.py draws the
crops, `datagen show`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .shards import listed_rows, read_manifest, read_shard, rows_mismatch, shard_files

QUANTILES = {"min": 0.0, "q05": 0.05, "q25": 0.25, "median": 0.5, "q75": 0.75, "q95": 0.95, "max": 1.0}
_STAT_FIELDS = ("label", "robust_quality", "grasp_depth", "object_id", "pose_id", "image_id",
                "grasp_id")


def dataset_stats(dataset_dir: str | Path) -> dict:
    """Counts, label balance and distributions of the dataset at `dataset_dir` (JSON-serialisable).

    Returns {"dataset", "complete", "seed", "label_threshold", "out_size", "config_hash",
    "counts": {"datapoints", "shards", "objects", "objects_ok", "objects_skipped",
               "objects_with_data", "poses", "images", "grasps"},
    "labels": {"positives", "negatives", "positive_rate"},
    "robust_quality": {"min", "q05", "q25", "median", "q75", "q95", "max", "mean"} or None,
    "grasp_depth": {"min", "max"} (metres) or None,
    "objects": the manifest's per-object summaries, "warnings": [sentences]}.
    Poses, images and grasps count distinct ids among the rows; objects come from the manifest.
    """
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    paths = shard_files(dataset_dir, manifest)
    warnings = []
    scan = _scan_rows(paths, listed_rows(dataset_dir, manifest), warnings)
    datapoints, positives, distinct = scan["datapoints"], scan["positives"], scan["distinct"]
    objects = manifest.get("objects", [])
    skipped = sum(1 for obj in objects if obj.get("status") != "ok")
    totals = manifest.get("totals", {})
    if "datapoints" in totals and totals["datapoints"] != datapoints:
        warnings.append(f"the shards hold {datapoints} rows, the manifest totals say "
                        f"{totals['datapoints']}.")
    complete = bool(manifest.get("complete", False))
    if not complete:
        warnings.append("the build is incomplete; rerun `datagen build` to finish it.")
    return {
        "dataset": str(dataset_dir),
        "complete": complete,
        "seed": manifest.get("seed"),
        "label_threshold": manifest.get("label_threshold"),
        "out_size": manifest.get("out_size"),
        "config_hash": manifest.get("config_hash"),
        "counts": {
            "datapoints": datapoints,
            "shards": len(paths),
            "objects": len(objects),
            "objects_ok": len(objects) - skipped,
            "objects_skipped": skipped,
            "objects_with_data": distinct["object_id"],
            "poses": distinct["pose_id"],
            "images": distinct["image_id"],
            "grasps": distinct["grasp_id"],
        },
        "labels": {
            "positives": positives,
            "negatives": datapoints - positives,
            "positive_rate": positives / datapoints if datapoints else 0.0,
        },
        "robust_quality": scan["robust_quality"],
        "grasp_depth": scan["grasp_depth"],
        "objects": objects,
        "warnings": warnings,
    }


def _scan_rows(paths: list[Path], listed: dict, warnings: list[str]) -> dict:
    """One pass over the shards' scalar columns: {"datapoints", "positives", "distinct": {id
    field: distinct ids}, "robust_quality": quantiles and mean or None, "grasp_depth": {"min",
    "max"} or None}; a shard whose rows differ from the manifest's count adds a warning."""
    datapoints = positives = 0
    unique_ids: dict[str, list[np.ndarray]] = {name: [] for name in
                                               ("object_id", "pose_id", "image_id", "grasp_id")}
    robust, z_min, z_max = [], np.inf, -np.inf
    for path in paths:
        cols = read_shard(path, _STAT_FIELDS)
        n = len(cols["label"])
        mismatch = rows_mismatch(path, n, listed)
        if mismatch:
            warnings.append(f"{mismatch}.")
        datapoints += n
        positives += int(np.count_nonzero(cols["label"]))
        for name in unique_ids:
            unique_ids[name].append(np.unique(cols[name]))
        robust.append(cols["robust_quality"])
        if n:
            z_min = min(z_min, float(cols["grasp_depth"].min()))
            z_max = max(z_max, float(cols["grasp_depth"].max()))
    robust_quality = None
    if datapoints:
        values = np.concatenate(robust).astype(np.float64)
        robust_quality = {key: float(np.quantile(values, q)) for key, q in QUANTILES.items()}
        robust_quality["mean"] = float(values.mean())
    return {"datapoints": datapoints, "positives": positives,
            "distinct": {name: len(np.unique(np.concatenate(parts))) if parts else 0
                         for name, parts in unique_ids.items()},
            "robust_quality": robust_quality,
            "grasp_depth": {"min": z_min, "max": z_max} if datapoints else None}


def format_stats(stats: dict) -> str:
    """A readable report of `dataset_stats` output: summary lines, then one row per object."""
    c, lab = stats["counts"], stats["labels"]
    lines = [
        f"dataset    {stats['dataset']}  ({'complete' if stats['complete'] else 'INCOMPLETE'})",
        f"datapoints {c['datapoints']:,} in {c['shards']} shards; objects {c['objects_ok']} ok, "
        f"{c['objects_skipped']} skipped",
        f"ids        {c['poses']:,} poses, {c['images']:,} images, {c['grasps']:,} grasps "
        "with datapoints",
        f"labels     {lab['positives']:,} positive / {lab['negatives']:,} negative "
        f"({100 * lab['positive_rate']:.1f}% positive, threshold {stats['label_threshold']})",
    ]
    rq = stats["robust_quality"]
    if rq is not None:
        lines.append("robust_q   " + "  ".join(f"{k} {v:.4g}" for k, v in rq.items()))
    if stats["grasp_depth"] is not None:
        z = stats["grasp_depth"]
        lines.append(f"z          {z['min']:.4f} .. {z['max']:.4f} m")
    objects = stats["objects"]
    if objects:
        width = max(6, max(len(str(obj.get("name", ""))) for obj in objects))
        lines.append("")
        lines.append(f"{'object':<{width}}  {'poses':>6}  {'grasps':>7}  {'datapoints':>11}  "
                     f"{'positive':>8}")
        for obj in objects:
            name = str(obj.get("name", ""))
            if obj.get("status") != "ok":
                lines.append(f"{name:<{width}}  skipped: {obj.get('reason') or 'no reason given'}")
                continue
            rate = obj.get("positive_rate")
            rate_text = f"{100 * rate:7.1f}%" if rate is not None else f"{'-':>8}"
            lines.append(f"{name:<{width}}  {obj.get('poses', 0):>6}  {obj.get('grasps', 0):>7}  "
                         f"{obj.get('datapoints', 0):>11,}  {rate_text}")
    for warning in stats.get("warnings", []):
        lines.append(f"warning: {warning}")
    return "\n".join(lines)
