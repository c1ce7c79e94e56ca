"""`train fit`: one training loop, from a laptop CPU to `torchrun` across GPUs (DDP).

Read top to bottom: open the data, split it (or read the run's split.json), compute the
normalisation on the training side, build the network, then step until `steps` (or `epochs`)
with validation, checkpoints and a per-step CSV log. `resume=True` restores the step count,
weights, optimizer and scheduler from last.pt and truncates the log to that step; augmentation
draws are a function of (seed, rank, step), so a killed run continues exactly as if it had not
stopped, on every rank.

Under torchrun (DDP) each rank trains on its own share of every batch (the loader deals windows
of blocks round-robin over ranks) and gradients are averaged; the logged loss and accuracy are
the means over ranks. Rank 0 alone writes the run folder and validates. BatchNorm (improved) is
synchronised across ranks on CUDA (SyncBatchNorm); torch has no CPU SyncBatchNorm, so on gloo
CPU each rank normalises by its own batch.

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
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from datagen.config import ConfigError
from train.augment import augment, normalise
from train.config import TrainConfig
from train.data import DataError, Dataset, open_dataset
from train.loader import BlockShuffleStream, make_loader
from train.metrics import margins, probabilities, summarise
from train.models import build_model
from train.normalise import compute_normalisation, load_normalisation, save_normalisation
from train.split import load_split, make_split, save_split, split_rows

LOG_FIELDS = ("step", "epoch", "phase", "loss", "accuracy", "lr", "samples_per_s",
              "auc", "ap", "ece")


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is visible; use --device cpu or auto.")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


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


def prepare_data(config: TrainConfig, run: Path, resume: bool, write: bool, world: int = 1):
    """(dataset, train_rows, val_rows, normalisation); writes split.json and normalisation.json
    for a new run, reads them back for a resumed one. Under DDP (world > 1) rank 0 alone
    streams the training side for the normalisation and sends it to the other ranks."""
    dataset = open_dataset(config.data)
    if resume:
        split = load_split(run)
    else:
        split = make_split(dataset, config.split, config.train_fraction, config.seed)
    train_rows, val_rows = split_rows(dataset, split)
    where = f"--split {config.split} of {dataset.root}"
    if len(train_rows) == 0 or len(val_rows) == 0:
        raise DataError(f"{where}: the {'training' if len(train_rows) == 0 else 'validation'} "
                        "side is empty; the run's split does not match this dataset.")
    classes = np.unique(dataset.labels[train_rows])
    if len(classes) < 2:
        name = "positive" if classes[0] == 1 else "negative"
        raise DataError(f"{where}: every training label is {name}; a classifier needs both "
                        "classes, so add objects or check the dataset's label_threshold.")
    if len(train_rows) < config.batch_size:
        raise DataError(f"{where}: {len(train_rows)} training rows, fewer than --batch-size "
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
    model = build_model(config.arch, out_size, config.gqcnn2_second_pool)
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([0.0, math.log(positive_rate / (1 - positive_rate))]))
    return model.to(device, memory_format=torch.channels_last)  # faster convolutions, CPU and GPU


def make_optimizer(config: TrainConfig, model: torch.nn.Module):
    """(optimizer, scheduler): Adam or SGD with L2 weight decay added to the gradient, and the
    lr multiplied by lr_decay every lr_decay_steps optimizer steps."""
    if config.optimizer == "adam":
        optimizer = torch.optim.Adam(model.parameters(), lr=config.resolved_lr(),
                                     weight_decay=config.weight_decay)
    else:
        optimizer = torch.optim.SGD(model.parameters(), lr=config.resolved_lr(),
                                    momentum=config.momentum, weight_decay=config.weight_decay)
    return optimizer, torch.optim.lr_scheduler.StepLR(optimizer, config.lr_decay_steps, config.lr_decay)


def augmentation_rng(seed: int, rank: int, step: int) -> np.random.Generator:
    """The augmentation draws of optimizer step `step` (0-based) on `rank`: a function of these
    three alone, so a resumed run draws what an uninterrupted one would, on every rank, with no
    state to checkpoint."""
    return np.random.default_rng([seed, rank, 1, step])


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # a checkpoint that exists is whole


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise DataError(f"{path}: missing; the run has no checkpoint yet, start it without --resume.") from None
    except Exception:
        raise DataError(f"{path}: not a readable checkpoint; the run folder is damaged.") from None


@torch.no_grad()
def predict(model: torch.nn.Module, stream: BlockShuffleStream, norm: dict, device: torch.device,
            workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N,), logits (N, 2)) of every row of `stream`, in eval mode, without augmentation."""
    was_training = model.training
    model.eval()
    labels, logits = [], []
    for depth, z, label in make_loader(stream, workers, device.type == "cuda"):
        image, zn = normalise(depth.to(device), z.to(device), norm)
        logits.append(model(image, zn).float().cpu())
        labels.append(label)
    model.train(was_training)
    return torch.cat(labels).numpy(), torch.cat(logits).numpy()


def validate(model, stream, norm, device, workers) -> dict:
    labels, logits = predict(model, stream, norm, device, workers)
    return summarise(labels, probabilities(logits), margins(logits))


def _truncate_log(path: Path, step: int) -> None:
    """Drop log rows written after the checkpoint at `step` (a killed run wrote some)."""
    if not path.is_file():
        return
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= step]
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def fit(config: TrainConfig, resume: bool = False) -> dict:
    """Train per `config` into config.out; return metrics.json's content."""
    from tqdm import tqdm

    rank, world, local_rank = _distributed(config.device)
    is_main = rank == 0
    device = pick_device(config.device, local_rank)
    run = Path(config.out)
    if not resume and (run / "last.pt").exists():
        raise ConfigError(f"--out {run}: already holds a run; pass --resume to continue it "
                          "or choose another --out.")
    if resume and not (run / "last.pt").exists():
        raise ConfigError(f"--resume: {run}/last.pt not found; start the run without --resume.")
    checkpoint = load_checkpoint(run / "last.pt") if resume else None
    config = dataclasses.replace(config, lr=config.resolved_lr())
    if is_main:
        run.mkdir(parents=True, exist_ok=True)
        _write_atomic(run / "config.json", json.dumps(config.to_dict(), indent=2))
    dataset, train_rows, val_rows, norm = prepare_data(config, run, resume, is_main, world)
    if checkpoint is not None and checkpoint["out_size"] != dataset.out_size:
        raise DataError(f"--data {dataset.root}: {dataset.out_size} px crops but the run was "
                        f"trained on {checkpoint['out_size']} px; resume with the run's dataset.")

    train_stream = BlockShuffleStream(dataset, train_rows, config.batch_size, shuffle=True,
                                      seed=config.seed, block_rows=config.block_rows,
                                      window_batches=config.window_batches, rank=rank, world=world)
    val_stream = BlockShuffleStream(dataset, val_rows, config.batch_size, shuffle=False,
                                    block_rows=config.block_rows, window_batches=config.window_batches)
    steps_per_epoch = len(train_stream)
    if steps_per_epoch == 0:
        raise DataError(f"--data {dataset.root}: {len(train_rows)} training rows make no batch of "
                        f"{config.batch_size} on each of {world} processes; lower --batch-size "
                        "or use more data.")
    total_steps = config.steps or config.epochs * steps_per_epoch
    eval_every = config.eval_every or steps_per_epoch

    model = init_model(config, dataset.out_size, float(dataset.labels[train_rows].mean()), device)
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        if device.type == "cuda":  # batch statistics over all ranks' batches (no CPU kernel)
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)
    optimizer, scheduler = make_optimizer(config, model)
    class_weight = None
    if config.class_weight == "balanced":
        counts = np.bincount(dataset.labels[train_rows], minlength=2)
        class_weight = torch.tensor(len(train_rows) / (2.0 * counts), dtype=torch.float32, device=device)
    augs = config.aug_set()

    step, best = 0, {"accuracy": -1.0}
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        step, best = checkpoint["step"], checkpoint["best"]
        if is_main:
            _truncate_log(run / "log.csv", step)

    def state() -> dict:
        return {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "world": world, "step": step, "best": best,
                "arch": config.arch, "out_size": dataset.out_size,
                "gqcnn2_second_pool": config.gqcnn2_second_pool, "config": config.to_dict()}

    log_path = run / "log.csv"
    new_log = not log_path.is_file()
    log_file = open(log_path, "a", newline="") if is_main else None
    log = csv.DictWriter(log_file, LOG_FIELDS) if is_main else None
    if is_main and new_log:
        log.writeheader()
    bar = tqdm(total=total_steps, initial=step, disable=None if is_main else True,
               desc=f"{config.arch} {config.split}", unit="step")
    pin = device.type == "cuda"
    final = None
    try:
        while step < total_steps:
            epoch, skip = divmod(step, steps_per_epoch)
            train_stream.set_epoch(epoch, skip)
            tick = time.perf_counter()
            for depth, z, label in make_loader(train_stream, config.workers, pin):
                depth = depth.to(device, non_blocking=True)
                z = z.to(device, non_blocking=True)
                label = label.to(device, non_blocking=True)
                if augs:
                    depth, z = augment(depth, z, augs, augmentation_rng(config.seed, rank, step),
                                       config.gamma_shape, config.gp_prob, config.gp_grid,
                                       config.gp_sigma)
                image, zn = normalise(depth, z, norm)
                logits = net(image, zn)
                loss = F.cross_entropy(logits, label, weight=class_weight)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                scheduler.step()
                step += 1
                now = time.perf_counter()
                rate = len(label) * world / max(now - tick, 1e-9)
                tick = now
                measured = torch.stack([loss.detach(), (logits.argmax(1) == label).float().mean()])
                if world > 1:  # log the whole step, not rank 0's share (equal shares: the mean)
                    import torch.distributed as dist

                    dist.all_reduce(measured)
                    measured /= world
                loss_value, accuracy = (float(v) for v in measured.cpu())
                if is_main:
                    log.writerow({"step": step, "epoch": epoch, "phase": "train", "loss": loss_value,
                                  "accuracy": accuracy, "lr": scheduler.get_last_lr()[0],
                                  "samples_per_s": round(rate, 1)})
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss_value:.3f}", acc=f"{accuracy:.3f}",
                                    samples_s=f"{rate:.0f}", refresh=False)
                validating = step % eval_every == 0 or step == total_steps
                if validating and is_main:
                    final = validate(model, val_stream, norm, device, config.workers)
                    log.writerow({"step": step, "epoch": epoch, "phase": "val",
                                  **{k: final[k] for k in ("loss", "accuracy", "auc", "ap", "ece")}})
                    if final["predicted_positive_rate"] in (0.0, 1.0) and 0 < final["positive_rate"] < 1:
                        bar.write(f"warning: step {step}: every validation prediction is one class "
                                  "(collapse); see docs/training.md, class imbalance.")
                    if final["accuracy"] > best["accuracy"]:
                        best = {**final, "step": step}
                        _save(run / "best.pt", state())
                    _write_metrics(run, final, best, step)
                if is_main and (validating or step % config.checkpoint_every == 0):
                    log_file.flush()
                    _save(run / "last.pt", state())
                if step >= total_steps:
                    break
                tick = time.perf_counter()  # validation and checkpoints are not data time
    finally:
        bar.close()
        if log_file is not None:
            log_file.close()
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    if final is None:  # resumed a run that had already finished
        final = validate(model, val_stream, norm, device, config.workers) if is_main else {}
        if is_main:
            _write_metrics(run, final, best, step)
    return json.loads((run / "metrics.json").read_text()) if is_main else {}


def _write_metrics(run: Path, final: dict, best: dict, step: int) -> None:
    metrics = {"step": step, "final": final, "best": best}
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
