"""Sizes of a run's best.pt (lean: weights, normalisation, config) and last.pt (with optimizer
state, for --resume), for both networks at 32 px and both recipes.

Each case is a real `train fit` of 2 steps on random 32 px shards written here (the sizes depend
on the network and optimizer only, not on the data or the step count).

    .venv/bin/python benchmarks/bench_checkpoints.py
"""

from __future__ import annotations

import contextlib
import io
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import write_dataset  # noqa: E402

from train.cli import main as train  # noqa: E402

CASES = (("gqcnn2", "default"), ("gqcnn2", "dexnet2"), ("improved", "default"))


def main() -> None:
    print("| arch | recipe | optimizer state | best.pt MB | last.pt MB | last / best |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        data = write_dataset(Path(tmp) / "data", rows=1024)
        for arch, recipe in CASES:
            run = Path(tmp) / f"{arch}-{recipe}"
            argv = ["fit", "--data", str(data), "--out", str(run), "--arch", arch, "--recipe",
                    recipe, "--aug", "none", "--steps", "2", "--batch-size", "32", "--workers",
                    "0", "--device", "cpu"]
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                assert train(argv) == 0, argv
            best, last = ((run / name).stat().st_size / 2**20 for name in ("best.pt", "last.pt"))
            state = "Adam: 2 moments" if recipe == "default" else "SGD: momentum"
            print(f"| {arch} | {recipe} | {state} | {best:.1f} | {last:.1f} | {last / best:.2f} |")


if __name__ == "__main__":
    main()
