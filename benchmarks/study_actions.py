"""The actions of benchmarks/study.py's steps: each drives a graspforge command (in this process,
through its `main(argv)`) or API and returns the step's result (a JSON-able dict)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from study import REPO, DataSpec, RunSpec, Study, main_data, sha256

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


def _call(main, argv: list[str], what: str) -> None:
    code = main([str(a) for a in argv])
    if code != 0:
        raise SystemExit(f"study: `{what} {' '.join(map(str, argv))}` exited with {code}; fix "
                         "what it printed and run the study again to resume.")


def _meshes(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)


def _bundled(study: Study) -> list[Path]:
    names = study.budget.bundled
    return [REPO / "meshes" / n for n in names] if names else _meshes(REPO / "meshes")


def import_step(study: Study) -> dict:
    from datagen.cli import main

    out = study.work / "meshes" / "pybullet"
    if study.pybullet_meshes:
        shutil.copytree(study.pybullet_meshes, out, dirs_exist_ok=True)
        return {"files": len(_meshes(out)), "copied_from_import": True}
    argv = ["meshes", "import", "pybullet", "--out", out, "--count", study.budget.pybullet,
            "--quiet"] + (["--wheel", study.wheel] if study.wheel else [])
    _call(main, argv, "datagen")
    return {"files": len(_meshes(out))}


def synth_step(study: Study) -> dict:
    from datagen.cli import main

    out = study.work / "meshes" / "synth"
    _call(main, ["meshes", "synth", "--count", study.budget.synth, "--out", out, "--seed", 0,
                 "--quiet"], "datagen")
    return {"files": len(_meshes(out))}


def heldout_step(study: Study) -> dict:
    """docs/results.md's `plan eval` objects: random_urdfs from 044 on whose content is not a
    bundled mesh (scripts/make_heldout_meshes.sh's rule), or the test budget's bundled names."""
    b, out = study.budget, study.work / "meshes" / "heldout"
    out.mkdir(parents=True, exist_ok=True)
    if b.heldout_bundled:
        sources = [REPO / "meshes" / n for n in b.heldout_bundled]
    else:
        known = {sha256(p) for p in _meshes(REPO / "meshes")}
        sources, i = [], b.heldout_first
        while len(sources) < b.heldout:
            path = study.work / "meshes" / "pybullet" / f"random_{i:03d}.obj"
            if not path.is_file():
                raise SystemExit(f"study: {path} is missing; the pybullet import is short.")
            if sha256(path) not in known:
                sources.append(path)
            i += 1
    for path in sources:
        shutil.copyfile(path, out / path.name)
    return {"count": len(sources), "files": [p.name for p in sources]}


def _link(source: Path, target: Path) -> None:
    if target.exists():
        return
    try:
        target.hardlink_to(source)
    except OSError:
        shutil.copyfile(source, target)


def train_mesh_step(study: Study) -> dict:
    """WORK/meshes/train: the bundled, pybullet and synthetic meshes, one per object_id, none
    of them a held-out object (compared by object_id, which follows the file content)."""
    from datagen.config import load_config
    from datagen.ingest import object_id_for

    ingest = load_config(None).ingest
    held = {object_id_for(p, ingest) for p in _meshes(study.work / "meshes" / "heldout")}
    out = study.work / "meshes" / "train"
    out.mkdir(parents=True, exist_ok=True)
    sources = [("", p) for p in _bundled(study)]
    for folder in ("pybullet", "synth"):
        if (study.work / "meshes" / folder).is_dir():
            sources += [(f"{folder}_", p) for p in _meshes(study.work / "meshes" / folder)]
    seen, excluded, duplicates = set(), 0, 0
    for prefix, path in sources:
        oid = object_id_for(path, ingest)
        if oid in held:
            excluded += 1
        elif oid in seen:
            duplicates += 1
        else:
            seen.add(oid)
            _link(path, out / (path.name if not prefix or prefix == "synth_" else prefix + path.name))
    return {"train": len(seen), "excluded_heldout": excluded, "duplicates": duplicates}


def measure_train_step(study: Study, runs: list[RunSpec]) -> dict:
    """Optimizer steps/s of each (network, crop size) the runs use, at the budget's batch and
    `--precision auto` (bench_train.training_rate, best of two), and a probe build's seconds
    per object and grasp."""
    import torch

    from bench_train import training_rate
    from train.checkpoint import pick_device
    from train.precision import resolve_precision

    b = study.budget
    device = pick_device("auto")
    precision = resolve_precision("auto", device)
    torch.set_num_threads(torch.get_num_threads())
    rates = {}
    for arch, px in sorted({(r.arch, r.data.px) for r in runs}) if not b.steps else ():
        measure = training_rate(arch, device, b.measure_steps, batch=b.batch, size=px,
                                precision=precision)
        rates[f"{arch}-{px}"] = max(measure(), measure()) / b.batch
    result = {"device": str(device), "precision": precision, "steps_per_s": rates}
    if not b.steps:
        result["build"] = _probe_build(study)
    return result


def _probe_build(study: Study) -> dict:
    from datagen.cli import main

    meshes = _meshes(study.work / "meshes" / "train")
    probe = study.work / "probe" / "meshes"
    probe.mkdir(parents=True, exist_ok=True)
    for path in meshes[:: max(1, len(meshes) // 6)][:6]:
        _link(path, probe / path.name)
    out = study.work / "probe" / f"build-{time.time_ns()}"
    start = time.perf_counter()
    _call(main, ["build", "--meshes", probe, "--out", out, "--images-per-pose", 1,
                 "--grasps-per-object", study.budget.grasps, "--quiet"], "datagen")
    seconds = time.perf_counter() - start
    shutil.rmtree(out)
    count = len(_meshes(probe))
    return {"objects": count, "seconds": seconds,
            "s_per_object_grasp": seconds / (count * study.budget.grasps)}


def data_dir(study: Study, data: DataSpec) -> Path:
    return study.work / "data" / data.name


def build_step(study: Study, data: DataSpec) -> dict:
    """`datagen build` (resumes an interrupted one) then `datagen verify`."""
    from datagen.cli import main
    from datagen.verify import verify_dataset

    out = data_dir(study, data)
    config = {}
    if data.labels == "fixed25":
        config["quality"] = {"sampling": "fixed", "num_samples": 25}
    if data.px != 32:
        config["crops"] = {"out_size": data.px}
    if data.onpolicy:
        config["onpolicy"] = {"enabled": True}
    argv = ["build", "--meshes", study.work / "meshes" / "train", "--out", out,
            "--images-per-pose", data.images, "--grasps-per-object", data.grasps, "--quiet"]
    if config:
        path = study.work / "data" / f"{data.name}.json"  # JSON is YAML
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(config))
        argv += ["--config", path]
    _call(main, argv, "datagen")
    report = verify_dataset(out)
    if not report.ok:
        raise SystemExit(f"study: datagen verify {out} failed; rerun the study to rebuild.")
    manifest = json.loads((out / "manifest.json").read_text())
    totals = {k: v for k, v in manifest["totals"].items() if k != "stage_seconds"}
    return {"dataset": data.name, "datapoints": int(totals["datapoints"]), "totals": totals,
            "verified": True, "stage_seconds": manifest["totals"].get("stage_seconds")}


def measure_plan_step(study: Study, main_spec: DataSpec) -> dict:
    """Seconds per `plan eval` trial with the budget's policy: a 2-step network on the main
    dataset planning two trials on the held-out meshes (planning costs the same whatever the
    network has learnt)."""
    from plan.cli import main as plan_main
    from train.cli import main as train_main

    probe = study.work / "probe" / "plan"
    if probe.exists():
        shutil.rmtree(probe)
    _call(train_main, ["fit", "--data", data_dir(study, main_spec), "--out", probe / "run",
                       "--steps", 2, "--arch", "improved", "--aug", "none", "--workers", 0,
                       "--batch-size", study.budget.batch], "train")
    trials = 2
    start = time.perf_counter()
    _call(plan_main, ["eval", "--model", probe / "run", "--meshes",
                      study.work / "meshes" / "heldout", "--trials", trials, "--out",
                      probe / "eval", "--policy", study.budget.plan_policy, "--no-free-space"],
          "plan")
    return {"s_per_trial": (time.perf_counter() - start) / trials, "policy":
            study.budget.plan_policy}


def run_dir(study: Study, run: RunSpec) -> Path:
    return study.work / "runs" / run.name


def _train_ids(study: Study, run: RunSpec) -> int:
    """--max-train-ids for the run's share of the split's training ids (0: all)."""
    if run.train_share >= 1.0:
        return 0
    from train.data import open_dataset
    from train.split import make_split

    split = make_split(open_dataset(data_dir(study, run.data)), run.split, 0.1, 0.1, run.seed)
    return max(1, round(run.train_share * len(split["train_ids"])))


def train_step(study: Study, run: RunSpec, steps: int) -> dict:
    """`train fit` (resumed from last.pt after a kill), then `train eval` on both sides."""
    from train.cli import main

    b, out = study.budget, run_dir(study, run)
    metrics = out / "metrics.json"
    done = metrics.is_file() and json.loads(metrics.read_text()).get("step", 0) >= steps
    if not done and (out / "last.pt").is_file():
        _call(main, ["fit", "--out", out, "--resume", "--steps", steps], "train")
    elif not done:
        if out.exists():
            shutil.rmtree(out)  # killed before its first checkpoint: start it again
        every = b.eval_every or max(1, steps // 10)
        config = study.work / "runs" / f"every-{every}.json"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text(json.dumps({"eval_every": every, "checkpoint_every": every}))
        argv = ["fit", "--data", data_dir(study, run.data), "--out", out, "--split", run.split,
                "--arch", run.arch, "--aug", run.aug, "--steps", steps, "--seed", run.seed,
                "--precision", "auto", "--batch-size", b.batch, "--workers", b.workers,
                "--config", config]
        limit = _train_ids(study, run)
        _call(main, argv + (["--max-train-ids", limit] if limit else []), "train")
    return _evaluate_run(study, run, steps)


def _evaluate_run(study: Study, run: RunSpec, steps: int) -> dict:
    from train.data import open_dataset
    from train.evaluate import evaluate
    from train.split import load_split, split_sides

    out = run_dir(study, run)
    labels = data_dir(study, run.score_labels) if run.score_labels else None
    val = evaluate(out, device="auto", plots=False, side="val", labels=labels)
    test = evaluate(out, device="auto", plots=True, side="test", labels=labels)
    dataset = open_dataset(data_dir(study, run.data))
    split = load_split(out)
    sides = split_sides(dataset, split)
    objects = {side: int(len(np.unique(dataset.ids["object_id"][rows])))
               for side, rows in sides.items()}
    spec = {"data": run.data.name, "arch": run.arch, "aug": run.aug, "split": run.split,
            "seed": run.seed, "train_share": run.train_share,
            "score_labels": run.score_labels.name if run.score_labels else None}
    precision = json.loads((out / "config.json").read_text()).get("precision", "fp32")
    return {"run": run.name, "spec": spec, "steps": steps, "precision": precision,
            "max_train_ids": split.get("max_train_ids", 0),
            "rows": {side: int(len(rows)) for side, rows in sides.items()}, "objects": objects,
            "epochs": steps * study.budget.batch / max(len(sides["train"]), 1),
            "val": _summary(val), "test": _summary(test)}


def _summary(report: dict) -> dict:
    keys = ("n", "accuracy", "auc", "ap", "loss", "ece", "temperature", "checkpoint_step")
    out = {k: report[k] for k in keys}
    n = max(report["n"], 1)
    out["positive_rate"] = (report["tp"] + report["fn"]) / n
    out["predicted_positive_rate"] = (report["tp"] + report["fp"]) / n
    out["mean_probability"] = report["mean_probability"]
    keys = ("ece", "loss", "accuracy", "mean_probability")
    out["calibrated"] = {k: report["calibrated"][k] for k in keys}
    if "calibrated_held_out" in report:
        held = report["calibrated_held_out"]
        out["calibrated_held_out"] = {k: held[k] for k in keys}
    if "final" in report:
        final = report["final"]
        out["final"] = {"accuracy": final["accuracy"], "auc": final["auc"], "ece": final["ece"],
                        "calibrated_ece": final["calibrated"]["ece"],
                        "temperature": final["temperature"],
                        "checkpoint_step": final["checkpoint_step"]}
    out["reliability"] = report["reliability"]
    return out


def plan_step(study: Study, run: RunSpec, trials_per_object: int, policies: str,
              tag: str = "") -> dict:
    """`plan eval` of the run's best checkpoint on the held-out meshes (resumes itself); tag
    names a second evaluation of the same run (claim 9's policies)."""
    from plan.cli import main

    heldout = study.work / "meshes" / "heldout"
    count = len(_meshes(heldout))
    out = study.work / "plans" / (f"{run.name}-t{trials_per_object}" + (f"-{tag}" if tag else ""))
    _call(main, ["eval", "--model", run_dir(study, run), "--meshes", heldout, "--trials",
                 trials_per_object * count, "--out", out, "--policy", policies,
                 "--no-free-space"], "plan")  # Dex-Net 2.0's policy, as every plan of the study
    report = json.loads((out / "eval.json").read_text())
    timing = {name: p.pop("mean_seconds") for name, p in report["policies"].items()}
    return {"run": run.name, "objects": report["objects"], "trials": report["trials"],
            "trials_per_object": trials_per_object, "policies": report["policies"],
            "skipped": report["skipped"], "seconds_per_plan": timing}


def report_step(study: Study, cells, models) -> dict:
    from study_report import write_report

    return write_report(study, cells, models, main_data(study.budget))
