"""CPU (and CUDA) inference paths for a trained GQ-CNN: the same network, run faster.

`inference_network(network, path)` returns a function (image (B, 1, S, S), z (B, 1)) -> logits
(B, 2) float32 for one of INFERENCE_PATHS, always on the network with BatchNorm folded into its
convolutions (train.models.fold_batchnorm):

- eager: PyTorch as trained, contiguous (NCHW) tensors, float32.
- channels_last: the same with NHWC tensors (oneDNN's preferred layout on CPU).
- bf16: channels_last under `torch.autocast(bfloat16)`; fast on CPUs with AVX-512 BF16 or AMX,
  emulated (slow) elsewhere. Probabilities move by about 1e-3 (bfloat16 keeps 8 bits).
- compile: `torch.compile` of the channels_last network (the first batch of each size compiles).
- onnxruntime: the network exported to ONNX, run by ONNX Runtime (pip install onnxruntime;
  the `onnx` extra).
- openvino: the network converted by OpenVINO, float32 (pip install openvino; the `fast` extra).
- openvino_bf16: the same with OpenVINO's bfloat16 precision hint (its default on AMX CPUs).
- auto: the fastest of these this machine has (`best_path`; the `fast` policy's default).

A path whose package is missing, or bf16 on a CPU without bfloat16 support, falls back to eager
with a note (`InferencePath.note`) that says what to install; nothing fails for want of it.
benchmarks/bench_inference.py measures them side by side (docs/performance.md).
"""

from __future__ import annotations

import importlib.util
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from train.models import fold_batchnorm

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
INFERENCE_PATHS = ("eager", "channels_last", "bf16", "compile", "onnxruntime", "openvino",
                   "openvino_bf16")
# what a config may name: a path, or "auto", the fastest path this machine has (`best_path`)
INFERENCE_CHOICES = INFERENCE_PATHS + ("auto",)
# path -> the pip package it needs; package -> graspforge's extra that installs it
PACKAGES = {"onnxruntime": "onnxruntime", "openvino": "openvino", "openvino_bf16": "openvino"}
EXTRAS = {"onnxruntime": "onnx", "openvino": "fast"}


@dataclass
class InferencePath:
    """What runs: `forward` (image, z) -> logits float32, the path asked for, the path that runs
    (eager when the asked one cannot) and a note saying why, or None."""

    forward: Forward
    asked: str
    path: str
    note: str | None = None


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 kernels natively (AVX-512 BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def best_path(device: torch.device) -> tuple[str, str | None]:
    """The path "auto" runs, and a note where it is not the fastest measured
    (docs/performance.md, "Grasp planning"): OpenVINO (bfloat16 on a CPU with native bfloat16,
    else float32) where it is installed, else PyTorch bf16 on such a CPU, else ONNX Runtime
    where installed, else eager; on a GPU, eager (cuDNN)."""
    if device.type != "cpu":
        return "eager", None
    has = {name: importlib.util.find_spec(name) is not None for name in ("openvino", "onnxruntime")}
    if has["openvino"]:
        return ("openvino_bf16" if bf16_supported() else "openvino"), None
    missing = ("inference auto: openvino is not installed, so the network runs in PyTorch "
               "({}); pip install 'graspforge[fast]' for OpenVINO, the fastest measured.")
    if bf16_supported():
        return "bf16", missing.format("bfloat16")
    if has["onnxruntime"]:
        return "onnxruntime", missing.replace("PyTorch ({})", "ONNX Runtime")
    return "eager", missing.format("eager")


def inference_network(network: torch.nn.Module, path: str = "eager",
                      size: int | None = None) -> InferencePath:
    """The network's forward pass by `path` (one of INFERENCE_PATHS), BatchNorm folded; size:
    the crop size S (needed by the onnxruntime and openvino exports; default 32)."""
    if path not in INFERENCE_CHOICES:
        raise ValueError(f"inference path {path!r}: choose one of {', '.join(INFERENCE_CHOICES)}.")
    if path == "auto":
        chosen, note = best_path(next(network.parameters()).device)
        built = inference_network(network, chosen, size)
        return InferencePath(built.forward, "auto", built.path, note or built.note)
    folded = fold_batchnorm(network)
    device = next(folded.parameters()).device
    note = None
    if path in PACKAGES and importlib.util.find_spec(PACKAGES[path]) is None:
        note = (f"inference {path}: the {PACKAGES[path]} package is not installed, so the network "
                f"runs in PyTorch (eager); pip install '{PACKAGES[path]}' (or "
                f"graspforge[{EXTRAS[PACKAGES[path]]}]).")
    elif path in PACKAGES and device.type != "cpu":
        note = f"inference {path}: CPU only, so the network runs in PyTorch (eager) on {device}."
    elif path in ("bf16", "openvino_bf16") and device.type == "cpu" and not bf16_supported():
        note = ("inference bf16: this CPU has no native bfloat16 (AVX-512 BF16 or AMX), where it "
                "is slower than float32, so the network runs in float32 (eager).")
    if note is not None:
        return InferencePath(_eager(folded.to(memory_format=torch.contiguous_format)), path,
                             "eager", note)
    builders = {"eager": lambda: _eager(folded.to(memory_format=torch.contiguous_format)),
                "channels_last": lambda: _channels_last(folded),
                "bf16": lambda: _bf16(folded, device),
                "compile": lambda: _compiled(folded),
                "onnxruntime": lambda: _onnxruntime(folded, size or 32),
                "openvino": lambda: _openvino(folded, size or 32),
                "openvino_bf16": lambda: _openvino(folded, size or 32, "bf16")}
    return InferencePath(builders[path](), path, path)


def _eager(network: torch.nn.Module) -> Forward:
    def forward(image, z):
        return network(image.contiguous(), z).float()
    return forward


def _channels_last(network: torch.nn.Module) -> Forward:
    network = network.to(memory_format=torch.channels_last)

    def forward(image, z):
        return network(image.contiguous(memory_format=torch.channels_last), z).float()
    return forward


def _bf16(network: torch.nn.Module, device: torch.device) -> Forward:
    network = network.to(memory_format=torch.channels_last)

    def forward(image, z):
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return network(image.contiguous(memory_format=torch.channels_last), z).float()
    return forward


def _compiled(network: torch.nn.Module) -> Forward:
    compiled = torch.compile(network.to(memory_format=torch.channels_last), dynamic=True)

    def forward(image, z):
        return compiled(image.contiguous(memory_format=torch.channels_last), z).float()
    return forward


def _export_onnx(network: torch.nn.Module, size: int, path: Path) -> None:
    example = (torch.zeros(2, 1, size, size), torch.zeros(2, 1))
    torch.onnx.export(network.cpu(), example, str(path), input_names=["image", "z"],
                      output_names=["logits"], opset_version=17, dynamo=False,
                      dynamic_axes={"image": {0: "batch"}, "z": {0: "batch"},
                                    "logits": {0: "batch"}})


def _onnxruntime(network: torch.nn.Module, size: int) -> Forward:
    import onnxruntime

    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "gqcnn.onnx"
        _export_onnx(network, size, model)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        options.inter_op_num_threads = 1
        session = onnxruntime.InferenceSession(str(model), options,
                                               providers=["CPUExecutionProvider"])

    def forward(image, z):
        out = session.run(None, {"image": image.numpy(), "z": z.numpy()})[0]
        return torch.from_numpy(out).float()
    return forward


def _openvino(network: torch.nn.Module, size: int, precision: str = "f32") -> Forward:
    import openvino

    example = (torch.zeros(2, 1, size, size), torch.zeros(2, 1))
    model = openvino.convert_model(network.cpu(), example_input=example,
                                   input=[("image", [-1, 1, size, size]), ("z", [-1, 1])])
    # f32 so that the figures are the network's own; OpenVINO picks bf16 on AMX CPUs otherwise
    compiled = openvino.compile_model(model, "CPU", {
        "INFERENCE_NUM_THREADS": str(torch.get_num_threads()),
        "INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"})
    request = compiled.create_infer_request()

    def forward(image, z):
        out = request.infer([image.numpy(), z.numpy()])
        return torch.from_numpy(out[compiled.output(0)].copy()).float()
    return forward
