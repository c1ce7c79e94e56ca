"""The grasp-quality networks: GQ-CNN 2.0 (Dex-Net 2.0) and the Improved GQ-CNN (seed paper).

Both take a normalised depth crop (B, 1, S, S) and a normalised grasp depth z (B, 1) and return
2 logits (B, 2) (index 1: robust grasp). Any square size S (32, 64, 96, ...) is set at
construction; the fully connected layer after the image tower scales with it. `NETWORKS` names
every network and its options (as `gqcnn2_second_pool`), read by `build_model`.
docs/architecture.md has the layer tables and `describe()`'s parameter and FLOP counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import nn


class ChannelLRN(nn.Module):
    """Local response normalisation across channels, the same function as
    `nn.LocalResponseNorm(size, alpha, beta, k)`: x / (k + alpha/size * sum of x^2 over the
    `size` neighbouring channels, zero padded)^beta.

    The channel window sum is a 1x1 convolution with a fixed banded matrix, which runs as one
    matrix product; on CPU this is 2.7x to 2.9x faster than torch's pooling-based version
    (benchmarks/bench_train.py), where LRN took some 40% of a GQ-CNN 2.0 training step.
    """

    def __init__(self, channels: int, size: int = 5, alpha: float = 1e-4, beta: float = 0.75,
                 k: float = 1.0):
        super().__init__()
        index = torch.arange(channels)
        band = ((index[:, None] - index[None, :]).abs() <= size // 2).double() * (alpha / size)
        self.register_buffer("band", band.reshape(channels, channels, 1, 1), persistent=False)
        self.size, self.alpha, self.beta, self.k = size, alpha, beta, k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        window = nn.functional.conv2d(x * x, self.band.to(x.dtype))
        return x * torch.pow(window + self.k, -self.beta)


def _lrn(channels: int = 64) -> ChannelLRN:
    # docs/references.md: radius 2, alpha 2e-5, beta 0.75, bias 1; as in torch, alpha is the sum's
    # coefficient times the window size 5
    return ChannelLRN(channels, 5, alpha=1e-4, beta=0.75, k=1.0)


def _conv(c_in: int, c_out: int, k: int, batchnorm: bool) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, k, padding=k // 2, bias=not batchnorm)]
    if batchnorm:
        layers.append(nn.BatchNorm2d(c_out))
    return layers + [nn.ReLU(inplace=True)]


class GQCNN2(nn.Module):
    """Dex-Net 2.0's GQ-CNN, layer by layer as docs/references.md lists it (SAME padding, ReLU):
    conv1_1 7x7x64, conv1_2 5x5x64, LRN, pool 2; conv2_1 3x3x64, conv2_2 3x3x64, LRN
    [, pool 2 with second_pool]; fc3 1024; pose stream pc1 16 on z; fc4 1024 on [fc3, pc1]; fc5 2."""

    def __init__(self, size: int = 32, second_pool: bool = False):
        super().__init__()
        self.image_tower = nn.Sequential(
            *_conv(1, 64, 7, False), *_conv(64, 64, 5, False), _lrn(), nn.MaxPool2d(2),
            *_conv(64, 64, 3, False), *_conv(64, 64, 3, False), _lrn(),
            *([nn.MaxPool2d(2)] if second_pool else []),
        )
        side = size // 2 // (2 if second_pool else 1)
        self.fc3 = nn.Linear(64 * side * side, 1024)
        self.pc1 = nn.Linear(1, 16)
        self.fc4 = nn.Linear(1024 + 16, 1024)
        self.head = nn.Linear(1024, 2)  # fc5

    def forward(self, image: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc3(self.image_tower(image).flatten(1)))
        p = torch.relu(self.pc1(z))
        return self.head(torch.relu(self.fc4(torch.cat([x, p], dim=1))))


class ImprovedGQCNN(nn.Module):
    """The seed paper's GQ-CNN: wider image tower with BatchNorm after every convolution and an
    extra pool after its last convolution; z mapped to a (16, S/4, S/4) map and merged with the
    image features by convolution; two more convolutions after the merge; fc4 1024; fc5 2."""

    Z_CHANNELS = 16

    def __init__(self, size: int = 32):
        super().__init__()
        self.image_tower = nn.Sequential(
            *_conv(1, 96, 7, True), *_conv(96, 96, 5, True), nn.MaxPool2d(2),
            *_conv(96, 192, 3, True), *_conv(192, 192, 3, True), nn.MaxPool2d(2),
        )
        self.side = size // 4
        # z "reshaped to the 2-D shape of the conv layer": a learned affine map of the scalar
        # per position and channel (a constant plane is the special case of equal weights)
        self.z_map = nn.Linear(1, self.Z_CHANNELS * self.side * self.side)
        self.merged_tower = nn.Sequential(
            *_conv(192 + self.Z_CHANNELS, 256, 3, True),  # conv3_1: the merge
            *_conv(256, 256, 3, True), *_conv(256, 256, 3, True),  # conv3_2, conv3_3
        )
        self.fc4 = nn.Linear(256 * self.side * self.side, 1024)
        self.head = nn.Linear(1024, 2)  # fc5

    def forward(self, image: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        x = self.image_tower(image)
        zmap = self.z_map(z).view(-1, self.Z_CHANNELS, self.side, self.side)
        x = self.merged_tower(torch.cat([x, zmap], dim=1))
        return self.head(torch.relu(self.fc4(x.flatten(1))))


@dataclass(frozen=True)
class Network:
    """A network: its module class, built as `module(size, **arguments)`, and its options, each a
    TrainConfig key (train/config.py holds the default) mapped to the constructor argument it
    sets. config.json, last.pt and best.pt store an option under its key."""

    module: type[nn.Module]
    options: dict[str, str]


# Every network `--arch` names, with its options. A new option is a constructor argument here
# and a TrainConfig key; fit, its checkpoints and load_network read it through this table.
NETWORKS: dict[str, Network] = {
    "gqcnn2": Network(GQCNN2, {"gqcnn2_second_pool": "second_pool"}),
    "improved": Network(ImprovedGQCNN, {}),
}


def network_options(arch: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """The options of network `arch` in `values` (a TrainConfig's dict, or a checkpoint), by key.
    An option `values` lacks (a checkpoint written before the option existed) is left out, so
    the network's own default, the one such a checkpoint was trained with, applies."""
    return {key: values[key] for key in NETWORKS[arch].options if key in values}


def build_model(arch: str, size: int, **options: Any) -> nn.Module:
    """The network `arch` (a key of NETWORKS: "gqcnn2" | "improved") for size x size crops,
    with `options` (its keys in NETWORKS, e.g. gqcnn2_second_pool=True)."""
    if size < 4:
        raise ValueError(f"crop size {size}: the networks need at least 4x4 pixels.")
    if arch not in NETWORKS:
        raise ValueError(f"unknown arch {arch!r}; choose {' or '.join(NETWORKS)}.")
    network = NETWORKS[arch]
    unknown = sorted(set(options) - set(network.options))
    if unknown:
        raise ValueError(f"{', '.join(unknown)}: not an option of {arch} (its options: "
                         f"{', '.join(network.options) or 'none'}).")
    return network.module(size, **{network.options[key]: value for key, value in options.items()})


def describe(model: nn.Module, size: int) -> dict:
    """Parameter count and forward FLOPs per sample (2 per multiply-add of every convolution and
    linear layer; normalisation, ReLU and pooling add under 1% and are left out), with a row per
    layer: {"params", "flops", "layers": [(name, output shape, params, flops), ...]}."""
    rows = []

    def hook(module, inputs, output):
        if isinstance(module, nn.Conv2d):
            per_out = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
            flops = 2 * output[0].numel() * per_out
        else:
            flops = 2 * module.in_features * module.out_features
        params = sum(p.numel() for p in module.parameters())
        rows.append((names[module], tuple(output.shape[1:]), params, flops))

    names = {m: n for n, m in model.named_modules()}
    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv2d, nn.Linear))]
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, 1, size, size), torch.zeros(1, 1))
    model.train(was_training)
    for h in handles:
        h.remove()
    return {"params": sum(p.numel() for p in model.parameters()),
            "flops": sum(r[3] for r in rows), "layers": rows}


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of `model` in eval mode with every BatchNorm2d that follows a Conv2d folded into
    that convolution (w' = w * g / sqrt(var + eps), b' = (b - mean) * g / sqrt(var + eps) + beta)
    and replaced by an identity: the same function with one pass less over each feature map.

    The copy is for inference only (its BatchNorm no longer learns statistics); the original
    and its checkpoint are untouched. A network without BatchNorm (GQ-CNN 2.0) comes back as an
    eval-mode copy of itself.
    """
    import copy

    folded = copy.deepcopy(model).eval()
    for parent in folded.modules():
        children = list(parent.named_children())
        for (_, conv), (bn_name, bn) in zip(children, children[1:]):
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            with torch.no_grad():
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                conv.weight.mul_(scale.reshape(-1, 1, 1, 1))
                conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias)
            setattr(parent, bn_name, nn.Identity())
    return folded
