"""`train fit` / `train eval` end to end on tiny datasets: run folder, resume, errors, eval."""

import csv
import json
import shutil

import numpy as np
import pytest
import torch

from train.cli import main
from train.data import open_dataset
from train.fit import pairwise_rank_loss, validation_metrics
from train.loader import BlockShuffleStream
from train.normalisation import compute_normalisation
from train_fixtures import make_rows, write_shards, one_torch_thread
from train_fixtures import cli_error as _error

BASE = ["--arch", "gqcnn2", "--batch-size", "16", "--lr", "1e-3", "--workers", "0",
        "--device", "cpu", "--aug", "all"]

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_shards(tmp_path_factory.mktemp("data"), make_rows(size=16), rows_per_shard=40)


def _log(run, phase="train"):
    with open(run / "log.csv", newline="") as handle:
        return [r for r in csv.DictReader(handle) if r["phase"] == phase]


def _weights(run, name="last.pt"):
    return torch.load(run / name, weights_only=False)["model"]


def _log_every(tmp_path, steps):
    """--config FILE setting log_every (a train row per `steps` steps; there is no flag)."""
    path = tmp_path / f"log_every_{steps}.yaml"
    path.write_text(f"log_every: {steps}\n")
    return ["--config", str(path)]


def test_resume_continues_exactly(data, tmp_path):
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--seed", "3", *_log_every(tmp_path, 1)]
    # 128 rows, pose split: 13 of 16 poses (104 rows) train, 6 steps per epoch
    assert main([*args, "--out", str(tmp_path / "whole"), "--steps", "10"]) == 0
    assert main([*args, "--out", str(tmp_path / "cut"), "--steps", "4"]) == 0
    # a kill after the checkpoint at step 4 leaves log rows the checkpoint does not know
    with open(tmp_path / "cut" / "log.csv", "a") as handle:
        handle.write("5,0,train,9.9,0.0,0.001,1.0,,,\n6,0,train,9.9,0.0,0.001,1.0,,,\n")
    assert main(["fit", "--out", str(tmp_path / "cut"), "--resume", "--steps", "10"]) == 0
    whole, cut = _log(tmp_path / "whole"), _log(tmp_path / "cut")
    assert [int(r["step"]) for r in cut] == list(range(1, 11))
    assert [r["loss"] for r in cut] == [r["loss"] for r in whole]
    assert [r["lr"] for r in cut] == [r["lr"] for r in whole]
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((tmp_path / "cut" / "split.json").read_text()) == \
        json.loads((tmp_path / "whole" / "split.json").read_text())


def test_run_folder_and_eval(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", "--data", str(data), "--split", "object", *BASE, "--out", str(run),
                 "--epochs", "2", *_log_every(tmp_path, 1)]) == 0
    for name in ("config.json", "split.json", "normalisation.json", "best.pt", "last.pt",
                 "metrics.json", "log.csv"):
        assert (run / name).is_file(), name
    config = json.loads((run / "config.json").read_text())
    assert config["arch"] == "gqcnn2" and config["lr"] == 1e-3 and config["weight_decay"] == 1e-5
    split = json.loads((run / "split.json").read_text())
    assert split["kind"] == "object" and not set(split["train_ids"]) & set(split["val_ids"])
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"accuracy", "loss", "auc", "ap", "ece"} <= set(metrics["final"]) <= set(metrics["best"]) | {"step"}
    val = _log(run, "val")
    assert len(val) == 2 and len(_log(run)) == metrics["step"]  # one validation per epoch
    capsys.readouterr()
    assert main(["eval", str(run), "--json", "--device", "cpu", "--side", "val"]) == 0
    report = json.loads(capsys.readouterr().out)
    # eval reads best.pt on the same validation rows: the numbers fit.py recorded for it
    assert report["accuracy"] == pytest.approx(metrics["best"]["accuracy"])
    assert report["auc"] == pytest.approx(metrics["best"]["auc"], abs=1e-6)
    assert report["tp"] + report["fp"] + report["tn"] + report["fn"] == report["n"] == 32
    assert len(report["reliability"]["count"]) == 15 and report["temperature"] > 0
    # T is fitted on the rows it is scored on: labelled so, with a held-out estimate beside it
    assert report["calibrated"]["fitted_on"].startswith("these same rows")
    assert len(report["calibrated_held_out"]["temperatures"]) == 2
    assert {"loss", "ece", "accuracy"} <= set(report["calibrated_held_out"])
    for name in ("calibration.png", "roc.png", "pr.png", "learning_curves.png", "eval.json"):
        assert (run / name).stat().st_size > 1000, name
    assert main(["eval", str(run), "--json", "--device", "cpu", "--data", str(data)]) == 0
    everything = json.loads(capsys.readouterr().out)  # every row of another dataset
    assert everything["n"] == 128 and everything["temperature"] == pytest.approx(report["temperature"])
    assert "validation side" in everything["calibrated"]["fitted_on"]
    assert "calibrated_held_out" not in everything
    assert main(["eval", str(run), "--device", "cpu", "--side", "val"]) == 0
    text = capsys.readouterr().out
    assert "raw (T = 1)" in text and "fitted on these same rows" in text and "held out" in text
    # a copy of the checkpoints and the files that describe them, without the training log
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("config.json", "split.json", "normalisation.json", "best.pt"):
        shutil.copy(run / name, copy / name)
    assert main(["eval", str(copy), "--json", "--device", "cpu", "--side", "val"]) == 0
    assert json.loads(capsys.readouterr().out)["accuracy"] == report["accuracy"]
    assert (copy / "roc.png").is_file() and not (copy / "learning_curves.png").exists()


def test_a_copied_run_resumes_in_the_copy_and_leaves_the_original_alone(data, tmp_path):
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--seed", "3"]
    assert main([*args, "--out", str(tmp_path / "first"), "--steps", "4"]) == 0
    shutil.copytree(tmp_path / "first", tmp_path / "copy")
    before = {p.name: p.read_bytes() for p in (tmp_path / "first").iterdir()}
    assert main(["fit", "--out", str(tmp_path / "copy"), "--resume", "--steps", "8"]) == 0
    assert {p.name: p.read_bytes() for p in (tmp_path / "first").iterdir()} == before
    assert json.loads((tmp_path / "copy" / "metrics.json").read_text())["step"] == 8
    assert json.loads((tmp_path / "copy" / "config.json").read_text())["out"] == str(tmp_path / "copy")


def test_log_rows_average_log_every_steps_and_resume_exactly(data, tmp_path):
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--seed", "3"]
    assert main([*args, "--out", str(tmp_path / "each"), "--steps", "10", *_log_every(tmp_path, 1)]) == 0
    every_3 = [*args, *_log_every(tmp_path, 3)]
    assert main([*every_3, "--out", str(tmp_path / "whole"), "--steps", "10"]) == 0
    # cut at step 4, inside the window of steps 4-6: last.pt carries step 4's loss into row 6
    assert main([*every_3, "--out", str(tmp_path / "cut"), "--steps", "4"]) == 0
    assert main(["fit", "--out", str(tmp_path / "cut"), "--resume", "--steps", "10"]) == 0
    each, whole, cut = (_log(tmp_path / name) for name in ("each", "whole", "cut"))
    assert [int(r["step"]) for r in whole] == [3, 6, 9]  # step 10 starts a window it does not end
    def exact(rows):  # every column but samples/s, which is measured
        return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rows]

    assert exact(cut) == exact(whole)
    losses = np.array([float(r["loss"]) for r in each])
    accuracies = np.array([float(r["accuracy"]) for r in each])
    for row, last in zip(whole, (3, 6, 9)):
        assert float(row["loss"]) == pytest.approx(losses[last - 3:last].mean(), rel=1e-6)
        assert float(row["accuracy"]) == pytest.approx(accuracies[last - 3:last].mean(), rel=1e-6)
        assert row["lr"] == each[last - 1]["lr"]
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_validation_ranks_confident_predictions_by_margin(data):
    class Confident(torch.nn.Module):
        """Right on every row of the fixture (a robust grasp has the box at the crop centre),
        with logit margins of 50 (robust) and 40 (not): probabilities that round to 1.0."""

        def forward(self, image, z):
            c = image.shape[-1] // 2
            robust = (image[:, 0, c, c] - image[:, 0, 0, 0] < -0.5).float()
            return torch.stack([torch.zeros_like(robust), 40.0 + 10.0 * robust], 1)

    dataset = open_dataset(data)
    rows = np.arange(len(dataset))
    stream = BlockShuffleStream(dataset, rows, 32, shuffle=False)
    result = validation_metrics(Confident(), stream, compute_normalisation(dataset, rows), torch.device("cpu"), 0)
    assert result["auc"] == 1.0 and result["ap"] == 1.0  # float32 softmax made these 0.5 and 0.2


def test_yaml_config_and_class_weight(data, tmp_path):
    first_losses = {}
    for weight in ("none", "balanced"):
        yaml_file = tmp_path / f"{weight}.yaml"
        yaml_file.write_text(f"class_weight: {weight}\nsplit: image\ncheckpoint_every: 1\nlog_every: 1\n")
        run = tmp_path / weight
        assert main(["fit", "--data", str(data), *BASE, "--config", str(yaml_file),
                     "--out", str(run), "--steps", "1"]) == 0
        assert json.loads((run / "config.json").read_text())["class_weight"] == weight
        first_losses[weight] = float(_log(run)[0]["loss"])
    # same weights, same batch: only the class weighting differs. The prior-initialised bias
    # makes rare positives costly, and balanced weights make them count more: a larger loss
    assert first_losses["balanced"] > first_losses["none"]


def test_imbalanced_training_does_not_collapse(tmp_path):
    rows = make_rows(n_objects=4, poses_per_object=2, images_per_pose=4, grasps_per_image=8,
                     size=16, positive_rate=0.2, seed=4)  # 256 rows, 20% positive
    data = write_shards(tmp_path / "data", rows, rows_per_shard=64)
    assert main(["fit", "--data", str(data), "--split", "datapoint", *BASE, "--aug", "none",
                 "--out", str(tmp_path / "run"), "--steps", "30", "--seed", "1"]) == 0
    best = json.loads((tmp_path / "run" / "metrics.json").read_text())["best"]
    assert best["predicted_positive_rate"] > 0.1 and best["accuracy"] > 0.9


def test_cli_errors_for_degenerate_data(tmp_path, capsys):
    fit = ["fit", *BASE, "--steps", "2"]
    missing = _error(capsys, [*fit, "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r0")])
    assert "no such folder" in missing
    (tmp_path / "empty").mkdir()
    assert "manifest.json" in _error(capsys, [*fit, "--data", str(tmp_path / "empty"),
                                              "--out", str(tmp_path / "r1")])
    garbled = write_shards(tmp_path / "garbled", make_rows(size=16))
    whole_manifest = json.loads((garbled / "manifest.json").read_text())
    (garbled / "manifest.json").write_text("{not json")
    assert "manifest.json: not valid JSON" in _error(capsys, [*fit, "--data", str(garbled),
                                                              "--out", str(tmp_path / "r2")])
    (garbled / "manifest.json").write_text(json.dumps({"schema_version": whole_manifest["schema_version"]}))
    assert "not a graspforge manifest" in _error(capsys, [*fit, "--data", str(garbled),
                                                          "--out", str(tmp_path / "r2")])
    (garbled / "manifest.json").write_text(json.dumps(whole_manifest))
    (garbled / whole_manifest["shards"][-1]["file"]).unlink()
    assert "shard-00003.h5" in _error(capsys, [*fit, "--data", str(garbled), "--out", str(tmp_path / "r2")])
    rows = make_rows(size=16)
    rows["label"][:] = 0
    negative = write_shards(tmp_path / "negative", rows)
    assert "every training label is negative" in _error(
        capsys, [*fit, "--data", str(negative), "--out", str(tmp_path / "r3")])
    one_object = write_shards(tmp_path / "one", {k: v[:32] for k, v in make_rows(size=16).items()})
    assert "--split object" in _error(capsys, [*fit, "--split", "object", "--data", str(one_object),
                                               "--out", str(tmp_path / "r4")])
    mismatched = write_shards(tmp_path / "mismatch", make_rows(size=16))
    manifest = json.loads((mismatched / "manifest.json").read_text())
    manifest["config"]["crops"]["out_size"] = 32
    (mismatched / "manifest.json").write_text(json.dumps(manifest))
    assert "out_size 32" in _error(capsys, [*fit, "--data", str(mismatched), "--out", str(tmp_path / "r5")])
    assert "--aug" in _error(capsys, [*fit, "--aug", "sym,blur", "--data", str(negative),
                                      "--out", str(tmp_path / "r6")])
    assert "--resume" in _error(capsys, ["fit", "--out", str(tmp_path / "r7"), "--resume"])
    assert "run folder" in _error(capsys, ["eval", str(tmp_path / "r8")])


def test_resume_on_another_dataset_is_refused(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--steps", "4", "--out", str(run)]
    assert main(args) == 0
    other = write_shards(tmp_path / "other", make_rows(size=16, seed=5))
    assert main(["fit", "--out", str(run), "--resume", "--data", str(other), "--steps", "6"]) == 2
    err = capsys.readouterr().err
    assert f"--data {other}" in err and "fingerprint" in err
    # The same content in another folder is the same dataset: the resume goes on.
    moved = tmp_path / "moved"
    shutil.copytree(data, moved)
    assert main(["fit", "--out", str(run), "--resume", "--data", str(moved), "--steps", "6"]) == 0


def test_verify_refuses_a_folder_without_a_manifest(tmp_path, capsys):
    from train_fixtures import write_dexnet

    dexnet = write_dexnet(tmp_path / "dexnet", make_rows(size=16))
    assert main(["fit", "--data", str(dexnet), "--verify", *BASE, "--steps", "1",
                 "--out", str(tmp_path / "run")]) == 2
    assert "has no manifest.json to check its shards against" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_soft_targets_train_resume_exactly_and_are_scored_on_the_label(data, tmp_path, capsys):
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--seed", "3", "--target", "soft",
            *_log_every(tmp_path, 1)]
    assert main([*args, "--out", str(tmp_path / "whole"), "--steps", "8"]) == 0
    assert main([*args, "--out", str(tmp_path / "cut"), "--steps", "3"]) == 0
    assert main(["fit", "--out", str(tmp_path / "cut"), "--resume", "--steps", "8"]) == 0
    whole, cut = _log(tmp_path / "whole"), _log(tmp_path / "cut")
    assert [r["loss"] for r in cut] == [r["loss"] for r in whole]
    assert json.loads((tmp_path / "whole" / "config.json").read_text())["target"] == "soft"
    # the same seed, weights and batches with the 0/1 label: only the loss's target differs
    hard = [a for a in args if a not in ("--target", "soft")]
    assert main([*hard, "--out", str(tmp_path / "hard"), "--steps", "1"]) == 0
    assert _log(tmp_path / "hard")[0]["loss"] != whole[0]["loss"]
    assert _log(tmp_path / "hard")[0]["accuracy"] == whole[0]["accuracy"]
    # validation scores the 0/1 label: its positive rate is the side's share of labels 1
    from train.split import load_split, split_rows

    final = json.loads((tmp_path / "whole" / "metrics.json").read_text())["final"]
    dataset = open_dataset(data)
    _, val_rows = split_rows(dataset, load_split(tmp_path / "whole"))
    assert final["positive_rate"] == pytest.approx(dataset.labels[val_rows].mean())
    (tmp_path / "bad.yaml").write_text("target: quality\n")
    message = _error(capsys, [*hard, "--config", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "bad")])
    assert "target" in message and "soft" in message


def test_the_rank_loss_compares_positives_with_negatives_of_their_own_image():
    # log-odds 1, 0, 2, -1, 3: rows 0-1 one image, 2-3 another, row 4 alone
    logits = torch.tensor([[0.0, 1.0], [0.0, 0.0], [1.0, 3.0], [0.0, -1.0], [0.0, 3.0]],
                          requires_grad=True)
    label = torch.tensor([1, 0, 0, 1, 1])
    groups = torch.tensor([7, 7, 9, 9, 4])
    loss = pairwise_rank_loss(logits, label, groups)
    # pairs (0 over 1): gap 1; (3 over 2): gap -1 - 2 = -3; row 4 has no negative of its image
    expected = (torch.nn.functional.softplus(torch.tensor(-1.0))
                + torch.nn.functional.softplus(torch.tensor(3.0))) / 2
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    loss.backward()
    assert logits.grad[3, 1] < 0 < logits.grad[2, 1]  # descent lifts the positive over the negative
    assert torch.all(logits.grad[4] == 0)
    # no pair in the batch: 0, and a zero gradient
    lonely = torch.zeros(3, 2, requires_grad=True)
    none = pairwise_rank_loss(lonely, torch.tensor([1, 0, 1]), torch.tensor([1, 2, 3]))
    none.backward()
    assert none.item() == 0.0 and torch.all(lonely.grad == 0)


def test_a_rank_weight_adds_the_rank_loss_and_resumes_exactly(data, tmp_path, capsys):
    args = ["fit", "--data", str(data), "--split", "pose", *BASE, "--seed", "3",
            *_log_every(tmp_path, 1)]
    assert main([*args, "--rank-weight", "1", "--out", str(tmp_path / "whole"), "--steps", "6"]) == 0
    assert main([*args, "--rank-weight", "1", "--out", str(tmp_path / "cut"), "--steps", "2"]) == 0
    assert main(["fit", "--out", str(tmp_path / "cut"), "--resume", "--steps", "6"]) == 0
    whole = _log(tmp_path / "whole")
    assert [r["loss"] for r in _log(tmp_path / "cut")] == [r["loss"] for r in whole]
    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert config["rank_weight"] == 1.0 and config["group_rows"] == 8
    # the same grouped batches and weights with a vanishing weight: step 1's loss is the
    # cross-entropy alone, and softplus is positive, so the weighted run's is larger
    assert main([*args, "--rank-weight", "1e-12", "--out", str(tmp_path / "tiny"), "--steps", "1"]) == 0
    tiny = _log(tmp_path / "tiny")[0]
    assert float(whole[0]["loss"]) > float(tiny["loss"]) and whole[0]["accuracy"] == tiny["accuracy"]
    message = _error(capsys, [*args, "--rank-weight", "-1", "--out", str(tmp_path / "bad")])
    assert "--rank-weight" in message
