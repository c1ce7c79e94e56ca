"""--precision: bf16 autocast with float32 master weights, auto's resolution, and runs that
train, resume and evaluate in bf16."""

import csv
import json
import math

import pytest
import torch

from train import precision
from train.cli import main
from train.config import load_config
from train.fit import open_run, train_step
from train.precision import autocast, cpu_flags, cpu_supports_bf16, resolve_precision
from train_fixtures import make_rows, one_torch_thread, write_shards

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)
CPU = torch.device("cpu")
ARGS = ["--batch-size", "16", "--lr", "1e-3", "--workers", "0", "--device", "cpu", "--aug", "all",
        "--split", "pose", "--seed", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_shards(tmp_path_factory.mktemp("data"), make_rows(size=16), rows_per_shard=40)


def test_cpu_flags_and_support(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 \n\nprocessor\t: 1\n")
    assert cpu_flags(info) == {"fpu", "sse", "avx512f", "avx512_bf16"}
    assert cpu_flags(tmp_path / "absent") == set()
    assert cpu_supports_bf16({"avx512_bf16"}, "AVX512")
    assert cpu_supports_bf16({"amx_bf16", "amx_tile"}, "AVX512")
    assert cpu_supports_bf16(set(), "AMX") and cpu_supports_bf16(set(), "AVX512_BF16")
    assert not cpu_supports_bf16({"avx2", "avx512f"}, "AVX2")


def test_auto_resolves_to_bf16_only_where_native(monkeypatch):
    assert resolve_precision("fp32", CPU) == "fp32" and resolve_precision("bf16", CPU) == "bf16"
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    assert resolve_precision("auto", CPU) == "bf16"
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: False)
    assert resolve_precision("auto", CPU) == "fp32"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", torch.device("cuda")) == "fp32"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision("auto", torch.device("cuda")) == "bf16"
    with pytest.raises(ValueError, match="fp16"):
        resolve_precision("fp16", CPU)


def test_bf16_step_computes_in_bf16_with_float32_master_weights(data, tmp_path):
    config = load_config(None, {"data": str(data), "out": str(tmp_path / "run"), "arch": "improved",
                                "batch_size": 16, "workers": 0, "device": "cpu", "steps": 2,
                                "split": "pose", "precision": "bf16"})
    run = open_run(config, resume=False)
    try:
        seen = []
        run.model.fc4.register_forward_hook(lambda m, i, out: seen.append(out.dtype))
        before = {k: v.clone() for k, v in run.model.state_dict().items()}
        batch = next(iter(run.train_stream))
        train_step(run, tuple(torch.as_tensor(t) for t in batch))
    finally:
        run.bar.close()
        run.log_file.close()
    assert seen == [torch.bfloat16]  # the forward pass ran under bf16 autocast
    loss = float(run.log_sums[0])
    assert math.isfinite(loss) and 0.0 < loss < 5.0
    params = dict(run.model.named_parameters())
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in params.values())
    assert not torch.equal(before["fc4.weight"], params["fc4.weight"].detach())  # it stepped
    state = run.optimizer.state[params["fc4.weight"]]
    assert state["exp_avg"].dtype == torch.float32


def test_autocast_is_a_no_op_in_fp32():
    layer = torch.nn.Linear(4, 3)
    with autocast(CPU, "fp32"):
        assert layer(torch.ones(2, 4)).dtype == torch.float32
    with autocast(CPU, "bf16"):
        assert layer(torch.ones(2, 4)).dtype == torch.bfloat16


def test_bf16_run_records_its_precision_trains_resumes_and_evaluates(data, tmp_path, capsys):
    out = tmp_path / "bf16"
    assert main(["fit", "--data", str(data), "--out", str(out), *ARGS, "--arch", "gqcnn2",
                 "--steps", "4", "--precision", "bf16"]) == 0
    assert json.loads((out / "config.json").read_text())["precision"] == "bf16"
    with open(out / "log.csv", newline="") as handle:
        losses = [float(r["loss"]) for r in csv.DictReader(handle)]
    assert losses and all(math.isfinite(v) for v in losses)
    weights = torch.load(out / "last.pt", weights_only=False)["model"]
    assert all(v.dtype in (torch.float32, torch.int64) for v in weights.values())
    # a resumed run may change precision: the checkpoint is float32 either way
    assert main(["fit", "--out", str(out), "--resume", "--steps", "6", "--precision", "fp32"]) == 0
    assert json.loads((out / "config.json").read_text())["precision"] == "fp32"
    capsys.readouterr()
    assert main(["eval", str(out), "--json", "--device", "cpu"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert 0.0 <= report["accuracy"] <= 1.0 and math.isfinite(report["loss"])


def test_auto_is_recorded_resolved(data, tmp_path, monkeypatch):
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    out = tmp_path / "auto"
    assert main(["fit", "--data", str(data), "--out", str(out), *ARGS, "--arch", "gqcnn2",
                 "--steps", "2", "--precision", "auto"]) == 0
    assert json.loads((out / "config.json").read_text())["precision"] == "bf16"


def test_unknown_precision_is_refused(data, tmp_path, capsys):
    from datagen.config import ConfigError

    refusal = r"^precision \(--precision\) is 'fp16': give one of fp32, bf16, auto\.$"
    with pytest.raises(ConfigError, match=refusal):
        load_config(None, {"data": str(data), "out": str(tmp_path), "precision": "fp16"})


def test_compile_wraps_the_stepping_network_but_not_the_checkpoint(data, tmp_path, monkeypatch):
    compiled = []

    def fake_compile(module):  # records the call; a real compile takes minutes on a small CPU
        compiled.append(module)
        return module

    monkeypatch.setattr(torch, "compile", fake_compile)
    out = tmp_path / "compiled"
    assert main(["fit", "--data", str(data), "--out", str(out), *ARGS, "--arch", "gqcnn2",
                 "--steps", "2", "--compile"]) == 0
    assert len(compiled) == 1 and json.loads((out / "config.json").read_text())["compile"] is True
    weights = torch.load(out / "last.pt", weights_only=False)["model"]
    assert "fc3.weight" in weights and not any(k.startswith("_orig_mod") for k in weights)
    assert main(["fit", "--out", str(out), "--resume", "--steps", "3", "--no-compile"]) == 0
    assert len(compiled) == 1 and json.loads((out / "config.json").read_text())["compile"] is False
