"""How much does the positive rate hang on the settings Dex-Net 2.0 leaves open? One at a time.

Starts from `--config` (default configs/dexnet2.yaml, the closest reading of Dex-Net 2.0's
release) with one image per pose, and changes one setting at a time on the meshes of `--meshes`
(default the 58 bundled ones). For each setting it prints the positive rate over all rows, the
share of rows whose label flips against the baseline, and the positive rate among
collision-free rows.

Paired where the setting allows. A grasp is named by its sampler candidate (`Grasps.keys`) and
draws its perturbations from its own stream `stage_rng(seed, object_id, "quality/<key>")`, as
a build draws them (datagen/pipeline.py), so settings that change only the labelling (sigmas,
finger radius, torque point) label the same rows with the same draws, and every row pairs. The
approach check drops candidates before coverage pruning, so the kept set changes; the rows
present in both (same candidate, same pose: the same 3-D grasp) pair, and the table gives their
share of the baseline's rows. Settings that change the geometry pair nothing and give the rate
only: the object scale (other contacts, other ids) and the sampling friction (it scales every
candidate's cone draw, so the same candidate is another grasp).

No images are rendered: with one image per pose a pose's rows are exactly its table-aligned
grasps (`CollisionChecker.check_pose` gives aligned and collision_free per pose) and the label
of a row is the build's, robust quality 0 where the gripper collides, stored as float32 and
compared with the threshold. Checked against a real build:

    .venv/bin/datagen build --meshes DIR --out OUT --config configs/dexnet2.yaml \\
        --images-per-pose 1
    .venv/bin/python benchmarks/bench_sensitivity.py --meshes DIR --compare-build OUT

gives, per object, the same row count and the same positives (done on all 58 bundled meshes,
2026-12-16: every count equal, 8,958 rows and 3,820 positives in all; lemon skipped by both).

Torques about the bounding-box centre, as Dex-Net's perturbed samples take them (the mesh
origin, moved with the sampled object pose, and with `sigma_obj_com` noise on it in its random
variable), are evaluated here rather than in datagen: the perturbation draws are those of the
build, the contacts are datagen's (`jaw_contacts`), and the wrenches are datagen's
`grasp_wrenches` with the contacts shifted by the torque point (torques depend on contact minus
point only). The row "torques about the centre of mass, this path" runs the same code with the
centre of mass as the point: its flips against the baseline show the path reproduces the
build's labels. Needs `sampling: fixed` with `grip_draws: 1` (the baseline's plain mean); other
configs leave those rows out.

Left out: signed-distance-field contacts (an emulation of Dex-Net's SDF marching, not a
datagen feature) and Dex-Net's YuMi collision mesh (non-commercial; graspforge uses its measured
dimensions as boxes).

    .venv/bin/python benchmarks/bench_sensitivity.py [--meshes meshes/] [--only duck bunny ...]
        [--config configs/dexnet2.yaml] [--workers 2] [--json OUT.json] [--compare-build DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from datagen.config import BuildConfig, load_config  # noqa: E402
from datagen.seeding import stage_rng  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TORQUE_NOISE = 0.01  # metres: the 1 cm noise on the torque point (Dex-Net's sigma_obj_com)


@dataclass(frozen=True)
class Setting:
    """One row of the table: a change to the baseline config, or a subset of its objects."""

    name: str
    source: str  # where the Dex-Net reading comes from
    kind: str  # "labels" (same grasps, same draws), "sampling", "geometry", "torque", "subset"
    overrides: dict = field(default_factory=dict)  # nested config values
    torque: str = ""  # "com" | "bbox" | "bbox+noise" for kind "torque"
    aspect: tuple[float, float] = (0.0, np.inf)  # for kind "subset": max/min extent in [lo, hi)


SETTINGS = (
    Setting("baseline", "configs/dexnet2.yaml, one image per pose", "labels"),
    Setting("test-config sigmas: grasp 5 mm, object 10 mm", "dex-net test/config.yaml",
            "labels", {"quality": {"sigma_grasp_trans": 0.005, "sigma_obj_trans": 0.01}}),
    Setting("grasp translation sigma 5 mm only", "dex-net test/config.yaml", "labels",
            {"quality": {"sigma_grasp_trans": 0.005}}),
    Setting("object translation sigma 10 mm only", "dex-net test/config.yaml", "labels",
            {"quality": {"sigma_obj_trans": 0.01}}),
    Setting("soft-finger radius 0.005 m", "dex-net quality.py default", "labels",
            {"gripper": {"finger_radius": 0.005}}),
    Setting("smallest extent 0.03 m", "Dex-Net 2.0: fit within 5 cm", "geometry",
            {"ingest": {"target_extent": 0.03}}),
    Setting("smallest extent 0.045 m", "Dex-Net 2.0: fit within 5 cm", "geometry",
            {"ingest": {"target_extent": 0.045}}),
    Setting("smallest extent 0.05 m", "Dex-Net 2.0: fit within 5 cm", "geometry",
            {"ingest": {"target_extent": 0.05}}),
    Setting("sampling friction 0.75", "dex-net release configs", "sampling",
            {"grasps": {"friction_coef": 0.75}}),
    Setting("sampling friction 0.6", "Dex-Net 2.0 supplement", "sampling",
            {"grasps": {"friction_coef": 0.6}}),
    Setting("approach check at sampling, 0.2 m", "dex-net grasp.py close_fingers", "approach",
            {"grasps": {"approach_check_dist": 0.2}}),
    # close_fingers' approach_dist is 0.2, but its line of action runs over half the length it
    # is given, so the line it marches is 0.1 m.
    Setting("approach check at sampling, 0.1 m", "the line close_fingers marches", "approach",
            {"grasps": {"approach_check_dist": 0.1}}),
    Setting("torques about the centre of mass, this path", "(check of the torque path)",
            "torque", torque="com"),
    Setting("torques about the bounding-box centre", "dex-net random_variables.py", "torque",
            torque="bbox"),
    Setting("torques about the bounding-box centre + 1 cm noise", "dex-net random_variables.py",
            "torque", torque="bbox+noise"),
    Setting("objects with max/min extent >= 2.5", "(subset of the baseline)", "subset",
            aspect=(2.5, np.inf)),
    Setting("objects with max/min extent < 1.5", "(subset of the baseline)", "subset",
            aspect=(0.0, 1.5)),
)


def merged(config: BuildConfig, overrides: dict) -> BuildConfig:
    from datagen.config import merge_config, validate

    return validate(merge_config(config, overrides)) if overrides else config


@dataclass
class Rows:
    """The datapoints of one object at one image per pose, without images: row i is grasp
    keys[i] in stable pose poses[i]."""

    keys: np.ndarray  # (r,) int64 candidate index of the grasp
    poses: np.ndarray  # (r,) int64 stable-pose index
    label: np.ndarray  # (r,) bool
    free: np.ndarray  # (r,) bool collision_free

    @classmethod
    def empty(cls) -> "Rows":
        return cls(*(np.zeros(0, dtype=t) for t in (np.int64, np.int64, bool, bool)))


@dataclass
class Geometry:
    """What the rows of one object are made of, before labelling."""

    obj: object  # ingest.PreparedObject
    caster: object  # raycast.MeshRaycaster
    grasps: object  # grasps.Grasps
    checks: list  # per stable pose (aligned, collision_free), (G,) bool each
    labelled: np.ndarray  # indices of the grasps collision-free in some pose


def object_geometry(path: Path, config: BuildConfig) -> Geometry | None:
    """Ingest, stable poses, grasps and collision checks of one mesh as a build does them
    (datagen/pipeline.py); None where the build skips the object before labelling."""
    from datagen.collision import CollisionChecker
    from datagen.grasps import sample_antipodal
    from datagen.ingest import MeshRejected, prepare_mesh
    from datagen.poses import stable_poses
    from datagen.raycast import MeshRaycaster

    try:
        obj = prepare_mesh(path, config.ingest)
    except MeshRejected:
        return None
    transforms, _ = stable_poses(obj.mesh, config.poses.min_prob, config.poses.merge_angle_deg)
    if len(transforms) == 0:
        return None
    caster = MeshRaycaster.from_trimesh(obj.mesh)
    grasps = sample_antipodal(obj.mesh, config.gripper,
                              stage_rng(config.seed, obj.object_id, "grasps"), config.grasps,
                              caster)
    if len(grasps) == 0:
        return None
    checker = CollisionChecker(obj.mesh, config.gripper, config.grasps)
    checks = [checker.check_pose(grasps, T) for T in transforms]
    labelled = np.flatnonzero(np.any([free for _, free in checks], axis=0))
    return Geometry(obj, caster, grasps, checks, labelled)


def grasp_streams(geo: Geometry, config: BuildConfig, stage: str = "quality"):
    oid = geo.obj.object_id
    return [stage_rng(config.seed, oid, f"{stage}/{key}") for key in geo.grasps.keys[geo.labelled]]


def robust_build(geo: Geometry, config: BuildConfig) -> np.ndarray:
    """(G,) robust quality of every grasp as the build computes it (0 where never free)."""
    from datagen.quality import robust_labels

    robust = np.zeros(len(geo.grasps))
    if len(geo.labelled):
        g = geo.grasps.subset(geo.labelled)
        labels = robust_labels(geo.caster, g.centers, g.axes, geo.obj.center_of_mass,
                               config.quality, config.gripper.max_width,
                               config.gripper.finger_radius, grasp_streams(geo, config))
        robust[geo.labelled] = labels.robust
    return robust


def robust_about(geo: Geometry, config: BuildConfig, torque: str) -> np.ndarray:
    """(G,) robust quality with the perturbed samples' torques taken about another point: the
    centre of mass ("com"), the bounding-box centre ("bbox"), or that plus N(0, TORQUE_NOISE^2 I)
    per sample ("bbox+noise", from the grasp's own stream "bench/torque-point/<key>"). The plain
    mean of config.quality.num_samples samples with the build's draws."""
    from datagen.quality import grasp_wrenches, hull_epsilons, sample_perturbations
    from datagen.raycast import jaw_contacts

    q, gripper = config.quality, config.gripper
    robust = np.zeros(len(geo.grasps))
    if not len(geo.labelled):
        return robust
    g = geo.grasps.subset(geo.labelled)
    com = geo.obj.center_of_mass
    draws = sample_perturbations(g.centers, g.axes, com, q, grasp_streams(geo, config),
                                 q.num_samples)
    n, k = draws.friction.shape
    point = np.broadcast_to(com if torque == "com" else geo.obj.mesh.bounds.mean(axis=0),
                            (n, k, 3)).copy()
    if torque == "bbox+noise":
        noise = grasp_streams(geo, config, "bench/torque-point")
        point += TORQUE_NOISE * np.stack([rng.standard_normal((k, 3)) for rng in noise])
    point = point.reshape(-1, 3)
    contacts, normals_in, found = jaw_contacts(geo.caster, draws.centers.reshape(-1, 3),
                                               draws.axes.reshape(-1, 3), gripper.max_width)
    rows = np.flatnonzero(found)
    pyramid = None if draws.pyramid_angle is None else draws.pyramid_angle.reshape(-1, 2)[rows]
    # Torques are (contact - point) x force and the contact chord is unchanged by a shift, so
    # shifting the contacts by -point with the origin as the torque point is the same wrench set.
    wrenches, grips = grasp_wrenches(
        contacts[rows] - point[rows, None, :], normals_in[rows], np.zeros(3),
        draws.friction.reshape(-1)[rows], num_cone_faces=q.num_cone_faces,
        torque_scaling=q.torque_scaling, soft_fingers=q.soft_fingers,
        finger_radius=gripper.finger_radius, pyramid_angle=pyramid)
    eps = np.zeros(n * k)
    eps[rows[grips]] = hull_epsilons(wrenches[grips])
    robust[geo.labelled] = eps.reshape(n, k).mean(axis=1)
    return robust


def rows_of(geo: Geometry | None, robust: np.ndarray, threshold: float) -> Rows:
    """The rows a build with one image per pose writes for these labels (pipeline.py's
    `_rendered_rows` without the images)."""
    if geo is None:
        return Rows.empty()
    parts = []
    for pose, (aligned, collision_free) in enumerate(geo.checks):
        keep = np.flatnonzero(aligned)
        free = collision_free[keep]
        pose_robust = np.where(free, robust[keep], 0.0).astype(np.float32)
        parts.append((geo.grasps.keys[keep], np.full(len(keep), pose, dtype=np.int64),
                      pose_robust > threshold, free))
    if not parts:
        return Rows.empty()
    return Rows(*(np.concatenate(p) for p in zip(*parts)))


def object_settings(path: str, config: BuildConfig) -> dict:
    """Every setting's rows of one mesh, with its aspect ratio and the seconds spent."""
    start = time.perf_counter()
    path = Path(path)
    threshold = config.quality.label_threshold
    base = object_geometry(path, config)
    out = {"name": path.stem, "aspect": None, "rows": {}}
    if base is not None:
        extents = base.obj.mesh.extents
        out["aspect"] = float(extents.max() / extents.min())
    plain = config.quality.sampling == "fixed" and config.quality.grip_draws == 1
    for s in SETTINGS:
        if s.kind == "subset":
            continue
        if s.kind == "torque":
            if not plain:
                continue
            rows = rows_of(base, robust_about(base, config, s.torque), threshold) \
                if base is not None else Rows.empty()
        elif s.kind == "labels":
            cfg = merged(config, s.overrides)
            rows = rows_of(base, robust_build(base, cfg), threshold) if base is not None \
                else Rows.empty()
        else:
            cfg = merged(config, s.overrides)
            geo = object_geometry(path, cfg)
            rows = rows_of(geo, robust_build(geo, cfg), threshold) if geo is not None \
                else Rows.empty()
        out["rows"][s.name] = rows
    out["seconds"] = time.perf_counter() - start
    return out


def paired_flips(base: Rows, other: Rows) -> tuple[int, int]:
    """(rows present in both, of those the ones whose label differs), matched on (key, pose)."""
    a = {(int(k), int(p)): bool(lab) for k, p, lab in zip(base.keys, base.poses, base.label)}
    both = flips = 0
    for k, p, lab in zip(other.keys, other.poses, other.label):
        mine = a.get((int(k), int(p)))
        if mine is not None:
            both += 1
            flips += mine != bool(lab)
    return both, flips


def table(results: list[dict], config: BuildConfig) -> list[dict]:
    """One dict per setting: rows, objects, rate, paired share and flips, collision-free rate."""
    plain = config.quality.sampling == "fixed" and config.quality.grip_draws == 1
    out = []
    for s in SETTINGS:
        if s.kind == "torque" and not plain:
            continue
        if s.kind == "subset":
            lo, hi = s.aspect
            chosen = [r for r in results if r["aspect"] is not None and lo <= r["aspect"] < hi]
            per = [r["rows"]["baseline"] for r in chosen]
        else:
            chosen = results
            per = [r["rows"][s.name] for r in results]
        rows = sum(len(p.label) for p in per)
        pos = sum(int(p.label.sum()) for p in per)
        free = sum(int(p.free.sum()) for p in per)
        free_pos = sum(int((p.label & p.free).sum()) for p in per)
        entry = {"setting": s.name, "source": s.source, "kind": s.kind,
                 "objects": sum(1 for p in per if len(p.label)), "rows": rows,
                 "positive_rate": pos / rows if rows else None,
                 "free_rate": free_pos / free if free else None,
                 "paired_share": None, "flip_share": None}
        if s.kind in ("labels", "torque", "approach") and s.name != "baseline":
            both = flips = 0
            for r in chosen:
                b, f = paired_flips(r["rows"]["baseline"], r["rows"][s.name])
                both, flips = both + b, flips + f
            base_rows = sum(len(r["rows"]["baseline"].label) for r in chosen)
            entry["paired_share"] = both / base_rows if base_rows else None
            entry["flip_share"] = flips / both if both else None
        out.append(entry)
    return out


def percent(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def print_table(entries: list[dict]) -> None:
    print("| setting | Dex-Net source | objects | rows | positive | flips vs baseline "
          "(paired rows) | positive among collision-free |")
    print("|---|---|---|---|---|---|---|")
    for e in entries:
        if e["flip_share"] is None:
            flips = "baseline" if e["setting"] == "baseline" else (
                "subset" if e["kind"] == "subset" else "not paired")
        else:
            flips = f"{percent(e['flip_share'])} ({percent(e['paired_share'])})"
        print(f"| {e['setting']} | {e['source']} | {e['objects']} | {e['rows']:,} | "
              f"{percent(e['positive_rate'])} | {flips} | {percent(e['free_rate'])} |")


def compare_build(results: list[dict], out: Path) -> bool:
    """Print, per object, the benchmark's baseline rows and positives against a build's manifest
    (built with the same config, seed and --images-per-pose 1); True if every count matches."""
    manifest = json.loads((out / "manifest.json").read_text())
    built = {o["name"]: o for o in manifest["objects"]}
    same = True
    for r in results:
        rows = r["rows"]["baseline"]
        o = built.get(r["name"])
        mine = (len(rows.label), int(rows.label.sum()))
        theirs = (o["datapoints"], o["positives"]) if o else None
        match = theirs == mine
        same &= match
        print(f"{r['name']}: benchmark {mine[0]} rows, {mine[1]} positive; build "
              f"{'-' if theirs is None else f'{theirs[0]} rows, {theirs[1]} positive'}"
              f"{'' if match else '  DIFFERENT'}")
    print(f"{'every' if same else 'NOT every'} object's rows and positives match the build in "
          f"{out}")
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=ROOT / "meshes")
    parser.add_argument("--only", nargs="+", help="mesh file stems to use (default: all)")
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "dexnet2.yaml")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the table here")
    parser.add_argument("--compare-build", type=Path,
                        help="a build of the same meshes with --config and --images-per-pose 1: "
                             "compare its per-object rows and positives with the baseline")
    args = parser.parse_args()

    from datagen.ingest import list_meshes

    config = load_config(args.config, {"seed": args.seed, "render": {"images_per_pose": 1}})
    paths = list_meshes(args.meshes)
    if args.only:
        paths = [p for p in paths if p.stem in set(args.only)]
    # Largest files first, so the last object to finish is a small one.
    paths.sort(key=lambda p: -p.stat().st_size)
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(object_settings, [str(p) for p in paths],
                                [config] * len(paths)))
    wall = time.perf_counter() - start
    results.sort(key=lambda r: r["name"])
    entries = table(results, config)
    print(f"{len(paths)} meshes from {args.meshes}, --config {args.config}, seed {args.seed}, "
          f"one image per pose; {wall:.0f} s wall with {args.workers} workers")
    print_table(entries)
    if args.json:
        args.json.write_text(json.dumps({"config": str(args.config), "seed": args.seed,
                                         "meshes": [p.stem for p in paths], "wall_s": wall,
                                         "workers": args.workers, "settings": entries},
                                        indent=2) + "\n")
    if args.compare_build and not compare_build(results, args.compare_build):
        sys.exit(1)


if __name__ == "__main__":
    main()
