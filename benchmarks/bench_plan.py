"""Planning speed: seconds per `cem` plan and GQ-CNN evaluations per second, per architecture.

Run: .venv/bin/python benchmarks/bench_plan.py [--scenes 5] [--model runs/RUN]
Renders --scenes bundled meshes resting on the table from datagen cameras (600x600), then per
architecture (untrained weights: speed does not depend on them; --model adds that run's network)
prints network evaluations/s (crop + forward, batches of 256) and the median seconds of a full
Dex-Net 2.0 cem plan (sampler, 250 seeds + 3 x 50 mixture draws = up to 400 evaluations) with
its split into sampling, crops, network and mixture fitting.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from datagen.config import BuildConfig, RenderConfig
from datagen.ingest import prepare_mesh
from datagen.poses import stable_poses
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, sample_cameras
from plan.config import PlanConfig
from plan.grasps import sample_image_grasps
from plan.model import PlanningModel, load_planning_model
from plan.policy import plan_grasp
from train.models import build_model

MESHES = ("duck.obj", "bunny.obj", "mug.obj", "random_003.obj", "can.stl", "jenga.obj",
          "teddy.obj", "bread.stl")


def scenes(count: int):
    """(depth (600, 600), intrinsics (4,)) of `count` bundled meshes in their likeliest pose."""
    out = []
    cams, intrs, offsets = sample_cameras(np.random.default_rng(0), count, RenderConfig())
    for i, name in enumerate(MESHES[:count]):
        obj = prepare_mesh(Path("meshes") / name)
        transforms, _ = stable_poses(obj.mesh)
        cam = cams[i].copy()
        cam[:2, 3] -= offsets[i]
        depth = render_depth(MeshRaycaster.from_trimesh(obj.mesh), transforms[0], cam, intrs[i],
                             600, 600, bounds=obj.mesh.bounds)
        out.append((depth, intrs[i]))
    return out


def untrained(arch: str, **options) -> PlanningModel:
    network = build_model(arch, 32, **options).eval().to(memory_format=torch.channels_last)
    norm = {"pixel_mean": 0.7, "pixel_std": 0.02, "z_mean": 0.7, "z_std": 0.02}
    return PlanningModel(run=Path("-"), network=network, norm=norm, arch=arch, crop_size=96,
                         out_size=32, build=BuildConfig(), data=Path("-"),
                         device=torch.device("cpu"))


def timed_score(model: PlanningModel, depth, intr, clock: dict):
    def score(grasps):
        t = time.perf_counter()
        images, z = model.crops(depth, intr, grasps)
        clock["crops"] += time.perf_counter() - t
        t = time.perf_counter()
        q = model.predict(images, z, 256)
        clock["network"] += time.perf_counter() - t
        return q
    return score


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--model", help="also time this run's network")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    config = PlanConfig()
    views = scenes(args.scenes)
    models = {"gqcnn2": untrained("gqcnn2"), "gqcnn2+pool": untrained("gqcnn2", gqcnn2_second_pool=True),
              "improved": untrained("improved")}
    if args.model:
        models[f"run {args.model}"] = load_planning_model(args.model)
    depth, intr = views[0]
    candidates, _ = sample_image_grasps(depth, intr, 250, config.sampler, 0.05,
                                        np.random.default_rng(0))
    sampler_s = []
    for d, k in views:
        t = time.perf_counter()
        sample_image_grasps(d, k, 250, config.sampler, 0.05, np.random.default_rng(0))
        sampler_s.append(time.perf_counter() - t)
    print(f"sampler: median {np.median(sampler_s):.3f} s for up to 250 antipodal candidates")
    for name, model in models.items():
        model.predict(*model.crops(depth, intr, candidates))  # warm-up
        times = []
        for _ in range(3):
            t = time.perf_counter()
            model.predict(*model.crops(depth, intr, candidates))
            times.append(time.perf_counter() - t)
        rate = len(candidates) / min(times)
        plans, splits = [], []
        for d, k in views:
            clock = {"crops": 0.0, "network": 0.0}
            plan = plan_grasp(d, k, timed_score(model, d, k, clock), config, 0.05,
                              np.random.default_rng(0), policy="cem")
            plans.append(plan)
            splits.append(clock)
        seconds = np.array([p.seconds for p in plans])
        evals = np.array([p.evaluations for p in plans])
        net = np.array([c["network"] for c in splits])
        crops = np.array([c["crops"] for c in splits])
        print(f"{name:<14} {rate:7.0f} evaluations/s | cem plan: median {np.median(seconds):.3f} s "
              f"(min {seconds.min():.3f}, max {seconds.max():.3f}), {evals.mean():.0f} evaluations; "
              f"network {np.median(net):.3f} s, crops {np.median(crops):.3f} s, sampler + mixture "
              f"{np.median(seconds - net - crops):.3f} s")


if __name__ == "__main__":
    main()
