"""Stable rest poses of a rigid object on a horizontal plane, with their probabilities.

Quasi-static and analytic (Dex-Net 2.0, docs/references.md#objects-and-stable-poses): each convex-hull facet gets the solid
angle it subtends at the centre of mass over 4 pi; a facet whose projected centre of mass falls
outside it topples to the neighbour across the nearest edge, and probabilities accumulate at the
facets that hold. trimesh.poses.compute_stable_poses implements this; with sigma = 0 and one
sample it is the deterministic analytic version used here.

A round object rests on many small hull facets whose orientations barely differ, so each keeps a
sliver of probability and falls below min_prob (the bundled lemon kept none). Rest poses whose
"down" directions in the object frame lie within merge_angle_deg of one another, chained, are one
pose: their probabilities are summed and the most probable facet's transform stands for them.
meshpy keeps every facet apart (merge_angle_deg 0).
"""

from __future__ import annotations

import numpy as np
import trimesh


def stable_poses(mesh: trimesh.Trimesh, min_prob: float = 0.01, merge_angle_deg: float = 0.0):
    """Rest poses of `mesh` on the plane z = 0.

    mesh : watertight trimesh.Trimesh in metres (its centre of mass is used).
    merge_angle_deg : rest poses whose down directions agree within this angle (single linkage)
    are merged, probabilities summed; 0 merges nothing.
    Returns transforms : (n, 4, 4) float, object frame -> table frame, the object resting on z = 0
    with its centre of mass above the origin; probs : (n,) float, sorted descending (`pose_order`),
    each >= min_prob (they sum to <= 1: poses below min_prob are dropped).
    """
    transforms, probs = trimesh.poses.compute_stable_poses(
        mesh, center_mass=mesh.center_mass, sigma=0.0, n_samples=1, threshold=0.0
    )
    transforms = np.asarray(transforms, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    order = pose_order(transforms, probs)
    transforms, probs = transforms[order], probs[order]
    if merge_angle_deg > 0 and len(probs) > 1:
        transforms, probs = _merge_similar(transforms, probs, merge_angle_deg)
    keep = probs >= min_prob
    return transforms[keep], probs[keep]


def _merge_similar(transforms: np.ndarray, probs: np.ndarray, angle_deg: float):
    """Merge poses (sorted by descending probability) whose object-frame down directions are
    chained within angle_deg; each group keeps its first (most probable) transform."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    # The table's -z axis in the object frame: the third row of R, negated.
    down = -transforms[:, 2, :3]
    chord = 2.0 * np.sin(0.5 * np.deg2rad(angle_deg))  # unit vectors within the angle
    pairs = cKDTree(down).query_pairs(chord, output_type="ndarray")
    n = len(probs)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, group = connected_components(graph, directed=False)
    totals = np.bincount(group, weights=probs)
    first = np.full(totals.shape, n)
    np.minimum.at(first, group, np.arange(n))
    merged = transforms[first]
    order = pose_order(merged, totals)
    return merged[order], totals[order]


# A symmetric object has rest poses of equal probability whose computed values differ in the
# last bits, differently on CPUs with other SIMD kernels: probabilities are compared to this
# many decimals, and ties are ordered by the pose's down direction, compared to DOWN_DECIMALS.
PROB_DECIMALS = 9
DOWN_DECIMALS = 6


def pose_order(transforms: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """(n,) index ordering poses by descending probability, equal probabilities (to
    PROB_DECIMALS) by their object-frame down direction, so the order is the same on any CPU.
    transforms : (n, 4, 4) object -> table; probs : (n,)."""
    down = np.round(-transforms[:, 2, :3], DOWN_DECIMALS) + 0.0  # + 0.0: -0.0 sorts as 0.0
    return np.lexsort((down[:, 2], down[:, 1], down[:, 0], -np.round(probs, PROB_DECIMALS)))
