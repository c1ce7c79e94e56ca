"""The study's figures (benchmarks/study.py): reliability diagrams without and with
augmentation side by side (claim 4), planning success against accuracy (claim 5), accuracy and
planning success against the number of training objects (claim 6). Each figure's entry in
study.json gives its test rows, test objects and runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pooled(runs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean_prob, positive_rate, count) per bin over the runs' test sides (exact pooling:
    the sums of each bin are count x mean)."""
    count = sum(np.asarray(r["test"]["reliability"]["count"], float) for r in runs)
    prob = sum(np.nan_to_num(np.asarray(r["test"]["reliability"]["mean_prob"], float)) *
               np.asarray(r["test"]["reliability"]["count"], float) for r in runs)
    pos = sum(np.nan_to_num(np.asarray(r["test"]["reliability"]["positive_rate"], float)) *
              np.asarray(r["test"]["reliability"]["count"], float) for r in runs)
    with np.errstate(invalid="ignore", divide="ignore"):
        return prob / count, pos / count, count


def _calibration_figure(path: Path, tables: dict, runs: dict) -> dict | None:
    import matplotlib.pyplot as plt

    rows = tables.get("2", [])
    if not rows:
        return None
    splits = [s for s in ("image", "pose", "object") if any(r["split"] == s for r in rows)]
    fig, axes = plt.subplots(2, len(splits), figsize=(3.6 * len(splits), 6.4), squeeze=False)
    info = {"runs": [], "test_rows": {}, "test_objects": {}}
    for j, split in enumerate(splits):
        for i, aug in enumerate(("none", "all")):
            row = next(r for r in rows if r["split"] == split and r["aug"] == aug)
            chosen = [runs[name] for name in row["runs"]]
            prob, pos, count = _pooled(chosen)
            ax = axes[i][j]
            ax.plot([0, 1], [0, 1], color="0.6", lw=0.8)
            keep = count > 0
            ax.plot(prob[keep], pos[keep], "o-", ms=3)
            ece = row["test_ece"]["mean"]
            ax.set_title(f"{split}, aug {aug}: ECE {ece:.3f}\n{sum(row['test_rows'])} rows, "
                         f"{len(chosen)} seeds", fontsize=8)
            ax.set_xlim(0, 1), ax.set_ylim(0, 1)
            ax.set_xlabel("predicted P(robust)", fontsize=8)
            ax.set_ylabel("fraction robust", fontsize=8)
            info["runs"] += row["runs"]
            info["test_rows"][f"{split}-{aug}"] = sum(row["test_rows"])
            info["test_objects"][f"{split}-{aug}"] = row["test_objects"]
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return info


def _planning_figure(path: Path, planning: list[dict], policy: str) -> dict | None:
    import matplotlib.pyplot as plt

    chosen = [p for p in planning if p["train_share"] == 1.0]
    if not chosen:
        return None
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    for p in chosen:
        s = p["policies"][policy]
        low, high = s["ci95"]
        ax.errorbar(p["val_accuracy"], s["success_rate"], yerr=[[s["success_rate"] - low],
                    [high - s["success_rate"]]], fmt="o", ms=4, capsize=2)
        ax.annotate(f"{p['arch']} {p['aug']} {p['split']}", (p["val_accuracy"], s["success_rate"]),
                    fontsize=6)
    ax.set_xlabel("validation accuracy")
    ax.set_ylabel(f"plan eval success ({policy})")
    ax.set_title(f"{chosen[0]['objects']} held-out objects, {chosen[0]['trials']} trials each",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"runs": [p["run"] for p in chosen], "objects": chosen[0]["objects"],
            "trials": chosen[0]["trials"]}


def _sizes_figure(path: Path, tables: dict, planning: list[dict], policy: str) -> dict | None:
    import matplotlib.pyplot as plt

    rows = sorted(tables.get("6", []), key=lambda r: r["train_share"])
    if not rows:
        return None
    objects = [np.mean(r["train_objects"]) for r in rows]
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    acc = [r["test_accuracy"]["mean"] for r in rows]
    sd = [r["test_accuracy"]["sd"] or 0.0 for r in rows]
    ax.errorbar(objects, acc, yerr=sd, fmt="o-", label="object-split test accuracy")
    success = {p["run"]: p["policies"][policy]["success_rate"] for p in planning}
    plan = [(o, success[r["runs"][0]]) for o, r in zip(objects, rows) if r["runs"][0] in success]
    if plan:
        ax.plot(*zip(*plan), "s--", label=f"plan eval success ({policy}, seed 0)")
    ax.set_xscale("log")
    ax.set_xticks(objects, [f"{o:.0f}" for o in objects])  # the runs' own counts, not decades
    ax.minorticks_off()
    ax.set_xlabel("training objects")
    ax.set_ylabel("fraction")
    ax.legend(fontsize=7)
    ax.set_title(f"test: {rows[-1]['test_objects'][0]} objects, {rows[-1]['test_rows'][0]} rows",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"runs": [n for r in rows for n in r["runs"]], "test_rows": rows[-1]["test_rows"],
            "test_objects": rows[-1]["test_objects"], "train_objects": objects}


def write_figures(folder: Path, tables: dict, report: dict, planning: list[dict],
                  policy: str) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    folder.mkdir(parents=True, exist_ok=True)
    made = {"calibration.png": _calibration_figure(folder / "calibration.png", tables,
                                                   report["runs"]),
            "planning.png": _planning_figure(folder / "planning.png", planning, policy),
            "sizes.png": _sizes_figure(folder / "sizes.png", tables, planning, policy)}
    return {name: info for name, info in made.items() if info is not None}
