"""The planner's inference paths: each computes the network's probabilities, and a missing
package falls back to eager with a note."""

import importlib.util

import numpy as np
import pytest
import torch
from torch import nn

from plan.inference import EXTRAS, INFERENCE_PATHS, PACKAGES, bf16_supported, inference_network
from train.models import build_model
from train_fixtures import one_torch_thread

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)

# float32 paths compute the same function to rounding; bfloat16 keeps 8 bits of each product
TOLERANCE = {"bf16": 2e-2, "openvino_bf16": 2e-2}


def _network(arch):
    torch.manual_seed(0)
    network = build_model(arch, 32).eval()
    with torch.no_grad():
        for m in network.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_var.uniform_(0.5, 2.0)
                m.running_mean.normal_(0, 0.3)
    return network


def _skip_reason(path):
    if path in PACKAGES and importlib.util.find_spec(PACKAGES[path]) is None:
        return f"{PACKAGES[path]} is not installed (optional: graspforge[{EXTRAS[PACKAGES[path]]}])"
    if path in ("bf16", "openvino_bf16") and not bf16_supported():
        return "this CPU has no native bfloat16"
    if path == "compile":
        return "torch.compile takes minutes on a 2-core machine; benchmarks/bench_inference.py runs it"
    return None


@pytest.mark.parametrize("arch", ["gqcnn2", "improved"])
@pytest.mark.parametrize("path", INFERENCE_PATHS)
def test_every_inference_path_computes_the_networks_probabilities(arch, path):
    if _skip_reason(path):
        pytest.skip(_skip_reason(path))
    network = _network(arch)
    generator = torch.Generator().manual_seed(1)
    image, z = torch.randn(5, 1, 32, 32, generator=generator), torch.randn(5, 1, generator=generator)
    built = inference_network(network, path, 32)
    assert built.path == path and built.note is None
    with torch.no_grad():
        expected = torch.softmax(network(image, z), 1)[:, 1].numpy()
        got = torch.softmax(built.forward(image, z), 1)[:, 1].numpy()
        # a batch size the export never saw
        single = torch.softmax(built.forward(image[:1], z[:1]), 1)[:, 1].numpy()
    assert np.allclose(got, expected, atol=TOLERANCE.get(path, 1e-5))
    assert np.allclose(single, expected[:1], atol=TOLERANCE.get(path, 1e-5))


@pytest.mark.parametrize("path", sorted(PACKAGES))
def test_a_missing_package_runs_eager_with_a_note(path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == PACKAGES[path] else real(name, *a))
    network = _network("gqcnn2")
    built = inference_network(network, path, 32)
    assert built.path == "eager" and built.asked == path
    assert f"pip install '{PACKAGES[path]}'" in built.note
    image, z = torch.randn(3, 1, 32, 32), torch.randn(3, 1)
    with torch.no_grad():
        assert torch.allclose(built.forward(image, z), network(image, z), atol=1e-5)


@pytest.mark.parametrize("bf16", [True, False])
def test_auto_falls_back_in_order_with_a_note(bf16, monkeypatch):
    """openvino where installed; without it PyTorch bf16 on a bfloat16 CPU, else eager (with
    onnxruntime also missing), with a note naming the extra."""
    import plan.inference

    monkeypatch.setattr(plan.inference, "bf16_supported", lambda: bf16)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in (
        "openvino", "onnxruntime") else real(name, *a))
    network = _network("gqcnn2")
    built = inference_network(network, "auto", 32)
    assert built.asked == "auto" and built.path == ("bf16" if bf16 else "eager")
    assert "graspforge[fast]" in built.note


def test_an_unknown_path_is_refused():
    with pytest.raises(ValueError, match="choose one of"):
        inference_network(_network("gqcnn2"), "tensorrt", 32)
