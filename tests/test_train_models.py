"""The networks: layer structure, sizes, parameter/FLOP counts by hand, and that they learn."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from train.normalisation import network_inputs
from train.models import GQCNN2, ChannelLRN, ImprovedGQCNN, build_model, describe
from train_fixtures import make_rows, one_torch_thread

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.mark.parametrize("arch", ["gqcnn2", "improved"])
@pytest.mark.parametrize("size", [32, 64, 96])
def test_any_square_size(arch, size):
    model = build_model(arch, size).eval()
    with torch.no_grad():
        out = model(torch.randn(2, 1, size, size), torch.randn(2, 1))
    assert out.shape == (2, 2)


def test_gqcnn2_counts_by_hand():
    d = describe(GQCNN2(32), 32)
    convs = (64 * 49 + 64) + (64 * 64 * 25 + 64) + 2 * (64 * 64 * 9 + 64)
    fcs = (16 * 16 * 64 * 1024 + 1024) + (1 * 16 + 16) + (1040 * 1024 + 1024) + (1024 * 2 + 2)
    assert d["params"] == convs + fcs
    flops = 2 * (32 * 32 * 64 * 49 + 32 * 32 * 64 * 64 * 25 + 2 * 16 * 16 * 64 * 64 * 9
                 + 16384 * 1024 + 16 + 1040 * 1024 + 1024 * 2)
    assert d["flops"] == flops
    assert [r[1] for r in d["layers"]][:4] == [(64, 32, 32), (64, 32, 32), (64, 16, 16), (64, 16, 16)]


def test_gqcnn2_layers_as_the_paper():
    model = GQCNN2(32)
    kinds = [type(m) for m in model.image_tower]
    assert kinds.count(ChannelLRN) == 2 and kinds.count(nn.MaxPool2d) == 1
    lrn = next(m for m in model.image_tower if isinstance(m, ChannelLRN))
    assert (lrn.size, lrn.alpha / lrn.size, lrn.beta, lrn.k) == (5, pytest.approx(2e-5), 0.75, 1.0)
    two_pool = GQCNN2(32, second_pool=True)
    assert [type(m) for m in two_pool.image_tower].count(nn.MaxPool2d) == 2
    assert two_pool.fc3.in_features == 8 * 8 * 64 and model.fc3.in_features == 16 * 16 * 64


def test_network_options_live_beside_the_networks_and_old_checkpoints_load(tmp_path):
    """NETWORKS names each option by its TrainConfig key, with the constructor's default; a
    checkpoint stores the option under that key, and one written before it existed loads with
    the default it was trained with."""
    import dataclasses
    import inspect

    from train.checkpoint import load_network, model_checkpoint, save_checkpoint
    from train.config import TrainConfig
    from train.models import NETWORKS, network_options

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for network in NETWORKS.values():
        arguments = inspect.signature(network.module).parameters
        for key, argument in network.options.items():
            assert defaults[key] == arguments[argument].default
    config = dataclasses.replace(TrainConfig(), arch="gqcnn2", gqcnn2_second_pool=True)
    assert network_options("gqcnn2", config.to_dict()) == {"gqcnn2_second_pool": True}
    assert network_options("improved", config.to_dict()) == {}
    with pytest.raises(ValueError, match="gqcnn2_second_pool: not an option of improved"):
        build_model("improved", 32, gqcnn2_second_pool=True)
    two_pool = build_model("gqcnn2", 16, gqcnn2_second_pool=True)
    lean = model_checkpoint(two_pool, "gqcnn2", 16, {"gqcnn2_second_pool": True}, {}, {}, 1, {})
    save_checkpoint(tmp_path / "lean.pt", lean)
    network, checkpoint = load_network(tmp_path / "lean.pt")
    assert checkpoint["gqcnn2_second_pool"] is True and network.fc3.in_features == 64 * 4 * 4
    older = {"model": build_model("gqcnn2", 16).state_dict(), "arch": "gqcnn2", "out_size": 16}
    save_checkpoint(tmp_path / "older.pt", older)  # no option keys: the one pool of that time
    assert load_network(tmp_path / "older.pt")[0].fc3.in_features == 64 * 8 * 8


def test_improved_structure():
    model = ImprovedGQCNN(32)
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d)]
    norms = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(convs) == 7 and len(norms) == 7  # BatchNorm after every convolution
    assert not any(isinstance(m, (nn.LocalResponseNorm, ChannelLRN)) for m in model.modules())
    # the merge is a convolution over image features and the z map (8x8 after two pools)
    merge = model.merged_tower[0]
    assert isinstance(merge, nn.Conv2d) and merge.in_channels == 192 + ImprovedGQCNN.Z_CHANNELS
    assert [type(m) for m in model.image_tower][-1] is nn.MaxPool2d
    assert sum(isinstance(m, nn.Conv2d) for m in model.merged_tower) == 3  # merge + two more
    d = describe(model, 32)
    assert d["params"] > describe(GQCNN2(32), 32)["params"]  # more filters, more weights
    model.eval()
    image = torch.randn(4, 1, 32, 32)
    with torch.no_grad():  # z reaches the output through the merge
        assert not torch.allclose(model(image, torch.zeros(4, 1)), model(image, torch.ones(4, 1)))


@pytest.mark.parametrize("arch", ["gqcnn2", "improved"])
def test_overfits_a_tiny_imbalanced_dataset(arch):
    rows = make_rows(n_objects=2, poses_per_object=2, images_per_pose=2, grasps_per_image=8,
                     size=16, positive_rate=0.2, seed=1)  # 64 rows, 13 positive
    depth, z = torch.from_numpy(rows["depth_ims"]), torch.from_numpy(rows["grasp_depth"])
    labels = torch.from_numpy(rows["label"].astype(np.int64))
    norm = {"pixel_mean": depth.mean().item(), "pixel_std": depth.std().item(),
            "z_mean": z.mean().item(), "z_std": z.std().item()}
    image, zn = network_inputs(depth, z, norm)
    torch.manual_seed(0)
    model = build_model(arch, 16)
    prior = labels.float().mean().item()
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([0.0, math.log(prior / (1 - prior))]))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    for step in range(300):
        batch = torch.randperm(64, generator=g)[:32]
        loss = F.cross_entropy(model(image[batch], zn[batch]), labels[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 10 == 9:
            model.eval()
            with torch.no_grad():
                predicted = model(image, zn).argmax(1)
            model.train()
            if (predicted == labels).float().mean() > 0.95:
                break
    assert (predicted == labels).float().mean() > 0.95
    assert (predicted[labels == 1] == 1).float().mean() > 0.9  # not collapsed to negative


def test_channel_lrn_equals_torch_local_response_norm():
    from train.models import ChannelLRN

    torch.manual_seed(0)
    x = torch.randn(4, 64, 8, 8, dtype=torch.float64) * 3
    reference = torch.nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)(x)
    torch.testing.assert_close(ChannelLRN(64)(x), reference, rtol=1e-12, atol=1e-12)
    # The edge channels see a zero-padded window, as in torch.
    x = torch.randn(2, 7, 3, 3, dtype=torch.float64) * 50
    torch.testing.assert_close(ChannelLRN(7, 5, alpha=0.1, beta=0.5, k=2.0)(x),
                               torch.nn.LocalResponseNorm(5, 0.1, 0.5, 2.0)(x))


@pytest.mark.parametrize("size", [64, 96])
def test_cost_grows_with_the_crop_area(size):
    # every convolution and the first fully connected layer scale with the pixel count; the
    # layers after it (and GQ-CNN 2.0's pose stream) do not: known differences in FLOPs
    area = (size // 32) ** 2
    improved = [describe(build_model("improved", s), s) for s in (32, size)]
    assert improved[1]["flops"] - area * improved[0]["flops"] == -(area - 1) * 2 * 1024 * 2
    assert build_model("improved", size).fc4.in_features == 256 * (size // 4) ** 2
    gqcnn2 = [describe(build_model("gqcnn2", s), s) for s in (32, size)]
    fixed = 2 * (1 * 16 + 1040 * 1024 + 1024 * 2)  # pc1, fc4, fc5
    assert gqcnn2[1]["flops"] - area * gqcnn2[0]["flops"] == -(area - 1) * fixed
    with torch.no_grad():
        out = build_model("improved", size).eval()(torch.randn(3, 1, size, size), torch.randn(3, 1))
    assert out.shape == (3, 2) and torch.isfinite(out).all()


def _random_batchnorm_statistics(model: nn.Module, generator: torch.Generator) -> None:
    """Give every BatchNorm2d running statistics and an affine map far from the identity, so
    that folding them has something to fold."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.num_features, generator=generator) * 0.5)
                m.running_var.copy_(torch.rand(m.num_features, generator=generator) * 2 + 0.1)
                m.weight.copy_(torch.rand(m.num_features, generator=generator) + 0.5)
                m.bias.copy_(torch.randn(m.num_features, generator=generator) * 0.2)


@pytest.mark.parametrize("arch", ["gqcnn2", "improved"])
def test_folded_batchnorm_computes_the_same_function(arch):
    from train.models import fold_batchnorm

    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = build_model(arch, 32)
    _random_batchnorm_statistics(model, generator)
    model.train()  # folding must work from a training-mode network and leave it as it was
    before = {k: v.clone() for k, v in model.state_dict().items()}
    folded = fold_batchnorm(model)
    assert model.training and not folded.training
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, nn.BatchNorm2d) for m in model.modules()) == (0 if arch == "gqcnn2" else 7)
    image, z = torch.randn(16, 1, 32, 32, generator=generator), torch.randn(16, 1, generator=generator)
    model.eval()
    with torch.no_grad():
        expected, got = model(image, z), folded(image, z)
        assert torch.allclose(got, expected, rtol=1e-5, atol=1e-5)
        assert torch.allclose(torch.softmax(got, 1), torch.softmax(expected, 1), atol=1e-5)
    # the original's weights are untouched, so its checkpoint is the one it always was
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
