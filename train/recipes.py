"""Training recipes: named sets of TrainConfig values, and the weight initialisations they use.

`default` is TrainConfig's own defaults (the seed paper's Adam recipe). `dexnet2` is gqcnn's
shipped GQ-CNN 2.0 training (docs/references.md#gq-cnn-architecture-and-training): momentum SGD
at batch 64, lr 0.01 x0.95 every 0.66 epoch, L2 5e-4 on every weight and bias, the pool after
conv2_2, and He truncated-normal initialisation. A recipe replaces the defaults only: keys set
in `--config FILE.yaml` or by flags still win over it (train/config.py, `load_config`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

RECIPES: dict[str, dict] = {
    "default": {},
    "dexnet2": {
        "optimizer": "sgd",
        "momentum": 0.9,
        "lr": 0.01,  # gqcnn base_lr
        "weight_decay": 5e-4,  # gqcnn train_l2_regularizer; its tf.nn.l2_loss halves sum(w^2),
        # so the gradient is 5e-4 w, which is what torch's weight_decay adds
        "lr_decay": 0.95,
        "lr_decay_epochs": 0.66,  # gqcnn decay_step_multiplier: a staircase decay per 0.66 epoch
        "batch_size": 64,
        "gqcnn2_second_pool": True,
        "init": "he",
    },
}
INITS = ("default", "he")  # default: torch's own layer initialisation


def he_truncated_normal_(model: nn.Module, generator: torch.Generator | None = None) -> nn.Module:
    """gqcnn's initialisation, in place: every convolution and linear layer's weight and bias
    drawn from a normal of std sqrt(2 / fan_in) truncated at 2 std (TensorFlow's
    truncated_normal), fan_in = in_channels x kernel area (or in_features). BatchNorm keeps
    torch's (1, 0). Returns `model`."""
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Conv2d):
                fan_in = module.in_channels // module.groups * math.prod(module.kernel_size)
            elif isinstance(module, nn.Linear):
                fan_in = module.in_features
            else:
                continue
            std = math.sqrt(2.0 / fan_in)
            for tensor in (module.weight, module.bias):
                if tensor is not None:
                    nn.init.trunc_normal_(tensor, 0.0, std, -2 * std, 2 * std, generator=generator)
    return model


def initialise(model: nn.Module, init: str) -> nn.Module:
    """`model` initialised per the config key `init` ("default" leaves torch's)."""
    return he_truncated_normal_(model) if init == "he" else model
