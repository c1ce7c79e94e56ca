"""Checkpoints of a run (last.pt, best.pt) and the device a run trains or evaluates on.

A checkpoint is one `torch.save`d dict, written through datagen/atomic.py, so a checkpoint that
exists is whole even when the run is killed while saving. last.pt is the full training state
for `--resume`: weights, optimizer and scheduler state, the step, the best validation so far,
and what is needed to rebuild the network (arch, out_size, the network's options of
train/models.py NETWORKS by their config keys, e.g. gqcnn2_second_pool; config). best.pt
is lean (`model_checkpoint`): weights, the network's build keys, the normalisation and the
config, without the optimizer (Adam's two moments per weight are twice the weights, so best.pt
is about a third of last.pt). `load_network` rebuilds the network from either kind, and from
the full best.pt of older runs.
"""

from __future__ import annotations

from pathlib import Path

import torch

from datagen.atomic import atomic_write
from datagen.config import ConfigError
from datagen.shards import DatasetError


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device for `--device` auto | cpu | cuda; under torchrun, this rank's GPU."""
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is visible; use --device cpu or auto.")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def save_checkpoint(path: Path, state: dict) -> None:
    with atomic_write(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    """The checkpoint at `path`, on the CPU; DatasetError saying what to do if missing or damaged."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing; the run has no checkpoint yet, start it without --resume.") from None
    except Exception:
        raise DatasetError(f"{path}: not a readable checkpoint; the run folder is damaged.") from None


LEAN_FORMAT = "graspforge-model-1"  # best.pt's "format"; full checkpoints have none


def model_checkpoint(model: torch.nn.Module, arch: str, out_size: int, options: dict,
                     norm: dict, config: dict, step: int, best: dict) -> dict:
    """The lean checkpoint of `model`: what inference needs and nothing to resume with.
    options : the network's options by key (train.models.network_options)."""
    return {"format": LEAN_FORMAT, "model": model.state_dict(), "arch": arch,
            "out_size": out_size, **options, "norm": dict(norm), "config": config, "step": step,
            "best": best}


def load_network(path: Path, device: torch.device | None = None) -> tuple[torch.nn.Module, dict]:
    """(network in eval mode on `device`, channels_last; the checkpoint dict) from a lean or full
    checkpoint at `path`; DatasetError saying what to do if it is missing or damaged."""
    from train.models import build_model, network_options

    checkpoint = load_checkpoint(path)
    try:
        arch = checkpoint["arch"]
        network = build_model(arch, checkpoint["out_size"], **network_options(arch, checkpoint))
        network.load_state_dict(checkpoint["model"])
    except (KeyError, TypeError, ValueError, RuntimeError):
        raise DatasetError(f"{path}: not a graspforge network checkpoint (its weights or build "
                           "keys do not fit); give a run folder written by `train fit`.") from None
    network.to(device or torch.device("cpu"), memory_format=torch.channels_last)
    return network.eval(), checkpoint
