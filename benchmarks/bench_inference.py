"""GQ-CNN inference paths side by side: evaluations per second and agreement with eager float32.

Run: .venv/bin/python benchmarks/bench_inference.py [--batch 256] [--repeats 5] [--threads 2]
For each network (GQ-CNN 2.0, the Improved GQ-CNN; untrained weights with random BatchNorm
statistics, speed does not depend on them) and each path of plan/inference.py INFERENCE_PATHS
it prints the best of --repeats timed forward passes of one batch of 32 x 32 crops (after two
warm-up passes; the paths take turns, one pass each per round, so that a change in the machine's
load reaches all of them alike), as evaluations/s, its ratio to eager float32 (the unfolded network as trained),
and the largest difference of P(robust) from eager float32 on those inputs. A path whose package
is missing prints its note.
"""

from __future__ import annotations

import argparse
import time

import torch

from plan.inference import INFERENCE_PATHS, inference_network
from train.models import build_model


def rates(forwards: dict, image, z, repeats: int) -> dict:
    """Evaluations/s of each forward: the best of `repeats` rounds, each path once a round."""
    best = {name: float("inf") for name in forwards}
    with torch.no_grad():
        for forward in forwards.values():
            for _ in range(2):
                forward(image, z)
        for _ in range(repeats):
            for name, forward in forwards.items():
                t = time.perf_counter()
                forward(image, z)
                best[name] = min(best[name], time.perf_counter() - t)
    return {name: len(z) / seconds for name, seconds in best.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--paths", default=",".join(INFERENCE_PATHS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}")
    generator = torch.Generator().manual_seed(0)
    image = torch.randn(args.batch, 1, 32, 32, generator=generator)
    z = torch.randn(args.batch, 1, generator=generator)
    for arch in ("gqcnn2", "improved"):
        torch.manual_seed(0)
        network = build_model(arch, 32).eval()
        for m in network.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_var.uniform_(0.5, 2.0)
                m.running_mean.normal_(0, 0.3)
        with torch.no_grad():
            reference = torch.softmax(network(image, z), 1)[:, 1]
        forwards = {"unfolded eager": lambda a, b: network(a, b)}
        for path in args.paths.split(","):
            built = inference_network(network, path, 32)
            if built.note:
                print(f"{arch:<9} {path:<14} {built.note}")
            else:
                forwards[path] = built.forward
        measured = rates(forwards, image, z, args.repeats)
        base = measured["unfolded eager"]
        for path, r in measured.items():
            with torch.no_grad():
                err = (torch.softmax(forwards[path](image, z), 1)[:, 1] - reference).abs().max()
            print(f"{arch:<9} {path:<14} {r:8.0f} evaluations/s  {r / base:4.2f}x  "
                  f"max |dP| {err:.1e}", flush=True)


if __name__ == "__main__":
    main()
