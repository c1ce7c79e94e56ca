"""Training-time augmentations of a batch (seed paper, "Data augmentation").

All act on raw metres, on whole batches in torch (on the training device), before
`train.normalisation.network_inputs`. Their random draws come from the numpy Generator passed
in; `train fit` rebuilds it for every step from (seed, rank, step) (`train.fit.augmentation_rng`),
so no generator state is checkpointed and a resumed run draws the same values.
  sym   : flip each image vertically (p 0.5) and horizontally (p 0.5); z unchanged
  mult  : multiply all pixels of an image by g ~ Gamma(shape k, scale 1/k), k = 1000
  multz : also multiply z by the same g, so the scene and the grasp move together (turns mult on)
  gp    : with p 0.5 add a k x k grid of N(0, sigma^2) values (k = 8 at 32 px, sigma = 0.005 m)
          upsampled bicubically to the image size: smooth, correlated depth noise. The grid
          scales with the crop (`gp_grid_size`: 16 at 64 px, 24 at 96 px), one grid value per
          4 x 4 pixels as in gqcnn, whose grid is the image size over a rescale factor of 4
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def augment(depth: torch.Tensor, z: torch.Tensor, augs: frozenset[str], rng: np.random.Generator,
            gamma_shape: float = 1000.0, gp_prob: float = 0.5, gp_grid: int = 8,
            gp_sigma: float = 0.005) -> tuple[torch.Tensor, torch.Tensor]:
    """Augmented copies of depth (B, S, S) metres and z (B,) metres; inputs are not modified."""
    n, size = depth.shape[0], depth.shape[-1]

    def on_device(values: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(values.astype(np.float32)).to(depth.device, non_blocking=True)

    if "sym" in augs:
        flips = on_device(rng.random((2, n)) < 0.5).bool()
        depth = torch.where(flips[0, :, None, None], depth.flip(1), depth)
        depth = torch.where(flips[1, :, None, None], depth.flip(2), depth)
    if "mult" in augs or "multz" in augs:
        factor = on_device(rng.gamma(gamma_shape, 1.0 / gamma_shape, n))
        depth = depth * factor[:, None, None]
        if "multz" in augs:
            z = z * factor
    if "gp" in augs:
        chosen = on_device(rng.random(n) < gp_prob)
        cells = gp_grid_size(size, gp_grid)
        grid = on_device(rng.normal(0.0, gp_sigma, (n, 1, cells, cells)))
        noise = F.interpolate(grid, size=(size, size), mode="bicubic", align_corners=False)
        depth = depth + noise[:, 0] * chosen[:, None, None]
    return depth, z



def gp_grid_size(size: int, gp_grid: int = 8) -> int:
    """The GP noise grid of a size x size crop: `gp_grid` (the grid of Dex-Net's 32 px crop)
    scaled with the crop, so the noise keeps its correlation length in pixels: 8 at 32 px,
    16 at 64, 24 at 96 (at least 1)."""
    return max(1, round(gp_grid * size / 32))
