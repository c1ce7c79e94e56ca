"""Every configurable value of `train fit`, with its reference default (docs/references.md).

One dataclass, read top to bottom like nanoGPT's header. A YAML file given with `--config`
overrides any subset of keys; command-line flags override the file. The resolved config is
written into the run folder as config.json and read back by `--resume` and `train eval`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from datagen.config import (ConfigError, Rule, above, at_least, check_rules, integer_at_least,
                            load_yaml_config, merge_config, one_of, refused)
from train.models import NETWORKS
from train.recipes import INITS, RECIPES
from train.precision import PRECISIONS

SPLITS = ("image", "view", "pose", "object", "datapoint")
ARCHS = tuple(NETWORKS)  # train/models.py
AUGMENTATIONS = ("sym", "mult", "multz", "gp")  # normalize is always on
OPTIMIZERS = ("adam", "sgd")
DEVICES = ("auto", "cpu", "cuda")
TARGETS = ("label", "soft")
REFERENCE_LR = {"adam": 1e-4, "sgd": 0.01}  # seed paper (Adam); Dex-Net's GQ-CNN 2.0 (SGD)


@dataclass
class TrainConfig:
    # data
    data: str = ""  # dataset folder: graspforge shards or a Dex-Net 2.0 tensors/ folder
    out: str = ""  # run folder
    # image: Dex-Net's image-wise split, random over datapoints (datapoint is an alias);
    # view | pose | object: by image_id (every crop of one rendered image), pose_id, object_id
    split: str = "image"
    # shares of ids (or rows, for image) on the validation and test sides; training gets the rest
    val_fraction: float = 0.1  # picks the best checkpoint and fits eval's temperature
    test_fraction: float = 0.1  # scored by `train eval` only; 0: no test side (a two-way split)
    train_fraction: float = 0.0  # older key: > 0 gives validation 1 - it - test_fraction (then 0)
    # > 0: keep this many of the training side's ids (objects for --split object), drawn with the
    # seed, nested across sizes; validation and test unchanged (learning curves over data size)
    max_train_ids: int = 0
    # model
    arch: str = "improved"  # gqcnn2 (Dex-Net 2.0) | improved (seed paper)
    # network options (train/models.py NETWORKS: which network reads each)
    gqcnn2_second_pool: bool = False  # gqcnn2 only: the later config's pool after conv2_2
    # augmentation, applied to raw metres before normalisation
    aug: str = "all"  # none | all | comma list of sym,mult,multz,gp
    gamma_shape: float = 1000.0  # multiplicative Gamma(shape, 1/shape): mean 1, std 0.0316
    gp_prob: float = 0.5  # share of images that get GP noise
    gp_grid: int = 8  # GP noise is drawn on a gp_grid x gp_grid grid, upsampled bicubically
    gp_sigma: float = 0.005  # metres, std of the GP noise grid values
    # optimisation
    recipe: str = "default"  # default (these values) | dexnet2 (gqcnn's, train/recipes.py)
    epochs: int = 5  # Dex-Net 2.0 trained 5 epochs; ignored when steps > 0
    steps: int = 0  # total optimizer steps; 0: run `epochs` epochs
    batch_size: int = 128  # per process (per rank under torchrun)
    optimizer: str = "adam"  # adam (seed paper) | sgd (Dex-Net, momentum below)
    lr: float = 0.0  # 0: the optimizer's reference rate, adam 1e-4 / sgd 0.01
    lr_decay: float = 0.95  # multiplied into the lr every lr_decay_steps steps
    lr_decay_steps: int = 50000
    lr_decay_epochs: float = 0.0  # > 0: decay every this many epochs instead (dexnet2: 0.66)
    init: str = "default"  # default (torch's) | he (truncated normal, std sqrt(2 / fan_in))
    weight_decay: float = 1e-5  # L2 penalty added to the gradient (both optimizers)
    momentum: float = 0.9  # sgd only
    class_weight: str = "none"  # none | balanced: weight classes by n / (2 n_class) in the loss
    # what the loss fits: label (Dex-Net: robust quality above the dataset's threshold, 0 or 1)
    # | soft (1 - 2^(-q / threshold), train.data.soft_labels: 0.5 at the threshold, rising with
    # the margin above it); accuracy, validation and `train eval` score the 0/1 label either way
    target: str = "label"
    # > 0: add this weight times a pairwise ranking loss between rows of one rendered image
    # (softplus of the negative log-odds gap of every positive-negative pair; RankNet), which
    # trains the order among one image's candidates that a planner uses; training batches are
    # then dealt in runs of up to group_rows rows of one image (train.loader)
    rank_weight: float = 0.0
    group_rows: int = 8
    seed: int = 0  # split, weight init, data order and augmentation draws
    # machinery
    workers: int = 2  # loader processes (0: read in the training process)
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    log_every: int = 10  # steps per log.csv train row (their mean loss and accuracy); one sync each
    eval_every: int = 0  # steps between validations; 0: at the end of every epoch
    checkpoint_every: int = 500  # steps between last.pt saves (also at every validation)
    block_rows: int = 256  # rows read contiguously from one shard; the unit of shuffling
    window_batches: int = 32  # batches drawn from one in-memory window of shuffled blocks
    # precision of the forward pass (train/precision.py): fp32 | bf16 (autocast; float32 master
    # weights, gradients and loss) | auto (bf16 where the CPU or GPU runs it natively);
    # config.json records the resolved fp32 or bf16
    precision: str = "fp32"
    compile: bool = False  # torch.compile the network (docs/performance.md: where it helps)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def aug_set(self) -> frozenset[str]:
        """The switched-on augmentations named by `aug`."""
        return augmentations(self.aug)

    def resolved_lr(self) -> float:
        return self.lr if self.lr > 0 else REFERENCE_LR[self.optimizer]


def augmentations(aug: str) -> frozenset[str]:
    """The augmentations the `aug` value names (none | all | a comma list)."""
    if aug == "none":
        return frozenset()
    if aug == "all":
        return frozenset(AUGMENTATIONS)
    return frozenset(a.strip() for a in aug.split(",") if a.strip())


def _names_augmentations(aug: str) -> bool:
    names = augmentations(aug)
    return aug in ("none", "all") or (bool(names) and names <= set(AUGMENTATIONS))


# The flag of `train fit` that sets each key, named beside it in errors.
FLAGS = {key: "--" + key.replace("_", "-") for key in (
    "data", "out", "split", "val_fraction", "test_fraction", "recipe", "arch", "aug", "epochs",
    "steps", "seed", "batch_size", "lr", "optimizer", "workers", "device", "precision",
    "compile", "max_train_ids", "target", "rank_weight")}

# Every range and enum of a train config, by key (datagen.config's grammar and rule makers).
RULES: dict[str, Rule] = {
    "split": one_of(SPLITS),
    "arch": one_of(ARCHS),
    "optimizer": one_of(OPTIMIZERS),
    "device": one_of(DEVICES),
    "class_weight": one_of(("none", "balanced")),
    "target": one_of(TARGETS),
    "precision": one_of(PRECISIONS),
    "aug": (_names_augmentations, f"none, all, or a comma list of {','.join(AUGMENTATIONS)}"),
    "recipe": one_of(RECIPES),
    "init": one_of(INITS),
    "train_fraction": (lambda v: v < 1.0, "a number in (0, 1), or 0 (unused)"),
    "seed": integer_at_least(0),
    "lr_decay_epochs": at_least(0),
    "lr": at_least(0),  # 0: the optimizer's reference rate
    "lr_decay": (lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "weight_decay": at_least(0),
    "momentum": (lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "gamma_shape": above(0),
    "gp_prob": (lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "gp_sigma": at_least(0),
    "rank_weight": at_least(0),
    **{key: integer_at_least(1) for key in ("batch_size", "lr_decay_steps", "block_rows",
                                             "window_batches", "checkpoint_every", "log_every",
                                             "gp_grid", "group_rows")},
    **{key: integer_at_least(0) for key in ("epochs", "steps", "workers", "eval_every",
                                             "max_train_ids")},
}


def validate(config: TrainConfig) -> TrainConfig:
    """Raise ConfigError naming the key, its flag, its value and what to give (datagen.config's
    grammar) for anything out of range; return config with its fractions resolved."""
    check_rules(config, RULES, FLAGS)
    config = _resolve_fractions(config)
    if config.steps == 0 and config.epochs == 0:
        raise refused([("epochs", 0), ("steps", 0)], "that trains nothing; give one of them above 0",
                      FLAGS)
    return config


def _resolve_fractions(config: TrainConfig) -> TrainConfig:
    """`config` with its val_fraction and test_fraction checked; an older config's
    train_fraction (> 0) is turned into the val_fraction it and the test side leave (and reset
    to 0). ConfigError naming the keys when a side would be empty or the shares exceed 1."""
    test, val = config.test_fraction, config.val_fraction
    if config.train_fraction > 0:
        val = round(1.0 - config.train_fraction - test, 10)
        if val <= 0:
            raise refused([("train_fraction", config.train_fraction), ("test_fraction", test)],
                          "they leave no validation side; drop train_fraction and give "
                          "--val-fraction and --test-fraction", FLAGS)
    if not 0.0 <= test < 1.0 or not 0.0 < val < 1.0 or val + test >= 1.0:
        raise refused([("val_fraction", val), ("test_fraction", test)],
                      "give shares with val_fraction above 0, test_fraction at least 0 and "
                      "their sum below 1", FLAGS)
    return dataclasses.replace(config, val_fraction=val, test_fraction=test, train_fraction=0.0)


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Defaults, then the YAML file at `path` (if any), then `overrides` (flat dict of keys).
    A `recipe` (in either) replaces the defaults it names before the file and flags apply."""
    config = load_yaml_config(TrainConfig(), path, overrides, FLAGS)
    if RECIPES.get(config.recipe):
        base = dataclasses.replace(TrainConfig(), recipe=config.recipe, **RECIPES[config.recipe])
        config = load_yaml_config(base, path, overrides, FLAGS)
    return validate(config)


def read_run_config(run: str | Path) -> TrainConfig:
    """The TrainConfig written into a run folder by `train fit`."""
    path = Path(run) / "config.json"
    try:
        values = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: not found; give a run folder written by `train fit`.") from None
    except json.JSONDecodeError:
        raise ConfigError(f"{path}: not valid JSON; the run folder is damaged.") from None
    if isinstance(values, dict):
        values = _older_run_config(values, Path(run))
    try:
        config = merge_config(TrainConfig(), values, flags=FLAGS)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return validate(config)


def _older_run_config(values: dict[str, Any], run: Path) -> dict[str, Any]:
    """config.json values of a run written by an older graspforge, read as it was meant: a
    train_fraction without val_fraction was a two-way split (validation 1 - train_fraction, no
    test side), and a relative data path, which named the folder from wherever `train fit` ran,
    is looked up from the current directory, then from the run folder and each folder above it.
    New runs store val_fraction and an absolute data path, which pass unchanged."""
    values = dict(values)
    if "val_fraction" not in values and "train_fraction" in values:
        values.update(val_fraction=round(1.0 - values["train_fraction"], 10), test_fraction=0.0,
                      train_fraction=0.0)
    data = values.get("data")
    if isinstance(data, str) and data and not Path(data).is_absolute() and not Path(data).exists():
        for folder in (run.resolve(), *run.resolve().parents):
            if (folder / data).exists():
                values["data"] = str(folder / data)
                break
    return values
