"""Print the markdown table of docs/results.md from the runs of scripts/results.sh.

    python scripts/results_table.py [RUNS_DIR]   (default runs/results)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/results")
    print("| run | arch | aug | split | steps | val rows | val positive | accuracy | AUC | AP | ECE |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in sorted(p for p in runs.iterdir() if (p / "eval.json").is_file()):
        config = json.loads((run / "config.json").read_text())
        report = json.loads((run / "eval.json").read_text())
        aug = config.get("aug")
        aug = ",".join(aug) if isinstance(aug, list) else aug
        print(f"| {run.name} | {config.get('arch')} | {aug or 'none'} | {config.get('split')} | "
              f"{report.get('checkpoint_step')} (best) | {report['n']:,} | "
              f"{100 * report['positive_rate']:.1f}% | {100 * report['accuracy']:.1f}% | "
              f"{report['auc']:.3f} | {report['ap']:.3f} | {report['ece']:.3f} |")


if __name__ == "__main__":
    main()
