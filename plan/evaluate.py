"""`plan eval`: the success of planned grasps in simulation, on objects the network never saw.

Trial t (its draws from the seed and t alone, so a resumed evaluation equals an uninterrupted
one): object t mod n of the held-out set, a stable pose drawn by its probability, a camera drawn
as datagen draws it (datagen.render.sample_cameras, with the object's table offset), and the
full rendered depth image. Each policy plans on that image alone; its grasp is taken back to
3-D (centre on the pixel's ray at the planned depth, jaw axis in the image plane), checked for
collision with gripper and table at that pose, approaching along the optical axis
(datagen's CollisionChecker.check_executed), and given a robust quality with
`quality_samples` perturbations by datagen's robust_quality (whose jaw contacts are datagen's
jaw_contacts). Success: collision-free and robust quality above the dataset's label threshold.
`oracle` picks, among the sampler's candidates, the one of best analytic robust quality (the
upper bound of any scorer on these candidates); `random` picks one at random (the baseline).
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from datagen.collision import CollisionChecker
from datagen.config import RenderConfig
from datagen.ingest import MeshRejected, list_meshes, object_id_for, prepare_mesh
from datagen.poses import stable_poses
from datagen.quality import robust_quality
from datagen.raycast import MeshRaycaster, jaw_contacts
from datagen.render import render_depth, sample_cameras
from plan.config import EvalConfig
from plan.grasps import ImageGrasps, lift_grasps, sample_image_grasps
from plan.model import PlanningModel
from plan.policy import POLICIES, NoGraspFound, plan_grasp
from plan.rerank import load_reranker, model_runs, rerank_score

TRIALS_NAME = "trials.jsonl"
ORACLE = "oracle"  # plan eval only: the candidate of best analytic robust quality


class EvalError(ValueError):
    """The evaluation cannot run as asked; str says how to fix it."""


def planner_policy(name: str) -> tuple[str, int | None] | None:
    """(name in plan/policy.py POLICIES, antipodal candidates or None for the policy's own
    number) that the `plan eval --policy` entry `name` plans with: a POLICIES name, or rankN
    (rank with N candidates); None for any other name (oracle included)."""
    if name in POLICIES:
        return name, None
    if name.startswith("rank") and name[4:].isdigit() and int(name[4:]) > 0:
        return "rank", int(name[4:])
    return None


def parse_policies(text: str) -> list[str]:
    """Policy names from "cem,rank,random,oracle": POLICIES names, rankN (rank with N
    candidates) and oracle."""
    names = [p.strip() for p in text.split(",") if p.strip()]
    for name in names:
        if name != ORACLE and planner_policy(name) is None:
            raise EvalError(f"--policy {name}: unknown; use {', '.join(POLICIES)}, rankN (e.g. "
                            f"rank50) or {ORACLE}, separated by commas.")
    if not names or len(set(names)) != len(names):
        raise EvalError(f"--policy {text}: give each policy once, e.g. cem,rank,random,oracle.")
    return names


@dataclass
class HeldOutObject:
    name: str
    object_id: int
    mesh: object  # trimesh.Trimesh, datagen-normalised
    center_of_mass: np.ndarray
    transforms: np.ndarray  # (p, 4, 4) stable poses, object -> table
    probs: np.ndarray  # (p,)
    caster: MeshRaycaster
    checker: CollisionChecker


def mesh_paths(meshes: str | Path) -> list[Path]:
    """The mesh files of the folder `meshes`; EvalError if it has none."""
    paths = list_meshes(meshes)
    if not paths:
        raise EvalError(f"--meshes {meshes}: no mesh files (.obj .stl .ply .off .glb) in it.")
    return paths


def refuse_training_meshes(meshes: str | Path, model: PlanningModel,
                           paths: list[Path] | None = None) -> list[Path]:
    """The mesh files of the folder `meshes` (`mesh_paths`; or `paths`, some of them); EvalError
    if any of them is an object of the model's training split (by the object id its dataset's
    ingest gives it)."""
    paths = mesh_paths(meshes) if paths is None else paths
    seen = model.training_object_ids()
    clash = [p.name for p in paths if object_id_for(p, model.build.ingest) in seen]
    if clash:
        raise EvalError(f"--meshes {meshes}: {', '.join(clash[:5])}{' ...' if len(clash) > 5 else ''}"
                        f" {'is an object' if len(clash) == 1 else 'are objects'} of the model's "
                        "training split; evaluate on meshes it never saw "
                        "(scripts/make_heldout_meshes.sh makes such a set).")
    return paths


def side_meshes(meshes: str | Path, model: PlanningModel, side: str) -> list[Path]:
    """The mesh files of the folder `meshes` whose objects are on `side` ("val" or "test") of
    the model's object split (`PlanningModel.split_object_ids`); EvalError if none is."""
    ids = model.split_object_ids(side)
    paths = [p for p in mesh_paths(meshes) if object_id_for(p, model.build.ingest) in ids]
    if not paths:
        raise EvalError(f"--split-side {side}: no mesh of --meshes {meshes} is an object of the "
                        f"{side} side of the model's split; give the folder of meshes its "
                        "training dataset was built from.")
    return paths


def load_heldout(meshes: str | Path, model: PlanningModel, training_meshes: bool = False,
                 paths: list[Path] | None = None) -> tuple[list[HeldOutObject], list]:
    """The usable objects of a mesh folder, ingested with the training dataset's settings, and
    [(name, reason)] for the skipped ones. Raises EvalError if any mesh is an object of the
    model's training split, unless `training_meshes` (a measurement on training objects, such
    as fitting a reranker: benchmarks/plan_candidates.py --training-meshes). `paths`: some of
    the folder's mesh files to load instead of all of them (`side_meshes`: those of the objects
    on one side of the model's object split, which it never trained on)."""
    build = model.build
    paths = mesh_paths(meshes) if paths is None else paths
    if not training_meshes:
        refuse_training_meshes(meshes, model, paths)
    objects, skipped = [], []
    for path in paths:
        try:
            obj = prepare_mesh(path, build.ingest)
        except MeshRejected as exc:
            skipped.append((path.name, str(exc)))
            continue
        transforms, probs = stable_poses(obj.mesh, build.poses.min_prob,
                                         build.poses.merge_angle_deg)
        if len(transforms) == 0:
            skipped.append((path.name, f"no stable pose with p >= {build.poses.min_prob}"))
            continue
        objects.append(HeldOutObject(
            name=path.stem, object_id=obj.object_id, mesh=obj.mesh,
            center_of_mass=obj.center_of_mass, transforms=transforms, probs=probs,
            caster=MeshRaycaster.from_trimesh(obj.mesh),
            checker=CollisionChecker(obj.mesh, build.gripper, build.grasps)))
    if not objects:
        raise EvalError(f"--meshes {meshes}: none of its meshes is usable "
                        f"({'; '.join(f'{n}: {r}' for n, r in skipped[:3])}).")
    return objects, skipped


@dataclass
class Scene:
    """One trial's scene: object index, stable pose index, camera and rendered depth."""

    object_index: int
    pose_index: int
    camera_pose: np.ndarray  # (4, 4) camera-to-table
    intr: np.ndarray  # (4,)
    depth: np.ndarray  # (H, W) metres


def render_scene(mesh, caster: MeshRaycaster, transforms: np.ndarray, probs: np.ndarray,
                 render: RenderConfig, rng: np.random.Generator, object_index: int = 0) -> Scene:
    """An object in a stable pose drawn by probability, seen from a camera drawn as datagen
    draws it (datagen.render.sample_cameras with the object's table offset): the full image."""
    pose = int(rng.choice(len(probs), p=probs / probs.sum()))
    cams, intrs, offsets = sample_cameras(rng, 1, render)
    # As in datagen build: moving the object on the table is moving the camera by minus that.
    cam = cams[0].copy()
    cam[:2, 3] -= offsets[0]
    depth = render_depth(caster, transforms[pose], cam, intrs[0], render.height, render.width,
                         bounds=mesh.bounds)
    return Scene(object_index, pose, cam, intrs[0], depth)


def object_mask(scene: Scene) -> np.ndarray:
    """bool (H, W): the scene's object pixels, nearer than the table plane at that pixel by
    more than 0.1 mm (what a segmentation of a real image would give)."""
    from datagen.render import table_depth

    table = table_depth(scene.camera_pose[None], scene.intr[None], *scene.depth.shape)[0]
    return scene.depth < table - 1e-4


def trial_scene(trial: int, objects: list[HeldOutObject], model: PlanningModel,
                seed: int) -> Scene:
    """The scene of trial `trial`: a function of (seed, trial) and the object list alone."""
    index = trial % len(objects)
    obj = objects[index]
    return render_scene(obj.mesh, obj.caster, obj.transforms, obj.probs, model.build.render,
                        np.random.default_rng([seed, trial, 0]), index)


def grasp_outcomes(grasps: ImageGrasps, scene: Scene, obj: HeldOutObject,
                   model: PlanningModel, num_samples: int, rng: np.random.Generator):
    """Simulated outcome of image grasps in a scene, with datagen's physics.

    Returns collision_free (n,) bool, robust (n,) robust quality (0 where colliding), contacts
    found (n,) bool at the nominal pose, and the grasps in the object frame (centres, axes).
    """
    build = model.build
    centers, axes, rotations = lift_grasps(grasps, scene.intr, scene.camera_pose,
                                           obj.transforms[scene.pose_index])
    max_width = build.gripper.max_width
    _, _, found = jaw_contacts(obj.caster, centers, axes, max_width)
    # The gripper as the planner executes it: along the optical axis, whatever the camera's tilt.
    free = obj.checker.check_executed(centers, rotations, obj.transforms[scene.pose_index])
    # A fixed number of perturbations per grasp, the same for every policy's grasp.
    quality = replace(build.quality, sampling="fixed", num_samples=num_samples)
    robust = robust_quality(obj.caster, centers, axes, obj.center_of_mass, quality, max_width,
                            build.gripper.finger_radius, rng)[0]
    return free, np.where(free, robust, 0.0), found, centers, axes


def _policy_key(name: str) -> int:
    return zlib.crc32(name.encode())


def run_trial(trial: int, policies: list[str], objects: list[HeldOutObject],
              model: PlanningModel, config: EvalConfig) -> list[dict]:
    """One record per policy for trial `trial`."""
    scene = trial_scene(trial, objects, model, config.seed)
    obj = objects[scene.object_index]
    threshold = model.label_threshold
    segmask = object_mask(scene) if config.segmask else None
    records = []
    for name in policies:
        key = _policy_key(name)
        plan_rng = np.random.default_rng([config.seed, trial, 1, key])
        outcome_rng = np.random.default_rng([config.seed, trial, 2, key])
        record = {"trial": trial, "policy": name, "object": obj.name, "object_id": obj.object_id,
                  "pose_index": scene.pose_index}
        start = time.perf_counter()
        try:
            if name == ORACLE:
                chosen, predicted, evaluations = _oracle(scene, obj, model, config, plan_rng,
                                                         segmask)
                network_evaluations = 0
            else:
                policy, count = planner_policy(name)
                inference = POLICIES[policy].inference(config.plan)
                score = rerank_score(model.scorer(scene.depth, scene.intr,
                                                  config.plan.batch_size, inference,
                                                  config.plan.views),
                                     config.plan.rerank, model, scene.depth, scene.intr,
                                     segmask, config.plan.sampler.depth_window)
                plan = plan_grasp(scene.depth, scene.intr, score,
                                  config.plan, model.max_width, plan_rng, segmask,
                                  policy=policy, num_candidates=count,
                                  gripper=model.build.gripper,
                                  clearance=model.build.grasps.table_clearance)
                chosen, predicted = plan.grasps(), plan.quality
                evaluations = network_evaluations = plan.evaluations
        except NoGraspFound:
            record.update({"planned": False, "success": False, "robust_quality": 0.0,
                           "collision_free": False, "contacts_found": False,
                           "seconds": time.perf_counter() - start, "network_evaluations": 0,
                           "evaluations": 0, "predicted": None})
            records.append(record)
            continue
        seconds = time.perf_counter() - start
        free, robust, found, _, _ = grasp_outcomes(chosen, scene, obj, model,
                                                   config.quality_samples, outcome_rng)
        record.update({
            "planned": True, "success": bool(free[0] and robust[0] > threshold),
            "robust_quality": float(robust[0]), "collision_free": bool(free[0]),
            "contacts_found": bool(found[0]), "seconds": seconds,
            "network_evaluations": int(network_evaluations), "evaluations": int(evaluations),
            "predicted": predicted, "center": chosen.centers[0].tolist(),
            "angle": float(chosen.angles[0]), "depth": float(chosen.depths[0])})
        records.append(record)
    return records


def _oracle(scene: Scene, obj: HeldOutObject, model: PlanningModel, config: EvalConfig,
            rng: np.random.Generator, segmask: np.ndarray | None = None):
    """The candidate of best analytic robust quality (oracle_samples perturbations each)."""
    candidates, _ = sample_image_grasps(scene.depth, scene.intr, config.oracle_candidates,
                                        config.plan.sampler, model.max_width, rng, segmask)
    if len(candidates) == 0:
        raise NoGraspFound("no antipodal candidate")
    _, robust, _, _, _ = grasp_outcomes(candidates, scene, obj, model, config.oracle_samples, rng)
    best = int(np.argmax(robust))
    return candidates.subset([best]), float(robust[best]), len(candidates)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (0, 1 for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the bounds contain p exactly (round-off would put 1 - 1e-16 under p = 1)
    return float(min(max(centre - half, 0.0), p)), float(max(min(centre + half, 1.0), p))


def summarise(records: list[dict], policies: list[str]) -> dict:
    """Per policy: trials, successes, success rate with its Wilson 95% interval, mean robust
    quality, mean planning seconds, mean network evaluations (and grasps scored) per plan."""
    out = {}
    for name in policies:
        rows = [r for r in records if r["policy"] == name]
        n, wins = len(rows), sum(r["success"] for r in rows)
        low, high = wilson_interval(wins, n)

        def mean(key: str) -> float | None:
            return float(np.mean([r[key] for r in rows])) if rows else None

        out[name] = {"trials": n, "successes": wins, "success_rate": wins / n if n else None,
                     "ci95": [low, high], "mean_robust_quality": mean("robust_quality"),
                     "collision_free_rate": mean("collision_free"),
                     "planned_rate": mean("planned"), "mean_seconds": mean("seconds"),
                     "mean_network_evaluations": mean("network_evaluations"),
                     "mean_evaluations": mean("evaluations")}
    return out


def with_new_defaults(old: dict, new: dict) -> dict:
    """`old` settings with every config key it lacks taken at its default, so that an
    evaluation written before a key existed resumes when the key keeps its default value."""
    defaults = EvalConfig().to_dict()

    def fill(old_part, new_part, default_part):
        if not (isinstance(old_part, dict) and isinstance(new_part, dict)):
            return old_part
        filled = dict(old_part)
        for key, value in new_part.items():
            if key not in filled and isinstance(default_part, dict) and key in default_part:
                filled[key] = default_part[key]
            elif key in filled and isinstance(default_part, dict):
                filled[key] = fill(filled[key], value, default_part.get(key))
        return filled

    return {**old, "config": fill(old.get("config"), new["config"], defaults)}


def evaluate_policies(model: PlanningModel, meshes: str | Path, trials: int, policies: list[str],
                      out: str | Path, config: EvalConfig, progress: bool = True,
                      side: str | None = None) -> dict:
    """Run (or resume) the trials into out/trials.jsonl; write out/eval.json and out/grid.png.
    `side` ("val" or "test"): the trials are on the meshes of --meshes on that side of the
    model's object split (`load_heldout`) instead of on held-out meshes."""
    from tqdm import tqdm

    out = Path(out)
    paths = side_meshes(meshes, model, side) if side is not None else None
    objects, skipped = load_heldout(meshes, model, paths=paths)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"model": model.name, "meshes": str(meshes), "policies": policies,
                "config": config.to_dict(), "objects": [o.name for o in objects]}
    if side is not None:  # absent otherwise, so that evaluations written before it resume
        settings["split_side"] = side
    if config.plan.rerank:  # the file's weights: a file fitted again is another second stage
        settings["rerank_weights"] = load_reranker(config.plan.rerank,
                                                   model_runs(model)).to_dict()
    settings_path = out / "settings.json"
    trials_path = out / TRIALS_NAME
    if settings_path.is_file():
        stored = with_new_defaults(json.loads(settings_path.read_text()), settings)
        if "rerank_weights" in settings:  # written before the weights were recorded
            stored.setdefault("rerank_weights", settings["rerank_weights"])
        if stored != settings:
            raise EvalError(f"--out {out} holds an evaluation with other settings (model, "
                            "meshes, policies, config or the rerank file's weights); use a new "
                            "--out folder, or the same arguments to resume it.")
    settings_path.write_text(json.dumps(settings, indent=2))
    records = []
    if trials_path.is_file():
        for line in trials_path.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: that trial is redone
    # A trial is whole only with every policy's record; a partial one is redone.
    counts: dict[int, int] = {}
    for r in records:
        counts[r["trial"]] = counts.get(r["trial"], 0) + 1
    complete = {t for t, c in counts.items() if c == len(policies) and t < trials}
    records = [r for r in records if r["trial"] in complete]
    with open(trials_path, "w") as handle:
        handle.writelines(json.dumps(r) + "\n" for r in records)
    with open(trials_path, "a") as handle:
        for trial in tqdm(range(trials), disable=not progress, desc="trials", unit="trial"):
            if trial in complete:
                continue
            new = run_trial(trial, policies, objects, model, config)
            handle.writelines(json.dumps(r) + "\n" for r in new)
            handle.flush()
            records.extend(new)
    records.sort(key=lambda r: (r["trial"], policies.index(r["policy"])))
    report = {"model": model.name, "arch": model.arch, "meshes": str(meshes),
              "objects": len(objects), "split_side": side,
              "skipped": [{"name": n, "reason": r} for n, r in skipped],
              "trials": trials, "label_threshold": model.label_threshold,
              "quality_samples": config.quality_samples, "policies": summarise(records, policies),
              "inference": {name: path.path for name, path in model.paths.items()},
              "notes": sorted({path.note for path in model.paths.values() if path.note})}
    (out / "eval.json").write_text(json.dumps(report, indent=2))
    draw_grid(out / "grid.png", records, policies, objects, model, config)
    return report


def draw_grid(path: Path, records: list[dict], policies: list[str], objects: list[HeldOutObject],
              model: PlanningModel, config: EvalConfig) -> None:
    """A PNG grid: one row per trial (the first grid_trials), one column per policy; each cell
    the depth image around the object with the planned grasp, green on success, red on failure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from plan.draw import draw_grasp

    trials = sorted({r["trial"] for r in records})[: config.grid_trials]
    if not trials:
        return
    fig, axes = plt.subplots(len(trials), len(policies), squeeze=False,
                             figsize=(2.2 * len(policies), 2.2 * len(trials)))
    by_key = {(r["trial"], r["policy"]): r for r in records}
    for row, trial in enumerate(trials):
        scene = trial_scene(trial, objects, model, config.seed)
        for col, name in enumerate(policies):
            ax = axes[row, col]
            r = by_key[(trial, name)]
            grasp = None
            if r["planned"]:
                grasp = ImageGrasps.make([r["center"]], [r["angle"]], [r["depth"]])
            draw_grasp(ax, scene.depth, scene.intr, grasp, model.max_width,
                       "limegreen" if r["success"] else "red", zoom=80)
            if row == 0:
                ax.set_title(name, fontsize=9)
            if col == 0:
                ax.set_ylabel(r["object"], fontsize=8)
            ax.text(0.03, 0.05, f"q {r['robust_quality'] * 1000:.1f}e-3", color="white",
                    fontsize=7, transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
