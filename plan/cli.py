"""Command line: `plan grasp` (one depth image in, one grasp out), `plan scene` (a mesh rendered
on the table as a depth image, with its intrinsics and mask, to plan on) and `plan eval` (success
in simulation on held-out meshes). docs/planning.md describes every flag."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from datagen.config import ConfigError, check_value, integer_at_least
from datagen.shards import DatasetError
from plan.images import InputError
from plan.model import SPLIT_SIDES
from plan.policy import POLICIES
from train.config import DEVICES

FREE_SPACE_HELP = ("score 0, without the network, a grasp whose gripper meets a surface the "
                   "depth image shows (the config's free_space; docs/planning.md)")
RERANK_HELP = ("JSON of second-stage weights for this model (benchmarks/plan_candidates.py "
               "--fit-rerank): score the network's logit with the grasp's place on the object "
               "(the config's plan.rerank; docs/planning.md)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="plan", description="Plan grasps with a trained GQ-CNN.")
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("grasp", help="plan one grasp on a depth image")
    g.add_argument("--model", required=True,
                   help="run folder written by train fit (a comma list: an ensemble, the mean "
                        "of the runs' probabilities)")
    g.add_argument("--depth", required=True, help=".npy (metres) or 16-bit .png (millimetres)")
    g.add_argument("--intr", help="camera intrinsics, BerkeleyAutomation .intr JSON")
    for name in ("fx", "fy", "cx", "cy"):
        g.add_argument(f"--{name}", type=float, help="intrinsics in pixels instead of --intr")
    g.add_argument("--segmask", help="binary PNG or .npy: sample grasps only on nonzero pixels")
    g.add_argument("--policy", choices=tuple(POLICIES), help="default: cem (Dex-Net 2.0)")
    g.add_argument("--config", help="YAML file of plan config keys (plan/config.py PlanConfig)")
    g.add_argument("--seed", type=int)
    g.add_argument("--free-space", dest="free_space", action=argparse.BooleanOptionalAction,
                   help=FREE_SPACE_HELP)
    g.add_argument("--rerank", help=RERANK_HELP)
    g.add_argument("--out", help="PNG to draw the grasp on the depth image")
    g.add_argument("--json", action="store_true", help="print the grasp as JSON")
    g.add_argument("--device", choices=DEVICES, default="auto",
                   help="auto (cuda if available, as train) | cpu | cuda")
    s = sub.add_parser("scene", help="render a mesh on the table as a depth image to plan on")
    s.add_argument("--mesh", required=True, help="mesh file (any format datagen reads)")
    s.add_argument("--out", required=True, help="folder for depth.npy, depth.png, camera.intr, "
                   "segmask.png")
    s.add_argument("--seed", type=int, default=0, help="stable pose and camera draw")
    s.add_argument("--tilt", type=float, help="camera tilt in degrees, the angle between the "
                   "optical axis and the table normal (default: drawn from datagen's render "
                   "range, 0 to 15)")
    e = sub.add_parser("eval", help="success of planned grasps in simulation on held-out meshes")
    e.add_argument("--model", required=True,
                   help="run folder written by train fit (a comma list: an ensemble, the mean "
                        "of the runs' probabilities)")
    e.add_argument("--meshes", required=True, help="folder of meshes the model never saw")
    e.add_argument("--trials", type=int, required=True, help="trials (object t mod n each)")
    e.add_argument("--policy", default="cem,rank,random,oracle",
                   help=f"comma list of {', '.join(POLICIES)}, rankN (rank of N candidates), "
                   "oracle")
    e.add_argument("--out", required=True, help="folder for eval.json, trials.jsonl, grid.png")
    e.add_argument("--config", help="YAML file of plan eval keys (plan/config.py EvalConfig)")
    e.add_argument("--seed", type=int)
    e.add_argument("--quality-samples", dest="quality_samples", type=int,
                   help="perturbations per robust quality of a planned grasp (default 100)")
    e.add_argument("--free-space", dest="free_space", action=argparse.BooleanOptionalAction,
                   help=FREE_SPACE_HELP)
    e.add_argument("--rerank", help=RERANK_HELP)
    e.add_argument("--split-side", dest="split_side", choices=SPLIT_SIDES,
                   help="plan on the meshes of --meshes whose objects are on this side of the "
                        "model's object split (val: never trained on) instead of held-out "
                        "meshes: choose a policy or second stage there, then evaluate the "
                        "held-out objects once")
    e.add_argument("--json", action="store_true", help="print the report as JSON")
    e.add_argument("--device", choices=DEVICES, default="auto",
                   help="auto (cuda if available, as train) | cpu | cuda")
    return parser


def _grasp(args: argparse.Namespace) -> int:
    import numpy as np

    from plan.config import load_plan_config
    from plan.images import inpaint, read_depth, read_intrinsics, read_segmask
    from plan.model import load_planning_model
    from plan.policy import plan_grasp
    from plan.rerank import rerank_score

    if args.out and Path(args.out).is_dir():
        raise InputError(f"--out {args.out}: is a folder; give the path of a PNG file to write.")
    overrides = {k: getattr(args, k) for k in ("policy", "seed", "free_space", "rerank")
                 if getattr(args, k) is not None}
    config = load_plan_config(args.config, overrides)
    depth = read_depth(args.depth)
    values = (args.fx, args.fy, args.cx, args.cy)
    intr = read_intrinsics(args.intr, None if all(v is None for v in values) else values,
                           depth.shape)
    segmask = read_segmask(args.segmask, depth.shape) if args.segmask else None
    model = load_planning_model(args.model, args.device)
    depth = inpaint(depth, config.inpaint_rescale)
    inference = POLICIES[config.policy].inference(config)
    score = rerank_score(model.scorer(depth, intr, config.batch_size, inference, config.views),
                         config.rerank, model, depth, intr, segmask, config.sampler.depth_window)
    plan = plan_grasp(depth, intr, score,
                      config, model.max_width, np.random.default_rng(config.seed), segmask,
                      gripper=model.build.gripper,
                      clearance=model.build.grasps.table_clearance)
    note = model.paths[inference].note if inference in model.paths else None
    if note:
        print(f"plan grasp: {note}", file=sys.stderr)
    if args.out:
        from plan.draw import save_grasp_picture

        q = "" if plan.quality is None else f", predicted quality {plan.quality:.3f}"
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        save_grasp_picture(args.out, depth, intr, plan.grasps(), model.max_width,
                           f"{plan.policy}: depth {plan.depth:.3f} m{q}")
    if args.json:
        print(json.dumps(plan.to_dict(), indent=2))
    else:
        q = f"n/a ({plan.policy})" if plan.quality is None else f"{plan.quality:.3f}"
        print(f"policy {plan.policy}: centre (row {plan.center[0]:.1f}, col {plan.center[1]:.1f}) px, "
              f"angle {np.degrees(plan.angle):.1f} deg, depth {plan.depth:.4f} m, "
              f"width {plan.width_px:.1f} px ({plan.width_m:.3f} m)")
        print(f"predicted quality {q}; {plan.evaluations} network evaluations on "
              f"{plan.candidates} candidates in {plan.seconds:.3f} s")
        print("pose in the camera frame (x jaw axis, z approach):")
        for row in plan.pose:
            print("  " + " ".join(f"{v:9.4f}" for v in row))
        if args.out:
            print(f"wrote {args.out}")
    return 0


def _scene(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import cv2
    import numpy as np

    from datagen.config import BuildConfig
    from datagen.ingest import MeshRejected, prepare_mesh
    from datagen.poses import stable_poses
    from datagen.raycast import MeshRaycaster
    from plan.evaluate import EvalError, object_mask, render_scene
    from plan.images import write_intrinsics

    config = BuildConfig()
    if args.tilt is not None:
        if not 0 <= args.tilt < 80:
            raise EvalError(f"--tilt {args.tilt:g}: give degrees from 0 to below 80 (the camera "
                            "must see the table).")
        config.render = replace(config.render, polar_min_deg=args.tilt, polar_max_deg=args.tilt)
    if not Path(args.mesh).is_file():
        raise EvalError(f"--mesh {args.mesh}: no such file; give a mesh file.")
    try:
        obj = prepare_mesh(args.mesh, config.ingest)
    except MeshRejected as exc:
        raise EvalError(f"--mesh {args.mesh}: cannot be used: {exc}.") from None
    transforms, probs = stable_poses(obj.mesh, config.poses.min_prob, config.poses.merge_angle_deg)
    if len(transforms) == 0:
        raise EvalError(f"--mesh {args.mesh}: no stable pose with p >= {config.poses.min_prob}.")
    scene = render_scene(obj.mesh, MeshRaycaster.from_trimesh(obj.mesh), transforms, probs,
                         config.render, np.random.default_rng(args.seed))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "depth.npy", scene.depth)
    cv2.imwrite(str(out / "depth.png"), np.round(scene.depth * 1000).astype(np.uint16))
    write_intrinsics(out / "camera.intr", scene.intr, scene.depth.shape)
    mask = object_mask(scene).astype(np.uint8) * 255  # the object's pixels, as plan eval's
    cv2.imwrite(str(out / "segmask.png"), mask)
    print(f"wrote {out}/depth.npy (metres), depth.png (mm), camera.intr, segmask.png: "
          f"{obj.name} in stable pose {scene.pose_index}, camera tilted "
          f"{_tilt_deg(scene.camera_pose):.1f} deg")
    return 0


def _tilt_deg(camera_pose) -> float:
    """The angle between a camera's optical axis (its +z, looking down) and the table normal."""
    import numpy as np

    return float(np.degrees(np.arccos(np.clip(-camera_pose[2, 2], -1.0, 1.0))))


def _eval(args: argparse.Namespace) -> int:
    from plan.config import load_eval_config
    from plan.evaluate import evaluate_policies, parse_policies
    from plan.model import load_planning_model

    check_value("--trials", args.trials, integer_at_least(1))
    overrides = {k: getattr(args, k) for k in ("seed", "quality_samples")
                 if getattr(args, k) is not None}
    overrides["plan"] = {k: getattr(args, k) for k in ("free_space", "rerank")
                         if getattr(args, k) is not None}
    config = load_eval_config(args.config, overrides)
    policies = parse_policies(args.policy)
    model = load_planning_model(args.model, args.device)
    report = evaluate_policies(model, args.meshes, args.trials, policies, args.out, config,
                               side=args.split_side)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    objects = (f"{report['objects']} objects of the split's {args.split_side} side"
               if args.split_side else f"{report['objects']} held-out objects")
    print(f"{objects}, {args.trials} trials; success = collision-free "
          f"and robust quality > {report['label_threshold']}")
    print(f"{'policy':<9} {'success':>8} {'95% interval':>15} {'robust q':>9} {'seconds':>8} "
          f"{'net evals':>9}")
    for name, s in report["policies"].items():
        print(f"{name:<9} {100 * s['success_rate']:7.1f}% {100 * s['ci95'][0]:6.1f}-"
              f"{100 * s['ci95'][1]:5.1f}%  {s['mean_robust_quality']:9.5f} "
              f"{s['mean_seconds']:8.3f} {s['mean_network_evaluations']:9.1f}")
    for note in report["notes"]:
        print(f"plan eval: {note}", file=sys.stderr)
    print(f"wrote {Path(args.out) / 'eval.json'} and {Path(args.out) / 'grid.png'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from plan.evaluate import EvalError
    from plan.policy import NoGraspFound
    from plan.rerank import RerankError

    try:
        return {"grasp": _grasp, "scene": _scene, "eval": _eval}[args.command](args)
    except (InputError, ConfigError, DatasetError, EvalError, NoGraspFound, RerankError) as exc:
        # Only the project's own errors carry a sentence for the user; anything else is a bug
        # and keeps its traceback.
        print(f"plan {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # python -m plan.cli (torchrun too): the allocator first, as `plan`
    from datagen.allocator import run_under_allocator

    run_under_allocator("plan")
    sys.exit(main())
