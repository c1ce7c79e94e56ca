"""Stable rest poses of a rigid object on a horizontal plane, with their probabilities.

Quasi-static and analytic (Dex-Net 2.0, REFERENCE.md): each convex-hull facet gets the solid
angle it subtends at the centre of mass over 4 pi; a facet whose projected centre of mass falls
outside it topples to the neighbour across the nearest edge, and probabilities accumulate at the
facets that hold. trimesh.poses.compute_stable_poses implements this; with sigma = 0 and one
sample it is the deterministic analytic version used here.
"""

from __future__ import annotations

import numpy as np
import trimesh


def stable_poses(mesh: trimesh.Trimesh, min_prob: float = 0.01):
    """Rest poses of `mesh` on the plane z = 0.

    mesh : watertight trimesh.Trimesh in metres (its centre of mass is used).
    Returns transforms : (n, 4, 4) float, object frame -> table frame, the object resting on z = 0
    with its centre of mass above the origin; probs : (n,) float, sorted descending, each >= min_prob
    (they sum to <= 1: poses below min_prob are dropped).
    """
    transforms, probs = trimesh.poses.compute_stable_poses(
        mesh, center_mass=mesh.center_mass, sigma=0.0, n_samples=1, threshold=0.0
    )
    transforms = np.asarray(transforms, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    order = np.argsort(-probs, kind="stable")
    transforms, probs = transforms[order], probs[order]
    keep = probs >= min_prob
    return transforms[keep], probs[keep]
