"""`train eval`: accuracy, loss, ROC AUC, AP, confusion counts and calibration of a trained run.

Predictions of best.pt (the checkpoint validation chose) on the test side of the run's split by
default, on the validation side with `side="val"`, or on every row of another dataset given with
--data; the final checkpoint (last.pt) is scored on the same rows under `final`. The top-level
metrics are the raw network's. A temperature T is fitted on the run's validation logits (NLL),
never on the rows scored unless they are the validation side, and the temperature-scaled metrics
are reported under `calibrated`, with `fitted_on` saying where T came from: on the validation
side itself they are optimistic, so `calibrated_held_out` adds a 2-fold cross-fit (T fitted on
one half of the rows, applied to the other). Results go to eval.json and PNG plots
(calibration with per-bin counts, ROC, PR, learning curves) into the run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from datagen.atomic import write_text_atomic
from datagen.shards import DatasetError
from train.checkpoint import load_network, pick_device
from train.config import TrainConfig, read_run_config
from train.data import Dataset, open_dataset
from train.fit import predict
from train.loader import BlockShuffleStream
from train.metrics import (fit_temperature, margins, probabilities, reliability, summarise,
                           within_group_auc)
from train.normalisation import load_normalisation
from train.split import load_split, split_sides


CALIBRATED_KEYS = ("loss", "ece", "accuracy", "mean_probability")
SIDES = {"test": "test", "val": "validation"}  # --side: what train eval scores


def cross_fitted_calibration(labels: np.ndarray, logits: np.ndarray, seed: int = 0) -> dict:
    """Temperature scaling measured on rows it was not fitted on: the rows are cut at random in
    two halves, T is fitted on each half and applied to the other; loss, ECE and accuracy of the
    combined held-out probabilities, and the two temperatures."""
    half = np.random.default_rng(seed).permutation(len(labels)) < len(labels) // 2
    probs = np.empty(len(labels))
    temperatures = []
    for fit_side in (half, ~half):
        t = fit_temperature(labels[fit_side], logits[fit_side])
        probs[~fit_side] = probabilities(logits[~fit_side], t)
        temperatures.append(t)
    return {**{k: v for k, v in summarise(labels, probs).items() if k in CALIBRATED_KEYS},
            "temperatures": temperatures}


def evaluate(run: str | Path, data: str | Path | None = None, device: str = "auto",
             workers: int = 0, plots: bool = True, side: str = "test",
             labels: str | Path | None = None) -> dict:
    """Metrics of the run's best checkpoint on the `side` ("test" | "val") of its split, or on
    every row of `data`, with those of the final checkpoint (last.pt) under "final"; writes
    eval.json (and the plots, of the best checkpoint) into `run`. `labels`: a dataset with the
    run's rows (same meshes, seed and build settings but the label sampler) whose labels replace
    the run's own, for the temperature fit and the scores alike."""
    run = Path(run)
    if not run.is_dir():
        raise DatasetError(f"{run}: no such run folder; give the --out folder of `train fit`.")
    if side not in SIDES:
        raise DatasetError(f"--side {side!r}: choose one of {', '.join(SIDES)}.")
    config = read_run_config(run)
    torch_device = pick_device(device)
    train_data = open_dataset(config.data)
    rows = split_sides(train_data, load_split(run))
    if len(rows["val"]) == 0:
        raise DatasetError(f"{run}/split.json: no validation rows in {config.data}; the split does "
                           "not match the dataset.")
    if data is None and len(rows[side]) == 0:
        raise DatasetError(f"{run}/split.json: no {SIDES[side]} rows (a run split in two, by an "
                           "older graspforge or with --test-fraction 0); use --side val.")
    other = open_dataset(data) if data is not None else None
    relabel = relabelling(train_data, labels, other)
    reports, scores = {}, {}
    for name, file in (("best", "best.pt"), ("final", "last.pt")):
        if name == "final" and not (run / file).is_file():
            continue  # a run folder copied without its training state
        reports[name], scores[name] = score_checkpoint(run / file, config, train_data, rows,
                                                       other, side, torch_device, workers, relabel)
    report = {"run": str(run), "side": "data" if other is not None else side, **reports["best"]}
    if relabel is not None:
        report["labels"] = str(relabel.root)
    if "final" in reports:
        report["final"] = {k: v for k, v in reports["final"].items() if k != "reliability"}
    write_text_atomic(run / "eval.json", json.dumps(report, indent=2, default=float))
    if plots:
        from train.plots import write_plots

        labels, logits, temperature = scores["best"]
        write_plots(run, labels, probabilities(logits), probabilities(logits, temperature),
                    temperature)
    return report


def relabelling(dataset: Dataset, labels: str | Path | None,
                other: Dataset | None) -> Dataset | None:
    """The dataset at `labels` (None for none) after checking it holds `dataset`'s rows: the
    same number, object, pose and image ids row for row. DatasetError naming the fix if not."""
    if labels is None:
        return None
    if other is not None:
        raise DatasetError("--labels relabels the run's own split; drop --data or --labels.")
    relabel = open_dataset(labels)
    same = len(relabel) == len(dataset) and all(
        np.array_equal(relabel.ids[k], dataset.ids[k]) for k in dataset.ids)
    if not same:
        raise DatasetError(f"--labels {relabel.root}: its rows are not those of {dataset.root}; "
                           "give a build of the same meshes, seed and settings but the labels.")
    return relabel


def score_checkpoint(path: Path, config: TrainConfig, train_data: Dataset,
                     rows: dict[str, np.ndarray], other: Dataset | None, side: str,
                     device: torch.device, workers: int = 0, relabel: Dataset | None = None):
    """The report of the checkpoint at `path` (`scored`, with its data and step) on the `side`
    rows of the run's split, or on every row of `other`, with its temperature fitted on the
    validation rows; and (labels, logits, temperature) for the plots. With `relabel` (a dataset
    of the same rows, `relabelling`), its labels replace the run's on every side."""
    model, checkpoint = load_network(path, device)
    norm = checkpoint.get("norm") or load_normalisation(path.parent)
    where = config.data if relabel is None else f"{config.data} labelled by {relabel.root}"
    val_labels, val_logits = checkpoint_logits(model, checkpoint, norm, train_data, rows["val"],
                                               config, device, workers)
    if relabel is not None:  # predictions come in the sorted order of the rows
        val_labels = relabel.labels[rows["val"]]
    temperature = fit_temperature(val_labels, val_logits)  # validation only, whatever is scored
    if other is not None:
        labels, logits = checkpoint_logits(model, checkpoint, norm, other, np.arange(len(other)),
                                           config, device, workers)
        source, fitted_on = f"every row of {other.root}", f"the run's validation side of {where}"
        images = other.ids["image_id"]
    elif side == "val":
        labels, logits, source = val_labels, val_logits, f"validation side of {where}"
        fitted_on = "these same rows (optimistic; see calibrated_held_out)"
        images = train_data.ids["image_id"][np.sort(rows["val"])]
    else:
        labels, logits = checkpoint_logits(model, checkpoint, norm, train_data, rows["test"],
                                           config, device, workers)
        if relabel is not None:
            labels = relabel.labels[rows["test"]]
        source, fitted_on = f"test side of {where}", f"the validation side of {where}"
        images = train_data.ids["image_id"][np.sort(rows["test"])]
    report = scored(labels, logits, temperature, fitted_on, held_out=other is None and side == "val")
    report.update(within_group_auc(labels, margins(logits), images))
    report.update(data=source, checkpoint_step=checkpoint["step"])
    return report, (labels, logits, temperature)


def checkpoint_logits(model: torch.nn.Module, checkpoint: dict, norm: dict, dataset: Dataset,
                      rows: np.ndarray, config: TrainConfig, device: torch.device,
                      workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(labels (n,), logits (n, 2)) of the checkpoint's network on `rows` of `dataset`, read in
    the run's blocks and batches; DatasetError if the dataset's crops are not the size the
    checkpoint was trained on."""
    if dataset.out_size != checkpoint["out_size"]:
        raise DatasetError(f"--data {dataset.root}: {dataset.out_size} px crops but the run "
                           f"was trained on {checkpoint['out_size']} px; give a dataset of "
                           "that size.")
    stream = BlockShuffleStream(dataset, rows, config.batch_size, shuffle=False,
                                block_rows=config.block_rows, window_batches=config.window_batches)
    return predict(model, stream, norm, device, workers)


def scored(labels: np.ndarray, logits: np.ndarray, temperature: float, fitted_on: str,
           held_out: bool) -> dict:
    """summarise()'s raw metrics of logits (N, 2), the temperature and the temperature-scaled
    loss, ECE and accuracy (`calibrated`), the reliability bins, and with `held_out` the 2-fold
    cross-fitted calibration (`calibrated_held_out`)."""
    raw, scaled = probabilities(logits), probabilities(logits, temperature)
    report = {**summarise(labels, raw, margins(logits)), "temperature": temperature,
              "calibrated": {**{k: v for k, v in summarise(labels, scaled).items()
                                if k in CALIBRATED_KEYS}, "fitted_on": fitted_on},
              "reliability": {k: np.asarray(v).tolist() for k, v in reliability(labels, raw).items()
                              if k != "ece"}}
    if held_out:
        report["calibrated_held_out"] = cross_fitted_calibration(labels, logits)
    return report
