"""Held-out test side, seeds, lean checkpoints and the dexnet2 recipe of `train fit` / `train eval`."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from plan.model import load_planning_model
from train.checkpoint import load_network
from train.cli import main
from train.config import TrainConfig, load_config, read_run_config
from train.data import open_dataset
from train.fit import decay_steps, make_optimizer, predict
from train.loader import BlockShuffleStream
from train.metrics import fit_temperature
from train.models import build_model
from train.recipes import he_truncated_normal_
from train.split import split_sides
from train_fixtures import make_rows, one_torch_thread, write_shards
from train_fixtures import cli_error as _error

REPO = Path(__file__).resolve().parents[1]
BASE = ["--arch", "gqcnn2", "--batch-size", "16", "--lr", "1e-3", "--workers", "0",
        "--device", "cpu", "--aug", "none"]

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(rows, data, run): 128 rows of 4 objects, object split 2 / 1 / 1, 8 Adam steps."""
    root = tmp_path_factory.mktemp("heldout")
    rows = make_rows(size=16)
    data = write_shards(root / "data", rows, rows_per_shard=40)
    assert main(["fit", "--data", str(data), "--split", "object", *BASE, "--steps", "8",
                 "--out", str(root / "run")]) == 0
    return rows, data, root / "run"


def _json(capsys, argv):
    capsys.readouterr()
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_three_sides_and_eval_on_test_by_default(trained, capsys):
    rows, data, run = trained
    split = json.loads((run / "split.json").read_text())
    sides = [set(split[f"{s}_ids"]) for s in ("train", "val", "test")]
    assert [len(s) for s in sides] == [2, 1, 1]  # 10% of 4 objects rounds to 0: one id each
    assert not (sides[0] & sides[1] or sides[0] & sides[2] or sides[1] & sides[2])
    assert set().union(*sides) == {100, 101, 102, 103}
    metrics = json.loads((run / "metrics.json").read_text())
    test = _json(capsys, ["eval", str(run), "--json", "--device", "cpu"])
    val = _json(capsys, ["eval", str(run), "--json", "--device", "cpu", "--side", "val"])
    test_objects = np.isin(rows["object_id"], split["test_ids"])
    assert test["side"] == "test" and test["n"] == test_objects.sum() == 32
    assert test["positive_rate"] == pytest.approx(rows["label"][test_objects].mean())
    assert val["side"] == "val" and val["accuracy"] == pytest.approx(metrics["best"]["accuracy"])
    # the temperature is the validation side's in both, scored on test only in the first
    assert test["temperature"] == pytest.approx(val["temperature"])
    assert test["calibrated"]["fitted_on"].startswith("the validation side")
    assert "calibrated_held_out" not in test and "calibrated_held_out" in val
    # the final checkpoint (last.pt, step 8) beside the best one
    assert test["final"]["checkpoint_step"] == 8 and test["final"]["n"] == 32
    assert test["checkpoint_step"] == metrics["best"]["step"]
    capsys.readouterr()
    assert main(["eval", str(run), "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "test side" in text and "final checkpoint (step 8)" in text


def test_temperature_is_fitted_on_validation_only(trained, tmp_path, capsys):
    rows, data, run = trained
    moved = tmp_path / "run"
    shutil.copytree(run, moved)
    config = json.loads((run / "config.json").read_text())

    def eval_on(name, labels):
        """eval of the run on a copy of its dataset with these labels (same depth and ids)."""
        copy = write_shards(tmp_path / name, {**rows, "label": labels}, rows_per_shard=40)
        (moved / "config.json").write_text(json.dumps({**config, "data": str(copy)}))
        return _json(capsys, ["eval", str(moved), "--json", "--device", "cpu"])

    before = eval_on("same", rows["label"])
    # the known answer: T minimises the NLL of best.pt's validation logits
    dataset = open_dataset(data)
    model, checkpoint = load_network(moved / "best.pt")
    sides = split_sides(dataset, json.loads((moved / "split.json").read_text()))
    labels, logits = predict(model, BlockShuffleStream(dataset, sides["val"], 16, shuffle=False),
                             checkpoint["norm"], torch.device("cpu"))
    assert before["temperature"] == pytest.approx(fit_temperature(labels, logits), rel=1e-6)
    # flip every test label: the temperature stays, the test accuracy becomes 1 - accuracy
    flipped = rows["label"].copy()
    flipped[sides["test"]] ^= 1
    after = eval_on("test_flipped", flipped)
    assert after["temperature"] == before["temperature"]
    assert after["accuracy"] == pytest.approx(1 - before["accuracy"])
    # flipping the validation labels instead moves it
    flipped = rows["label"].copy()
    flipped[sides["val"]] ^= 1
    assert abs(eval_on("val_flipped", flipped)["temperature"] - before["temperature"]) > 1e-3


def test_lean_best_checkpoint(trained):
    rows, data, run = trained
    best, last = torch.load(run / "best.pt", weights_only=False), torch.load(run / "last.pt", weights_only=False)
    assert "optimizer" not in best and "scheduler" not in best and "optimizer" in last
    assert best["norm"] == json.loads((run / "normalisation.json").read_text())
    assert best["config"]["arch"] == "gqcnn2"
    # Adam keeps two moments per weight: last.pt is about 3x the weights, best.pt about 1x
    ratio = (run / "last.pt").stat().st_size / (run / "best.pt").stat().st_size
    assert 2.8 < ratio < 3.1
    planner = load_planning_model(run)
    images = rows["depth_ims"][:8]
    z = rows["grasp_depth"][:8]
    network, _ = load_network(run / "best.pt")
    with torch.no_grad():
        from train.normalisation import network_inputs
        logits = network(*network_inputs(torch.from_numpy(images), torch.from_numpy(z), best["norm"]))
    np.testing.assert_allclose(planner.predict(images, z), torch.softmax(logits, 1)[:, 1].numpy(), rtol=1e-5)


def test_older_run_folders_still_load(trained, tmp_path, monkeypatch, capsys):
    """A run written before test sides and lean checkpoints: full best.pt, no norm inside it, a
    two-way split.json, a config.json with train_fraction and a data path relative to where
    fit ran."""
    rows, data, run = trained
    old = tmp_path / "runs" / "old"
    shutil.copytree(run, old)
    shutil.copytree(data, tmp_path / "data")
    full = torch.load(run / "last.pt", weights_only=False)
    for key in ("norm", "format"):
        full.pop(key, None)
    torch.save(full, old / "best.pt")
    config = json.loads((run / "config.json").read_text())
    for key in ("val_fraction", "test_fraction"):
        config.pop(key)
    (old / "config.json").write_text(json.dumps({**config, "train_fraction": 0.8, "data": "data"}))
    split = json.loads((run / "split.json").read_text())
    split["train_ids"] += split.pop("test_ids")
    for key in ("val_fraction", "test_fraction"):
        split.pop(key)
    split["train_fraction"] = 0.8
    (old / "split.json").write_text(json.dumps(split))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # "data" is found from the run folder's parents
    loaded = read_run_config(old)
    assert loaded.data == str(tmp_path / "data") and loaded.val_fraction == pytest.approx(0.2)
    assert loaded.test_fraction == 0.0
    assert "--side val" in _error(capsys, ["eval", str(old), "--device", "cpu"])
    report = _json(capsys, ["eval", str(old), "--json", "--device", "cpu", "--side", "val"])
    assert report["n"] == 32 and report["checkpoint_step"] == 8
    assert load_planning_model(old).network is not None


def test_new_runs_store_an_absolute_data_path(tmp_path, monkeypatch, capsys):
    write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=64)
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--data", "data", "--split", "image", *BASE, "--steps", "2",
                 "--out", "run"]) == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"] == str(tmp_path / "data")
    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.chdir(other)
    assert _json(capsys, ["eval", str(tmp_path / "run"), "--json", "--device", "cpu"])["n"] == 13


def test_fraction_flags_and_errors(tmp_path, capsys):
    data = write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=64)
    assert main(["fit", "--data", str(data), "--split", "image", *BASE, "--steps", "1",
                 "--val-fraction", "0.25", "--test-fraction", "0.0", "--out", str(tmp_path / "r")]) == 0
    split = json.loads((tmp_path / "r" / "split.json").read_text())
    assert (len(split["train_ids"]), len(split["val_ids"]), len(split["test_ids"])) == (96, 32, 0)
    assert "--test-fraction" in _error(capsys, ["fit", "--data", str(data), *BASE, "--steps", "1",
                                                "--val-fraction", "0.6", "--test-fraction", "0.5",
                                                "--out", str(tmp_path / "r2")])
    old_yaml = tmp_path / "old.yaml"
    old_yaml.write_text("train_fraction: 0.7\n")  # an older config: validation gets 0.2 beside test 0.1
    config = load_config(old_yaml)
    assert config.val_fraction == pytest.approx(0.2) and config.test_fraction == 0.1
    assert load_config(old_yaml, {"val_fraction": 0.3, "train_fraction": 0.0}).val_fraction == 0.3


def test_seeds_run_one_fit_each_and_the_table_reports_their_spread(tmp_path, capsys):
    data = write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=64)
    out = tmp_path / "runs" / "gq"
    args = ["fit", "--data", str(data), "--split", "object", *BASE, "--steps", "2", "--seeds", "0,1"]
    assert main([*args, "--out", str(out)]) == 0
    for seed in (0, 1):
        assert json.loads((out / f"seed-{seed}" / "config.json").read_text())["seed"] == seed
        assert json.loads((out / f"seed-{seed}" / "split.json").read_text())["seed"] == seed
    assert "already holds a run" in _error(capsys, [*args, "--out", str(out)])
    # a loop killed before seed 1 finished: --resume continues seed 0 and starts seed 1 afresh
    shutil.rmtree(out / "seed-1")
    assert main(["fit", "--out", str(out), "--seeds", "0,1", "--resume", "--steps", "3"]) == 0
    for seed in (0, 1):
        assert json.loads((out / f"seed-{seed}" / "metrics.json").read_text())["step"] == 3
    assert json.loads((out / "seed-1" / "config.json").read_text())["seed"] == 1
    accuracies = []
    for seed in (0, 1):
        report = _json(capsys, ["eval", str(out / f"seed-{seed}"), "--json", "--device", "cpu"])
        accuracies.append(report["accuracy"])
    table = subprocess.run([sys.executable, str(REPO / "scripts" / "results_table.py"),
                            str(tmp_path / "runs")], capture_output=True, text=True, check=True).stdout
    row = next(line for line in table.splitlines() if line.startswith("| gq |"))
    cells = [c.strip() for c in row.split("|")]
    mean, sd = 100 * np.mean(accuracies), 100 * np.std(accuracies, ddof=1)
    assert cells[6] == "0,1" and cells[10] == f"{mean:.1f} ± {sd:.1f}%"


def test_default_recipe_is_unchanged():
    config = load_config(None, {"data": "d", "out": "o"})
    reference = TrainConfig()
    for key in ("optimizer", "lr_decay_steps", "weight_decay", "batch_size", "gqcnn2_second_pool"):
        assert getattr(config, key) == getattr(reference, key)
    assert config.recipe == "default" and config.init == "default" and config.lr_decay_epochs == 0
    assert config.resolved_lr() == 1e-4 and decay_steps(config, 100) == 50000


def test_recipe_dexnet2_builds_gqcnns_sgd_and_schedule(tmp_path):
    config = load_config(None, {"recipe": "dexnet2", "arch": "gqcnn2", "data": "d", "out": "o"})
    assert config.batch_size == 64 and config.gqcnn2_second_pool and config.init == "he"
    model = build_model("gqcnn2", 32, gqcnn2_second_pool=config.gqcnn2_second_pool)
    optimizer, scheduler = make_optimizer(config, model, steps_per_epoch=100)
    assert type(optimizer) is torch.optim.SGD
    group = optimizer.param_groups[0]
    assert (group["lr"], group["momentum"], group["weight_decay"], group["nesterov"]) == (0.01, 0.9, 5e-4, False)
    assert len(group["params"]) == len(list(model.parameters()))  # L2 on every weight and bias
    lrs = []
    for _ in range(140):
        optimizer.step()
        scheduler.step()
        lrs.append(scheduler.get_last_lr()[0])
    # x0.95 every 0.66 epoch = 66 of 100 steps, as a staircase
    assert lrs[64] == 0.01 and lrs[65] == pytest.approx(0.0095) and lrs[131] == pytest.approx(0.009025)
    # flags and the config file still win over the recipe
    yaml_file = tmp_path / "r.yaml"
    yaml_file.write_text("recipe: dexnet2\nbatch_size: 32\n")
    mixed = load_config(yaml_file, {"lr": 0.005})
    assert (mixed.optimizer, mixed.batch_size, mixed.lr, mixed.weight_decay) == ("sgd", 32, 0.005, 5e-4)


def test_he_truncated_normal_init():
    torch.manual_seed(0)
    model = he_truncated_normal_(build_model("gqcnn2", 32, gqcnn2_second_pool=True))
    # a normal truncated at 2 std has std 0.8796 of the untruncated one
    factor = math.sqrt(1 - 4 * math.exp(-2) / math.sqrt(2 * math.pi) / math.erf(2 / math.sqrt(2)))
    for name, fan_in in (("fc3", 64 * 8 * 8), ("image_tower.2", 64 * 25), ("fc4", 1040)):
        layer = dict(model.named_modules())[name]
        std = math.sqrt(2 / fan_in)
        w = layer.weight.detach()
        assert w.abs().max() <= 2 * std and w.std().item() == pytest.approx(factor * std, rel=0.03)
        assert layer.bias.abs().max() <= 2 * std and layer.bias.std() > 0.5 * std


def test_recipe_dexnet2_end_to_end(tmp_path):
    data = write_shards(tmp_path / "data", make_rows(size=16), rows_per_shard=64)
    yaml_file = tmp_path / "log.yaml"
    yaml_file.write_text("log_every: 1\n")
    run = tmp_path / "run"
    assert main(["fit", "--data", str(data), "--split", "image", "--arch", "gqcnn2", "--recipe",
                 "dexnet2", "--batch-size", "16", "--workers", "0", "--device", "cpu",
                 "--aug", "none", "--steps", "9", "--config", str(yaml_file), "--out", str(run)]) == 0
    config = json.loads((run / "config.json").read_text())
    assert (config["recipe"], config["optimizer"], config["lr"], config["weight_decay"]) == \
        ("dexnet2", "sgd", 0.01, 5e-4)
    assert config["gqcnn2_second_pool"] and config["init"] == "he" and config["batch_size"] == 16
    dataset = open_dataset(data)
    train_rows = split_sides(dataset, json.loads((run / "split.json").read_text()))["train"]
    per_epoch = len(BlockShuffleStream(dataset, train_rows, 16, shuffle=True))  # 102 rows: 6
    every = round(0.66 * per_epoch)
    import csv
    with open(run / "log.csv", newline="") as handle:
        lrs = [float(r["lr"]) for r in csv.DictReader(handle) if r["phase"] == "train"]
    assert lrs == pytest.approx([0.01 * 0.95 ** (step // every) for step in range(1, 10)])
    network, checkpoint = load_network(run / "best.pt")
    assert checkpoint["gqcnn2_second_pool"] and network.fc3.in_features == 64 * 4 * 4
