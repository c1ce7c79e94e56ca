"""Antipodal parallel-jaw grasps on a mesh: sampled in the friction cone, pruned for coverage.

Dex-Net 2.0's sampler (docs/references.md#antipodal-grasp-sampling): a surface point, a jaw axis
drawn inside its friction cone, the second contact where the opposite jaw meets the surface;
kept when both contacts lie in their cones and the width fits the gripper, then thinned so no
two grasps are closer than the coverage distance. All candidates are cast in one batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.config import GraspsConfig, GripperConfig
from datagen.quality import tangent_basis
from datagen.raycast import MeshRaycaster, jaw_contacts


@dataclass
class Grasps:
    """n parallel-jaw grasps in the object frame (metres).

    centers : (n, 3) midpoint of the two contacts.
    axes : (n, 3) unit jaw axis, from contact 0 to contact 1.
    widths : (n,) distance between the contacts.
    contacts : (n, 2, 3) contact points; jaw 0 closes along +axis onto contact 0, jaw 1 along -axis.
    normals_in : (n, 2, 3) unit inward surface normals at the contacts.
    keys : (n,) int64 index of the candidate each grasp came from (`sample_antipodal`; 0..n-1
        when not given): the grasp's identity, from which its id and its random streams derive,
        so a grasp kept or dropped elsewhere does not rename it.
    """

    centers: np.ndarray
    axes: np.ndarray
    widths: np.ndarray
    contacts: np.ndarray
    normals_in: np.ndarray
    keys: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.keys is None:
            self.keys = np.arange(len(self.centers), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.centers)

    def subset(self, mask_or_index) -> "Grasps":
        """The grasps selected by a (n,) bool mask or an integer index array."""
        sel = np.asarray(mask_or_index)
        return Grasps(
            centers=self.centers[sel],
            axes=self.axes[sel],
            widths=self.widths[sel],
            contacts=self.contacts[sel],
            normals_in=self.normals_in[sel],
            keys=self.keys[sel],
        )

    @classmethod
    def empty(cls) -> "Grasps":
        return cls(
            centers=np.zeros((0, 3)),
            axes=np.zeros((0, 3)),
            widths=np.zeros(0),
            contacts=np.zeros((0, 2, 3)),
            normals_in=np.zeros((0, 2, 3)),
            keys=np.zeros(0, dtype=np.int64),
        )


def sample_surface(mesh, count: int, rng: np.random.Generator):
    """Area-weighted uniform points on the mesh surface.

    Returns points : (count, 3) metres and face_index : (count,) int, both drawn from rng only.
    """
    areas = mesh.area_faces
    cdf = np.cumsum(areas)
    face_index = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face_index = np.minimum(face_index, len(areas) - 1)
    uv = rng.random((count, 2))
    # Reflect the upper triangle of the unit square back so (u, v) is uniform on the triangle.
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    tri = mesh.triangles[face_index]
    points = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return points, face_index


def in_friction_cones(axes: np.ndarray, normals_in: np.ndarray, friction_coef: float) -> np.ndarray:
    """(n,) bool: both jaws' closing directions (+axis at contact 0, -axis at contact 1) lie
    within atan(friction_coef) of the inward normals. axes (n, 3) unit, normals_in (n, 2, 3) unit.
    """
    cos_cone = np.cos(np.arctan(friction_coef))
    dot0 = np.einsum("ij,ij->i", axes, normals_in[:, 0])
    dot1 = -np.einsum("ij,ij->i", axes, normals_in[:, 1])
    return (dot0 >= cos_cone) & (dot1 >= cos_cone)


def coverage_prune(
    centers: np.ndarray, axes: np.ndarray, config: GraspsConfig, limit: int
) -> np.ndarray:
    """Greedy coverage pruning in candidate order; returns the kept indices (k,), k <= limit.

    A candidate is kept only if for every grasp kept before it
    |c1 - c2| + coverage_angle_weight * (2/pi) * arccos|a1 . a2| >= coverage_dist.
    centers (n, 3) metres, axes (n, 3) unit.
    """
    kept: list[int] = []
    kept_centers = np.empty((limit, 3))
    kept_axes = np.empty((limit, 3))
    for i in range(len(centers)):
        if len(kept) == limit:
            break
        k = len(kept)
        if k:
            dist = np.linalg.norm(kept_centers[:k] - centers[i], axis=1)
            cos = np.minimum(np.abs(kept_axes[:k] @ axes[i]), 1.0)
            dist += config.coverage_angle_weight * (2.0 / np.pi) * np.arccos(cos)
            if np.any(dist < config.coverage_dist):
                continue
        kept_centers[k] = centers[i]
        kept_axes[k] = axes[i]
        kept.append(i)
    return np.asarray(kept, dtype=np.int64)


def sampling_approaches(axes: np.ndarray) -> np.ndarray:
    """(n, 3) unit approach directions of grasps with jaw axes (n, 3) at sampling time, before
    any table is known: Dex-Net's grasp frame at approach angle 0, the horizontal (object-frame
    x-y) direction (a_y, -a_x, 0) perpendicular to the jaw axis a, and (1, 0, 0) for a vertical
    axis. The gripper comes from -approach towards the grasp."""
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    approach = np.stack([axes[:, 1], -axes[:, 0], np.zeros(len(axes))], axis=1)
    norm = np.linalg.norm(approach, axis=1)
    vertical = norm == 0.0
    approach[vertical] = [1.0, 0.0, 0.0]
    norm[vertical] = 1.0
    return approach / norm[:, None]


def approach_blocked(caster: MeshRaycaster, centers: np.ndarray, axes: np.ndarray,
                     max_width: float, dist: float) -> np.ndarray:
    """(n,) bool: the open jaws of n grasps cannot come in along their sampling approach.

    centers (n, 3) metres, axes (n, 3) unit. Each open jaw sits at centre -+ max_width/2 along
    the axis; a grasp is blocked when either jaw starts inside the object or the line from the
    jaw `dist` metres back along -`sampling_approaches` meets its surface (Dex-Net's
    `check_approach`, which marches the same lines on its SDF).
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    n = len(centers)
    half = 0.5 * max_width
    jaws = np.concatenate([centers - half * axes, centers + half * axes])
    back = -np.tile(sampling_approaches(axes), (2, 1))
    t, _, hit = caster.cast(jaws, back)
    blocked = (hit & (t <= dist)) | caster.contains(jaws)
    return blocked[:n] | blocked[n:]


def sample_antipodal(
    mesh,
    gripper: GripperConfig,
    rng: np.random.Generator,
    config: GraspsConfig = GraspsConfig(),
    caster: MeshRaycaster | None = None,
) -> Grasps:
    """Antipodal grasps on a watertight mesh (metres), at most config.target_num_grasps of them.

    num_surface_samples points x num_cone_samples jaw axes v = n + r (cos t t1 + sin t t2),
    r = mu U(0, 1), t = U(0, 2 pi), n the inward normal. Each closing line through the point
    along v is cast once (both jaws, all candidates in one batch); a pair is kept when both
    contacts' closing directions lie within atan(mu) of their inward normals and the width is
    within [min_width, max_width], then pruned greedily for coverage. Deterministic given rng.
    With config.approach_check_dist > 0, a pair whose open jaws are blocked along their sampling
    approach (`approach_blocked`) is dropped before pruning, as Dex-Net's sampler drops it.

    Every candidate's variates sit at fixed places of rng's stream (each draw is one batch of a
    size the config fixes), so a decision that flips for one candidate on another CPU (a ray
    that grazes an edge, a cone test at its boundary) changes that candidate alone: the others
    keep their draws, and the kept grasps keep their candidate index as `keys`. Pruning runs in
    candidate order, which no float decides.
    """
    if caster is None:
        caster = MeshRaycaster.from_trimesh(mesh)
    mu = config.friction_coef
    max_width = gripper.max_width
    m = config.num_surface_samples * config.num_cone_samples
    if m == 0:
        return Grasps.empty()

    points, face_index = sample_surface(mesh, config.num_surface_samples, rng)
    normals = -mesh.face_normals[face_index]
    t1, t2 = tangent_basis(normals)
    points = np.repeat(points, config.num_cone_samples, axis=0)
    normals = np.repeat(normals, config.num_cone_samples, axis=0)
    t1 = np.repeat(t1, config.num_cone_samples, axis=0)
    t2 = np.repeat(t2, config.num_cone_samples, axis=0)
    r = mu * rng.random(m)
    theta = 2.0 * np.pi * rng.random(m)
    v = normals + r[:, None] * (np.cos(theta)[:, None] * t1 + np.sin(theta)[:, None] * t2)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    # Dex-Net flips v at random because its SDF normals have no reliable sign; face normals of a
    # watertight mesh do, so the random sign instead picks which jaw meets the sampled point,
    # which keeps the reported axis direction unbiased without wasting half the candidates.
    sign = np.where(rng.random(m) < 0.5, 1.0, -1.0)

    # Near jaw starts max_width/2 behind the point, far jaw max_width beyond it. A jaw closing
    # from the midpoint +- max_width/2 (the contact definition used for labelling) starts inside
    # these segments whenever both gaps t >= (max_width - width)/2, so it finds the same contacts.
    start_near = points - 0.5 * max_width * v
    start_far = points + max_width * v
    centers_cast = 0.5 * (start_near + start_far)
    axes = sign[:, None] * v
    contacts, normals_in, found = jaw_contacts(caster, centers_cast, axes, 1.5 * max_width,
                                               stop_at_center=False)

    widths = np.linalg.norm(contacts[:, 1] - contacts[:, 0], axis=1)
    start0 = centers_cast - 0.75 * max_width * axes
    start1 = centers_cast + 0.75 * max_width * axes
    gap0 = np.linalg.norm(contacts[:, 0] - start0, axis=1)
    gap1 = np.linalg.norm(contacts[:, 1] - start1, axis=1)
    slack = 0.5 * (max_width - widths)
    ok = (found & (widths >= gripper.min_width) & (widths <= max_width) & (gap0 >= slack)
          & (gap1 >= slack) & in_friction_cones(axes, normals_in, mu))
    grasp_centers = 0.5 * (contacts[:, 0] + contacts[:, 1])
    if config.approach_check_dist > 0:
        cand = np.flatnonzero(ok)
        ok[cand] = ~approach_blocked(caster, grasp_centers[cand], axes[cand], max_width,
                                     config.approach_check_dist)
    idx = np.flatnonzero(ok)
    kept = idx[coverage_prune(grasp_centers[idx], axes[idx], config, config.target_num_grasps)]
    return Grasps(
        centers=grasp_centers[kept],
        axes=axes[kept],
        widths=widths[kept],
        contacts=contacts[kept],
        normals_in=normals_in[kept],
        keys=kept.astype(np.int64),
    )
