"""Robust Ferrari-Canny labelling throughput on bundled meshes (single process, one core).

Per mesh (ingested: centred, smallest extent 0.04 m; antipodal grasps from datagen.grasps):
  - robust labels per second at config.quality.num_samples (25) perturbations;
  - the ratio of that time to bare scipy ConvexHull calls (the fast qhull options) on the same
    perturbed wrench sets, i.e. what everything except the hulls costs;
  - the speed-up of ferrari_canny_l1 over the slow QP-per-facet reference of tests/test_quality.py.

    .venv/bin/python benchmarks/bench_quality.py [--meshes duck bunny ...] [--grasps 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, QhullError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from datagen.config import BuildConfig  # noqa: E402
from datagen.grasps import sample_antipodal  # noqa: E402
from datagen.ingest import prepare_mesh  # noqa: E402
from datagen.quality import (  # noqa: E402
    QHULL_FAST,
    ferrari_canny_l1,
    grasp_wrenches,
    robust_quality,
    ContactModel,
    sample_perturbations,
)
from datagen.raycast import MeshRaycaster, jaw_contacts  # noqa: E402
from test_quality import reference_epsilon, reference_wrenches  # noqa: E402


def slsqp_min_norm(columns: np.ndarray) -> float:
    """min |G a| over a >= 0, sum a = 1 with a general-purpose QP solver (Dex-Net used cvxopt)."""
    k = columns.shape[1]
    gram = columns.T @ columns
    result = minimize(
        lambda a: a @ gram @ a, np.full(k, 1.0 / k), jac=lambda a: 2.0 * gram @ a, method="SLSQP",
        bounds=[(0.0, None)] * k, constraints=[{"type": "eq", "fun": lambda a: a.sum() - 1.0}],
        options={"ftol": 1e-15, "maxiter": 200},
    )
    return float(np.sqrt(max(result.fun, 0.0)))


def slsqp_epsilon(contacts, normals_in, com, mu) -> float:
    """The QP-per-facet epsilon solved the way Dex-Net does it: a generic QP per hull facet."""
    columns = reference_wrenches(contacts, normals_in, com, mu, 1000.0, True, 0.01)
    if slsqp_min_norm(columns) > 1e-3:  # Dex-Net's "origin outside" threshold
        return 0.0
    return min(slsqp_min_norm(columns[:, f]) for f in ConvexHull(columns.T).simplices)


def bare_hulls(points: np.ndarray) -> float:
    """Seconds for one scipy ConvexHull per wrench set (k, 20, 6), nothing else."""
    start = time.perf_counter()
    for p in points:
        try:
            ConvexHull(p, qhull_options=QHULL_FAST)
        except QhullError:
            pass
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", nargs="+", default=["duck", "bunny", "mug", "random_003", "can"])
    parser.add_argument("--grasps", type=int, default=100, help="grasps labelled per mesh")
    parser.add_argument("--reference", type=int, default=15, help="grasps timed with the QP reference")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    config = BuildConfig()
    q = dataclasses.replace(config.quality, sampling="fixed")  # 25 samples per label
    print(f"num_samples={q.num_samples}, cores in use: 1 (single process), load avg {os.getloadavg()[0]:.2f}")
    print(f"{'mesh':12s} {'grasps':>6s} {'labels/s':>9s} {'ms/label':>9s} {'hulls/label':>11s} "
          f"{'vs bare hulls':>13s} {'(gripping)':>10s} {'vs NNLS ref':>11s} {'max rel err':>11s} "
          f"{'vs SLSQP ref':>12s} {'rel err':>8s}")
    totals = dict.fromkeys(["robust_s", "bare_s", "gripping_s", "fast_s", "ref_s", "generic_s"], 0.0)
    totals["labels"] = 0
    for name in args.meshes:
        path = next((ROOT / "meshes").glob(f"{name}.*"))
        obj = prepare_mesh(path, config.ingest)
        caster = MeshRaycaster.from_trimesh(obj.mesh)
        grasps = sample_antipodal(obj.mesh, config.gripper, np.random.default_rng(0), config.grasps, caster)
        n = min(args.grasps, len(grasps))
        centers, axes, com = grasps.centers[:n], grasps.axes[:n], obj.center_of_mass
        width, radius = config.gripper.max_width, config.gripper.finger_radius

        robust_quality(caster, centers[:2], axes[:2], com, q, width, radius, np.random.default_rng(1))
        start = time.perf_counter()
        robust, quality = robust_quality(caster, centers, axes, com, q, width, radius, np.random.default_rng(1))
        robust_s = time.perf_counter() - start

        # The same perturbed grasps (same rng draws), their wrench sets, and bare hulls on them.
        draws = sample_perturbations(centers, axes, com, q, np.random.default_rng(1))
        s_centers, s_axes, friction = draws.centers, draws.axes, draws.friction
        contacts, normals, found = jaw_contacts(caster, s_centers.reshape(-1, 3), s_axes.reshape(-1, 3), width)
        wrenches, grips = grasp_wrenches(contacts[found], normals[found], com, friction.reshape(-1)[found],
                                         ContactModel.of(q, radius),
                                         pyramid_angle=None if draws.pyramid_angle is None
                                         else draws.pyramid_angle.reshape(-1, 2)[found])
        points = np.ascontiguousarray(wrenches.transpose(0, 2, 1))
        bare_s = bare_hulls(points)

        # Reference vs fast path on nominal grasps.
        idx = np.arange(min(args.reference, n))
        nominal_c, nominal_n, _ = jaw_contacts(caster, centers[idx], axes[idx], width)
        start = time.perf_counter()
        fast = [ferrari_canny_l1(nominal_c[i], nominal_n[i], com, q.friction_coef) for i in idx]
        fast_s = time.perf_counter() - start
        start = time.perf_counter()
        ref = [reference_epsilon(nominal_c[i], nominal_n[i], com, q.friction_coef) for i in idx]
        ref_s = time.perf_counter() - start
        start = time.perf_counter()
        generic = [slsqp_epsilon(nominal_c[i], nominal_n[i], com, q.friction_coef) for i in idx[:5]]
        generic_s = (time.perf_counter() - start) * len(idx) / len(generic)
        generic_err = np.max(np.abs(np.array(generic) - fast[:5]) / np.maximum(fast[:5], 1e-300))
        fast, ref = np.array(fast), np.array(ref)
        err = np.max(np.abs(fast - ref) / np.maximum(ref, 1e-300), initial=0.0)

        gripping_s = bare_hulls(points[grips])
        hull_count = grips.sum() + (quality > 0).sum()
        print(f"{name:12s} {n:6d} {n / robust_s:9.1f} {1e3 * robust_s / n:9.2f} {hull_count / n:11.1f} "
              f"{robust_s / bare_s:13.2f} {robust_s / gripping_s:10.2f} {ref_s / fast_s:10.0f}x "
              f"{err:11.1e} {generic_s / fast_s:11.0f}x {generic_err:8.1e}")
        print(f"{'':12s} robust>thr {np.mean(robust > q.label_threshold):.2f}  "
              f"quality>0 {np.mean(quality > 0):.2f}  found {found.mean():.2f}")
        totals["labels"] += n
        for key in ("robust_s", "bare_s", "gripping_s", "fast_s", "ref_s", "generic_s"):
            totals[key] += locals()[key]
    print(f"ALL: {totals['labels'] / totals['robust_s']:.1f} robust labels/s per core; "
          f"time / bare hulls on all found samples = {totals['robust_s'] / totals['bare_s']:.2f}, "
          f"on the gripping samples actually hulled = {totals['robust_s'] / totals['gripping_s']:.2f}; "
          f"speed-up over QP per facet: NNLS {totals['ref_s'] / totals['fast_s']:.0f}x, "
          f"SLSQP {totals['generic_s'] / totals['fast_s']:.0f}x")


if __name__ == "__main__":
    main()
