"""The seed paper's study on graspforge data, and the questions it left open (issue 18).

One resumable command builds the datasets, trains and evaluates every run, judges planning on
held-out objects and writes WORK/study.json plus the figures:

    .venv/bin/python benchmarks/study.py --work /work/study [--budget cpu|gpu|test]
        [--status] [--dry-run] [--claims 1,2,3,4,5,6,7,8] [--max-steps N] [--wheel FILE]

The study is a list of named steps (`Step`), each with the steps it needs, an estimate of its
compute and an action; a step is done when its result file WORK/steps/NAME.json exists (written
atomically, last). A rerun skips the done steps and reruns the one that was cut: `datagen build`
and `plan eval` resume themselves, a training run resumes from its last.pt (`train fit
--resume`). The plan is recomputed after every step, because its sizes (optimizer steps per
run, planning trials per object) follow measurements that are themselves steps (`measure-train`,
`measure-plan`), made once and stored. Claims declare their runs (`Cell`s of `RunSpec`s); a run
named by several claims is one step. Another stage set (e.g. a planner trained on on-policy
data) is more `Cell`s and `Step`s declared in `study_steps`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SPLITS = ("image", "pose", "object")
BATCH = 128
# Seed paper (Tables 1-3): test accuracy in percent on Dex-Net 2.0's data.
PAPER = {
    "1": {"gqcnn2": {"image": 92.2, "pose": 88.9, "object": 85.9},
          "improved": {"image": 96.7, "pose": 88.2, "object": 86.7}},
    "2": {"none": {"image": 96.7, "pose": 88.2, "object": 86.7},
          "all": {"image": 95.8, "pose": 89.7, "object": 88.0}},
    "3": {"none": 96.78, "sym,mult": 94.64, "sym,multz": 96.03, "all": 95.75},
}


@dataclass(frozen=True)
class Budget:
    """How large the study is. `hours` of compute on this machine are shared out from measured
    rates: optimizer steps per run (the same for every run) and planning trials per object."""
    name: str
    hours: float
    grasps: int  # grasps per object (Dex-Net 2.0: 100)
    images: int  # rendered images per stable pose (Dex-Net 2.0: 50)
    res_images: int  # images per pose of claim 7's 32 px / 64 px pair
    pybullet: int  # pybullet objects to import (0: none)
    synth: int  # synthetic objects across complexity levels 1..5
    seeds: tuple[int, ...] = (0, 1, 2)
    splits: tuple[str, ...] = SPLITS  # the splits of claims 1 and 2 (claim 3 needs image)
    sizes: tuple[float, ...] = (0.125, 0.25, 0.5)  # claim 6: shares of the training objects
    heldout_first: int = 44  # random_urdfs 044 on: docs/results.md's plan eval objects
    heldout: int = 60
    bundled: tuple[str, ...] = ()  # a subset of meshes/ (empty: all of it)
    heldout_bundled: tuple[str, ...] = ()  # held-out meshes taken from meshes/ (test budget)
    plan_policy: str = "rank50"
    trials: int = 0  # > 0: plan eval trials per held-out object (else the measured share)
    max_trials_per_object: int = 4
    plan_share: float = 0.15  # share of the hours planning may take
    steps: int = 0  # > 0: fixed optimizer steps per run instead of the measured share
    epochs: float = 0.0  # > 0: steps per run for this many epochs of the main training side
    batch: int = BATCH
    workers: int = 2
    eval_every: int = 0  # 0: ten validations per run
    measure_steps: int = 6
    # claim 9 (beyond `hours`): GQ-CNN 2.0 trained on mesh or on-policy data, planned with
    planner_policies: str = "cem,fast,rank50,random,oracle"
    planner_trials: int = 4  # per held-out object


BUDGETS = {
    # 2-core CPU: 12 grasps per object and 1 image per pose (Dex-Net: 100, 50) so that the
    # table runs see several epochs; rank50 plans (cem costs 5x as much). Sized by data, not by
    # a machine's rates, so that its runs are the same wherever its ledger goes on: 4 epochs of
    # the main training side a run and 3 trials per object (training about 4 h where the CPU
    # trains in bf16 with AMX, about 25 h in fp32 on AVX2 alone: docs/study.md).
    "cpu": Budget("cpu", hours=6.0, grasps=12, images=1, res_images=1, pybullet=1015,
                  synth=200, epochs=4.0, trials=3),
    # the same study at Dex-Net 2.0's scale on a 16-core GPU machine: ~6.5 M rows of the main
    # dataset; claim 7's 64 px pair at 8 images per pose (the 64 px crops of 40 would not fit
    # the 64 GB disk), cem plans, 5 trials per object.
    "gpu": Budget("gpu", hours=24.0, grasps=100, images=40, res_images=8, pybullet=1015,
                  synth=200, plan_policy="cem", max_trials_per_object=5, plan_share=0.05,
                  workers=8, measure_steps=20, epochs=5.0),
    # a few bundled meshes and a handful of steps: the end-to-end test
    "test": Budget("test", hours=0.01, grasps=8, images=1, res_images=1, pybullet=0, synth=0,
                   seeds=(0,), splits=("object",), sizes=(0.75,),
                   bundled=("bunny.obj", "can.stl", "duck.obj", "mug.obj", "random_003.obj",
                            "random_010.obj"),
                   heldout_bundled=("jenga.obj",), max_trials_per_object=1, steps=2, batch=8,
                   workers=0, eval_every=2, measure_steps=1, planner_policies="rank50,oracle",
                   planner_trials=1),
}


@dataclass(frozen=True)
class DataSpec:
    """One `datagen build` over the training meshes."""
    grasps: int
    images: int
    px: int = 32
    labels: str = "default"  # default (sampled until decided) | fixed25 (Dex-Net 2.0's 25)
    onpolicy: bool = False  # also the grasps the planner's sampler finds in each image

    @property
    def name(self) -> str:
        return (f"g{self.grasps}-i{self.images}-px{self.px}-{self.labels}"
                + ("-onpolicy" if self.onpolicy else ""))


@dataclass(frozen=True)
class RunSpec:
    """One `train fit` and its `train eval` (test and validation sides)."""
    data: DataSpec
    arch: str
    aug: str
    split: str
    seed: int
    train_share: float = 1.0  # claim 6: share of the training ids kept (--max-train-ids)
    score_labels: DataSpec | None = None  # eval against this build's labels (claim 8)

    @property
    def name(self) -> str:
        share = "" if self.train_share == 1.0 else f"-n{self.train_share:g}"
        return (f"{self.arch}-{self.aug.replace(',', '+')}-{self.split}-{self.data.name}"
                f"{share}-s{self.seed}")


@dataclass
class Cell:
    """One row of a claim's table: its settings and the runs over seeds."""
    claim: str
    row: dict
    runs: list[RunSpec]


@dataclass
class Step:
    name: str
    kind: str
    estimate_s: float
    action: Callable[[], dict]
    needs: tuple[str, ...] = ()
    extra: bool = False  # claim 9's own compute, beyond the budget's hours
    like: str = ""  # steps of one kind and `like` (network, data, trials) cost alike
    rated_s: float | None = None  # the estimate by this machine's measured rates alone, where
    # estimate_s was taken from done steps (estimated_from_ledger)


@dataclass
class Study:
    work: Path
    budget: Budget
    claims: tuple[str, ...]
    wheel: str | None = None
    pybullet_meshes: str | None = None  # a `datagen meshes import pybullet` folder to copy
    ledger: Path | None = None  # `--ledger`: results kept in the checkout (see import_ledger)
    measured: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- the design

def main_data(b: Budget) -> DataSpec:
    return DataSpec(b.grasps, b.images)


def seeds_of(b: Budget, **kw) -> list[RunSpec]:
    return [RunSpec(seed=s, **kw) for s in b.seeds]


def design(b: Budget, claims: tuple[str, ...],
           one_seed: frozenset[str] = frozenset()) -> list[Cell]:
    """Every claim's table rows and their runs (claims 4 and 5 read the runs of the others);
    the claims in `one_seed` (of ADAPTIVE, see decide_seeds) run their first seed only."""
    main, cells = main_data(b), []
    for arch in ("gqcnn2", "improved"):  # 1: architecture, no augmentation, three splits
        cells += [Cell("1", {"arch": arch, "split": s}, seeds_of(b, data=main, arch=arch,
                                                                 aug="none", split=s))
                  for s in b.splits]
    for aug in ("none", "all"):  # 2 (and 4): no augmentation against all, three splits
        cells += [Cell("2", {"aug": aug, "split": s}, seeds_of(b, data=main, arch="improved",
                                                               aug=aug, split=s))
                  for s in b.splits]
    ablation = ("none", "sym,mult", "sym,multz", "all") if "image" in b.splits else ()
    for aug in ablation:  # 3: the cumulative augmentation ablation
        cells.append(Cell("3", {"aug": aug, "split": "image"},
                          seeds_of(b, data=main, arch="improved", aug=aug, split="image")))
    noisy = replace(main, labels="fixed25")
    for data in (noisy, main):  # 8: trained on fixed-25 or converged labels, scored on converged
        cells.append(Cell("8", {"train_labels": data.labels}, seeds_of(
            b, data=data, arch="improved", aug="none", split="object",
            score_labels=main if data != main else None)))
    for share in (*b.sizes, 1.0):  # 6: training objects
        cells.append(Cell("6", {"train_share": share}, seeds_of(
            b, data=main, arch="improved", aug="all", split="object", train_share=share)))
    low, high = DataSpec(b.grasps, b.res_images, 32), DataSpec(b.grasps, b.res_images, 64)
    for data in (low, high):  # 7: input resolution
        cells.append(Cell("7", {"px": data.px}, seeds_of(b, data=data, arch="improved",
                                                         aug="none", split="object")))
    for data in (main, replace(main, onpolicy=True)):  # 9: the planner's own candidates
        cells.append(Cell("9", {"train_data": "onpolicy" if data.onpolicy else "mesh"},
                          [RunSpec(data=data, arch="gqcnn2", aug="none", split="object",
                                   seed=b.seeds[0])]))
    for cell in cells:
        if cell.claim in one_seed and cell.claim in ADAPTIVE:
            cell.runs = cell.runs[:1]
    wanted = set(claims) | ({"2"} if "4" in claims else set())
    if "5" in claims:
        wanted |= {"1", "2"}
    return [c for c in cells if c.claim in wanted]


# Claims 6 to 8 ask what the paper left open, so no figure of its sizes their effects in advance.
# Their runs past the first seed are kept only where the first seed's effect is small: under 2
# points of test accuracy (three seeds wherever the effect tested is under 2 points) or under
# twice the sd of a difference of two one-seed runs, the seed sd pooled over claims 1 to 3's
# cells. The decision is made once the claim's first seeds and two seeds of every cell of claims
# 1 to 3 are done, and kept (WORK/seeds.json, copied to the ledger) however the sd moves later.
ADAPTIVE = ("6", "7", "8")
SMALL_EFFECT = 0.02


def seed_decisions(study: Study) -> dict:
    """WORK/seeds.json: the decisions of decide_seeds made so far, by claim."""
    path = study.work / "seeds.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def one_seed_claims(study: Study) -> frozenset[str]:
    return frozenset(c for c, d in seed_decisions(study).items() if d["seeds"] == 1)


def _test_accuracy(study: Study, run: RunSpec) -> float | None:
    return (json.loads(step_file(study, f"train-{run.name}").read_text())["result"]["test"]
            ["accuracy"] if is_done(study, f"train-{run.name}") else None)


def pooled_seed_sd(study: Study) -> tuple[float, int] | None:
    """The sd of test accuracy over seeds pooled over claims 1 to 3's cells (variances weighted
    by their degrees of freedom) and its degrees of freedom; None before every cell has two
    seeds done (the second seeds of claims 1 to 3 come before those of claims 6 to 8, so the
    wait delays nothing, and the sd then has a dozen degrees of freedom rather than one)."""
    squares, dof = 0.0, 0
    cells = {tuple(c.runs): c for c in design(study.budget, ("1", "2", "3"))}  # a cell of two
    for cell in cells.values():  # claims (claim 2's no-aug runs are claim 1's) counts once
        values = [a for a in (_test_accuracy(study, r) for r in cell.runs) if a is not None]
        if len(values) < 2:
            return None
        squares += float(np.var(values, ddof=1)) * (len(values) - 1)
        dof += len(values) - 1
    return (float(np.sqrt(squares / dof)), dof) if dof else None


def first_seed_effect(study: Study, claim: str) -> float | None:
    """The claim's last row against its first at the first seed, in test accuracy: 6 all the
    training objects - 1/8; 7 64 px - 32 px; 8 converged - fixed-25 labels (both scored on the
    converged ones). None until both runs are done."""
    cells = [c for c in design(study.budget, (claim,)) if c.claim == claim]
    last, first = (_test_accuracy(study, c.runs[0]) for c in (cells[-1], cells[0]))
    return None if last is None or first is None else last - first


def decide_seeds(study: Study) -> dict:
    """Decide, once, each of ADAPTIVE's claims whose first-seed effect can be judged (above)."""
    from datagen.atomic import write_json_atomic

    decisions = seed_decisions(study)
    pooled = pooled_seed_sd(study)
    for claim in ADAPTIVE:
        effect = first_seed_effect(study, claim) if claim in study.claims else None
        if claim in decisions or effect is None or pooled is None or len(study.budget.seeds) < 2:
            continue
        threshold = max(SMALL_EFFECT, 2 * np.sqrt(2) * pooled[0])
        decisions[claim] = {"effect": effect, "seed_sd": pooled[0], "seed_sd_dof": pooled[1],
                            "threshold": float(threshold),
                            "seeds": 1 if abs(effect) >= threshold else len(study.budget.seeds)}
        write_json_atomic(study.work / "seeds.json", decisions)
        if study.ledger:
            record_in_ledger(study, None)
    return decisions


def plan_models(b: Budget, cells: list[Cell], claims: tuple[str, ...]) -> list[RunSpec]:
    """Claim 5: the first seed of the no-aug / all-aug runs of both networks on the image and
    object splits; claim 6: the first seed of each size."""
    chosen = []
    for cell in cells:
        first = cell.runs[0]
        if "5" in claims and cell.claim in ("1", "2") and first.split in ("image", "object"):
            chosen.append(first)
        if "6" in claims and cell.claim == "6":
            chosen.append(first)
    return list(dict.fromkeys(chosen))


# ------------------------------------------------------------------------ the estimates

def train_rate(study: Study, arch: str, px: int) -> float:
    """Measured optimizer steps/s (train steps with loader and validation overhead of 15%)."""
    rates = study.measured.get("train", {}).get("steps_per_s", {})
    guess = {"gqcnn2": 2.2, "improved": 0.95}[arch] * (32 / px) ** 2 * BATCH / study.budget.batch
    return rates.get(f"{arch}-{px}", guess) / 1.15


def estimated_rows(study: Study, data: DataSpec) -> int:
    built = study.measured.get("rows", {}).get(data.name)
    if built:
        return built
    objects = study.measured.get("meshes", {}).get("train", 0) or (
        study.budget.pybullet + study.budget.synth + 58)
    return int(objects * 1.2 * data.grasps * data.images)  # ~1.2 rows per grasp and image


def build_seconds(study: Study, data: DataSpec) -> float:
    """About 0.01 s per grasp and object and 1.6 ms per image on 2 cores (docs/performance.md),
    scaled by the measured probe when there is one."""
    b = study.budget
    objects = study.measured.get("meshes", {}).get("train", 0) or (b.pybullet + b.synth + 58)
    per_object = study.measured.get("build", {}).get("s_per_object_grasp", 0.01) * data.grasps
    per_object += 0.0016 * 8 * data.images * (data.px / 32) ** 2
    cores = max(os.cpu_count() or 2, 2)
    return 5 + objects * per_object * 2 / cores


def run_steps(study: Study, cells: list[Cell]) -> int:
    """Optimizer steps per run: the training share of the hours over the runs' measured cost."""
    b = study.budget
    if b.steps:
        return b.steps
    if b.epochs:
        return max(10, int(b.epochs * 0.8 * estimated_rows(study, main_data(b)) / b.batch))
    runs = unique_runs([c for c in cells if c.claim != "9"])  # claim 9 is beyond the hours
    datasets = {r.data for r in runs} | {r.score_labels for r in runs if r.score_labels}
    fixed = sum(build_seconds(study, d) for d in datasets) + 300 * (len(datasets) + 1)
    fixed += b.plan_share * b.hours * 3600 if plan_models(b, cells, study.claims) else 0
    fixed += sum(eval_seconds(study, r) for r in runs)
    per_step = sum(1 / train_rate(study, r.arch, r.data.px) for r in runs)
    return max(10, int((b.hours * 3600 - fixed) / max(per_step, 1e-9)))


def eval_seconds(study: Study, run: RunSpec) -> float:
    # two checkpoints on two sides (val scored twice): ~6 passes over 10% of the rows at ~8x
    # the training rate
    rows = 0.1 * estimated_rows(study, run.data)
    return 6 + 6 * rows / (8 * train_rate(study, run.arch, run.data.px) * study.budget.batch)


def trials_per_object(study: Study, models: int) -> int:
    b = study.budget
    cost = study.measured.get("plan", {}).get("s_per_trial", 2.0)
    if not models:
        return 0
    if b.trials:
        return b.trials
    fits = int(b.plan_share * b.hours * 3600 / (models * heldout_count(study) * cost))
    return int(np.clip(fits, 1, b.max_trials_per_object))


def planner_models(cells: list[Cell]) -> list[RunSpec]:
    """Claim 9: the GQ-CNN 2.0 trained on mesh-sampled data and the one on on-policy data."""
    return [c.runs[0] for c in cells if c.claim == "9"]


def frozen_run_steps(study: Study, cells: list[Cell]) -> int:
    """`run_steps`, fixed once the first training run starts (WORK/run-steps.json), so that
    every run of the study trains as long, however the estimates move afterwards."""
    path = study.work / "run-steps.json"
    if path.is_file():
        return int(json.loads(path.read_text())["steps"])
    return run_steps(study, cells)


def freeze_run_steps(study: Study, steps: int) -> int:
    from datagen.atomic import write_json_atomic

    path = study.work / "run-steps.json"
    if not path.is_file():
        write_json_atomic(path, {"steps": steps})
    return int(json.loads(path.read_text())["steps"])


def heldout_count(study: Study) -> int:
    return study.measured.get("meshes", {}).get("heldout", 0) or (
        len(study.budget.heldout_bundled) or study.budget.heldout)


def unique_runs(cells: list[Cell]) -> list[RunSpec]:
    return list(dict.fromkeys(r for c in cells for r in c.runs))


# ---------------------------------------------------------------------------- the steps

def study_steps(study: Study) -> list[Step]:
    """The study as named steps in an order that respects `needs`."""
    from study_actions import (build_step, heldout_step, import_step, measure_plan_step,
                               measure_train_step, plan_step, report_step, synth_step,
                               train_mesh_step, train_step)

    b = study.budget
    cells = design(b, study.claims, one_seed_claims(study))
    runs = unique_runs(cells)
    steps = []
    if b.pybullet:
        steps.append(Step("meshes-pybullet", "meshes", 60, lambda: import_step(study)))
    if b.synth:
        steps.append(Step("meshes-synth", "meshes", 0.2 * b.synth, lambda: synth_step(study)))
    steps.append(Step("meshes-heldout", "meshes", 2, lambda: heldout_step(study),
                      tuple(s.name for s in steps)))
    steps.append(Step("meshes-train", "meshes", 10, lambda: train_mesh_step(study),
                      ("meshes-heldout",)))
    steps.append(Step("measure-train", "measure", 60 if b.steps == 0 else 5,
                      lambda: measure_train_step(study, runs), ("meshes-train",)))
    datasets = list(dict.fromkeys([r.data for r in runs] +
                                  [r.score_labels for r in runs if r.score_labels]))
    budgeted = set(unique_runs([c for c in cells if c.claim != "9"]))
    in_budget = {r.data for r in budgeted} | {r.score_labels for r in budgeted if r.score_labels}
    for data in datasets:
        steps.append(Step(f"build-{data.name}", "build", build_seconds(study, data),
                          lambda d=data: build_step(study, d), ("meshes-train",),
                          extra=data not in in_budget))
    models = plan_models(b, cells, study.claims)
    if models and not b.steps:  # a fixed-steps budget plans its fixed trials unmeasured
        main = main_data(b)
        steps.append(Step("measure-plan", "measure", 120 if b.steps == 0 else 5,
                          lambda: measure_plan_step(study, main),
                          (f"build-{main.name}", "meshes-heldout")))
    n_steps = frozen_run_steps(study, cells)
    trials = trials_per_object(study, len(models))
    cost = study.measured.get("plan", {}).get("s_per_trial", 2.0)
    plans = {run: i for i, run in enumerate(models)}
    planners = set(planner_models(cells))
    seed_rank = {f"{kind}-{run.name}": b.seeds.index(run.seed)
                 for run in runs for kind in ("train", "plan", "planner")}
    for run in runs:  # each run's plan evaluations right after it, while its model is here
        needs = (f"build-{run.data.name}", "measure-train") + (
            (f"build-{run.score_labels.name}",) if run.score_labels else ())
        estimate = n_steps / train_rate(study, run.arch, run.data.px) + eval_seconds(study, run)
        steps.append(Step(f"train-{run.name}", "train", estimate,
                          lambda r=run: train_step(study, r, freeze_run_steps(study, n_steps)),
                          needs, extra=run not in budgeted, like=f"{run.arch}-{run.data.name}"))
        trained = (f"train-{run.name}",) + (() if b.steps else ("measure-plan",))
        if run in plans:
            policies = b.plan_policy + (",random,oracle" if plans[run] == 0 else "")
            steps.append(Step(f"plan-{run.name}", "plan", trials * heldout_count(study) * cost,
                              lambda r=run, p=policies: plan_step(study, r, trials, p), trained,
                              like=f"{run.arch}-{run.data.px}-{policies}"))
        if run in planners:
            steps.append(Step(f"planner-{run.name}", "plan",
                              6 * b.planner_trials * heldout_count(study) * cost,  # cem: ~6x
                              lambda r=run: plan_step(study, r, b.planner_trials,
                                                      b.planner_policies, tag="planner"),
                              trained, extra=True, like=f"planner-{run.arch}-{run.data.px}"))
    # Claim 9's runs and plans first (the planner's measure is wanted soonest), then the first
    # seed of every other 32 px run, so that a study stopped part way has a first reading of
    # every claim before it repeats any; then the later seeds claim by claim in the order of
    # `design` (the paper's claims 1 to 3, then 8 and 6), so that whole claims, with their
    # verdicts, come one after another rather than all at the end; claim 7's 64 px runs last
    # (each costs about seven 32 px runs). Claims 1 to 3's second seeds so still come before
    # those of claims 6 to 8 (decide_seeds waits for them). The sort is stable and a plan has
    # its run's key, so every step still follows the steps it needs.
    first = {f"{kind}-{r.name}" for r in planners for kind in ("train", "planner")}
    claim_rank = {}
    for i, cell in enumerate(cells):
        for run in cell.runs:
            for kind in ("train", "plan"):  # planner steps are all in `first`
                claim_rank.setdefault(f"{kind}-{run.name}", i)
    wide = {f"{kind}-{r.name}" for r in runs if r.data.px > 32 for kind in ("train", "plan")}

    def order(step: Step) -> tuple:
        if step.kind not in ("train", "plan") or step.name in first:
            return (0,)
        seed = seed_rank.get(step.name, 0)
        return (1, step.name in wide, seed > 0, claim_rank.get(step.name, 0) if seed else 0,
                seed)

    steps.sort(key=order)
    steps.append(Step("report", "report", 30, lambda: report_step(study, cells, models),
                      tuple(s.name for s in steps)))
    return estimated_from_ledger(study, steps)


def estimated_from_ledger(study: Study, steps: list[Step]) -> list[Step]:
    """`steps` with each step not done re-estimated by the done steps it is like (the same kind
    and `like`): the median of their seconds, as the machines that ran them ran them (a ledger's
    steps may come from other machines, and from loaded ones). The sizing estimates (measured
    rates of a short probe on this machine) stand where no such step is done yet, and are kept
    as `rated_s` where they are replaced."""
    import statistics

    spent: dict[tuple[str, str], list[float]] = {}
    for step in steps:
        if step.like and is_done(study, step.name):
            seconds = json.loads(step_file(study, step.name).read_text())["seconds"]
            spent.setdefault((step.kind, step.like), []).append(seconds)
    return [replace(step, estimate_s=statistics.median(spent[(step.kind, step.like)]),
                    rated_s=step.estimate_s)
            if (step.kind, step.like) in spent and not is_done(study, step.name) else step
            for step in steps]


def step_file(study: Study, name: str) -> Path:
    return study.work / "steps" / f"{name}.json"


def is_done(study: Study, name: str) -> bool:
    return step_file(study, name).is_file()


def load_measured(study: Study) -> None:
    """The stored measurements (measure-train, measure-plan, meshes, builds) the plan sizes by."""
    study.measured = {}
    for name, key in (("measure-train", "train"), ("measure-plan", "plan"),
                      ("meshes-train", "meshes")):
        if is_done(study, name):
            study.measured[key] = json.loads(step_file(study, name).read_text())["result"]
    if "meshes" in study.measured and is_done(study, "meshes-heldout"):
        held = json.loads(step_file(study, "meshes-heldout").read_text())["result"]
        study.measured["meshes"]["heldout"] = held["count"]
    rows = {}
    for path in sorted((study.work / "steps").glob("build-*.json")):
        result = json.loads(path.read_text())["result"]
        rows[result["dataset"]] = result["datapoints"]
    study.measured["rows"] = rows
    if "train" in study.measured:
        study.measured["build"] = study.measured["train"].get("build", {})


def print_plan(study: Study, steps: list[Step], show_done: bool = True) -> None:
    left = [s for s in steps if not is_done(study, s.name)]
    print(f"study {study.budget.name} in {study.work}: {len(steps) - len(left)} of "
          f"{len(steps)} steps done, {len(left)} left")
    by_kind: dict[str, list[float]] = {}
    for step in steps:
        done = is_done(study, step.name)
        seconds = json.loads(step_file(study, step.name).read_text())["seconds"] if done else None
        by_kind.setdefault(step.kind, [0.0, 0.0])[0 if done else 1] += (
            seconds if done else step.estimate_s)
        if show_done or not done:
            state = f"done ({seconds:.0f} s)" if done else f"left (~{step.estimate_s:.0f} s)"
            print(f"  {step.name:60s} {state}")
    for kind, (spent, rest) in by_kind.items():
        print(f"  {kind:8s} spent {spent / 3600:6.2f} h, left ~{rest / 3600:6.2f} h")
    cells = design(study.budget, study.claims, one_seed_claims(study))
    rows = estimated_rows(study, main_data(study.budget))
    n_steps = frozen_run_steps(study, cells)
    trials = trials_per_object(study, len(plan_models(study.budget, cells, study.claims)))
    print(f"  {n_steps} optimizer steps of batch {study.budget.batch} per run: "
          f"{n_steps * study.budget.batch / (0.8 * rows):.1f} epochs of the main dataset's "
          f"training side ({rows} rows{'' if rows in study.measured['rows'].values() else ', estimated'}); "
          f"{trials} plan eval trials per held-out object")
    decisions = seed_decisions(study)
    for claim in (c for c in ADAPTIVE if c in study.claims and len(study.budget.seeds) > 1):
        if claim in decisions:
            d = decisions[claim]
            print(f"  claim {claim}: first seed's effect {100 * d['effect']:+.1f} points against "
                  f"{100 * d['threshold']:.1f} (seed sd {100 * d['seed_sd']:.1f}): "
                  f"{'one seed' if d['seeds'] == 1 else 'all seeds'}")
        else:
            print(f"  claim {claim}: all seeds until its first seed's effect is known")
    extra = sum(s.estimate_s for s in left if s.extra)
    total = sum(v[1] for v in by_kind.values()) - extra
    b = study.budget
    sized = "" if b.epochs or b.steps else f" (budget {b.hours:g} h)"
    rated = sum(s.estimate_s if s.rated_s is None else s.rated_s for s in left if not s.extra)
    by_done = any(s.rated_s is not None for s in left)
    print(f"estimated compute left: {total / 3600:.2f} h{sized}"
          + (f" by the done steps like each (their seconds, on the machines that ran them); "
             f"{rated / 3600:.2f} h at this machine's measured rates (measure-train, "
             "measure-plan)" if by_done else
             " at this machine's measured rates"))
    if extra or any(s.extra for s in steps):
        print(f"claim 9 (the planner's data, beyond the budget): ~{extra / 3600:.2f} h left")


def write_step(study: Study, name: str, result: dict, seconds: float) -> None:
    from datagen.atomic import write_json_atomic
    from datagen.machine import platform_record

    cpu = platform_record()
    write_json_atomic(step_file(study, name), {"step": name, "seconds": seconds,
                                               "cpu": f"{cpu['cpu']} ({cpu['simd']})",
                                               "result": result})
    if study.ledger:
        record_in_ledger(study, name)


# ---------------------------------------------------------------------------- the ledger
# A study's results are small, its data and models are not: `--ledger DIR` keeps a copy of
# every finished step's result in DIR (a folder of the checkout, committed), so that the study
# goes on from another machine with an empty --work. There the meshes and datasets are made
# again (each build's rows follow its meshes, config and seed: docs/pipeline.md), and every
# other step the ledger holds counts as done, except a training run whose model a step not yet
# in the ledger still needs (it trains again).

REMADE = ("meshes-", "build-", "measure-", "report")  # files the later steps read; this
# machine's rates (a measurement that sizes the study is taken from the ledger, above)


FROZEN = ("budget.json", "run-steps.json", "seeds.json")  # decisions kept beside the steps


def record_in_ledger(study: Study, name: str | None) -> None:
    """Copy step `name`'s result (None: only the decisions, FROZEN) to the ledger."""
    from datagen.atomic import write_text_atomic

    ledger = study.ledger
    if name is not None:
        write_text_atomic(ledger / "steps" / f"{name}.json", step_file(study, name).read_text())
    for extra in FROZEN:
        if (study.work / extra).is_file():
            write_text_atomic(ledger / extra, (study.work / extra).read_text())


def import_ledger(study: Study) -> list[str]:
    """Take as done the ledger's steps this work folder lacks (see above); return their names."""
    ledger = study.ledger
    held = {p.stem: p for p in sorted((ledger / "steps").glob("*.json"))}
    if not held:
        return []
    (study.work / "steps").mkdir(parents=True, exist_ok=True)
    for name in FROZEN[1:]:
        if (ledger / name).is_file() and not (study.work / name).is_file():
            (study.work / name).write_text((ledger / name).read_text())
    taken = []

    def take(name: str) -> None:
        step_file(study, name).write_text(held[name].read_text())
        taken.append(name)

    b = study.budget
    sizing = {"measure-train": not (b.steps or b.epochs), "measure-plan": not b.trials}
    for name, sizes in sizing.items():  # a measurement that sizes the study comes from the
        if sizes and name in held and not is_done(study, name):  # ledger; else it is made
            take(name)  # again here, for this machine's estimates
    load_measured(study)
    steps = study_steps(study)
    users = {s.name: [t.name for t in steps if s.name in t.needs and t.kind != "report"]
             for s in steps}
    for step in steps:
        name = step.name
        if name not in held or is_done(study, name) or name.startswith(REMADE):
            continue
        if step.kind == "train" and not all(u in held or is_done(study, u)
                                            for u in users[name]):
            continue  # its model is still needed here: train it again
        take(name)
    return taken


def check_build_against_ledger(study: Study, name: str, theirs: dict | None) -> None:
    """A dataset made again here should hold the ledger's rows (`theirs`: the ledger's copy of
    the step, read before this machine's result replaced it); say so where it does not."""
    if theirs is None:
        return
    mine = json.loads(step_file(study, name).read_text())["result"]
    keys = ("datapoints", "positives")
    a = {k: mine["totals"].get(k) for k in keys}
    b = {k: theirs["result"]["totals"].get(k) for k in keys}
    if a != b:
        print(f"[study] note: {name} here holds {a}, the ledger's ({theirs.get('cpu')}) "
              f"{b}: ray hits or floating point differ between the CPUs in a few items; "
              "the runs taken from the ledger were trained on its rows.", flush=True)


def run_study(study: Study, max_steps: int | None = None) -> int:
    """Run the steps not yet done, re-planning after each; return the number run."""
    ran = 0
    while max_steps is None or ran < max_steps:
        load_measured(study)
        decide_seeds(study)
        steps = study_steps(study)
        todo = [s for s in steps if not is_done(study, s.name)]
        if not todo:
            break
        step = todo[0]
        missing = [n for n in step.needs if not is_done(study, n)]
        assert not missing, f"{step.name} needs {missing}"  # the list is in dependency order
        left = sum(s.estimate_s for s in todo)
        print(f"[study] {step.name} ({len(todo)} steps left, ~{left / 3600:.2f} h)", flush=True)
        held = study.ledger / "steps" / f"{step.name}.json" if study.ledger else None
        theirs = json.loads(held.read_text()) if held and held.is_file() else None
        start = time.perf_counter()
        result = step.action()
        write_step(study, step.name, result, time.perf_counter() - start)  # replaces `held`
        if step.kind == "build":
            check_build_against_ledger(study, step.name, theirs)
        if study.ledger and step.kind == "report":
            copy_report_to_ledger(study)
        ran += 1
    return ran


def complete_claims(study: Study, cells: list[Cell]) -> list[str]:
    """The claims whose every run (and, for claim 5, every plan) is done: claim 4 reads claim
    2's runs, claim 5 claims 1 and 2's plans."""
    done = {c.claim for c in cells} - {c.claim for c in cells if not all(
        is_done(study, f"train-{r.name}") for r in c.runs)}
    if "2" in done and "4" in study.claims:
        done.add("4")
    models = plan_models(study.budget, cells, study.claims)
    if "5" in study.claims and {"1", "2"} <= done and all(
            is_done(study, f"plan-{r.name}") for r in models if r.train_share == 1.0):
        done.add("5")
    if "6" in done and not all(is_done(study, f"plan-{r.name}") for r in models
                               if r.train_share != 1.0):
        done.discard("6")
    if "9" in done and not all(is_done(study, f"planner-{r.name}")
                               for r in planner_models(cells)):
        done.discard("9")
    return sorted(done & set(study.claims))


def partial_report(study: Study) -> list[str]:
    """study.json and figures/ from the claims that are complete (`--report`)."""
    from study_report import write_report

    cells = design(study.budget, study.claims, one_seed_claims(study))
    claims = complete_claims(study, cells)
    kept = [c for c in cells if c.claim in claims or (c.claim == "2" and "4" in claims)]
    models = [r for r in plan_models(study.budget, cells, study.claims)
              if is_done(study, f"plan-{r.name}")]
    finished = [r.name for r in unique_runs(cells) if is_done(study, f"train-{r.name}")]
    write_report(study, kept, models, main_data(study.budget), complete=claims,
                 also_runs=finished)
    if study.ledger:
        copy_report_to_ledger(study)
    return claims


def copy_report_to_ledger(study: Study) -> None:
    import shutil

    for name in ("study.json", "timings.json"):
        shutil.copyfile(study.work / name, study.ledger / name)
    (study.ledger / "figures").mkdir(exist_ok=True)
    for figure in (study.work / "figures").glob("*.png"):
        shutil.copyfile(figure, study.ledger / "figures" / figure.name)


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # from the shell: the study trains in this process, so it takes the allocator
        from datagen.allocator import run_under_allocator

        run_under_allocator("study")
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", required=True, help="folder of the study's data, runs and "
                        "results (outside the checkout); rerun with it to resume")
    parser.add_argument("--budget", choices=tuple(BUDGETS), default="cpu")
    parser.add_argument("--claims", default="1,2,3,4,5,6,7,8,9", help="comma list of claims")
    parser.add_argument("--status", action="store_true", help="print done and left, run nothing")
    parser.add_argument("--dry-run", action="store_true", help="list the plan, run nothing")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    parser.add_argument("--wheel", help="pybullet wheel for `datagen meshes import --wheel`")
    parser.add_argument("--pybullet-meshes", help="a folder `datagen meshes import pybullet` "
                        "wrote, copied instead of importing (a machine without internet)")
    parser.add_argument("--ledger", help="a folder (in the checkout, committed) that keeps a "
                        "copy of every finished step's result; with an empty --work the study "
                        "goes on from it on another machine, making only the data again")
    parser.add_argument("--report", action="store_true", help="write study.json and the "
                        "figures from the claims that are complete, run nothing")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    work = Path(args.work).resolve()
    if work == REPO or REPO in work.parents:
        print(f"study: --work {work} is inside the checkout; give a folder outside it.",
              file=sys.stderr)
        return 2
    claims = tuple(c.strip() for c in args.claims.split(",") if c.strip())
    ledger = Path(args.ledger).resolve() if args.ledger else None
    study = Study(work, BUDGETS[args.budget], claims, args.wheel, args.pybullet_meshes, ledger)
    recorded = json.loads(json.dumps({"budget": asdict(study.budget), "claims": list(claims)}))
    for folder, flag in ((work, "--work"), (ledger, "--ledger")):
        budget_file = folder / "budget.json" if folder else None
        if budget_file and budget_file.is_file() and not extends(
                json.loads(budget_file.read_text()), recorded):
            print(f"study: {folder} holds a study with another --budget or --claims; give "
                  f"those or another {flag}.", file=sys.stderr)
            return 2
    if args.dry_run:
        load_measured(study)
        print_plan(study, study_steps(study))
        return 0
    work.mkdir(parents=True, exist_ok=True)
    (work / "budget.json").write_text(json.dumps(recorded))
    if ledger:
        ledger.mkdir(parents=True, exist_ok=True)
        taken = import_ledger(study)
        if taken:
            print(f"[study] {len(taken)} steps taken from the ledger {ledger}", flush=True)
        for path in sorted((work / "steps").glob("*.json")):  # done before the ledger was named
            if not (ledger / "steps" / path.name).is_file():
                record_in_ledger(study, path.stem)
    if args.status:
        load_measured(study)
        print_plan(study, study_steps(study))
        return 0
    if args.report:
        claims_done = partial_report(study)
        report = json.loads((work / "study.json").read_text())
        print(f"study: {work / 'study.json'} holds claims {', '.join(claims_done) or 'none'} "
              f"and {len(report['runs'])} finished runs (test side, best checkpoint):")
        for name, run in report["runs"].items():
            test = run["test"]
            print(f"  {name:58s} acc {test['accuracy']:.4f}  AUC {test['auc']:.4f}  ECE "
                  f"{test['ece']:.4f} -> {test['calibrated']['ece']:.4f} (T "
                  f"{test['temperature']:.3f}), {test['n']} rows, val acc "
                  f"{run['val']['accuracy']:.4f}")
        from study_report import intervals

        def span(interval) -> str:
            return f" [{100 * interval[0]:+.1f}, {100 * interval[1]:+.1f}]" if interval else ""

        for key, v in report["verdicts"].items():
            paper = "" if v["paper"] is None else f", paper {100 * v['paper']:+.1f}"
            pair = v.get("paired_interval")
            paired = f" (paired by seed{span(pair)})" if pair else ""
            print(f"  claim {key}: ours {100 * v['ours']:+.1f} points{span(v['interval'])}"
                  f"{paper}: {v['verdict']}{paired}")
        for key, d in report["differences"].items():  # the rest: claims 6 to 8, the ablation's
            if key in report["verdicts"]:
                continue
            interval, pair = intervals(d)
            paired = f" (paired by seed{span(pair)})" if pair else ""
            print(f"  claim {key}: {100 * d['difference']:+.1f} points{span(interval)}{paired}")
        late = report["still_learning"]
        print(f"  {late['best_in_last_tenth']} of {late['runs']} runs chose a checkpoint in "
              "their last tenth of steps (still learning when they stopped)")
        return 0
    run_study(study, args.max_steps)
    load_measured(study)
    print_plan(study, study_steps(study), show_done=False)
    return 0


def extends(old: dict, new: dict) -> bool:
    """Whether a study recorded as `old` (budget.json) may go on as `new`: the same value of
    every budget field it recorded (fields added since keep their defaults) and every claim it
    had (claims may be added: their steps are new, the done ones keep their names)."""
    return (all(new["budget"].get(key) == value for key, value in old["budget"].items())
            and set(old["claims"]) <= set(new["claims"]))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


if __name__ == "__main__":
    sys.exit(main())
