"""What succeeds among an on-policy dataset's image-sampled grasps: success (collision-free and
positive, what `plan eval` counts) by the sampler's depth offset below the surface, and why the
others fail (collision, no contact, robust quality at or below the threshold).

The rows of a `datagen build --on-policy` dataset carry no origin flag; a row is image-sampled
when its grasp_id is one of its image's `datagen.onpolicy.image_grasp_ids` (the manifest's
objects, poses and images per pose give every candidate). The depth offset is the row's grasp
depth less the surface depth at the grasp centre, read as the nearest of the crop's four middle
pixels (the crop is resampled, so a few tenths of a millimetre off the sampler's own value).

    python benchmarks/onpolicy_report.py DATASET [--bins 5 10 15 20 25 30 40] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.manifest import Manifest  # noqa: E402
from datagen.onpolicy import possible_image_grasp_ids  # noqa: E402
from datagen.shards import DatasetError, iter_shards  # noqa: E402

FIELDS = ("depth_ims", "grasp_depth", "grasp_id", "label", "collision_free", "robust_samples",
          "quality")


def image_grasp_id_set(manifest: Manifest) -> np.ndarray:
    """Sorted ids of every image grasp the dataset's objects could hold."""
    fraction = manifest.config["onpolicy"]["guiding_fraction"]
    views = manifest.config["render"]["images_per_pose"]
    ids = [i for o in manifest.objects if o.datapoints > 0
           for i in possible_image_grasp_ids(o.object_id, o.poses, views, o.grasps, fraction)]
    return np.sort(np.array(ids, dtype=np.int64))


def image_sampled_rows(folder: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    """`fields` of the image-sampled rows of an on-policy dataset (DatasetError if it is not)."""
    manifest = Manifest.read(folder)
    if not manifest.config.get("onpolicy", {}).get("enabled"):
        raise DatasetError(f"{folder}: not built with --on-policy; build the rows with "
                           "`datagen build --on-policy`.")
    known = image_grasp_id_set(manifest)
    parts = [{name: shard[name][np.isin(shard["grasp_id"], known)] for name in fields}
             for shard in iter_shards(folder, fields)]
    return {name: np.concatenate([p[name] for p in parts]) for name in fields}


def image_rows(folder: Path) -> dict[str, np.ndarray]:
    """The image-sampled rows' fields (FIELDS but the crops), plus their depth offset (metres)."""
    rows = image_sampled_rows(folder, FIELDS)
    depth = rows.pop("depth_ims")
    h, w = depth.shape[1:]
    middle = depth[:, h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1]
    rows["offset"] = rows["grasp_depth"] - middle.reshape(len(middle), -1).min(axis=1)
    return rows


def breakdown(rows: dict[str, np.ndarray], edges_mm: list[float]) -> list[dict]:
    """One record per depth-offset bin: rows, success, and the causes of failure."""
    free, positive = rows["collision_free"], rows["label"] == 1
    no_contact = free & (rows["robust_samples"] == 0)
    offset_mm = 1000.0 * rows["offset"]
    records = []
    for low, high in zip(edges_mm[:-1], edges_mm[1:]):
        inside = (offset_mm >= low) & (offset_mm < high)
        n = int(inside.sum())
        share = (lambda mask: float((mask & inside).sum() / n) if n else float("nan"))  # noqa: E731
        records.append({"offset_mm": [low, high], "rows": n, "success": share(free & positive),
                        "collides": share(~free), "no_contact": share(no_contact),
                        "below_threshold": share(free & ~no_contact & ~positive)})
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--bins", type=float, nargs="+", default=[0, 5, 10, 15, 20, 25, 30, 45],
                        help="depth-offset bin edges in millimetres")
    parser.add_argument("--json", type=Path, help="write the records here too")
    args = parser.parse_args()
    rows = image_rows(args.dataset)
    records = breakdown(rows, args.bins)
    print(f"{args.dataset}: {len(rows['label'])} image-sampled rows, success "
          f"{np.mean(rows['collision_free'] & (rows['label'] == 1)):.1%}")
    print(f"{'offset (mm)':>12} {'rows':>7} {'success':>8} {'collides':>9} {'no contact':>11} "
          f"{'<= thresh':>10}")
    for r in records:
        low, high = r["offset_mm"]
        print(f"{f'{low:g}-{high:g}':>12} {r['rows']:7d} {r['success']:8.1%} {r['collides']:9.1%} "
              f"{r['no_contact']:11.1%} {r['below_threshold']:10.1%}")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))


if __name__ == "__main__":
    main()
