"""How much does each source of perturbation variates (`quality.variates`) shrink the variance of
a grasp's robust mean, and how much of that variance is whether the perturbed grasp grips?

On `--grasps` antipodal grasps of each of `--meshes`, with the default QualityConfig: for every
grasp and each of `--seeds` seeds, the plain mean of `--samples` perturbations' epsilon, drawn
as `random`, `antithetic` or `sobol` variates from the grasp's own stream; the variance of that
mean over the seeds, per grasp, relative to `random` (median over grasps, and the ratio of the
sums). Also the share of a sample's epsilon variance that is the grip indicator's (the law of
total variance: Var(E[eps | grips]) / Var(eps)), which is what a mirrored or evenly spread
perturbation cannot predict.

    .venv/bin/python benchmarks/bench_variates.py [--meshes duck mug] [--grasps 40]
        [--samples 64] [--seeds 10]
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_labels import mesh_grasps  # noqa: E402

from datagen.config import BuildConfig  # noqa: E402
from datagen.quality import _epsilons_and_grips, draw_variates, perturb, variate_streams  # noqa: E402

VARIATES = ("random", "antithetic", "sobol")


def sample_epsilons(caster, grasps, com, config, variates: str, k: int, seed: int):
    """(n, k) epsilon and grip flags of k perturbations of each grasp, from per-grasp streams."""
    q, gripper = config.quality, config.gripper
    rngs = np.random.SeedSequence([seed, len(grasps)]).spawn(len(grasps))
    streams = variate_streams([np.random.default_rng(r) for r in rngs], variates)
    normals, uniforms = draw_variates(streams, k, variates)
    d = perturb(grasps.centers, grasps.axes, com, q, normals, uniforms)
    eps, grips = _epsilons_and_grips(caster, d.centers.reshape(-1, 3), d.axes.reshape(-1, 3),
                                     d.friction.reshape(-1), com, q, gripper.max_width,
                                     gripper.finger_radius, pyramid_angle=d.pyramid_angle)
    return eps.reshape(len(grasps), k), grips.reshape(len(grasps), k)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", nargs="+", default=["duck", "mug"])
    parser.add_argument("--grasps", type=int, default=40, help="grasps per mesh")
    parser.add_argument("--samples", type=int, default=64, help="perturbations per mean (even)")
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args()
    config = BuildConfig()
    variance = {name: [] for name in VARIATES}
    grip_share = []
    for mesh in args.meshes:
        caster, grasps, com = mesh_grasps(mesh, config, args.grasps)
        for name in VARIATES:
            means = []
            for seed in range(args.seeds):
                eps, grips = sample_epsilons(caster, grasps, com, config, name, args.samples, seed)
                means.append(eps.mean(axis=1))
                if name == "random":
                    # Var(E[eps | grips]) / Var(eps) per grasp, over its samples.
                    p = grips.mean(axis=1)
                    mean_grip = np.where(p > 0, (eps * grips).sum(1) / np.maximum(grips.sum(1), 1), 0)
                    between = p * (1 - p) * mean_grip**2
                    total = eps.var(axis=1)
                    ok = total > 0
                    grip_share.extend(between[ok] / total[ok])
            variance[name].append(np.var(means, axis=0, ddof=1))
        print(f"  {mesh}: {len(grasps)} grasps")
    base = np.concatenate(variance["random"])
    print(f"\n{args.samples}-sample plain means, variance over {args.seeds} seeds, per grasp, "
          "against random draws (grasps whose mean varies):")
    print(f"{'variates':<12} {'median ratio':>13} {'ratio of sums':>14}")
    for name in VARIATES:
        v = np.concatenate(variance[name])
        ok = base > 0
        print(f"{name:<12} {np.median(v[ok] / base[ok]):>13.2f} {v.sum() / base.sum():>14.2f}")
    print(f"\nshare of a sample's epsilon variance that is whether it grips: median "
          f"{np.median(grip_share):.0%}, interquartile {np.percentile(grip_share, 25):.0%} to "
          f"{np.percentile(grip_share, 75):.0%}")


if __name__ == "__main__":
    main()
