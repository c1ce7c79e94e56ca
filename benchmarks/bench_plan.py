"""Planning speed: seconds per `cem` and per `fast` plan and GQ-CNN evaluations per second.

Run: .venv/bin/python benchmarks/bench_plan.py [--scenes 5] [--model runs/RUN] [--rounds 3]
     [--archs gqcnn2,gqcnn2+pool,improved] [--paths eager,bf16,...] [--rerank FILE.json]
Renders --scenes bundled meshes resting on the table from datagen cameras (600x600), then per
architecture (untrained weights: speed does not depend on them; --model adds that run's network)
prints network evaluations/s (crop + forward, batches of 256) and, for each planner, the median
seconds of a full plan with its split into crops, network and the rest (sampler, mixture fits):
- cem: today's Dex-Net 2.0 cem (250 seeds + 3 x 50 mixture draws = up to 400 evaluations),
  eager float32, no segmask;
- fast: the `fast` policy (100 seeds + 2 x 50 draws, draws kept on the object's mask, the best
  of all scored) with its inference path (config fast_inference, "auto"), given the mask;
- cem+free, fast+free: the same with `free_space: true` (the depth image's free-space check
  before the network; its time is in "rest");
- cem+free+rerank, fast+free+rerank (with --model and --rerank FILE, a second stage fitted for
  that run): the same behind the second stage (plan/rerank.py: the mask's cues and the jaws'
  contact angles, in "rest").
--paths adds the `fast` policy with each of those inference paths (plan/inference.py), for
the table of paths x networks. The planners take turns on each scene, --rounds times (the median over scenes and rounds), so a
change in the machine's load reaches both alike and their ratio holds on any machine.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from datagen.config import BuildConfig, RenderConfig
from datagen.ingest import prepare_mesh
from datagen.poses import stable_poses
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, sample_cameras, table_depth
from plan.config import PlanConfig
from plan.grasps import sample_image_grasps
from plan.model import PlanningModel, load_planning_model
from plan.policy import POLICIES, plan_grasp
from plan.rerank import RerankScore, load_reranker, model_runs, table_mask
from train.models import build_model

MESHES = ("duck.obj", "bunny.obj", "mug.obj", "random_003.obj", "can.stl", "jenga.obj",
          "teddy.obj", "bread.stl")


def scenes(count: int):
    """(depth (600, 600), intrinsics (4,), object mask (600, 600) bool) of `count` bundled
    meshes in their likeliest pose."""
    out = []
    cams, intrs, offsets = sample_cameras(np.random.default_rng(0), count, RenderConfig())
    for i, name in enumerate(MESHES[:count]):
        obj = prepare_mesh(Path("meshes") / name)
        transforms, _ = stable_poses(obj.mesh)
        cam = cams[i].copy()
        cam[:2, 3] -= offsets[i]
        depth = render_depth(MeshRaycaster.from_trimesh(obj.mesh), transforms[0], cam, intrs[i],
                             600, 600, bounds=obj.mesh.bounds)
        table = table_depth(cam[None], intrs[i][None], 600, 600)[0]
        out.append((depth, intrs[i], depth < table - 1e-4))
    return out


def untrained(arch: str, **options) -> PlanningModel:
    network = build_model(arch, 32, **options).eval().to(memory_format=torch.channels_last)
    norm = {"pixel_mean": 0.7, "pixel_std": 0.02, "z_mean": 0.7, "z_std": 0.02}
    return PlanningModel(run=Path("-"), network=network, norm=norm, arch=arch, crop_size=96,
                         out_size=32, build=BuildConfig(), data=Path("-"),
                         device=torch.device("cpu"))


def timed_score(model: PlanningModel, depth, intr, clock: dict, inference: str | None):
    def score(grasps):
        t = time.perf_counter()
        images, z = model.crops(depth, intr, grasps)
        clock["crops"] += time.perf_counter() - t
        t = time.perf_counter()
        q = model.predict(images, z, 256, inference)
        clock["network"] += time.perf_counter() - t
        return q
    return score


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--model", help="also time this run's network")
    parser.add_argument("--archs", default="gqcnn2,gqcnn2+pool,improved")
    parser.add_argument("--paths", default="", help="also time fast with these inference paths")
    parser.add_argument("--rerank", help="with --model: also time cem and fast behind this "
                                         "second stage (fitted for that run)")
    args = parser.parse_args()
    if args.rerank and not args.model:
        parser.error("--rerank FILE: give the --model RUN it was fitted for.")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    config = PlanConfig()
    views = scenes(args.scenes)
    models = {"gqcnn2": untrained("gqcnn2"), "gqcnn2+pool": untrained("gqcnn2", gqcnn2_second_pool=True),
              "improved": untrained("improved")}
    models = {name: models[name] for name in args.archs.split(",") if name}
    if args.model:
        models[f"run {args.model}"] = load_planning_model(args.model)
    depth, intr, _ = views[0]
    candidates, _ = sample_image_grasps(depth, intr, 250, config.sampler, 0.05,
                                        np.random.default_rng(0))
    sampler_s = []
    for d, k, _ in views:
        t = time.perf_counter()
        sample_image_grasps(d, k, 250, config.sampler, 0.05, np.random.default_rng(0))
        sampler_s.append(time.perf_counter() - t)
    print(f"sampler: median {np.median(sampler_s):.3f} s for up to 250 antipodal candidates")
    # planner: (policy, inference path or None for the network as loaded, pass the mask,
    # free-space check)
    fast_path = POLICIES["fast"].inference(config)
    planners = {"cem": ("cem", None, False, False), "fast": ("fast", fast_path, True, False),
                "cem+free": ("cem", None, False, True), "fast+free": ("fast", fast_path, True, True)}
    for path in filter(None, args.paths.split(",")):
        planners[f"fast:{path}"] = ("fast", path, True, False)
    reranker = None
    if args.rerank:
        reranker = load_reranker(args.rerank, model_runs(models[f"run {args.model}"]))
        planners["cem+free+rerank"] = ("cem", None, False, True)
        planners["fast+free+rerank"] = ("fast", fast_path, True, True)
    for name, model in models.items():
        rates = {}
        for planner, (_, inference, _, _) in planners.items():
            model.predict(*model.crops(depth, intr, candidates), 256, inference)  # warm-up
            times = []
            for _ in range(3):
                t = time.perf_counter()
                model.predict(*model.crops(depth, intr, candidates), 256, inference)
                times.append(time.perf_counter() - t)
            rates[planner] = len(candidates) / min(times)
        rows = {planner: [] for planner in planners}
        for _ in range(args.rounds):
            for d, k, mask in views:
                for planner, (policy, inference, masked, free) in planners.items():
                    clock = {"crops": 0.0, "network": 0.0}
                    score = timed_score(model, d, k, clock, inference)
                    setup = 0.0
                    if planner.endswith("+rerank"):
                        if not name.startswith("run "):
                            continue  # the file serves its own run's network only
                        t = time.perf_counter()  # the mask's fit and the gradient: the plan's
                        score = RerankScore(score, reranker, d, mask if masked else table_mask(d),
                                            config.sampler.depth_window, k, model.max_width)
                        setup = time.perf_counter() - t
                    plan = plan_grasp(d, k, score,
                                      replace(config, free_space=free), 0.05, np.random.default_rng(0),
                                      mask if masked else None, policy=policy,
                                      gripper=model.build.gripper,
                                      clearance=model.build.grasps.table_clearance)
                    rows[planner].append((plan.seconds + setup, plan.evaluations, clock["network"],
                                          clock["crops"]))
        cem_median = np.median([r[0] for r in rows["cem"]])
        for planner, (_, inference, _, _) in planners.items():
            if not rows[planner]:
                continue
            seconds, evals, net, crops = (np.array(c) for c in zip(*rows[planner]))
            path = (model.inference(inference).path if inference not in (None, "eager")
                    else "eager (as loaded)")
            print(f"{name:<14} {planner:<9} [{path}] {rates[planner]:6.0f} evaluations/s | plan: "
                  f"median {np.median(seconds):.3f} s (min {seconds.min():.3f}, max "
                  f"{seconds.max():.3f}), {evals.mean():.0f} evaluations; network "
                  f"{np.median(net):.3f} s, crops {np.median(crops):.3f} s, rest "
                  f"{np.median(seconds - net - crops):.3f} s; {cem_median / np.median(seconds):.2f}x "
                  "cem's speed", flush=True)


if __name__ == "__main__":
    main()
