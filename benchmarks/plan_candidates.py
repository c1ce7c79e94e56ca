"""Where a planner loses to the oracle: every candidate of `plan eval`'s trials, scored by one
or more networks and judged by the physics.

`plan eval` reports what each policy picked; this script keeps what each policy chose from. For
each trial (the same scenes as `plan eval --seed`) it draws the candidates `rank50` draws (the
sampler with rank50's planning seed, so the first 50 are exactly rank50's candidates and its
pick is the best-scored of them), scores all of them with every model, runs the image's
free-space check (`plan: {free_space: true}`) on them, and judges every one as `plan eval` judges
a planned grasp: collision with gripper and table, robust quality by `--samples` perturbations,
success above the models' label threshold. From that table it reports, per model (and their
mean, when several are given):

- AUC of the score for success over all candidates, over the collision-free ones (does the
  network tell grasps that hold from grasps that slip?), and the mean AUC within a trial (what
  ranking needs: one scene's candidates against each other), over all of a trial's candidates,
  its collision-free ones, and its clear cases (collision-free at twice the threshold or more
  against half of it or less);
- the success of the best-scored candidate among the first K (K = 50 is `rank50`), with and
  without the free-space check, beside the best any scorer could do (a success among the first
  K: the oracle at K) and a random pick (the candidates' success rate);
- why the best-scored pick failed (it collides, or holds at or below the threshold);
- success against the predicted probability on candidates (the network's calibration where it
  plans, not on its test rows);
- what the image alone says of a grasp's place on the object (`image_features`: distance from
  the object's centroid, jaw axis against its major axis, the angle at which the jaws meet the
  surface), the success of collision-free candidates by it, and whether a second-stage ranker
  on the score and those cues, fitted on half of the objects, picks better on the other half
  (`rerank`).

    python benchmarks/plan_candidates.py --model RUN[,RUN...] --meshes HELDOUT --trials 180 \\
        --out DIR [--candidates 250] [--samples 100] [--config eval.yaml]

With `--fit-rerank FILE` it also writes the planner's second stage (`plan.rerank`,
plan/rerank.py) for one of the models (`--fit-for RUN`, default the first): a logistic regression
of success on the score's logit and the image's cues over the candidates that pass the
free-space check (`--fit-for RUN,RUN`: for the ensemble of those runs, the mean of their
probabilities, to serve `plan --model RUN,RUN`). Fit it on training objects
(`--training-meshes` lets --meshes be the models' own: a folder of some of the training
meshes), never on the held-out ones it is measured on:

    python benchmarks/plan_candidates.py --model RUN --meshes TRAIN_SUBSET --trials 180 \\
        --out DIR --training-meshes --fit-rerank rerank.json
    plan eval --model RUN --meshes HELDOUT --trials 180 --out EVAL --policy rank50,fast \\
        --rerank rerank.json

`--split-side val` takes the meshes of --meshes (then the folder of the training meshes) whose
objects are on the validation side of the first model's object split, objects it never trained
on (docs/planning.md, "Choosing before measuring").

Resumable: each trial's table is DIR/trials/NNNNN.npz, written whole or not at all, and a rerun
with the same arguments scores only the trials that are missing. A rerun with more runs after
the same --model list scores the tables' candidates with the new runs only, without judging
them again (minutes instead of the physics' half hour): how a reranker is fitted for a newly
trained network on tables made for an older one. DIR/report.json and
DIR/candidates.png hold the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.atomic import atomic_write  # noqa: E402
from datagen.config import ConfigError  # noqa: E402
from datagen.shards import DatasetError  # noqa: E402
from plan.config import load_eval_config  # noqa: E402
from plan.evaluate import (EvalError, _policy_key, grasp_outcomes, load_heldout,  # noqa: E402
                           object_mask, refuse_training_meshes, side_meshes, trial_scene,
                           with_new_defaults)
from plan.grasps import SurfaceCheck, sample_image_grasps, surface_depth  # noqa: E402
from plan.rerank import (INPUTS, RerankError, Reranker, checkpoint_digest,  # noqa: E402
                         fit_logistic, image_cues, jaw_contact_angles, model_runs,
                         rerank_inputs)
from train.metrics import roc_auc  # noqa: E402

TOP_K = (10, 50, 250)
BINS = np.linspace(0.0, 1.0, 11)
FEATURES = ("centroid_distance", "axis_alignment", "contact_angle")
FREE, TABLE, OBJECT = 0, 1, 2  # what a candidate's gripper meets first (`collides_with`)


def collides_with(scene, obj, grasps, collision_free: np.ndarray) -> np.ndarray:
    """(n,) FREE, TABLE or OBJECT: what each image grasp's gripper meets, executed as `plan
    eval` executes it. Given the full check's verdict (`grasp_outcomes`), only the table's
    cheap half is run again (CollisionChecker.executed_clears_table): a grasp that clears the
    table and is not collision-free meets the object."""
    from plan.grasps import lift_grasps

    T = obj.transforms[scene.pose_index]
    centers, _, rotations = lift_grasps(grasps, scene.intr, scene.camera_pose, T)
    clears_table = obj.checker.executed_clears_table(centers, rotations, T)
    return np.where(~clears_table, TABLE, np.where(collision_free, FREE, OBJECT)).astype(np.int8)


def image_features(scene, grasps, max_width: float) -> dict[str, np.ndarray]:
    """plan/rerank.py `image_cues` on the scene's rendered object mask, and the jaws' contact
    angle in degrees (`jaw_contact_angles`)."""
    return {**image_cues(object_mask(scene), grasps.centers, grasps.angles),
            "contact_angle": jaw_contact_angles(scene.depth, scene.intr, grasps, max_width)}


def candidate_table(trial: int, objects, models, config, num_candidates: int,
                    num_samples: int) -> dict[str, np.ndarray]:
    """One trial's candidates (rank50's draws), each model's score, the free-space check and
    the physics' verdict on each. Arrays of length n (scores: (models, n))."""
    first = models[0]
    scene = trial_scene(trial, objects, first, config.seed)
    obj = objects[scene.object_index]
    plan_rng = np.random.default_rng([config.seed, trial, 1, _policy_key("rank50")])
    segmask = object_mask(scene) if config.segmask else None  # as plan eval passes it
    candidates, _ = sample_image_grasps(scene.depth, scene.intr, num_candidates,
                                        config.plan.sampler, first.max_width, plan_rng, segmask)
    n = len(candidates)
    scores = np.zeros((len(models), n), np.float32)
    clear = np.zeros(n, bool)
    free = robust = found = np.zeros(n)
    if n:
        for i, model in enumerate(models):
            scores[i] = model.scorer(scene.depth, scene.intr, config.plan.batch_size)(candidates)
        build = first.build
        clear = SurfaceCheck(scene.depth, scene.intr, build.gripper,
                             build.grasps.table_clearance)(candidates)
        outcome_rng = np.random.default_rng([config.seed, trial, 2, _policy_key("candidates")])
        free, robust, found, _, _ = grasp_outcomes(candidates, scene, obj, first, num_samples,
                                                   outcome_rng)
    offset = candidates.depths - surface_depth(scene.depth, candidates.centers,
                                               config.plan.sampler.depth_window)
    return {"trial": np.int64(trial), "object_index": np.int64(scene.object_index),
            "pose_index": np.int64(scene.pose_index), "scores": scores, "clear": clear,
            "collision_free": np.asarray(free, bool), "robust_quality": np.asarray(robust, float),
            "contacts_found": np.asarray(found, bool), "depth_offset": offset,
            "centers": candidates.centers, "angles": candidates.angles,
            "depths": candidates.depths,
            "collides_with": collides_with(scene, obj, candidates, np.asarray(free, bool)),
            **image_features(scene, candidates, first.max_width)}


def run_tables(models, meshes: str, trials: int, out: Path, config, num_candidates: int,
               num_samples: int, progress: bool = True, training_meshes: bool = False,
               side: str | None = None) -> list[dict]:
    """Every trial's table, computing the missing ones into out/trials/. `training_meshes`
    lets the meshes be the models' training objects (to fit a reranker on); `side` ("val" or
    "test") takes the meshes of the objects on that side of the first model's object split."""
    from tqdm import tqdm

    paths = side_meshes(meshes, models[0], side) if side else None
    objects, _ = load_heldout(meshes, models[0], training_meshes, paths)
    for model in models[1:]:
        if not training_meshes:
            refuse_training_meshes(meshes, model, paths)
        # the scenes are drawn with the first model's camera settings (one image a trial, so
        # images_per_pose plays no part)
        if replace(model.build.render, images_per_pose=1) != replace(models[0].build.render,
                                                                      images_per_pose=1):
            raise EvalError(f"--model {model.run}: rendered with other camera settings than "
                            f"{models[0].run}; give models of datasets built alike.")
    settings = {"models": [str(m.run) for m in models], "meshes": str(meshes),
                "candidates": num_candidates, "samples": num_samples,
                "config": config.to_dict(), "objects": [o.name for o in objects]}
    if side:  # absent otherwise, so that tables written before it resume
        settings["split_side"] = side
    out.mkdir(parents=True, exist_ok=True)
    settings_path = out / "settings.json"
    if settings_path.is_file():
        stored = with_new_defaults(json.loads(settings_path.read_text()), settings)
        if {**stored, "models": settings["models"]} != settings:
            raise EvalError(f"--out {out} holds candidates of other settings (meshes, "
                            "candidates, samples or config); use a new --out or the same "
                            "arguments.")
        if settings["models"][:len(stored["models"])] != stored["models"]:
            raise EvalError(f"--out {out} holds tables scored with --model "
                            f"{','.join(stored['models'])}; give those runs first, with more "
                            "runs after them, or use a new --out.")
    settings_path.write_text(json.dumps(settings, indent=2))
    folder = out / "trials"
    folder.mkdir(exist_ok=True)
    tables = []
    for trial in tqdm(range(trials), disable=not progress, desc="trials", unit="trial"):
        path = folder / f"{trial:05d}.npz"
        if not path.is_file():
            table = candidate_table(trial, objects, models, config, num_candidates, num_samples)
            with atomic_write(path) as tmp, open(tmp, "wb") as handle:
                np.savez(handle, **table)
        with np.load(path) as data:
            table = {k: data[k] for k in data.files}
        older = any(name not in table for name in (*FEATURES, "collides_with"))
        scored = len(table["scores"])
        if older or scored < len(models):
            # an older table, or one written with fewer of the models: complete it without
            # judging its candidates again (the physics is most of a table's cost)
            from plan.grasps import ImageGrasps

            scene = trial_scene(trial, objects, models[0], config.seed)
            grasps = ImageGrasps.make(table["centers"], table["angles"], table["depths"])
            if older:
                table.update(image_features(scene, grasps, models[0].max_width),
                             collides_with=collides_with(scene, objects[scene.object_index],
                                                         grasps, table["collision_free"]))
            if scored < len(models):
                more = [m.scorer(scene.depth, scene.intr, config.plan.batch_size)(grasps)
                        if len(grasps) else np.zeros(0, np.float32) for m in models[scored:]]
                table["scores"] = np.concatenate([table["scores"],
                                                  np.stack(more).astype(np.float32)])
            with atomic_write(path) as tmp, open(tmp, "wb") as handle:
                np.savez(handle, **table)
        tables.append(table)
    return tables


def _pick_outcomes(tables, scorer, success_of, k: int, check: bool) -> dict:
    """The best-scored of each trial's first k candidates (behind the free-space check when
    `check`: a grasp it refuses scores 0, as plan_grasp's FreeSpaceScore does)."""
    picks = {"success": 0, "collides": 0, "holds_below": 0, "planned": 0, "quality": [],
             "collides_table": 0, "collides_object": 0}
    for t in tables:
        score = scorer(t)[:k]
        if len(score) == 0:
            continue
        if check:
            score = np.where(t["clear"][:k], score, 0.0)
        best = int(np.argmax(score))
        picks["planned"] += 1
        picks["quality"].append(float(t["robust_quality"][best]))
        if success_of(t)[best]:
            picks["success"] += 1
        elif not t["collision_free"][best]:
            picks["collides"] += 1
            if "collides_with" in t:
                part = int(t["collides_with"][best])
                picks["collides_table"] += part == TABLE
                picks["collides_object"] += part == OBJECT
        else:
            picks["holds_below"] += 1
    n = len(tables)
    quality = picks.pop("quality")
    return {**{key: value / n for key, value in picks.items()},
            "mean_robust_quality": float(np.mean(quality)) if quality else None}


def _mean_within_auc(tables, scorer, success_of, mask_of=None) -> tuple[float, int]:
    aucs = []
    for t in tables:
        keep = np.ones(len(t["clear"]), bool) if mask_of is None else mask_of(t)
        y, s = success_of(t)[keep], scorer(t)[keep]
        if 0 < y.sum() < len(y):
            aucs.append(roc_auc(y, s))
    return (float(np.mean(aucs)) if aucs else float("nan")), len(aucs)


DISTANCE_BINS = (0.0, 0.1, 0.2, 0.3, 0.5, np.inf)
ALIGNMENT_BINS = (0.0, 0.3, 0.7, 0.9, 1.0 + 1e-9)
CONTACT_ANGLE_BINS = (0.0, 10.0, 20.0, 30.0, 45.0, 90.0 + 1e-9)  # degrees
RERANK_K = 50


def _by_feature(tables, success_of, key: str, edges) -> list[dict]:
    """Success of the collision-free candidates in bins of an image feature."""
    value = np.concatenate([t[key] for t in tables])
    free = np.concatenate([t["collision_free"] for t in tables])
    success = np.concatenate([success_of(t) for t in tables])
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = free & (value >= lo) & (value < hi)
        rows.append({"bin": [float(lo), float(min(hi, 1e9))], "collision_free": int(inside.sum()),
                     "success_rate": float(success[inside].mean()) if inside.any() else None})
    return rows


def _rerank_inputs(t, scorer, k: int) -> np.ndarray:
    """(n, 7): the score's logit, the image features, the depth offset (cm), the contact angle
    (tens of degrees), the free-space check, and 1: what the half-and-half measurement's ranker
    may use (plan/rerank.py rerank_inputs with the check inserted before the bias)."""
    x = rerank_inputs(scorer(t)[:k], t["centroid_distance"][:k], t["axis_alignment"][:k],
                      t["depth_offset"][:k], t["contact_angle"][:k])
    return np.insert(x, x.shape[1] - 1, t["clear"][:k].astype(float), axis=1)


def rerank(tables, scorer, success_of, k: int = RERANK_K) -> dict:
    """Does the image hold more than the score? A logistic regression of success on the score
    and the image's cues (`_rerank_inputs`), fitted on the candidates of the objects of one
    parity of object_index and ranking the other's (and the other way round), against the
    score alone: the success of the best of each trial's first k, over all trials."""
    usable = [t for t in tables if len(t["clear"]) and np.isfinite(t["centroid_distance"]).all()]
    halves = [[t for t in usable if int(t["object_index"]) % 2 == side] for side in (0, 1)]
    if not all(halves):
        return {}
    pairs, weights = [], []
    for fit_on, rank_on in ((halves[0], halves[1]), (halves[1], halves[0])):
        w = fit_logistic(np.concatenate([_rerank_inputs(t, scorer, k) for t in fit_on]),
                          np.concatenate([success_of(t)[:k] for t in fit_on]).astype(float))
        weights.append(w.tolist())
        pairs += [(bool(success_of(t)[:k][int(np.argmax(scorer(t)[:k]))]),
                   bool(success_of(t)[:k][int(np.argmax(_rerank_inputs(t, scorer, k) @ w))]))
                  for t in rank_on]
    alone, reranked = np.array(pairs).T
    return {"k": k, "trials": len(usable), "score_alone": float(alone.mean()),
            "reranked": float(reranked.mean()), "gained": int((reranked & ~alone).sum()),
            "lost": int((alone & ~reranked).sum()), "weights": weights,
            "inputs": ["logit(score)", "centroid_distance", "axis_alignment",
                       "depth_offset_cm", "contact_angle_10deg", "clear", "bias"]}


def fit_rerank(tables, threshold: float, model_index: int | list[int] = 0
               ) -> tuple[np.ndarray, dict]:
    """The planner's reranker (plan/rerank.py, `plan.rerank`) for the model `model_index` of
    the tables (a list of indices: the ensemble of those models, whose score is the mean of
    their probabilities, as `plan --model RUN,RUN` scores): a logistic regression of success on
    rerank_inputs over every candidate that passes the free-space check (the planner's default
    puts the check before the score, so the reranker only ever sees such grasps). Returns the
    weights and what they were fitted on."""
    members = [model_index] if isinstance(model_index, int) else list(model_index)
    rows = [(rerank_inputs(t["scores"][members].mean(0), t["centroid_distance"],
                           t["axis_alignment"], t["depth_offset"], t["contact_angle"]),
             t["collision_free"] & (t["robust_quality"] > threshold), t["clear"]) for t in tables
            if len(t["clear"]) and np.isfinite(t["centroid_distance"]).all()]
    if not rows:
        raise RerankError("--fit-rerank: no trial has candidates on an object; give more trials.")
    x = np.concatenate([r[0][r[2]] for r in rows])
    y = np.concatenate([r[1][r[2]] for r in rows]).astype(float)
    if not 0 < y.sum() < len(y):
        raise RerankError(f"--fit-rerank: the {len(y)} candidates that pass the free-space check "
                          "all succeed or all fail; give more trials.")
    return fit_logistic(x, y), {"trials": len(rows), "candidates": int(len(y)),
                                "success_rate": float(y.mean()), "threshold": threshold}


def report(tables: list[dict], names: list[str], threshold: float) -> dict:
    """The figures of the module docstring from the per-trial tables."""
    def success_of(t):
        return t["collision_free"] & (t["robust_quality"] > threshold)

    scorers = {name: (lambda t, i=i: t["scores"][i]) for i, name in enumerate(names)}
    if len(names) > 1:
        scorers["mean of the models"] = lambda t: t["scores"].mean(0)
    pooled = {key: np.concatenate([t[key] for t in tables])
              for key in ("collision_free", "robust_quality", "clear")}
    success = pooled["collision_free"] & (pooled["robust_quality"] > threshold)
    n_trials = len(tables)
    counts = [len(t["clear"]) for t in tables]
    out = {"trials": n_trials, "threshold": threshold, "candidates": int(sum(counts)),
           "candidates_per_trial": float(np.mean(counts)) if counts else 0.0,
           "candidate_success_rate": float(success.mean()) if len(success) else None,
           "candidate_collision_free_rate": float(pooled["collision_free"].mean())
           if len(success) else None,
           "check_clear_rate": float(pooled["clear"].mean()) if len(success) else None,
           "oracle": {}, "random": {}, "models": {}}
    quality = pooled["robust_quality"][pooled["collision_free"]]
    edges = (-np.inf, threshold / 2, threshold, 2 * threshold, np.inf)
    out["collision_free_quality_shares"] = [  # the first bin holds the zeros (no contact)
        {"above": float(max(lo, 0.0)), "at_most": float(min(hi, 1e9)),
         "share": float(((quality > lo) & (quality <= hi)).mean()) if len(quality) else None}
        for lo, hi in zip(edges[:-1], edges[1:])]
    for k in TOP_K:
        out["oracle"][str(k)] = float(np.mean([success_of(t)[:k].any() for t in tables]))
        out["random"][str(k)] = float(np.mean([success_of(t)[:k].mean() for t in tables
                                               if len(t["clear"])]))
    free = pooled["collision_free"]
    for name, scorer in scorers.items():
        score = np.concatenate([scorer(t) for t in tables])
        within, n_within = _mean_within_auc(tables, scorer, success_of)
        within_free, _ = _mean_within_auc(tables, scorer, success_of,
                                          lambda t: t["collision_free"])
        # the same, on clear cases only: collision-free grasps at least twice the threshold
        # against those at half of it or less (none of the label's noise at the threshold)
        clear_cases, _ = _mean_within_auc(
            tables, scorer, success_of,
            lambda t: t["collision_free"] & ((t["robust_quality"] > 2 * threshold)
                                             | (t["robust_quality"] <= threshold / 2)))
        rates = []
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            inside = (score >= lo) & ((score < hi) | (hi == 1.0))
            rates.append({"bin": [round(float(lo), 6), round(float(hi), 6)],
                          "candidates": int(inside.sum()),
                          "success_rate": float(success[inside].mean()) if inside.any() else None,
                          "collision_free_rate": float(free[inside].mean())
                          if inside.any() else None})
        out["models"][name] = {
            "auc_success": roc_auc(success, score),
            "auc_success_collision_free": roc_auc(success[free], score[free]),
            "auc_collision_free": roc_auc(free, score),
            "mean_within_trial_auc": within, "trials_with_both": n_within,
            "mean_within_trial_auc_collision_free": within_free,
            "mean_within_trial_auc_clear_cases": clear_cases,
            "best_of": {str(k): _pick_outcomes(tables, scorer, success_of, k, False)
                        for k in TOP_K},
            "best_of_with_check": {str(k): _pick_outcomes(tables, scorer, success_of, k, True)
                                   for k in TOP_K},
            "by_predicted": rates}
    if all(all(name in t for name in FEATURES) for t in tables):
        out["by_centroid_distance"] = _by_feature(tables, success_of, "centroid_distance",
                                                  DISTANCE_BINS)
        out["by_axis_alignment"] = _by_feature(tables, success_of, "axis_alignment",
                                               ALIGNMENT_BINS)
        out["by_contact_angle"] = _by_feature(tables, success_of, "contact_angle",
                                              CONTACT_ANGLE_BINS)
        out["centroid_distance_within_trial_auc_collision_free"] = _mean_within_auc(
            tables, lambda t: -t["centroid_distance"], success_of,
            lambda t: t["collision_free"])[0]
        out["contact_angle_within_trial_auc_collision_free"] = _mean_within_auc(
            tables, lambda t: -t["contact_angle"], success_of, lambda t: t["collision_free"])[0]
        for name, scorer in scorers.items():
            out["models"][name]["rerank"] = rerank(tables, scorer, success_of)
    return out


def print_report(rep: dict) -> None:
    print(f"{rep['trials']} trials, {rep['candidates']} candidates "
          f"({rep['candidates_per_trial']:.0f} a trial): {100 * rep['candidate_success_rate']:.1f}%"
          f" succeed, {100 * rep['candidate_collision_free_rate']:.1f}% collision-free, "
          f"{100 * rep['check_clear_rate']:.1f}% pass the free-space check")
    print("robust quality of the collision-free ones: " + ", ".join(
        f"{r['above']:g}-{r['at_most']:g}: {100 * r['share']:.1f}%"
        for r in rep["collision_free_quality_shares"] if r["share"] is not None
    ).replace("1e+09", "inf"))
    ks = [str(k) for k in TOP_K]
    print("oracle (a success among the first K): "
          + ", ".join(f"K={k} {100 * rep['oracle'][k]:.1f}%" for k in ks))
    print("random pick among the first K:        "
          + ", ".join(f"K={k} {100 * rep['random'][k]:.1f}%" for k in ks))
    print(f"{'model':40s} {'AUC':>6} {'AUC cf':>6} {'in-trial':>8} {'in cf':>6} {'clear':>6}  "
          + " ".join(f"{'best@' + k:>8}" for k in ks) + "  "
          + " ".join(f"{'+chk@' + k:>8}" for k in ks) + "  collides  holds<=thr (@50)")
    for name, m in rep["models"].items():
        b, c = m["best_of"], m["best_of_with_check"]
        print(f"{Path(name).name[:40]:40s} {m['auc_success']:6.3f} "
              f"{m['auc_success_collision_free']:6.3f} {m['mean_within_trial_auc']:8.3f} "
              f"{m['mean_within_trial_auc_collision_free']:6.3f} "
              f"{m['mean_within_trial_auc_clear_cases']:6.3f}  "
              + " ".join(f"{100 * b[k]['success']:7.1f}%" for k in ks) + "  "
              + " ".join(f"{100 * c[k]['success']:7.1f}%" for k in ks)
              + f"  {100 * b['50']['collides']:7.1f}%  {100 * b['50']['holds_below']:7.1f}%")
    print("picks of the first 50 that collide, with the table / with the object (and with the "
          "free-space check):")
    for name, m in rep["models"].items():
        b, c = m["best_of"]["50"], m["best_of_with_check"]["50"]
        print(f"  {Path(name).name[:40]:40s} {100 * b['collides_table']:5.1f}% / "
              f"{100 * b['collides_object']:5.1f}%   ({100 * c['collides_table']:5.1f}% / "
              f"{100 * c['collides_object']:5.1f}%)")
    if "by_centroid_distance" not in rep:
        return
    print("collision-free candidates that succeed, by the distance of the grasp from the object's "
          "centroid (over sqrt(object pixels)):")
    print("  " + ", ".join(f"{r['bin'][0]:.1f}-{r['bin'][1]:.1f}: {100 * r['success_rate']:.1f}% "
                           f"of {r['collision_free']}" for r in rep["by_centroid_distance"]
                           if r["success_rate"] is not None).replace("1000000000.0", "inf"))
    print("  by |cos| of the jaw axis to the object's major axis: "
          + ", ".join(f"{r['bin'][0]:.1f}-{min(r['bin'][1], 1.0):.1f}: "
                      f"{100 * r['success_rate']:.1f}% of {r['collision_free']}"
                      for r in rep["by_axis_alignment"] if r["success_rate"] is not None))
    print("  by the larger of the jaws' contact angles (degrees): "
          + ", ".join(f"{r['bin'][0]:.0f}-{r['bin'][1]:.0f}: {100 * r['success_rate']:.1f}% of "
                      f"{r['collision_free']}" for r in rep["by_contact_angle"]
                      if r["success_rate"] is not None))
    print(f"  within a trial, the centroid distance alone ranks them with AUC "
          f"{rep['centroid_distance_within_trial_auc_collision_free']:.3f}, the contact angle "
          f"alone with {rep['contact_angle_within_trial_auc_collision_free']:.3f}")
    print(f"best of the first {RERANK_K}: the score alone against the score reranked with the "
          "image's cues (logistic regression fitted on the other half of the objects)")
    for name, m in rep["models"].items():
        r = m.get("rerank")
        if r:
            print(f"  {Path(name).name[:40]:40s} {100 * r['score_alone']:5.1f}% -> "
                  f"{100 * r['reranked']:5.1f}% (+{r['gained']}/-{r['lost']} of {r['trials']} "
                  "trials)")


def draw(path: Path, rep: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, m in rep["models"].items():
        mids = [np.mean(r["bin"]) for r in m["by_predicted"] if r["success_rate"] is not None]
        rates = [r["success_rate"] for r in m["by_predicted"] if r["success_rate"] is not None]
        axes[0].plot(mids, rates, "o-", label=Path(name).name[:34])
        ks = [int(k) for k in m["best_of"]]
        axes[1].plot(ks, [m["best_of"][str(k)]["success"] for k in ks], "o-",
                     label=Path(name).name[:34])
    axes[0].plot([0, 1], [0, 1], "k:", lw=1)
    axes[0].set(xlabel="predicted probability (bin centre)", ylabel="candidates that succeed",
                title="success against prediction, on the planner's candidates")
    ks = [int(k) for k in rep["oracle"]]
    axes[1].plot(ks, [rep["oracle"][str(k)] for k in ks], "k--", label="oracle")
    axes[1].plot(ks, [rep["random"][str(k)] for k in ks], "k:", label="random")
    axes[1].set(xscale="log", xlabel="candidates K", ylabel="success of the pick",
                title="best-scored of the first K candidates", ylim=(0, 1))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from plan.model import SPLIT_SIDES, load_planning_model

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="run folder, or a comma list of them")
    parser.add_argument("--meshes", required=True, help="held-out mesh folder")
    parser.add_argument("--trials", type=int, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--candidates", type=int, default=250,
                        help="candidates drawn a trial (default 250, the oracle's)")
    parser.add_argument("--samples", type=int,
                        help="perturbations of each candidate's robust quality (default the "
                             "config's quality_samples, 100: plan eval's judge)")
    parser.add_argument("--config", help="YAML of plan eval keys (plan/config.py EvalConfig)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--training-meshes", action="store_true",
                        help="allow meshes the models were trained on (to fit --fit-rerank on "
                             "training objects: a reranker fitted on held-out ones is no "
                             "measure of them)")
    parser.add_argument("--split-side", choices=SPLIT_SIDES,
                        help="take the meshes of --meshes whose objects are on this side of the "
                             "first model's object split (val: objects it never trained on, "
                             "from the folder of its training meshes)")
    parser.add_argument("--fit-rerank", metavar="FILE",
                        help="write the planner's second stage (plan.rerank) for one "
                             "--model (--fit-for), fitted on these trials' candidates, to FILE "
                             "(JSON)")
    parser.add_argument("--fit-for", metavar="RUN",
                        help="the run of --model that --fit-rerank fits for (default the "
                             "first), or a comma list of them: the ensemble `plan --model "
                             "RUN,RUN` scores with")
    args = parser.parse_args(argv)
    if args.trials < 1 or args.candidates < 1:
        parser.error("--trials and --candidates take a whole number of at least 1.")
    try:
        config = load_eval_config(args.config)
        models = [load_planning_model(run, args.device) for run in args.model.split(",") if run]
        thresholds = {m.label_threshold for m in models}
        if len(thresholds) > 1:
            parser.error(f"--model: the runs' datasets have other label thresholds {thresholds};"
                         " give models trained at one threshold.")
        runs = [str(m.run) for m in models]
        chosen = ([runs[0]] if args.fit_for is None else
                  [str(Path(run)) for run in args.fit_for.split(",") if run])
        if args.fit_rerank and (not chosen or len(set(chosen)) != len(chosen)
                                or not set(chosen) <= set(runs)):
            raise RerankError(f"--fit-for {args.fit_for}: give one of --model's runs, or a "
                              f"comma list of some of them (an ensemble): {', '.join(runs)}.")
        out = Path(args.out)
        tables = run_tables(models, args.meshes, args.trials, out, config, args.candidates,
                            args.samples or config.quality_samples,
                            training_meshes=args.training_meshes, side=args.split_side)
        if args.fit_rerank:
            indices = [runs.index(run) for run in chosen]
            weights, fitted = fit_rerank(tables, models[indices[0]].label_threshold, indices)
            members = [path for i in indices for path in model_runs(models[i])]
            reranker = Reranker(weights, checkpoint_digest(members), ",".join(chosen))
            path = Path(args.fit_rerank)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({**reranker.to_dict(), "meshes": str(args.meshes),
                                        **fitted}, indent=2))
            print(f"rerank weights for {reranker.run} on {fitted['candidates']} candidates of "
                  f"{fitted['trials']} trials ({100 * fitted['success_rate']:.1f}% succeed): "
                  + ", ".join(f"{name} {w:+.3f}" for name, w in zip(INPUTS, weights))
                  + f"; wrote {path}")
    except (ConfigError, DatasetError, EvalError, RerankError, FileNotFoundError) as exc:
        print(f"plan_candidates: {exc}", file=sys.stderr)
        return 2
    rep = report(tables, [str(m.run) for m in models], models[0].label_threshold)
    (out / "report.json").write_text(json.dumps(rep, indent=2))
    draw(out / "candidates.png", rep)
    print_report(rep)
    print(f"wrote {out / 'report.json'} and {out / 'candidates.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
