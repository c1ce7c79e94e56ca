"""PNG figures of a run: reliability diagram with per-bin counts, ROC, PR, learning curves."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from datagen.atomic import atomic_write


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")  # the temporary name has no .png to infer it from
    plt.close(fig)
    return path


def write_plots(run: Path, labels: np.ndarray, probs: np.ndarray, calibrated: np.ndarray,
                temperature: float) -> list[Path]:
    """calibration.png, roc.png, pr.png and, where the run folder holds its log.csv (a copy may
    hold only the checkpoints), learning_curves.png in `run`; returns their paths.
    labels (N,) 0/1, probs (N,) raw and calibrated (N,) temperature-scaled P(robust)."""
    import matplotlib

    matplotlib.use("Agg")
    paths = [plot_calibration(run / "calibration.png", labels, probs, calibrated, temperature),
             plot_roc(run / "roc.png", labels, probs),
             plot_precision_recall(run / "pr.png", labels, probs)]
    if (run / "log.csv").is_file():
        paths.append(plot_learning_curves(run / "learning_curves.png", run / "log.csv"))
    return paths


def plot_calibration(path: Path, labels: np.ndarray, probs: np.ndarray, calibrated: np.ndarray,
                     temperature: float) -> Path:
    """The seed paper's figure: reliability bars of the raw and the temperature-scaled
    probabilities above, the predictions per bin (log scale) below."""
    import matplotlib.pyplot as plt

    from train.metrics import N_BINS, reliability

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(5, 6), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 1]})
    width = 1.0 / N_BINS
    for p, name, colour in ((probs, "raw", "tab:blue"), (calibrated, f"T = {temperature:.2f}", "tab:orange")):
        table = reliability(labels, p)
        centres = table["edges"][:-1] + width / 2
        top.bar(centres, np.nan_to_num(table["positive_rate"]), width=width, alpha=0.5,
                color=colour, edgecolor="k", label=f"{name}, ECE {table['ece']:.3f}")
        bottom.bar(centres, table["count"], width=width, alpha=0.5, color=colour, edgecolor="k")
    top.plot([0, 1], [0, 1], "k--", lw=1)
    top.set_ylabel("observed positive rate")
    top.legend(loc="upper left")
    bottom.set_yscale("log")
    bottom.set_ylabel("predictions")
    bottom.set_xlabel("predicted P(robust)")
    return _save(fig, path)


def plot_roc(path: Path, labels: np.ndarray, probs: np.ndarray) -> Path:
    """The ROC curve, with its AUC."""
    import matplotlib.pyplot as plt

    from train.metrics import roc_auc, roc_curve

    fpr, tpr, _ = roc_curve(labels, probs)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot(fpr, tpr, label=f"AUC {roc_auc(labels, probs):.3f}")
    ax.plot([0, 1], [0, 1], "k--", lw=1)
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.legend(loc="lower right")
    return _save(fig, path)


def plot_precision_recall(path: Path, labels: np.ndarray, probs: np.ndarray) -> Path:
    """The precision-recall curve, as a step plot."""
    import matplotlib.pyplot as plt

    from train.metrics import precision_recall_curve

    precision, recall, _ = precision_recall_curve(labels, probs)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.step(np.r_[0, recall], np.r_[precision[0] if len(precision) else 1, precision], where="post")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_ylim(0, 1.02)
    return _save(fig, path)


def plot_learning_curves(path: Path, log_csv: Path) -> Path:
    """Loss and accuracy per step of the run's log.csv, train rows (a running mean when there
    are many) and validation rows."""
    import matplotlib.pyplot as plt

    with open(log_csv, newline="") as handle:
        rows = list(csv.DictReader(handle))
    fig, (loss_ax, acc_ax) = plt.subplots(1, 2, figsize=(9, 3.5))
    for phase, style in (("train", "-"), ("val", "o-")):
        steps = [int(r["step"]) for r in rows if r["phase"] == phase]
        for ax, key in ((loss_ax, "loss"), (acc_ax, "accuracy")):
            values = np.array([float(r[key]) for r in rows if r["phase"] == phase])
            if phase == "train" and len(values) > 20:  # rows of a few steps are noisy: running mean
                k = max(len(values) // 50, 1)
                values = np.convolve(values, np.ones(k) / k, mode="same")
            ax.plot(steps, values, style, label=phase, ms=3)
    loss_ax.set_ylabel("cross-entropy")
    acc_ax.set_ylabel("accuracy")
    for ax in (loss_ax, acc_ax):
        ax.set_xlabel("step")
        ax.legend()
    return _save(fig, path)
