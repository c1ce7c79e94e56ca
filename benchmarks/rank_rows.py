"""How well networks order one image's grasp candidates, measured on the image-sampled rows of an
on-policy dataset: the offline counterpart of `plan eval --policy rank50`, minutes instead of
an hour of physics, and on the planner's own candidates.

Build the rows once from meshes no model trained on (the held-out set), with many candidates an
image, then score any number of runs on them:

    datagen build --meshes HELDOUT --out heldout-op --on-policy --guiding-fraction 0.1 \\
        --images-per-pose 1 --grasps-per-object 12
    python benchmarks/rank_rows.py --data heldout-op --model RUN[,RUN...] [--views 2|4] [--json F]

Per model, over the image-sampled rows (`benchmarks/onpolicy_report.py` tells them from the
mesh-sampled ones; a row's label is success as `plan eval` counts it, since a colliding or
contactless candidate is labelled 0): the pooled AUC; the AUC within one image's rows, averaged
over the images that hold both labels, over all its rows and over its collision-free rows only
(the order the networks find hard); and the success of each image's best-scored row (top-1),
against the share of images with any positive (an oracle's) and a random row's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.shards import DatasetError  # noqa: E402
from onpolicy_report import image_sampled_rows  # noqa: E402
from plan.model import symmetric_views  # noqa: E402
from train.checkpoint import load_network  # noqa: E402
from train.metrics import margins, roc_auc, within_group_auc  # noqa: E402
from train.normalisation import load_normalisation, network_inputs  # noqa: E402

FIELDS = ("depth_ims", "grasp_depth", "grasp_id", "label", "collision_free", "image_id")


def image_rows(folder: Path) -> dict[str, np.ndarray]:
    """The image-sampled rows of an on-policy dataset (FIELDS)."""
    try:
        return image_sampled_rows(folder, FIELDS)
    except DatasetError as exc:
        raise DatasetError(f"--data {exc}") from None


@torch.no_grad()
def scores(run: Path, rows: dict[str, np.ndarray], batch: int = 512, views: int = 1) -> np.ndarray:
    """(n,) log-odds of the run's best checkpoint for every row; with `views` 2 or 4, of the
    mean probability over each crop's symmetric views (plan/model.py symmetric_views, the
    planner's `views`)."""
    if views > 1:
        turned = dict(rows, depth_ims=symmetric_views(rows["depth_ims"], views),
                      grasp_depth=np.tile(rows["grasp_depth"], views))
        p = 1 / (1 + np.exp(-scores(run, turned, batch).astype(np.float64)))
        p = np.clip(p.reshape(views, -1).mean(axis=0), 1e-12, 1 - 1e-12)
        return np.log(p) - np.log1p(-p)
    network, checkpoint = load_network(run / "best.pt")
    if checkpoint["out_size"] != rows["depth_ims"].shape[1]:
        raise DatasetError(f"--model {run}: trained on {checkpoint['out_size']} px crops, the "
                           f"rows are {rows['depth_ims'].shape[1]} px; build them at its size.")
    norm = checkpoint.get("norm") or load_normalisation(run)
    out = []
    for i in range(0, len(rows["grasp_depth"]), batch):
        depth = torch.from_numpy(rows["depth_ims"][i:i + batch])
        z = torch.from_numpy(rows["grasp_depth"][i:i + batch])
        out.append(network(*network_inputs(depth, z, norm)).float().numpy())
    return margins(np.concatenate(out))


def top_one(label: np.ndarray, score: np.ndarray, image: np.ndarray) -> float:
    """Mean over images of the label of the image's best-scored row."""
    order = np.lexsort((-score, image))  # by image, best score first
    first = np.r_[True, image[order][1:] != image[order][:-1]]
    return float(label[order][first].mean())


def report(rows: dict[str, np.ndarray], score: np.ndarray) -> dict:
    label, image, free = rows["label"].astype(int), rows["image_id"], rows["collision_free"]
    within_free = within_group_auc(label[free], score[free], image[free])
    return {"auc": roc_auc(label, score),
            **within_group_auc(label, score, image),
            "auc_within_image_collision_free": within_free["auc_within_image"],
            "images_ranked_collision_free": within_free["images_ranked"],
            "top1": top_one(label, score, image)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="an on-policy dataset of held-out meshes")
    parser.add_argument("--model", required=True, help="run folder(s), comma-separated")
    parser.add_argument("--views", type=int, default=1, choices=(1, 2, 4), help="score each "
                        "row by the mean over its crop's symmetric views (the planner's views)")
    parser.add_argument("--json", help="write the report here too")
    args = parser.parse_args(argv)
    try:
        rows = image_rows(Path(args.data))
        runs = [Path(m) for m in args.model.split(",")]
        for run in runs:
            if not (run / "best.pt").is_file():
                raise DatasetError(f"--model {run}: no best.pt; give run folders of `train fit`.")
        label, image = rows["label"].astype(int), rows["image_id"]
        images = np.unique(image)
        oracle = float(np.mean([label[image == i].max() for i in images]))
        result = {"data": args.data, "rows": len(label), "images": len(images),
                  "positive_rate": float(label.mean()),
                  "collision_free_rate": float(rows["collision_free"].mean()),
                  "oracle_top1": oracle, "random_top1": float(np.mean([label[image == i].mean()
                                                                       for i in images])),
                  "views": args.views,
                  "models": {str(run): report(rows, scores(run, rows, views=args.views))
                             for run in runs}}
    except (DatasetError, FileNotFoundError) as exc:
        print(f"rank_rows: {exc}", file=sys.stderr)
        return 2
    print(f"{result['rows']} image-sampled rows of {result['images']} images, "
          f"{100 * result['positive_rate']:.1f}% succeed, "
          f"{100 * result['collision_free_rate']:.1f}% collision-free; an image's best row "
          f"succeeds: oracle {100 * oracle:.1f}%, random {100 * result['random_top1']:.1f}%")
    print(f"{'model':48s} {'AUC':>6s} {'within':>7s} {'w. free':>8s} {'top-1':>6s}")
    for name, r in result["models"].items():
        print(f"{name[-48:]:48s} {r['auc']:6.3f} {r['auc_within_image']:7.3f} "
              f"{r['auc_within_image_collision_free']:8.3f} {100 * r['top1']:5.1f}%")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
