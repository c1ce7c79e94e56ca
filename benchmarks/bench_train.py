"""Training throughput of both GQ-CNNs, their FLOP utilisation, and the loader's rate.

Prints, for this machine: the float32 and bfloat16 matmul rates (2048^2, the FLOP/s
references), per device, model, precision (fp32 | bf16 autocast, train/precision.py) and
torch.compile (off | on) the training samples/s at batch 128 on 32 px crops (Adam step
included) and the model FLOP/s (forward + backward ~ 3x forward FLOPs of
train.models.describe) as a share of the bf16 matmul rate (and of the fp32 one), then the
loader's samples/s with every augmentation on over HDF5 shards written here (lzf, like
datagen's default) at each --loader-sizes crop size, against the slowest 32 px training rate.

    .venv/bin/python benchmarks/bench_train.py [--steps 6] [--rows 16384] [--workers 2]
        [--precisions fp32,bf16] [--compile off,on] [--archs gqcnn2,improved]
        [--loader-sizes 32,64,96]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from datagen.schema import FIELDS, SCHEMA_VERSION, SHARD_PATTERN, empty_rows
from train.augment import augment
from train.config import AUGMENTATIONS
from train.data import open_dataset
from train.loader import BlockShuffleStream, make_loader
from train.models import ChannelLRN, build_model, describe
from train.normalisation import network_inputs
from train.precision import autocast


def best_of(trials: int, measure):
    # the best of a few trials: other processes on a shared machine only ever slow a trial down
    return max(measure() for _ in range(trials))


def matmul_rate(device: torch.device, n: int = 2048, reps: int = 10,
                dtype: torch.dtype = torch.float32) -> float:
    """FLOP/s of an n x n matmul in `dtype` on `device`."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    _sync(device)
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    _sync(device)
    return 2 * n**3 * reps / (time.perf_counter() - start)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def training_rate(arch: str, device: torch.device, steps: int, batch: int = 128, size: int = 32,
                  precision: str = "fp32", compiled: bool = False):
    """A function timing `steps` full training steps (forward under `precision`'s autocast,
    float32 loss, backward, Adam) on random inputs and returning samples/s; the model is built
    (and compiled, and warmed up) once, so repeated trials measure the steady state."""
    model = build_model(arch, size).to(device, memory_format=torch.channels_last)
    net = torch.compile(model) if compiled else model
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-5)
    image = torch.randn(batch, 1, size, size, device=device)
    z = torch.randn(batch, 1, device=device)
    label = torch.randint(0, 2, (batch,), device=device)

    def step():
        with autocast(device, precision):
            logits = net(image, z)
        loss = F.cross_entropy(logits.float(), label)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(2 if device.type == "cpu" else 10):  # compiles here when compiled
        step()

    def measure() -> float:
        _sync(device)
        start = time.perf_counter()
        for _ in range(steps):
            step()
        _sync(device)
        return batch * steps / (time.perf_counter() - start)

    return measure


def write_dataset(root: Path, rows: int, size: int = 32, per_shard: int = 4096) -> Path:
    """A graspforge folder of `rows` random depth crops in lzf-compressed shards."""
    import json

    rng = np.random.default_rng(0)
    (root / "shards").mkdir(parents=True)
    shards = []
    for k, start in enumerate(range(0, rows, per_shard)):
        n = min(per_shard, rows - start)
        data = empty_rows(size, n)
        data["depth_ims"] = (0.7 + 0.01 * rng.random((n, size, size))).astype(np.float32)
        data["grasp_depth"] = (0.68 + 0.01 * rng.random(n)).astype(np.float32)
        data["label"] = (rng.random(n) < 0.2).astype(np.uint8)
        data["object_id"] = np.full(n, k, dtype=np.int64)
        data["pose_id"] = np.full(n, k, dtype=np.int64)
        data["image_id"] = (start + np.arange(n)) // 16
        name = f"shards/{SHARD_PATTERN.format(k)}"
        with h5py.File(root / name, "w") as handle:
            for field in FIELDS:
                chunks = (min(256, n),) + data[field].shape[1:]
                handle.create_dataset(field, data=data[field], chunks=chunks, compression="lzf")
            handle.attrs["schema_version"] = SCHEMA_VERSION
            handle.attrs["label_threshold"] = 0.002
        shards.append({"file": name, "rows": n, "sha256": ""})
    (root / "manifest.json").write_text(json.dumps({
        "schema_version": SCHEMA_VERSION, "config": {"crops": {"out_size": size}},
        "label_threshold": 0.002, "shards": shards, "totals": {"rows": rows}}))
    return root


def loader_rate(root: Path, workers: int, batch: int = 128) -> float:
    """Samples/s of one shuffled epoch, all augmentations and normalisation applied."""
    dataset = open_dataset(root)
    stream = BlockShuffleStream(dataset, np.arange(len(dataset)), batch, shuffle=True, seed=0)
    norm = {"pixel_mean": 0.705, "pixel_std": 0.003, "z_mean": 0.685, "z_std": 0.003}
    rng = np.random.default_rng(0)
    count, start = 0, time.perf_counter()
    for depth, z, _ in make_loader(stream, workers):
        depth, z = augment(depth, z, frozenset(AUGMENTATIONS), rng)
        network_inputs(depth, z, norm)
        count += len(z)
    return count / (time.perf_counter() - start)


def lrn_seconds(module: torch.nn.Module, reps: int = 20) -> float:
    """Seconds per forward + backward of an LRN on GQ-CNN 2.0's conv1_2 output at batch 128."""
    x = torch.randn(128, 64, 16, 16, requires_grad=True)
    for _ in range(3):
        module(x).sum().backward()
    start = time.perf_counter()
    for _ in range(reps):
        module(x).sum().backward()
    return (time.perf_counter() - start) / reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6, help="timed training steps per model")
    parser.add_argument("--rows", type=int, default=16384,
                        help="rows in the loader's 32 px dataset (fewer at larger sizes, same bytes, "
                             "at least 4096)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--trials", type=int, default=3, help="best of this many trials")
    parser.add_argument("--archs", default="gqcnn2,improved")
    parser.add_argument("--precisions", default="fp32,bf16", help="comma list of fp32,bf16")
    parser.add_argument("--compile", default="off,on", help="comma list of off,on (torch.compile)")
    parser.add_argument("--loader-sizes", default="32", help="comma list of crop sizes, e.g. 32,64,96")
    parser.add_argument("--skip-lrn", action="store_true", help="leave out the LRN comparison")
    args = parser.parse_args()
    archs, precisions = args.archs.split(","), args.precisions.split(",")
    compiles = [c == "on" for c in args.compile.split(",")]
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    slowest = float("inf")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}")
    for device in devices:
        peak = best_of(args.trials, lambda: matmul_rate(device))
        peak16 = best_of(args.trials, lambda: matmul_rate(device, dtype=torch.bfloat16))
        print(f"{device.type}: matmul 2048^2 float32 {peak / 1e9:.1f} GFLOP/s, "
              f"bfloat16 {peak16 / 1e9:.1f} GFLOP/s ({peak16 / peak:.1f}x)")
        for arch in archs:
            steps = args.steps if device.type == "cpu" else 50
            flops = describe(build_model(arch, 32), 32)["flops"]
            for precision in precisions:
                for compiled in compiles:
                    start = time.perf_counter()
                    measure = training_rate(arch, device, steps, precision=precision,
                                            compiled=compiled)
                    setup = time.perf_counter() - start
                    rate = best_of(args.trials, measure)
                    used = 3 * flops * rate
                    print(f"  {arch:9s} {precision} compile {'on ' if compiled else 'off'} "
                          f"{flops / 1e6:6.1f} MFLOP/sample fwd  train {rate:8.1f} samples/s  "
                          f"{used / 1e9:7.1f} GFLOP/s = {100 * used / peak16:5.1f}% of bf16 matmul, "
                          f"{100 * used / peak:5.1f}% of fp32  (setup {setup:.0f} s)", flush=True)
                    if device.type == "cpu":
                        slowest = min(slowest, rate)
    if not args.skip_lrn:
        torch_lrn = best_of(args.trials, lambda: 1 / lrn_seconds(torch.nn.LocalResponseNorm(5, 1e-4, 0.75, 1.0)))
        ours = best_of(args.trials, lambda: 1 / lrn_seconds(ChannelLRN(64)))
        print(f"LRN forward+backward (128x64x16x16): torch LocalResponseNorm {1e3 / torch_lrn:.1f} ms, "
              f"ChannelLRN {1e3 / ours:.1f} ms ({ours / torch_lrn:.1f}x faster)")
    for size in (int(v) for v in args.loader_sizes.split(",")):
        rows = max(4096, args.rows * 32 * 32 // (size * size))
        with tempfile.TemporaryDirectory() as tmp:
            root = write_dataset(Path(tmp) / "data", rows, size=size)
            loader_rate(root, args.workers)  # warm the page cache: steady-state reads
            rate = best_of(args.trials, lambda: loader_rate(root, args.workers))
        print(f"loader {size} px: {rate:.0f} samples/s with sym,mult,multz,gp ({args.workers} "
              f"workers, {rows} rows, lzf shards) = {rate / slowest:.1f}x the slowest CPU training "
              "rate at 32 px", flush=True)


if __name__ == "__main__":
    main()
