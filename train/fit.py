"""`train fit`: one training loop, from a laptop CPU to `torchrun` across GPUs (DDP).

Read top to bottom: `open_run` opens the data, splits it (or reads the run's split.json),
computes the normalisation on the training side, builds the network and restores a resumed run;
`fit` then takes `train_step` after `train_step` until `steps` (or `epochs`), writing a log.csv
train row every `log_every` steps (`log_train`) and validating and checkpointing on schedule
(`validate_and_checkpoint`). `resume=True` restores the step count, weights, optimizer,
scheduler and the unlogged steps' loss sums from last.pt and truncates the log to that step;
the augmentation generator is not checkpointed but rebuilt for every step from
(seed, rank, step) (`augmentation_rng`), so a killed run continues exactly as if it had not
stopped, on every rank.

Under torchrun (DDP) each rank trains on its own share of every batch (the loader deals windows
of blocks round-robin over ranks) and gradients are averaged; the logged loss and accuracy are
the means over ranks, all-reduced once per log row rather than every step. Rank 0 alone writes
the run folder and validates. BatchNorm (improved) is synchronised across ranks on CUDA
(SyncBatchNorm); torch has no CPU SyncBatchNorm, so on gloo CPU each rank normalises by its
own batch.

Class imbalance (Dex-Net data is ~20% positive): the output bias starts at the training prior's
log-odds, so the first updates do not spend themselves pushing every logit towards "negative";
BatchNorm (improved) and Adam's per-weight step sizes keep the later updates from dying out;
`class_weight: balanced` additionally weights the loss by n / (2 n_class). Validation reports
the predicted positive rate and a collapse to one class is warned about.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np
import torch
import torch.nn.functional as F

from datagen.atomic import atomic_write, write_json_atomic, write_text_atomic
from datagen.config import ConfigError
from datagen.shards import DatasetError
from train.augment import augment
from train.checkpoint import load_checkpoint, model_checkpoint, pick_device, save_checkpoint
from train.config import TrainConfig
from train.data import Dataset, open_dataset
from train.loader import BlockShuffleStream, make_loader
from train.metrics import margins, probabilities, summarise
from train.models import build_model, network_options
from train.normalisation import (compute_normalisation, load_normalisation, network_inputs,
                                 save_normalisation)
from train.recipes import initialise
from train.precision import autocast, resolve_precision
from train.split import check_same_dataset, load_split, make_split, save_split, split_rows

LOG_FIELDS = ("step", "epoch", "phase", "loss", "accuracy", "lr", "samples_per_s",
              "auc", "ap", "ece")


def fit(config: TrainConfig, resume: bool = False) -> dict:
    """Train per `config` into config.out; return metrics.json's content ({} on ranks > 0)."""
    run = open_run(config, resume)
    try:
        for epoch, batch in training_batches(run):
            train_step(run, batch)
            if run.step % run.config.log_every == 0:
                log_train(run, epoch)
            validating = run.step % run.eval_every == 0 or run.step == run.total_steps
            if validating or run.step % run.config.checkpoint_every == 0:
                validate_and_checkpoint(run, epoch, validating)
                run.tick = time.perf_counter()  # validation and checkpoints are not data time
    finally:
        run.bar.close()
        if run.log_file is not None:
            run.log_file.close()
    if run.world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    if not run.is_main:
        return {}
    if run.final is None:  # resumed a run that had already finished
        run.final = validation_metrics(run.model, run.val_stream, run.norm, run.device,
                                       run.config.workers)
        _write_metrics(run)
    return json.loads((run.folder / "metrics.json").read_text())


@dataclass
class Run:
    """An open run: what the loop steps with, its progress, and (rank 0) its log."""

    config: TrainConfig  # lr resolved
    folder: Path
    rank: int
    world: int
    device: torch.device
    dataset: Dataset
    norm: dict[str, float]
    train_stream: BlockShuffleStream  # this rank's share of every training batch
    val_stream: BlockShuffleStream
    total_steps: int
    eval_every: int
    model: torch.nn.Module  # the network whose weights are checkpointed
    net: torch.nn.Module  # what steps: the model, or the model in DistributedDataParallel
    optimizer: torch.optim.Optimizer
    scheduler: Any
    class_weight: torch.Tensor | None
    augs: frozenset[str]
    step: int = 0  # optimizer steps taken
    best: dict = dataclasses.field(default_factory=lambda: {"accuracy": -1.0})
    final: dict | None = None  # the latest validation of this process
    # this rank's (loss, accuracy) summed over the steps since the last log row, on the device:
    # read back only for a row, so between rows the CPU queues steps without waiting for the GPU
    log_sums: torch.Tensor | None = None
    log_samples: int = 0  # rows stepped on, all ranks, since the last log row
    log_seconds: float = 0.0  # data and step time since the last log row
    tick: float = 0.0
    log_file: IO[str] | None = None
    log: csv.DictWriter | None = None
    bar: Any = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0


# open the run: process group, device, run folder, data, network, optimizer, resumed state, log
def open_run(config: TrainConfig, resume: bool) -> Run:
    from tqdm import tqdm

    config = dataclasses.replace(config, data=str(Path(config.data).resolve()))  # eval from anywhere
    rank, world, local_rank = _distributed(config.device)
    device = pick_device(config.device, local_rank)
    folder = Path(config.out)
    if not resume and (folder / "last.pt").exists():
        raise ConfigError(f"--out {folder}: already holds a run; pass --resume to continue it "
                          "or choose another --out.")
    if resume and not (folder / "last.pt").exists():
        raise ConfigError(f"--resume: {folder}/last.pt not found; start the run without --resume.")
    checkpoint = load_checkpoint(folder / "last.pt") if resume else None
    config = dataclasses.replace(config, lr=config.resolved_lr())
    config = dataclasses.replace(config, precision=resolve_precision(config.precision, device))
    if rank == 0:
        folder.mkdir(parents=True, exist_ok=True)
        write_json_atomic(folder / "config.json", config.to_dict())
    dataset, train_rows, val_rows, norm = prepare_data(config, folder, resume, rank == 0, world)
    if checkpoint is not None and checkpoint["out_size"] != dataset.out_size:
        raise DatasetError(f"--data {dataset.root}: {dataset.out_size} px crops but the run was "
                           f"trained on {checkpoint['out_size']} px; resume with the run's dataset.")
    train_stream = BlockShuffleStream(dataset, train_rows, config.batch_size, shuffle=True,
                                      seed=config.seed, block_rows=config.block_rows,
                                      window_batches=config.window_batches, rank=rank, world=world,
                                      soft=config.target == "soft",
                                      group_rows=config.group_rows if config.rank_weight > 0 else 0)
    val_stream = BlockShuffleStream(dataset, val_rows, config.batch_size, shuffle=False,
                                    block_rows=config.block_rows, window_batches=config.window_batches)
    if len(train_stream) == 0:
        raise DatasetError(f"--data {dataset.root}: {len(train_rows)} training rows make no batch of "
                           f"{config.batch_size} on each of {world} processes; lower --batch-size "
                           "or use more data.")
    model = init_model(config, dataset.out_size, float(dataset.labels[train_rows].mean()), device)
    model, net = _parallel(model, device, world, local_rank)
    if config.compile:
        net = torch.compile(net)  # model stays uncompiled: its state_dict keys are unchanged
    optimizer, scheduler = make_optimizer(config, model, len(train_stream))
    run = Run(config, folder, rank, world, device, dataset, norm, train_stream, val_stream,
              total_steps=config.steps or config.epochs * len(train_stream),
              eval_every=config.eval_every or len(train_stream), model=model, net=net,
              optimizer=optimizer, scheduler=scheduler,
              class_weight=_class_weight(config, dataset.labels[train_rows], device),
              augs=config.aug_set(), log_sums=torch.zeros(2, device=device))
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        run.step, run.best = checkpoint["step"], checkpoint["best"]
        if "log_sums" in checkpoint:  # absent in checkpoints written before log_every
            run.log_sums = checkpoint["log_sums"].to(device)
    if run.is_main:
        run.log_file, run.log = _open_log(folder / "log.csv", run.step if resume else None)
    run.bar = tqdm(total=run.total_steps, initial=run.step, disable=None if run.is_main else True,
                   desc=f"{config.arch} {config.split}", unit="step")
    run.tick = time.perf_counter()
    return run


# the batches of the remaining steps, epoch after epoch; a resumed run starts mid-epoch
def training_batches(run: Run) -> Iterator[tuple[int, tuple[torch.Tensor, ...]]]:
    steps_per_epoch, step = len(run.train_stream), run.step
    while step < run.total_steps:
        epoch, skip = divmod(step, steps_per_epoch)
        run.train_stream.set_epoch(epoch, skip)
        for batch in make_loader(run.train_stream, run.config.workers, run.device.type == "cuda"):
            yield epoch, batch
            step += 1
            if step == run.total_steps:
                return


# one training step: augment raw metres, normalise, forward, backward, update
def train_step(run: Run, batch: tuple[torch.Tensor, ...]) -> None:
    config = run.config
    depth, z, label, *extra = (t.to(run.device, non_blocking=True) for t in batch)
    soft = extra[:1] if config.target == "soft" else []
    if run.augs:
        depth, z = augment(depth, z, run.augs, augmentation_rng(config.seed, run.rank, run.step),
                           config.gamma_shape, config.gp_prob, config.gp_grid, config.gp_sigma)
    with autocast(run.device, config.precision):  # float32 weights; bf16 compute where asked
        logits = run.net(*network_inputs(depth, z, run.norm))
    logits = logits.float()  # the loss and its gradient's start in float32
    # --target soft: cross-entropy against the probabilities (1 - s, s) instead of the class
    target = torch.stack([1.0 - soft[0], soft[0]], 1) if soft else label
    loss = F.cross_entropy(logits, target, weight=run.class_weight)
    if config.rank_weight > 0:  # the last member is each row's image id
        loss = loss + config.rank_weight * pairwise_rank_loss(logits, label, extra[-1])
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    run.optimizer.step()
    run.scheduler.step()
    run.step += 1
    run.log_sums += torch.stack([loss.detach(), (logits.argmax(1) == label).float().mean()])
    now = time.perf_counter()
    run.log_seconds += now - run.tick
    run.log_samples += len(label) * run.world
    run.tick = now
    run.bar.update(1)


def pairwise_rank_loss(logits: torch.Tensor, label: torch.Tensor,
                       groups: torch.Tensor) -> torch.Tensor:
    """RankNet's loss between rows of one group: the mean over every (positive i, negative j)
    pair with groups[i] == groups[j] of softplus(-(s_i - s_j)), s the log-odds logits[:, 1] -
    logits[:, 0]; 0 (with a gradient of 0) where the batch holds no such pair.
    logits : (B, 2); label : (B,) 0/1; groups : (B,) ids."""
    score = logits[:, 1] - logits[:, 0]
    pairs = (groups[:, None] == groups[None, :]) & (label[:, None] == 1) & (label[None, :] == 0)
    if not bool(pairs.any()):
        return score.sum() * 0.0
    gap = score[:, None] - score[None, :]
    return F.softplus(-gap[pairs]).mean()


# a log.csv train row for the last log_every steps: their mean loss and accuracy over all ranks
def log_train(run: Run, epoch: int) -> None:
    loss, accuracy = (float(v) for v in (_mean_over_ranks(run) / run.config.log_every).cpu())
    rate = run.log_samples / max(run.log_seconds, 1e-9)
    run.log_sums.zero_()
    run.log_samples, run.log_seconds = 0, 0.0
    if run.is_main:
        run.log.writerow({"step": run.step, "epoch": epoch, "phase": "train", "loss": loss,
                          "accuracy": accuracy, "lr": run.scheduler.get_last_lr()[0],
                          "samples_per_s": round(rate, 1)})
        run.log_file.flush()  # so `tail -f log.csv` follows the run
        run.bar.set_postfix(loss=f"{loss:.3f}", acc=f"{accuracy:.3f}", samples_s=f"{rate:.0f}",
                            refresh=False)


# validate (rank 0, when `validating`), keep best.pt and metrics.json, then save last.pt
def validate_and_checkpoint(run: Run, epoch: int, validating: bool) -> None:
    if run.step % run.config.log_every:
        # last.pt holds the unlogged steps' sums once for all ranks: their mean, which every
        # rank restores on resume, so the next row's all-reduce still gives the mean over ranks
        run.log_sums = _mean_over_ranks(run)
    if not run.is_main:
        return
    if validating:
        run.final = final = validation_metrics(run.model, run.val_stream, run.norm, run.device,
                                               run.config.workers)
        run.log.writerow({"step": run.step, "epoch": epoch, "phase": "val",
                          **{k: final[k] for k in ("loss", "accuracy", "auc", "ap", "ece")}})
        if final["predicted_positive_rate"] in (0.0, 1.0) and 0 < final["positive_rate"] < 1:
            run.bar.write(f"warning: step {run.step}: every validation prediction is one class "
                          "(collapse); see docs/training.md, class imbalance.")
        if final["accuracy"] > run.best["accuracy"]:
            run.best = {**final, "step": run.step}
            save_checkpoint(run.folder / "best.pt", _model_state(run))
        _write_metrics(run)
    run.log_file.flush()
    save_checkpoint(run.folder / "last.pt", _checkpoint_state(run))


def _checkpoint_state(run: Run) -> dict:
    return {"model": run.model.state_dict(), "optimizer": run.optimizer.state_dict(),
            "scheduler": run.scheduler.state_dict(), "world": run.world, "step": run.step,
            "best": run.best, "log_sums": run.log_sums.cpu(), "arch": run.config.arch,
            "out_size": run.dataset.out_size, **_network_options(run.config),
            "config": run.config.to_dict()}


def _model_state(run: Run) -> dict:
    """best.pt: what inference needs, without optimizer state (train/checkpoint.py)."""
    return model_checkpoint(run.model, run.config.arch, run.dataset.out_size,
                            _network_options(run.config), run.norm, run.config.to_dict(),
                            run.step, run.best)


def _network_options(config: TrainConfig) -> dict[str, Any]:
    """The options of config.arch's network (train/models.py NETWORKS), by config key."""
    return network_options(config.arch, config.to_dict())


def _mean_over_ranks(run: Run) -> torch.Tensor:
    """run.log_sums averaged over the ranks (one all-reduce; every rank must call it)."""
    if run.world == 1:
        return run.log_sums
    import torch.distributed as dist

    total = run.log_sums.clone()
    dist.all_reduce(total)
    return total / run.world


def _write_metrics(run: Run) -> None:
    metrics = {"step": run.step, "final": run.final, "best": run.best}
    write_text_atomic(run.folder / "metrics.json", json.dumps(metrics, indent=2, default=float))


def _open_log(path: Path, resumed_step: int | None) -> tuple[IO[str], csv.DictWriter]:
    """log.csv opened for appending, with its header if new; a resumed run first drops the rows
    written after the checkpoint at `resumed_step` (a killed run wrote some)."""
    if resumed_step is not None and path.is_file():
        with open(path, newline="") as handle:
            rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= resumed_step]
        with atomic_write(path) as tmp, open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
    new = not path.is_file()
    log_file = open(path, "a", newline="")
    log = csv.DictWriter(log_file, LOG_FIELDS)
    if new:
        log.writeheader()
    return log_file, log


def _distributed(device_name: str) -> tuple[int, int, int]:
    """(rank, world, local_rank); initialises the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    import torch.distributed as dist

    use_nccl = torch.cuda.is_available() and device_name != "cpu"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_nccl else "gloo")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if use_nccl:
        torch.cuda.set_device(local_rank)
    return dist.get_rank(), dist.get_world_size(), local_rank


def _parallel(model: torch.nn.Module, device: torch.device, world: int,
              local_rank: int) -> tuple[torch.nn.Module, torch.nn.Module]:
    """(model, net): under DDP the model with synchronised BatchNorm on CUDA (batch statistics
    over all ranks' batches; torch has no CPU kernel) and net wrapping it; else both the model."""
    if world == 1:
        return model, model
    from torch.nn.parallel import DistributedDataParallel

    if device.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return model, DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)


def _class_weight(config: TrainConfig, labels: np.ndarray, device: torch.device) -> torch.Tensor | None:
    """The loss's class weights: None, or n / (2 n_class) of the training labels for `balanced`."""
    if config.class_weight != "balanced":
        return None
    counts = np.bincount(labels, minlength=2)
    return torch.tensor(len(labels) / (2.0 * counts), dtype=torch.float32, device=device)


def prepare_data(config: TrainConfig, run: Path, resume: bool, write: bool, world: int = 1):
    """(dataset, train_rows, val_rows, normalisation); writes split.json and normalisation.json
    for a new run, reads them back for a resumed one. Under DDP (world > 1) rank 0 alone
    streams the training side for the normalisation and sends it to the other ranks."""
    dataset = open_dataset(config.data)
    if resume:
        split = load_split(run)
        check_same_dataset(split, dataset, run)
    else:
        split = make_split(dataset, config.split, config.val_fraction, config.test_fraction, config.seed,
                           config.max_train_ids)
    train_rows, val_rows = split_rows(dataset, split)
    where = f"--split {config.split} of {dataset.root}"
    if len(train_rows) == 0 or len(val_rows) == 0:
        raise DatasetError(f"{where}: the {'training' if len(train_rows) == 0 else 'validation'} "
                           "side is empty; the run's split does not match this dataset.")
    classes = np.unique(dataset.labels[train_rows])
    if len(classes) < 2:
        name = "positive" if classes[0] == 1 else "negative"
        raise DatasetError(f"{where}: every training label is {name}; a classifier needs both "
                           "classes, so add objects or check the dataset's label_threshold.")
    if len(train_rows) < config.batch_size:
        raise DatasetError(f"{where}: {len(train_rows)} training rows, fewer than --batch-size "
                           f"{config.batch_size}; lower --batch-size or use more data.")
    if resume:
        norm = load_normalisation(run)
    elif world > 1:
        import torch.distributed as dist

        box = [compute_normalisation(dataset, train_rows) if write else None]
        dist.broadcast_object_list(box, src=0)
        norm = box[0]
    else:
        norm = compute_normalisation(dataset, train_rows)
    if write and not resume:
        save_split(split, run)
        save_normalisation(norm, run)
    return dataset, train_rows, val_rows, norm


def init_model(config: TrainConfig, out_size: int, positive_rate: float,
               device: torch.device) -> torch.nn.Module:
    """The network of `config.arch`, seeded by config.seed, its output bias at the training
    prior's log-odds (see the module docstring), on `device` in channels_last."""
    torch.manual_seed(config.seed)
    model = build_model(config.arch, out_size, **_network_options(config))
    initialise(model, config.init)  # train/recipes.py: torch's, or gqcnn's He truncated normal
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([0.0, math.log(positive_rate / (1 - positive_rate))]))
    return model.to(device, memory_format=torch.channels_last)  # faster convolutions, CPU and GPU


def make_optimizer(config: TrainConfig, model: torch.nn.Module, steps_per_epoch: int = 0):
    """(optimizer, scheduler): Adam or SGD with L2 weight decay added to the gradient, and the
    lr multiplied by lr_decay every lr_decay_steps optimizer steps (every lr_decay_epochs x
    `steps_per_epoch` steps, rounded, when lr_decay_epochs > 0)."""
    if config.optimizer == "adam":
        optimizer = torch.optim.Adam(model.parameters(), lr=config.resolved_lr(),
                                     weight_decay=config.weight_decay)
    else:
        optimizer = torch.optim.SGD(model.parameters(), lr=config.resolved_lr(),
                                    momentum=config.momentum, weight_decay=config.weight_decay)
    return optimizer, torch.optim.lr_scheduler.StepLR(optimizer, decay_steps(config, steps_per_epoch),
                                                      config.lr_decay)


def decay_steps(config: TrainConfig, steps_per_epoch: int) -> int:
    """Optimizer steps between lr decays: lr_decay_steps, or lr_decay_epochs of this process's
    epochs (gqcnn counts its 0.66 epoch in samples; per rank that is the same share of steps)."""
    if config.lr_decay_epochs <= 0:
        return config.lr_decay_steps
    if steps_per_epoch < 1:
        raise ValueError("lr_decay_epochs needs the number of steps per epoch")
    return max(1, round(config.lr_decay_epochs * steps_per_epoch))


def augmentation_rng(seed: int, rank: int, step: int) -> np.random.Generator:
    """The augmentation draws of optimizer step `step` (0-based) on `rank`: a function of these
    three alone, so a resumed run draws what an uninterrupted one would, on every rank, with no
    state to checkpoint."""
    return np.random.default_rng([seed, rank, 1, step])


@torch.no_grad()
def predict(model: torch.nn.Module, stream: BlockShuffleStream, norm: dict, device: torch.device,
            workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N,), logits (N, 2)) of every row of `stream`, in eval mode, without augmentation."""
    was_training = model.training
    model.eval()
    labels, logits = [], []
    for depth, z, label in make_loader(stream, workers, device.type == "cuda"):
        logits.append(model(*network_inputs(depth.to(device), z.to(device), norm)).float().cpu())
        labels.append(label)
    model.train(was_training)
    return torch.cat(labels).numpy(), torch.cat(logits).numpy()


def validation_metrics(model: torch.nn.Module, stream: BlockShuffleStream, norm: dict,
                       device: torch.device, workers: int = 0) -> dict:
    """summarise()'s metrics of the model's predictions of every row of `stream`."""
    labels, logits = predict(model, stream, norm, device, workers)
    return summarise(labels, probabilities(logits), margins(logits))
