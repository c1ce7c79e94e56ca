"""GQ-CNN 2.0 evaluated fully convolutionally: its image tower slid over a whole region once.

GQ-CNN 2.0 (train/models.py GQCNN2) takes the grasp depth z only at fc4, after the image tower
and fc3, so everything up to fc3 depends on the crop alone. `gqcnn2_tower_map` runs the image
tower over a whole (normalised, already rotated and resized) region, and `gqcnn2_grid_logits`
applies fc3 as a convolution whose kernel is the crop's feature map (S/2 x S/2 positions, or
S/4 with the second pool), then pc1, fc4 and fc5 as 1x1 convolutions: logits at every grid point,
spaced 2 (4) region pixels apart.

Where it equals the crop network: fc3-as-convolution on a region of exactly one crop is the crop
network (tests/test_plan_fully_conv.py, 1e-4); on a larger region, the tower's features at a crop's
interior positions (those whose receptive field, 2p - 9 to 2p + 10 region pixels for position p,
lies inside the crop: 6 x 6 of the 16 x 16 of a 32 px crop) equal the crop's. The border ring does
not: the crop network was trained with SAME zero padding at every convolution, which the region
replaces with the neighbouring pixels, and fc3 reads all 16 x 16 positions, so the grid logits
are a different (context-seeing) function from the crop network's, not a faster way to compute it.
An exact sharing that holds for any padding: a grasp's crop does not depend on its depth, and
everything before fc4 (99.3% of GQ-CNN 2.0's 290 MFLOP) is z-free, so one crop's other depths
cost pc1 + fc4 + fc5 each (`gqcnn2_depths_logits`).
"""

from __future__ import annotations

import torch
from torch import nn

from train.models import GQCNN2


def gqcnn2_tower_map(network: GQCNN2, region: torch.Tensor) -> torch.Tensor:
    """(B, 64, H/2, W/2) image-tower features (H/4, W/4 with the second pool) of normalised
    regions (B, 1, H, W)."""
    return network.image_tower(region)


def gqcnn2_grid_logits(network: GQCNN2, features: torch.Tensor, z: torch.Tensor,
                       crop_size: int) -> torch.Tensor:
    """Logits (B, 2, h, w) at every grid point of tower features (B, 64, H', W') for one
    normalised depth z (B, 1) per region: fc3 as a convolution with the crop's (crop_size/2)^2
    kernel (h = H' - crop_size/2 + 1), then pc1, fc4 and fc5 as 1x1 convolutions."""
    side = features.shape[1], *_side(network, crop_size)
    fc3 = network.fc3.weight.view(network.fc3.out_features, *side)
    x = torch.relu(nn.functional.conv2d(features, fc3, network.fc3.bias))
    p = torch.relu(network.pc1(z))  # (B, 16)
    w4 = network.fc4.weight
    w_image, w_pose = w4[:, :x.shape[1]], w4[:, x.shape[1]:]
    pose = p @ w_pose.T + network.fc4.bias  # (B, 1024): the same at every grid point
    y = torch.einsum("oc,bchw->bohw", w_image, x) + pose[:, :, None, None]
    y = torch.relu(y)
    return torch.einsum("oc,bchw->bohw", network.head.weight, y) + network.head.bias[None, :, None, None]


def gqcnn2_depths_logits(network: GQCNN2, image: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Logits (B, D, 2) of crops (B, 1, S, S) each at D normalised depths z (B, D): the image
    tower and fc3 run once per crop, pc1, fc4 and fc5 once per depth."""
    x = torch.relu(network.fc3(network.image_tower(image).flatten(1)))  # (B, 1024)
    p = torch.relu(network.pc1(z[..., None]))  # (B, D, 16)
    x = x[:, None, :].expand(-1, z.shape[1], -1)
    return network.head(torch.relu(network.fc4(torch.cat([x, p], dim=2))))


def _side(network: GQCNN2, crop_size: int) -> tuple[int, int]:
    pools = sum(isinstance(m, nn.MaxPool2d) for m in network.image_tower)
    side = crop_size // 2 ** pools
    return side, side
