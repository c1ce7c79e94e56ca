"""Each augmentation does what the seed paper says, and only when switched on."""

import numpy as np
import pytest
import torch

from train.augment import augment
from train.normalisation import network_inputs
from train.config import TrainConfig
from train_fixtures import one_torch_thread

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture
def batch():
    g = torch.Generator().manual_seed(0)
    depth = 0.7 + 0.01 * torch.rand(2000, 16, 16, generator=g)
    z = 0.68 + 0.01 * torch.rand(2000, generator=g)
    return depth, z


def test_aug_flag_parsing():
    assert TrainConfig(aug="none").aug_set() == frozenset()
    assert TrainConfig(aug="all").aug_set() == {"sym", "mult", "multz", "gp"}
    assert TrainConfig(aug="sym,gp").aug_set() == {"sym", "gp"}


def test_none_leaves_data_unchanged(batch):
    depth, z = batch
    out_d, out_z = augment(depth, z, frozenset(), np.random.default_rng(0))
    assert torch.equal(out_d, depth) and torch.equal(out_z, z)


def test_symmetrize_flips_half_and_keeps_z(batch):
    depth, z = batch
    out_d, out_z = augment(depth, z, frozenset({"sym"}), np.random.default_rng(1))
    assert torch.equal(out_z, z)
    candidates = torch.stack([depth, depth.flip(1), depth.flip(2), depth.flip(1).flip(2)])
    match = (candidates == out_d[None]).flatten(2).all(2)  # (4, B): which flip each image got
    assert bool(match.any(0).all())  # every output is one of the four flips of its input
    vertical = (match[1] | match[3]).float().mean().item()
    horizontal = (match[2] | match[3]).float().mean().item()
    assert 0.45 < vertical < 0.55 and 0.45 < horizontal < 0.55


def test_mult_scales_pixels_by_gamma_and_keeps_z(batch):
    depth, z = batch
    out_d, out_z = augment(depth, z, frozenset({"mult"}), np.random.default_rng(2))
    ratio = (out_d / depth).flatten(1)
    assert torch.allclose(ratio, ratio[:, :1], rtol=1e-5)  # one factor per image
    factor = ratio[:, 0].numpy()
    assert factor.mean() == pytest.approx(1.0, abs=0.003)
    assert factor.std() == pytest.approx(1 / np.sqrt(1000), rel=0.08)  # Gamma(1000, 0.001)
    assert torch.equal(out_z, z)


def test_multz_scales_z_by_the_pixels_factor(batch):
    depth, z = batch
    out_d, out_z = augment(depth, z, frozenset({"multz"}), np.random.default_rng(3))
    pixel_factor = out_d[:, 0, 0] / depth[:, 0, 0]
    assert not torch.allclose(pixel_factor, torch.ones_like(pixel_factor))
    assert torch.allclose(out_z / z, pixel_factor, rtol=1e-5)


def test_gp_adds_smooth_noise_of_the_right_scale_to_half(batch):
    depth, z = torch.full((2000, 32, 32), 0.7), batch[1]  # Dex-Net's 32 px: 8x8 grid upsampled 4x
    out_d, out_z = augment(depth, z, frozenset({"gp"}), np.random.default_rng(4))
    noise = (out_d - depth).double()
    touched = noise.abs().flatten(1).amax(1) > 0
    assert 0.45 < touched.float().mean().item() < 0.55 and torch.equal(out_z, z)
    noise = noise[touched]
    # 8x8 grid of N(0, 0.005^2), bicubic to 32x32: the spread stays close to 5 mm
    assert 0.0035 < noise.std().item() < 0.0055
    assert abs(noise.mean().item()) < 2e-4
    # smooth: neighbouring pixels differ far less than independent noise would (sqrt(2) sigma)
    step = (noise[:, 1:, :] - noise[:, :-1, :]).std().item()
    assert step < 0.5 * noise.std().item()


def test_augment_draws_are_reproducible(batch):
    depth, z = batch
    a = augment(depth, z, frozenset({"sym", "mult", "multz", "gp"}), np.random.default_rng(7))
    b = augment(depth, z, frozenset({"sym", "mult", "multz", "gp"}), np.random.default_rng(7))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_network_inputs_are_standardised(batch):
    depth, z = batch
    norm = {"pixel_mean": depth.mean().item(), "pixel_std": depth.std().item(),
            "z_mean": z.mean().item(), "z_std": z.std().item()}
    image, zn = network_inputs(depth, z, norm)
    assert image.shape == (2000, 1, 16, 16) and zn.shape == (2000, 1)
    assert abs(image.mean().item()) < 1e-3 and image.std().item() == pytest.approx(1.0, abs=1e-3)
    assert abs(zn.mean().item()) < 1e-3 and zn.std().item() == pytest.approx(1.0, abs=1e-3)


def test_gp_grid_scales_with_the_crop_size():
    from train.augment import gp_grid_size

    assert [gp_grid_size(s) for s in (32, 64, 96)] == [8, 16, 24]  # one value per 4 x 4 px
    assert gp_grid_size(48, gp_grid=4) == 6 and gp_grid_size(2) == 1
    # at 64 px the noise is exactly a 16 x 16 grid of the run's draws, upsampled bicubically
    n = 6
    depth, z = torch.full((n, 64, 64), 0.7), torch.full((n,), 0.68)
    out, _ = augment(depth, z, frozenset({"gp"}), np.random.default_rng(5))
    rng = np.random.default_rng(5)
    chosen = rng.random(n) < 0.5
    grid = torch.from_numpy(rng.normal(0.0, 0.005, (n, 1, 16, 16)).astype(np.float32))
    expected = torch.nn.functional.interpolate(grid, size=(64, 64), mode="bicubic",
                                               align_corners=False)[:, 0]
    assert 0 < chosen.sum() < n
    torch.testing.assert_close(out - depth, expected * torch.from_numpy(chosen)[:, None, None],
                               atol=1e-6, rtol=0)
