"""Classification and calibration metrics for robust-grasp predictions, in numpy.

labels are (N,) {0, 1}; probs are (N,) predicted P(robust). ROC AUC and average precision
follow the usual definitions with tied scores grouped (AUC = Mann-Whitney U / (P N), AP = sum
over thresholds of (recall step) x precision); ECE bins P(robust) into 15 equal-width bins and
averages |observed positive rate - mean predicted probability| weighted by bin counts.
A confident network's probabilities round to exactly 1.0 (float32 softmax past a logit margin of
~17, float64 past ~37) and would tie; `summarise` therefore ranks AUC and AP by the logit
margin when it is given as `scores`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.stats import rankdata

N_BINS = 15


def _check(labels: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    probs = np.asarray(probs, dtype=np.float64).reshape(-1)
    if labels.shape != probs.shape:
        raise ValueError(f"labels {labels.shape} and probs {probs.shape} differ in length")
    return labels, probs


def roc_auc(labels: np.ndarray, probs: np.ndarray) -> float:
    """Area under the ROC curve; ties count one half. NaN if one class is absent."""
    labels, probs = _check(labels, probs)
    n_pos = int(labels.sum())
    n_neg = len(labels) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(probs)  # average ranks: a tied positive/negative pair counts 1/2
    return float((ranks[labels == 1].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _curve(labels: np.ndarray, probs: np.ndarray):
    """True and false positive counts at each distinct threshold, highest first."""
    order = np.argsort(-probs, kind="stable")
    y, p = labels[order], probs[order]
    last = np.r_[np.flatnonzero(np.diff(p) != 0), len(p) - 1]  # last index of each tie group
    tps = np.cumsum(y)[last]
    fps = last + 1 - tps
    return tps, fps, p[last]


def roc_curve(labels: np.ndarray, probs: np.ndarray):
    """(fpr, tpr, thresholds), starting at (0, 0)."""
    labels, probs = _check(labels, probs)
    tps, fps, thresholds = _curve(labels, probs)
    return (np.r_[0, fps] / max(fps[-1], 1), np.r_[0, tps] / max(tps[-1], 1),
            np.r_[np.inf, thresholds])


def precision_recall_curve(labels: np.ndarray, probs: np.ndarray):
    """(precision, recall, thresholds) at each distinct threshold, highest threshold first."""
    labels, probs = _check(labels, probs)
    tps, fps, thresholds = _curve(labels, probs)
    return tps / (tps + fps), tps / max(tps[-1], 1), thresholds


def average_precision(labels: np.ndarray, probs: np.ndarray) -> float:
    """sum_n (R_n - R_{n-1}) P_n over distinct thresholds. NaN without positives."""
    labels, probs = _check(labels, probs)
    if labels.sum() == 0:
        return float("nan")
    precision, recall, _ = precision_recall_curve(labels, probs)
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def reliability(labels: np.ndarray, probs: np.ndarray, n_bins: int = N_BINS) -> dict:
    """Per bin of P(robust) in [0, 1]: edges (n_bins + 1,), count, mean_prob, positive_rate
    (n_bins,) (NaN in empty bins) and the expected calibration error `ece`."""
    labels, probs = _check(labels, probs)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    index = np.clip((probs * n_bins).astype(np.int64), 0, n_bins - 1)
    count = np.bincount(index, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_prob = np.bincount(index, probs, n_bins) / count
        positive_rate = np.bincount(index, labels, n_bins) / count
    gaps = np.where(count > 0, np.abs(positive_rate - mean_prob), 0.0)
    ece = float(np.sum(count * gaps) / max(len(labels), 1))
    return {"edges": edges, "count": count, "mean_prob": mean_prob,
            "positive_rate": positive_rate, "ece": ece}


def ece_noise_floor(bins: dict) -> float:
    """The ECE a perfectly calibrated predictor would show with these reliability bins' counts
    and mean probabilities (`reliability`'s count and mean_prob): the sum over bins of count/n
    times E|binomial rate - p|, with the normal approximation sqrt(2 p (1 - p) / (pi count)).
    An ECE near it says nothing about calibration."""
    count = np.asarray(bins["count"], dtype=np.float64)
    prob = np.nan_to_num(np.asarray(bins["mean_prob"], dtype=np.float64))
    keep = count > 0
    spread = np.sqrt(2.0 * prob[keep] * (1.0 - prob[keep]) / (np.pi * count[keep]))
    return float(np.sum(count[keep] * spread) / max(count.sum(), 1.0))


def expected_calibration_error(labels: np.ndarray, probs: np.ndarray, n_bins: int = N_BINS) -> float:
    return reliability(labels, probs, n_bins)["ece"]


def log_loss(labels: np.ndarray, probs: np.ndarray) -> float:
    """Mean binary cross-entropy in nats (probabilities clipped to [1e-7, 1 - 1e-7])."""
    labels, probs = _check(labels, probs)
    p = np.clip(probs, 1e-7, 1 - 1e-7)
    return float(-np.mean(labels * np.log(p) + (1 - labels) * np.log1p(-p)))


def probabilities(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """P(robust) (N,) float64 of logits (N, 2): the sigmoid of (logit 1 - logit 0) / T."""
    margin = (np.asarray(logits, dtype=np.float64) @ np.array([-1.0, 1.0])) / temperature
    return 0.5 * (1.0 + np.tanh(0.5 * margin))  # the sigmoid, without exp overflow


def margins(logits: np.ndarray) -> np.ndarray:
    """The log-odds of robust (N,) float64, logit 1 - logit 0: the ranking score of AUC and AP."""
    return np.asarray(logits, dtype=np.float64) @ np.array([-1.0, 1.0])


def fit_temperature(labels: np.ndarray, logits: np.ndarray) -> float:
    """The temperature T > 0 minimising the NLL of softmax(logits / T); logits (N, 2)."""
    labels = np.asarray(labels).astype(np.int64)
    margin = np.asarray(logits, dtype=np.float64) @ np.array([-1.0, 1.0])  # log-odds of robust

    def nll(log_t: float) -> float:
        s = margin / np.exp(log_t)
        # -log sigmoid(s) for positives, -log sigmoid(-s) for negatives, stably
        return float(np.mean(np.logaddexp(0.0, np.where(labels == 1, -s, s))))

    return float(np.exp(minimize_scalar(nll, bounds=(-4.0, 4.0), method="bounded").x))


def within_group_auc(labels: np.ndarray, scores: np.ndarray, groups: np.ndarray) -> dict:
    """The ranking a planner needs: roc_auc among the rows of each group (one rendered image's
    candidates) that holds both classes, averaged over those groups with equal weight.
    Returns {"auc_within_image": mean (NaN if no group has both), "images_ranked": count}."""
    labels, scores = _check(labels, scores)
    groups = np.asarray(groups).reshape(-1)
    order = np.argsort(groups, kind="stable")
    cuts = np.flatnonzero(np.diff(groups[order])) + 1
    aucs = [roc_auc(labels[part], scores[part]) for part in np.split(order, cuts)
            if 0 < labels[part].sum() < len(part)]
    return {"auc_within_image": float(np.mean(aucs)) if aucs else float("nan"),
            "images_ranked": len(aucs)}


def summarise(labels: np.ndarray, probs: np.ndarray, scores: np.ndarray | None = None) -> dict:
    """accuracy (threshold 0.5), loss, auc, ap, ece and the confusion counts. `scores` (N,), any
    increasing function of probs (the logit margin), ranks AUC and AP in their place."""
    labels, probs = _check(labels, probs)
    ranked = probs if scores is None else _check(labels, scores)[1]
    predicted = probs > 0.5
    tp = int(np.sum(predicted & (labels == 1)))
    fp = int(np.sum(predicted & (labels == 0)))
    fn = int(np.sum(~predicted & (labels == 1)))
    tn = len(labels) - tp - fp - fn
    return {"n": len(labels), "accuracy": (tp + tn) / max(len(labels), 1),
            "loss": log_loss(labels, probs), "auc": roc_auc(labels, ranked),
            "ap": average_precision(labels, ranked), "ece": expected_calibration_error(labels, probs),
            "positive_rate": float(labels.mean()) if len(labels) else float("nan"),
            # mean predicted P(robust): |mean_probability - positive_rate| is a floor of the ECE
            # (calibration in the large), which no temperature can lower
            "mean_probability": float(probs.mean()) if len(labels) else float("nan"),
            "predicted_positive_rate": (tp + fp) / max(len(labels), 1),
            "tp": tp, "fp": fp, "tn": tn, "fn": fn}
