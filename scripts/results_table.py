"""Print the markdown table of docs/results.md from the runs of scripts/results.sh.

    python scripts/results_table.py [RUNS_DIR]   (default runs/results)

A run is a folder with the eval.json of `train eval`; a folder of seed-N runs (`train fit
--seeds`) is one row with the mean and the sample standard deviation over its seeds
(docs/training.md, Seeds), and the spread of the accuracy (lowest to highest seed).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

METRICS = ("accuracy", "auc", "ap", "ece")


def runs_of(folder: Path) -> list[Path]:
    """The evaluated runs a table row stands for: the folder itself, or its seed-N runs."""
    if (folder / "eval.json").is_file():
        return [folder]
    return sorted((p for p in folder.glob("seed-*") if (p / "eval.json").is_file()),
                  key=lambda p: (len(p.name), p.name))  # seed-2 before seed-10


def summary(runs: list[Path]) -> dict:
    """Config of the first run, the number of seeds, and per metric (mean, sd) over the runs
    (sd 0 for one run); accuracy also (min, max)."""
    config = json.loads((runs[0] / "config.json").read_text())
    reports = [json.loads((run / "eval.json").read_text()) for run in runs]
    row = {"config": config, "seeds": [json.loads((r / "config.json").read_text()).get("seed")
                                       for r in runs],
           "report": reports[0]}
    for key in METRICS:
        values = [float(r[key]) for r in reports]
        row[key] = (statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0)
    accuracies = [float(r["accuracy"]) for r in reports]
    row["accuracy_range"] = (min(accuracies), max(accuracies))
    return row


def _pm(mean: float, sd: float, n: int, scale: float = 1.0, digits: int = 3) -> str:
    text = f"{scale * mean:.{digits}f}"
    return text if n == 1 else f"{text} ± {scale * sd:.{digits}f}"


def main() -> None:
    runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/results")
    folders = [runs] if runs_of(runs) else sorted(runs.iterdir())
    print("| run | arch | aug | split | side | seeds | steps | rows | positive | accuracy | "
          "accuracy range | AUC | AP | ECE |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for folder in folders:
        group = runs_of(folder) if folder.is_dir() else []
        if not group:
            continue
        row = summary(group)
        config, report, n = row["config"], row["report"], len(group)
        aug = config.get("aug")
        aug = ",".join(aug) if isinstance(aug, list) else aug
        low, high = row["accuracy_range"]
        seeds = ",".join(str(s) for s in row["seeds"])
        print(f"| {folder.name} | {config.get('arch')} | {aug or 'none'} | {config.get('split')} | "
              f"{report.get('side', 'val')} | {seeds} | {report.get('checkpoint_step')} (best) | "
              f"{report['n']:,} | {100 * report['positive_rate']:.1f}% | "
              f"{_pm(*row['accuracy'], n, 100, 1)}% | "
              f"{'' if n == 1 else f'{100 * low:.1f}-{100 * high:.1f}%'} | "
              f"{_pm(*row['auc'], n)} | {_pm(*row['ap'], n)} | {_pm(*row['ece'], n)} |")
    print("\n± is the sample standard deviation over the seeds; a seed draws the split, the "
          "initial weights, the data order and the augmentation; rows and positive are the first "
          "seed's.")


if __name__ == "__main__":
    main()
