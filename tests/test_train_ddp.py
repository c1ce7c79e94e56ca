"""`train fit` under torchrun: 2 CPU ranks (gloo) against a single-process run on the union of
their batches.

The run uses SGD, linear in the gradient, rather than Adam: Adam's steps hardly change if the
gradients are summed instead of averaged, and it turns the float rounding of near-zero
gradients into visible weight differences. It uses GQ-CNN 2.0 because it has no BatchNorm:
torch has no CPU SyncBatchNorm, so the improved network normalises each rank's half batch by
its own statistics on gloo CPU and cannot equal one process on the whole batch. Augmentation
is on: each rank's draws are a function of (seed, rank, step) (train.fit.augmentation_rng),
which the reference replays.
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from datagen.atomic import temporary_path
from train.augment import augment
from train.config import read_run_config
from train.data import open_dataset
from train.fit import augmentation_rng, init_model, make_optimizer
from train.loader import BlockShuffleStream, make_loader
from train.normalisation import compute_normalisation, load_normalisation, network_inputs
from train.split import load_split, split_rows
from train_fixtures import make_rows, one_torch_thread, write_shards

# processes compared with processes on one machine: .ci/run's second pass leaves these out
pytestmark = pytest.mark.orchestration
REPO = Path(__file__).resolve().parents[1]
WORLD = 2

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)

# Loaded by every Python process of the launch (PYTHONPATH): records, per rank, each file
# opened for writing and each rename under the run folder, through Python's audit hooks.
# torch.save writes from C++, but every checkpoint lands by os.replace, which is recorded.
TRACER = '''
import os, sys
_run, _out = os.environ.get("TRACE_RUN"), os.environ.get("TRACE_DIR")
if _run and _out:
    _rank, _busy = os.environ.get("RANK", "launcher"), [False]
    _file = open(os.path.join(_out, f"trace-{os.getpid()}.txt"), "a", buffering=1)
    _file.write(f"{_rank} start -\\n")
    _writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND

    def _hook(event, args):
        if _busy[0] or event not in ("open", "os.rename"):
            return
        _busy[0] = True
        try:
            if event == "open":
                path, mode, flags = args
                writes = any(c in mode for c in "wax+") if isinstance(mode, str) else bool(flags & _writing)
            else:
                path, writes = args[1], True
            if writes and isinstance(path, (str, os.PathLike)):
                path = os.path.abspath(os.fspath(path))
                if path.startswith(_run + os.sep):
                    _file.write(f"{_rank} {event} {os.path.relpath(path, _run)}\\n")
        finally:
            _busy[0] = False

    sys.addaudithook(_hook)
'''


def _torchrun(args, trace_dir, run, timeout=180):
    trace_dir.mkdir(exist_ok=True)
    (trace_dir / "sitecustomize.py").write_text(TRACER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TRACE_RUN": str(run.resolve()),
           "TRACE_DIR": str(trace_dir),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(trace_dir), os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc_per_node", str(WORLD), "-m", "train.cli", "fit", *args],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    events = [line.split(" ", 2) for p in sorted(trace_dir.glob("trace-*.txt"))
              for line in p.read_text().splitlines()]
    for p in trace_dir.glob("trace-*.txt"):
        p.unlink()
    return events


def _writes(events, rank):
    return [(event, path) for r, event, path in events if r == rank and event != "start"]


def _train_log(run):
    with open(run / "log.csv", newline="") as handle:
        return [r for r in csv.DictReader(handle) if r["phase"] == "train"]


def _reference(data: Path, run: Path, steps: int):
    """One process stepping on the concatenation of both ranks' batches, each augmented with
    its rank's draws: {step: weights}, the losses, and per step the row numbers of each rank."""
    config = read_run_config(run)
    dataset = open_dataset(data)
    train_rows, _ = split_rows(dataset, load_split(run))
    norm = load_normalisation(run)
    assert norm == pytest.approx(compute_normalisation(dataset, train_rows), rel=1e-12)
    row_of = {image.tobytes(): row for row, image in
              zip(range(len(dataset)), dataset.read_rows(np.arange(len(dataset)))["depth_ims"])}
    streams = [BlockShuffleStream(dataset, train_rows, config.batch_size, shuffle=True,
                                  seed=config.seed, block_rows=config.block_rows,
                                  window_batches=config.window_batches, rank=r, world=WORLD)
               for r in range(WORLD)]
    model = init_model(config, dataset.out_size, float(dataset.labels[train_rows].mean()),
                       torch.device("cpu"))
    optimizer, scheduler = make_optimizer(config, model)
    weights, losses, rows_seen = {}, [], []
    step = 0
    while step < steps:
        for stream in streams:
            stream.set_epoch(step // len(streams[0]))
        for batches in zip(*(make_loader(s, 0) for s in streams)):
            rows_seen.append([[row_of[d.numpy().tobytes()] for d in depth] for depth, _, _ in batches])
            parts = [augment(depth, z, config.aug_set(), augmentation_rng(config.seed, rank, step),
                             config.gamma_shape, config.gp_prob, config.gp_grid, config.gp_sigma)
                     for rank, (depth, z, _) in enumerate(batches)]
            image, zn = network_inputs(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]), norm)
            loss = F.cross_entropy(model(image, zn), torch.cat([b[2] for b in batches]))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            scheduler.step()
            step += 1
            losses.append(loss.item())
            weights[step] = {k: v.clone() for k, v in model.state_dict().items()}
            if step == steps:
                break
    return weights, losses, rows_seen, set(train_rows.tolist())


def test_torchrun_fit_averages_gradients_and_resumes(tmp_path):
    data = write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=40)
    run = tmp_path / "run"
    (tmp_path / "each_step.yaml").write_text("log_every: 1\n")  # a log row per step
    # 104 training rows (pose split, seed 3): 48 per rank and epoch, 6 steps of 8 per rank
    args = ["--data", str(data), "--out", str(run), "--split", "pose", "--seed", "3",
            "--arch", "gqcnn2", "--aug", "all", "--batch-size", "8", "--optimizer", "sgd", "--lr", "0.05",
            "--workers", "0", "--device", "cpu", "--config", str(tmp_path / "each_step.yaml")]
    first = _torchrun([*args, "--steps", "3"], tmp_path / "trace", run)
    assert {r for r, event, _ in first if event == "start"} >= {"0", "1"}  # both ranks traced
    assert _writes(first, "1") == []  # rank 1 writes nothing into the run
    written = _writes(first, "0")
    renamed = [path for event, path in written if event == "os.rename"]
    assert renamed.count("config.json") == 1 and renamed.count("last.pt") == 1
    assert renamed.count("best.pt") == 1  # one validation (the last step), its first best
    opened = [p for e, p in written if e == "open"]
    for name in ("split.json", "normalisation.json"):  # written once, whole (datagen/atomic.py)
        assert opened.count(temporary_path(name).name) == 1 and renamed.count(name) == 1
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "config.json", "last.pt", "log.csv",
                                                     "metrics.json", "normalisation.json", "split.json"]
    after_first = torch.load(run / "last.pt", weights_only=False)

    # the same command with --resume continues the step count into the next epoch (6 steps)
    second = _torchrun(["--out", str(run), "--resume", "--steps", "8"], tmp_path / "trace", run)
    assert _writes(second, "1") == []
    last = torch.load(run / "last.pt", weights_only=False)
    assert after_first["step"] == 3 and last["step"] == 8 and last["world"] == WORLD
    log = _train_log(run)
    assert [int(r["step"]) for r in log] == list(range(1, 9))
    assert json.loads((run / "metrics.json").read_text())["step"] == 8

    weights, losses, rows_seen, train_rows = _reference(data, run, 8)
    for step_rows in rows_seen:  # each step the two ranks read different rows of the training side
        assert not set(step_rows[0]) & set(step_rows[1])
        assert set(step_rows[0]) | set(step_rows[1]) <= train_rows
    first_epoch = [row for step_rows in rows_seen[:6] for rank_rows in step_rows for row in rank_rows]
    assert len(first_epoch) == len(set(first_epoch)) == 96  # an epoch reads a row at most once
    # gradients averaged over the ranks = one process on the union of their batches, and the
    # resumed run (rank 1's augmentation included) continues as if it had never stopped
    for step, checkpoint in ((3, after_first), (8, last)):
        for name, value in weights[step].items():
            torch.testing.assert_close(checkpoint["model"][name], value, rtol=1e-4, atol=1e-6,
                                       msg=lambda m: f"step {step}, {name}: {m}")
    moved = max((weights[8][k] - weights[3][k]).abs().max().item() for k in weights[8])
    assert moved > 1e-3  # the comparison is between weights that training moved
    # the logged loss is the whole step's (mean over ranks), not rank 0's half
    np.testing.assert_allclose([float(r["loss"]) for r in log], losses, rtol=1e-5)


def test_torchrun_log_rows_average_over_steps_and_ranks_across_a_resume(tmp_path):
    data = write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=40)
    run = tmp_path / "run"
    (tmp_path / "every_2.yaml").write_text("log_every: 2\n")
    args = ["--data", str(data), "--out", str(run), "--split", "pose", "--seed", "3",
            "--arch", "gqcnn2", "--aug", "all", "--batch-size", "8", "--optimizer", "sgd", "--lr", "0.05",
            "--workers", "0", "--device", "cpu", "--config", str(tmp_path / "every_2.yaml")]
    # stopped at step 3, inside the window of steps 3-4: each rank's step-3 sums must survive
    _torchrun([*args, "--steps", "3"], tmp_path / "trace", run)
    _torchrun(["--out", str(run), "--resume", "--steps", "6"], tmp_path / "trace", run)
    log = _train_log(run)
    assert [int(r["step"]) for r in log] == [2, 4, 6]
    _, losses, _, _ = _reference(data, run, 6)
    # each row: the mean over its 2 steps of the whole step's loss (the mean over ranks)
    np.testing.assert_allclose([float(r["loss"]) for r in log],
                               np.reshape(losses, (3, 2)).mean(1), rtol=1e-5)
