"""benchmarks/study.py's last step: WORK/study.json (every claim's table, the differences it
tests, calibration before and after temperature scaling, planning) and WORK/figures/*.png.

study.json holds no timings and no paths outside WORK, so a study interrupted and resumed
writes the same file as one that ran through; seconds are in WORK/timings.json."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from study import PAPER, Study
from train.metrics import ece_noise_floor

METRICS = ("accuracy", "auc", "ap", "ece")


def _step_path(study: Study, name: str) -> Path:
    """A step's result file: the work folder's, else (a partial report before the data is made
    again on this machine) the ledger's."""
    path = study.work / "steps" / f"{name}.json"
    if not path.is_file() and study.ledger and (study.ledger / "steps" / path.name).is_file():
        return study.ledger / "steps" / path.name
    return path


def _result(study: Study, name: str) -> dict:
    return json.loads(_step_path(study, name).read_text())["result"]


def _built(study: Study) -> list[str]:
    folders = [study.work / "steps"] + ([study.ledger / "steps"] if study.ledger else [])
    return sorted({p.stem for f in folders for p in f.glob("build-*.json")})


def _stats(values: list[float]) -> dict:
    values = [float(v) for v in values]
    sd = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return {"mean": float(np.mean(values)), "sd": sd, "n": len(values), "values": values}


def _cell_row(study: Study, cell) -> dict:
    results = [_result(study, f"train-{r.name}") for r in cell.runs]
    row = dict(cell.row, seeds=[r.seed for r in cell.runs], runs=[r.name for r in cell.runs])
    for metric in METRICS:
        row[f"test_{metric}"] = _stats([x["test"][metric] for x in results])
    row["val_accuracy"] = _stats([x["val"]["accuracy"] for x in results])
    row["chosen_step"] = [x["test"]["checkpoint_step"] for x in results]
    row["steps"] = results[0]["steps"]
    row["epochs"] = _stats([x["epochs"] for x in results])
    row["test_rows"] = [x["rows"]["test"] for x in results]
    row["test_objects"] = [x["objects"]["test"] for x in results]
    row["train_objects"] = [x["objects"]["train"] for x in results]
    row["test_positive_rate"] = _stats([x["test"]["positive_rate"] for x in results])
    return row


def _difference(a: dict, b: dict, metric: str = "test_accuracy") -> dict:
    """a - b of the seed means, with the standard error of that difference from the sample sds
    (None with one seed) and its Welch-Satterthwaite degrees of freedom (the verdicts' rule);
    and, where both arms ran the same seeds, the paired difference's: a run's split follows its
    seed, so both arms of one seed train and test on the same ids, and the spread that the split
    adds to each arm cancels in their per-seed difference (`paired`, beside the rule, not in it)."""
    x, y = a[metric], b[metric]
    arms = [{k: arm[k] for k in ("mean", "sd", "n")} for arm in (x, y)]
    if x["sd"] is None or y["sd"] is None:
        return {"difference": x["mean"] - y["mean"], "se": None, "dof": None, "paired": None,
                "arms": arms}
    vx, vy = x["sd"] ** 2 / x["n"], y["sd"] ** 2 / y["n"]
    se = math.sqrt(vx + vy)
    dof = ((vx + vy) ** 2 / (vx ** 2 / (x["n"] - 1) + vy ** 2 / (y["n"] - 1))
           if vx + vy > 0 else float(x["n"] + y["n"] - 2))
    paired = None
    if a.get("seeds") is not None and a.get("seeds") == b.get("seeds"):
        each = np.subtract(x["values"], y["values"])
        paired = {"se": float(np.std(each, ddof=1) / math.sqrt(len(each))),
                  "dof": float(len(each) - 1), "per_seed": [float(d) for d in each]}
    return {"difference": x["mean"] - y["mean"], "se": se, "dof": dof, "paired": paired,
            "arms": arms}


# The verdict rules, fixed before the study's results were read (2026-12-21). Each compared
# difference of the paper's claims 1 to 4, with the paper's figure and the kind of its claim:
# "higher" / "lower" (the first arm beats / trails the second) or "same" (the paper's arms within
# a point of each other). A directional claim is reproduced when the 95% interval of our
# difference (t with Welch's degrees of freedom) lies on the paper's side of 0, not reproduced
# when it lies on the other side, else inconclusive; a "same" claim is reproduced when the
# interval lies within +-EQUIVALENCE, not reproduced when it lies outside it, else inconclusive.
# Claims 2 to 4 are about augmentation as a regulariser: where such a claim is not reproduced or
# inconclusive (with an interval) and most of the no-augmentation runs were still improving at
# their last validations (their chosen step in the last tenth), the verdict is "not testable at
# this budget" instead, with that count.
EQUIVALENCE = 0.02
PAPER_CLAIMS = {
    "1: improved - gqcnn2, image": ("higher", 0.967 - 0.922),
    "1: improved - gqcnn2, pose": ("same", 0.882 - 0.889),
    "1: improved - gqcnn2, object": ("same", 0.867 - 0.859),
    "2: all - none, image": ("lower", 0.958 - 0.967),
    "2: all - none, pose": ("higher", 0.897 - 0.882),
    "2: all - none, object": ("higher", 0.880 - 0.867),
    "3: sym,multz - sym,mult, image": ("higher", 0.9603 - 0.9464),
    "4: ECE all - none, image": ("lower", None),  # the paper's figure: no numbers, a picture
    "4: ECE all - none, pose": ("lower", None),
    "4: ECE all - none, object": ("lower", None),
}


def _interval(d: dict) -> tuple[float, float] | None:
    from scipy.stats import t

    if d["se"] is None or d["dof"] is None:
        return None
    half = float(t.ppf(0.975, max(d["dof"], 1.0))) * d["se"]
    return d["difference"] - half, d["difference"] + half


def intervals(d: dict) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """A difference's 95% intervals: Welch's over the seeds, and paired by seed (None where a
    side has too few seeds)."""
    paired = d.get("paired")
    return _interval(d), (_interval(paired | {"difference": d["difference"]}) if paired else None)


def _verdicts(differences: dict, tables: dict) -> dict:
    """Every claim-1-to-4 difference present: the paper's figure, ours with its 95% interval,
    and the verdict by the rules above."""
    none_runs = [row for row in tables.get("2", []) if row["aug"] == "none"]
    late = sum(step >= 0.9 * row["steps"] for row in none_runs for step in row["chosen_step"])
    total = sum(len(row["chosen_step"]) for row in none_runs)
    out = {}
    for key, (kind, paper) in PAPER_CLAIMS.items():
        if key not in differences:
            continue
        d = differences[key]
        interval, paired = intervals(d)
        if interval is None:
            verdict = "inconclusive (one seed)"
        elif kind == "same":
            verdict = ("reproduced" if -EQUIVALENCE < interval[0] and interval[1] < EQUIVALENCE
                       else "not reproduced" if interval[0] >= EQUIVALENCE
                       or interval[1] <= -EQUIVALENCE else "inconclusive")
        else:
            sign = 1 if kind == "higher" else -1
            low, high = sorted((sign * interval[0], sign * interval[1]))
            verdict = ("reproduced" if low > 0 else "not reproduced" if high < 0
                       else "inconclusive")
        if verdict in ("not reproduced", "inconclusive") and key[0] in "234" and late > total / 2:
            verdict = (f"not testable at this budget ({late} of {total} no-augmentation runs "
                       "chose a step in their last tenth: still learning)")
        # the count goes with every verdict of claims 2 to 4, "reproduced" included: a network
        # still learning also favours "augmentation costs a little" on the image split
        caveat = (f"{late} of {total} no-augmentation runs chose a step in their last tenth"
                  if key[0] in "234" and total else None)
        out[key] = {"claim": kind, "paper": paper, "ours": d["difference"],
                    "still_learning": caveat,
                    "interval": list(interval) if interval else None, "verdict": verdict,
                    "paired_interval": list(paired) if paired else None,
                    "arms": d.get("arms"), "se": d["se"], "dof": d["dof"]}
    return out


def _find(rows: list[dict], **match) -> dict | None:
    for row in rows:
        if all(row.get(k) == v for k, v in match.items()):
            return row
    return None


def _differences(tables: dict) -> dict:
    out = {}
    t = tables.get("1", [])
    for split in ("image", "pose", "object"):
        a, b = _find(t, arch="improved", split=split), _find(t, arch="gqcnn2", split=split)
        if a and b:
            out[f"1: improved - gqcnn2, {split}"] = _difference(a, b)
    t = tables.get("2", [])
    for split in ("image", "pose", "object"):
        a, b = _find(t, aug="all", split=split), _find(t, aug="none", split=split)
        if a and b:
            out[f"2: all - none, {split}"] = _difference(a, b)
    for split in ("image", "pose", "object"):  # 4: calibration, the same runs as claim 2
        a, b = _find(t, aug="all", split=split), _find(t, aug="none", split=split)
        if a and b:
            out[f"4: ECE all - none, {split}"] = _difference(a, b, "test_ece")
    t = tables.get("3", [])
    a, b = _find(t, aug="sym,multz"), _find(t, aug="sym,mult")
    if a and b:
        out["3: sym,multz - sym,mult, image"] = _difference(a, b)
    for first, second in (("sym,mult", "none"), ("all", "sym,multz")):  # the ablation's other
        a, b = _find(t, aug=first), _find(t, aug=second)  # steps (paper -2.1 and -0.3),
        if a and b:  # reported beside the claim's comparison, not judged
            out[f"3: {first} - {second}, image"] = _difference(a, b)
    t = tables.get("6", [])
    if len(t) > 1:
        out[f"6: all - {t[0]['train_share']:g} of the training objects, object"] = _difference(
            t[-1], t[0])
    t = tables.get("7", [])
    a, b = _find(t, px=64), _find(t, px=32)
    if a and b:
        out["7: 64 px - 32 px, object"] = _difference(a, b)
    t = tables.get("8", [])
    a, b = _find(t, train_labels="default"), _find(t, train_labels="fixed25")
    gap_rows = tables.get("1", [])
    image, obj = (_find(gap_rows, arch="improved", split=s) for s in ("image", "object"))
    if a and b:
        out["8: converged - fixed25 labels, object"] = _difference(a, b)
        if image and obj:
            out["8: object-split gap (image - object), improved, no aug"] = _difference(image, obj)
    return out


def _calibration(study: Study, runs: list) -> list[dict]:
    """Every run: ECE before and after the temperature (fitted on validation) on both sides."""
    rows = []
    for name in runs:
        r = _result(study, f"train-{name}")
        rows.append({"run": name, "temperature": r["test"]["temperature"],
                     "val_ece": r["val"]["ece"], "val_ece_T": r["val"]["calibrated"]["ece"],
                     "val_ece_T_held_out": r["val"].get("calibrated_held_out", {}).get("ece"),
                     "test_ece": r["test"]["ece"], "test_ece_T": r["test"]["calibrated"]["ece"],
                     "val_ece_noise_floor": ece_noise_floor(r["val"]["reliability"]),
                     "test_ece_noise_floor": ece_noise_floor(r["test"]["reliability"]),
                     # calibration in the large (a floor of the ECE no temperature lowers)
                     "test_bias": r["test"]["mean_probability"] - r["test"]["positive_rate"],
                     "test_bias_T": (r["test"]["calibrated"]["mean_probability"]
                                     - r["test"]["positive_rate"]),
                     "val_bias": r["val"]["mean_probability"] - r["val"]["positive_rate"],
                     "val_positive_rate": r["val"]["positive_rate"],
                     "test_positive_rate": r["test"]["positive_rate"],
                     "test_predicted_positive_rate": r["test"]["predicted_positive_rate"],
                     "val_loss": r["val"]["loss"], "val_loss_T": r["val"]["calibrated"]["loss"],
                     "test_loss": r["test"]["loss"], "test_loss_T": r["test"]["calibrated"]["loss"]})
    return rows


def _temperature_summary(rows: list[dict]) -> dict | None:
    """When the temperature fitted on validation helps on test, over the runs: how often it
    lowers or raises the test ECE and the test NLL (which it minimises on validation), the mean
    changes, and whether the ECE's change follows the gap between the sides' positive rates or
    the test side's calibration in the large (Spearman's rho; docs/training.md, "When
    temperature scaling helps": a rate gap is an ECE floor no temperature lowers); and the same
    counts by the temperature itself (`by_temperature`: a network that validation finds
    under-confident, T below TEMPERATURE_BANDS[0], about right, or over-confident, T above
    TEMPERATURE_BANDS[1])."""
    if not rows:
        return None
    ece = [r["test_ece_T"] - r["test_ece"] for r in rows]
    nll = [r["test_loss_T"] - r["test_loss"] for r in rows]
    gap = [abs(r["val_positive_rate"] - r["test_positive_rate"]) for r in rows]
    bias = [abs(r["test_bias"]) for r in rows]
    return {"runs": len(rows), "ece_lowered": sum(d < 0 for d in ece),
            "ece_raised": sum(d > 0 for d in ece), "mean_ece_change": float(np.mean(ece)),
            "nll_lowered": sum(d < 0 for d in nll), "mean_nll_change": float(np.mean(nll)),
            "temperatures": [r["temperature"] for r in rows],
            "ece_change_vs_rate_gap": _rank_correlation(gap, ece),
            "ece_change_vs_test_bias": _rank_correlation(bias, ece),
            "test_ece_above_noise_floor": sum(r["test_ece"] > r["test_ece_noise_floor"]
                                              for r in rows),
            "by_temperature": _by_temperature(rows, ece)}


TEMPERATURE_BANDS = (0.9, 1.1)


def _by_temperature(rows: list[dict], ece: list[float]) -> dict:
    """The test ECE's change under the validation temperature, by the temperature's band."""
    low, high = TEMPERATURE_BANDS
    bands = {f"T < {low}": lambda t: t < low, f"{low} <= T <= {high}": lambda t: low <= t <= high,
             f"T > {high}": lambda t: t > high}
    out = {}
    for band, inside in bands.items():
        changes = [d for r, d in zip(rows, ece) if inside(r["temperature"])]
        out[band] = {"runs": len(changes), "ece_lowered": sum(d < 0 for d in changes),
                     "mean_ece_change": float(np.mean(changes)) if changes else None}
    return out


def _planning(study: Study, models: list) -> list[dict]:
    rows = []
    for run in models:
        step = _step_path(study, f"plan-{run.name}")
        if not step.is_file():
            continue
        plan, train = json.loads(step.read_text())["result"], _result(study, f"train-{run.name}")
        rows.append({"run": run.name, "split": run.split, "arch": run.arch, "aug": run.aug,
                     "train_share": run.train_share, "val_accuracy": train["val"]["accuracy"],
                     "test_accuracy": train["test"]["accuracy"], "test_auc": train["test"]["auc"],
                     "objects": plan["objects"], "trials": plan["trials"],
                     "policies": plan["policies"]})
    return rows


def _planner(study: Study, cells) -> list[dict]:
    """Claim 9: each policy's success on the held-out objects with GQ-CNN 2.0 trained on mesh
    grasps or on-policy data (the planner's own candidates beside the mesh grasps)."""
    rows = []
    for cell in cells:
        run = cell.runs[0]
        step = _step_path(study, f"planner-{run.name}")
        if cell.claim != "9" or not step.is_file():
            continue
        plan, train = json.loads(step.read_text())["result"], _result(study, f"train-{run.name}")
        rows.append({"train_data": cell.row["train_data"], "run": run.name,
                     "train_rows": train["rows"]["train"],
                     "train_objects": train["objects"]["train"],
                     "test_accuracy": train["test"]["accuracy"], "test_auc": train["test"]["auc"],
                     "objects": plan["objects"], "trials": plan["trials"],
                     "policies": plan["policies"]})
    return rows


def _still_learning(study: Study, runs: list) -> dict:
    """How many runs validation chose a checkpoint of in their last tenth of steps: runs that
    were still improving when they stopped (underfit), where a regulariser such as augmentation
    is expected to cost accuracy rather than win it."""
    results = {name: _result(study, f"train-{name}") for name in runs}
    late = [name for name, r in results.items()
            if r["test"]["checkpoint_step"] >= 0.9 * r["steps"]]
    return {"runs": len(runs), "best_in_last_tenth": len(late), "names": late}


def _seed_decisions(study: Study) -> dict:
    """Claims 6 to 8: their first seed's effect, the threshold, and the seeds run (study.py's
    decide_seeds)."""
    from study import seed_decisions

    held = seed_decisions(study)
    if not held and study.ledger and (study.ledger / "seeds.json").is_file():
        return json.loads((study.ledger / "seeds.json").read_text())  # a partial report
    return held


def _rank_correlation(x: list[float], y: list[float]) -> float | None:
    """Spearman's rho, tied values taking their mean rank (success rates of a few hundred trials
    tie); None under 3 pairs or where either side is constant (no order to correlate)."""
    from scipy.stats import spearmanr

    if len(x) < 3 or len(set(x)) < 2 or len(set(y)) < 2:
        return None
    return float(spearmanr(x, y).statistic)


def write_report(study: Study, cells, models, main_spec, complete: list | None = None,
                 also_runs: tuple = ()) -> dict:
    """study.json and the figures from `cells` (all of the study's, or those of the claims in
    `complete`, a partial report: benchmarks/study.py --report, whose `runs` and `calibration`
    also hold the finished runs of the claims not complete, `also_runs`)."""
    tables: dict[str, list] = {}
    for cell in cells:
        tables.setdefault(cell.claim, []).append(_cell_row(study, cell))
    runs = list(dict.fromkeys([r.name for c in cells for r in c.runs] + list(also_runs)))
    planning = _planning(study, models)
    differences = _differences(tables)
    policy = study.budget.plan_policy
    calibration = _calibration(study, runs)
    planned = {p["run"]: p["policies"][policy] for p in planning}
    for row in tables.get("6", []):  # claim 6 asks for planning as the objects grow: seed 0's
        plan = planned.get(row["runs"][0])
        row["plan_success"] = None if plan is None else {
            "policy": policy, "success_rate": plan["success_rate"], "ci95": plan["ci95"],
            "trials": plan["trials"], "run": row["runs"][0]}
    full = [p for p in planning if p["train_share"] == 1.0]  # claim 5: claim 6's smaller
    success = [p["policies"][policy]["success_rate"] for p in full]  # shares are its own
    report = {
        "budget": asdict(study.budget), "claims": list(study.claims),
        "complete_claims": list(study.claims) if complete is None else list(complete),
        "datasets": {name[len("build-"):]: {k: v for k, v in _result(study, name).items()
                                             if k != "stage_seconds"}
                     for name in _built(study)},
        "meshes": {k: _result(study, f"meshes-{k}") for k in ("heldout", "train")},
        "steps_per_run": tables and next(iter(tables.values()))[0]["steps"],
        "tables": tables, "paper": PAPER, "differences": differences,
        "verdicts": _verdicts(differences, tables),
        "calibration": calibration, "temperature": _temperature_summary(calibration),
        "planning": planning,
        "planner": _planner(study, cells),
        "still_learning": _still_learning(study, runs),
        "planning_rank_correlation": {
            "val_accuracy": _rank_correlation([p["val_accuracy"] for p in full], success),
            "test_accuracy": _rank_correlation([p["test_accuracy"] for p in full], success)},
        "runs": {name: _result(study, f"train-{name}") for name in runs},
        "seed_decisions": _seed_decisions(study),
    }
    from study_figures import write_figures

    report["figures"] = write_figures(study.work / "figures", tables, report, planning, policy)
    (study.work / "study.json").write_text(json.dumps(report, indent=1, default=float))
    timings = {p.stem: {k: json.loads(p.read_text()).get(k) for k in ("seconds", "cpu")}
               for p in sorted((study.work / "steps").glob("*.json"))}
    (study.work / "timings.json").write_text(json.dumps(timings, indent=1))
    return {"study": "study.json", "figures": sorted(report["figures"])}
