"""GQ-CNN 2.0 evaluated fully convolutionally equals the crop network where padding allows."""

import pytest
import torch

from plan.fully_conv import gqcnn2_depths_logits, gqcnn2_grid_logits, gqcnn2_tower_map
from train.models import GQCNN2
from train_fixtures import one_torch_thread

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture
def network():
    torch.manual_seed(0)
    return GQCNN2(32).eval()


def test_fc3_as_a_convolution_on_one_crop_is_the_crop_network(network):
    generator = torch.Generator().manual_seed(1)
    crops, z = torch.randn(4, 1, 32, 32, generator=generator), torch.randn(4, 1, generator=generator)
    with torch.no_grad():
        expected = network(crops, z)
        grid = gqcnn2_grid_logits(network, gqcnn2_tower_map(network, crops), z, 32)
    assert grid.shape == (4, 2, 1, 1)
    assert torch.allclose(grid[:, :, 0, 0], expected, atol=1e-4)


def test_the_tower_slid_over_a_region_has_each_crops_interior_features(network):
    """At a crop cut from the region at an even offset, the features whose receptive field lies
    inside the crop (positions 5 to 10 of 16) are the crop's; the border ring, where the crop
    network saw zero padding and the region sees pixels, is not."""
    generator = torch.Generator().manual_seed(2)
    region = torch.randn(1, 1, 80, 72, generator=generator)
    with torch.no_grad():
        features = gqcnn2_tower_map(network, region)
        for row, col in ((0, 0), (20, 14), (48, 40)):
            crop = gqcnn2_tower_map(network, region[:, :, row:row + 32, col:col + 32])
            window = features[:, :, row // 2:row // 2 + 16, col // 2:col // 2 + 16]
            assert torch.allclose(window[:, :, 5:11, 5:11], crop[:, :, 5:11, 5:11], atol=1e-4)
            if row and col:  # a crop inside the region: its padding differs from the context
                assert (window[:, :, 0, :] - crop[:, :, 0, :]).abs().max() > 1e-3


def test_one_crop_at_many_depths_is_the_crop_network_at_each(network):
    generator = torch.Generator().manual_seed(3)
    crops, z = torch.randn(3, 1, 32, 32, generator=generator), torch.randn(3, 5, generator=generator)
    with torch.no_grad():
        shared = gqcnn2_depths_logits(network, crops, z)
        for d in range(5):
            assert torch.allclose(shared[:, d], network(crops, z[:, d:d + 1]), atol=1e-4)
