"""When does temperature scaling help? For each run: the temperature fitted on the validation
side (as `train eval` fits it) against the one the test side itself would choose, the ECE before
and after on both sides, its floor from calibration in the large (|mean P(robust) - positive
rate|, which no temperature lowers), the ECE a perfectly calibrated predictor would show on as
many rows (the noise floor of 10-bin ECE), and a bootstrap over the split's units (images,
poses or objects: rows of one unit are not independent) of the change in test ECE.

    .venv/bin/python benchmarks/calibration_report.py RUN [RUN ...] [--boot 300] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from train.checkpoint import load_network, pick_device
from train.config import read_run_config
from train.data import open_dataset
from train.evaluate import checkpoint_logits
from train.metrics import expected_calibration_error, fit_temperature, log_loss, probabilities
from train.normalisation import load_normalisation
from train.split import load_split, split_sides


def side_scores(run: Path, device) -> dict:
    """{side: (labels, logits, units)} of the run's best checkpoint on its val and test rows;
    units: the split's id of every row (the rows are scored in sorted order)."""
    config = read_run_config(run)
    dataset = open_dataset(config.data)
    split = load_split(run)
    rows = split_sides(dataset, split)
    field = split["id_field"] if split["id_field"] != "row" else "image_id"  # rows of an image
    # are not independent even where the split cuts between rows
    model, checkpoint = load_network(run / "best.pt", device)
    norm = checkpoint.get("norm") or load_normalisation(run)
    out = {}
    for side in ("val", "test"):
        labels, logits = checkpoint_logits(model, checkpoint, norm, dataset, rows[side], config,
                                           device)
        out[side] = (labels, logits, dataset.ids[field][np.sort(rows[side])])
    return out


def side_figures(labels, logits, temperature: float, rng, draws: int = 100) -> dict:
    raw, scaled = probabilities(logits), probabilities(logits, temperature)
    floor = np.mean([expected_calibration_error((rng.random(len(scaled)) < scaled).astype(int),
                                                scaled) for _ in range(draws)])
    return {"rows": int(len(labels)), "positive_rate": float(labels.mean()),
            "mean_p": float(raw.mean()), "mean_p_T": float(scaled.mean()),
            "ece": expected_calibration_error(labels, raw),
            "ece_T": expected_calibration_error(labels, scaled),
            "nll": log_loss(labels, raw), "nll_T": log_loss(labels, scaled),
            "bias": float(raw.mean() - labels.mean()),
            "ece_noise_floor": float(floor)}


def grouped_bootstrap(scores: dict, boot: int, rng) -> dict:
    """Units of both sides resampled with replacement; T refitted on each resampled validation
    side; the change in test ECE (after - before) over the draws."""
    def draw(side):
        labels, logits, units = scores[side]
        names, index = np.unique(units, return_inverse=True)
        members = [np.flatnonzero(index == i) for i in range(len(names))]
        chosen = rng.integers(0, len(members), len(members))
        rows = np.concatenate([members[i] for i in chosen])
        return labels[rows], logits[rows]

    changes = []
    for _ in range(boot):
        val_labels, val_logits = draw("val")
        test_labels, test_logits = draw("test")
        t = fit_temperature(val_labels, val_logits)
        changes.append(expected_calibration_error(test_labels, probabilities(test_logits, t))
                       - expected_calibration_error(test_labels, probabilities(test_logits)))
    changes = np.asarray(changes)
    return {"test_ece_change_mean": float(changes.mean()),
            "test_ece_change_ci95": [float(np.quantile(changes, 0.025)),
                                     float(np.quantile(changes, 0.975))],
            "share_of_draws_where_T_raises_test_ece": float(np.mean(changes > 0))}


def report(run: Path, boot: int, device) -> dict:
    rng = np.random.default_rng(0)
    scores = side_scores(run, device)
    t_val = fit_temperature(*scores["val"][:2])
    t_test = fit_temperature(*scores["test"][:2])
    return {"run": str(run), "split": load_split(run)["kind"],
            "units": {side: int(len(np.unique(s[2]))) for side, s in scores.items()},
            "temperature_val": t_val, "temperature_test": t_test,
            "val": side_figures(*scores["val"][:2], t_val, rng),
            "test": side_figures(*scores["test"][:2], t_val, rng),
            "bootstrap": grouped_bootstrap(scores, boot, rng)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="`train fit --out` folders")
    parser.add_argument("--boot", type=int, default=300, help="bootstrap draws (default 300)")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    args = parser.parse_args(argv)
    device = pick_device("auto")
    reports = []
    for run in args.runs:
        if not (run / "best.pt").is_file():
            print(f"calibration_report: {run}/best.pt is missing; give a finished `train fit` "
                  "run folder.", file=sys.stderr)
            return 2
        r = report(run, args.boot, device)
        reports.append(r)
        b = r["bootstrap"]
        print(f"{run} ({r['split']} split; units val {r['units']['val']}, test "
              f"{r['units']['test']}): T fitted on val {r['temperature_val']:.3f}, the test "
              f"side's own {r['temperature_test']:.3f}")
        for side in ("val", "test"):
            s = r[side]
            print(f"  {side:4s} {s['rows']:6d} rows, positive {s['positive_rate']:.3f}, mean P "
                  f"{s['mean_p']:.3f} -> {s['mean_p_T']:.3f}; ECE {s['ece']:.4f} -> "
                  f"{s['ece_T']:.4f} (noise floor {s['ece_noise_floor']:.4f}, bias "
                  f"{s['bias']:+.4f}); NLL {s['nll']:.4f} -> {s['nll_T']:.4f}")
        print(f"  test ECE change with T, bootstrap over units: {b['test_ece_change_mean']:+.4f} "
              f"[{b['test_ece_change_ci95'][0]:+.4f}, {b['test_ece_change_ci95'][1]:+.4f}], "
              f"T raises it in {100 * b['share_of_draws_where_T_raises_test_ece']:.0f}% of draws")
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
