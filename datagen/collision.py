"""Parallel-jaw gripper poses per stable pose, and their collisions with the object and the table.

The gripper is two box fingers and a palm box (GripperConfig: the YuMi by default, the Franka
Hand with `preset: panda`), or meshes a user gives (`gripper.mesh`). Per stable pose a grasp is
kept when its jaw axis lies near the table plane; it is collision-free when, for any approach
offset about the jaw axis, the open gripper swept along its approach clears the object
(python-fcl) and the table plane z = 0 with the object lifted by table_clearance
(docs/references.md#table-alignment-and-collisions). Boxes are swept exactly (a box moved along
one of its axes sweeps a longer box); meshes are placed every SWEEP_STEP of the approach, as
Dex-Net does.
"""

from __future__ import annotations

import numpy as np

from datagen.config import GraspsConfig, GripperConfig
from datagen.grasps import Grasps

SWEEP_STEP = 0.005  # metres between mesh-gripper placements along the approach (Dex-Net)


def approach_offsets(config: GraspsConfig) -> np.ndarray:
    """(k,) radians: the approach angles tried about the jaw axis, evenly in [-a, +a]."""
    a = np.deg2rad(config.approach_offset_deg)
    return np.linspace(-a, a, config.num_approach_offsets)


def gripper_rotations(axes: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Gripper orientations in the table frame for jaw axes given in the table frame.

    axes : (n, 3) unit jaw axes; offsets : (k,) radians about the jaw axis.
    Returns (n, k, 3, 3) rotations whose columns are x = jaw axis, y = z cross x, z = approach.
    The nominal approach (offset 0) is the part of -z perpendicular to the jaw axis, so the
    gripper comes down from above; a vertical jaw axis has no such part and gets an arbitrary
    horizontal approach (such grasps fail the alignment test anyway).
    """
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    down = np.array([0.0, 0.0, -1.0])
    nominal = down - (axes @ down)[:, None] * axes
    norm = np.linalg.norm(nominal, axis=1)
    vertical = norm < 1e-9
    if np.any(vertical):
        helper = np.where(np.abs(axes[vertical, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        nominal[vertical] = np.cross(axes[vertical], helper)
        norm[vertical] = np.linalg.norm(nominal[vertical], axis=1)
    nominal /= norm[:, None]
    side = np.cross(axes, nominal)
    cos, sin = np.cos(offsets)[None, :, None], np.sin(offsets)[None, :, None]
    # Rodrigues about the jaw axis; nominal is perpendicular to it, so no axial term remains.
    approach = cos * nominal[:, None] + sin * side[:, None]
    x = np.broadcast_to(axes[:, None], approach.shape)
    y = np.cross(approach, x)
    return np.stack([x, y, approach], axis=-1)


def swept_gripper_boxes(gripper: GripperConfig, approach_dist: float, tip_depth: float):
    """The open gripper swept along its approach, as boxes in the gripper frame (metres).

    The gripper frame has its origin at the grasp centre, x along the jaw axis, z along the
    approach; fingertips reach tip_depth past the centre. Translating a box along one of its own
    axes sweeps a longer box, so the path from approach_dist back to the grasp pose is exact.
    Returns centres (3, 3) and half extents (3, 3): finger at -x, finger at +x, palm.
    """
    finger_x = 0.5 * gripper.max_width + 0.5 * gripper.finger_thickness
    finger_len = gripper.finger_length + approach_dist
    finger_z = tip_depth - 0.5 * finger_len
    palm_front = tip_depth - gripper.finger_length
    palm_len = gripper.palm_thickness + approach_dist
    palm_z = palm_front - 0.5 * palm_len
    centres = np.array([[-finger_x, 0.0, finger_z], [finger_x, 0.0, finger_z], [0.0, 0.0, palm_z]])
    half = 0.5 * np.array(
        [
            [gripper.finger_thickness, gripper.finger_breadth, finger_len],
            [gripper.finger_thickness, gripper.finger_breadth, finger_len],
            [gripper.palm_width, gripper.palm_breadth, palm_len],
        ]
    )
    return centres, half


def load_gripper_meshes(gripper: GripperConfig) -> list:
    """The user's gripper meshes (fingers, palm) as trimesh.Trimesh in the grasp frame, metres;
    [] for the box model. ConfigError names a file trimesh cannot read."""
    if not gripper.mesh.fingers:
        return []
    import trimesh

    from datagen.config import refused

    parts = []
    for name in ("fingers", "palm"):
        path = getattr(gripper.mesh, name)
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:  # trimesh raises many types for unreadable files
            raise refused([(f"gripper.mesh.{name}", path)], f"trimesh cannot read it "
                          f"({type(exc).__name__}); give an OBJ, STL or PLY file") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise refused([(f"gripper.mesh.{name}", path)],
                          "holds no triangles; give a mesh file")
        parts.append(mesh)
    return parts


def gripper_mesh(gripper: GripperConfig, tip_depth: float | None = None):
    """The open gripper at the grasp pose (not swept) as one trimesh.Trimesh in the grasp frame:
    the user's meshes, or the three boxes. For drawing and for tests."""
    import trimesh

    parts = load_gripper_meshes(gripper)
    if not parts:
        tip = gripper.tip_depth if tip_depth is None else tip_depth
        centres, half = swept_gripper_boxes(gripper, 0.0, tip)
        for centre, h in zip(centres, half):
            part = trimesh.creation.box(2.0 * h)
            part.apply_translation(centre)
            parts.append(part)
    return trimesh.util.concatenate(parts)


class CollisionChecker:
    """Gripper-versus-object-and-table checks for one mesh, reused across its stable poses.

    mesh : trimesh.Trimesh in metres (object frame). tip_depth : metres the fingertips reach past
    the grasp centre along the approach; default gripper.tip_depth.
    """

    def __init__(
        self,
        mesh,
        gripper: GripperConfig,
        config: GraspsConfig = GraspsConfig(),
        tip_depth: float | None = None,
    ):
        import fcl

        self._fcl = fcl
        self.gripper = gripper
        self.config = config
        self.tip_depth = gripper.tip_depth if tip_depth is None else tip_depth
        self.offsets = approach_offsets(config)
        self._mesh_obj = fcl.CollisionObject(_bvh(fcl, mesh), fcl.Transform())
        self._request = fcl.CollisionRequest()
        parts = load_gripper_meshes(gripper)
        if parts:
            # Mesh gripper: placed every SWEEP_STEP back along the approach.
            self._part_objs = [fcl.CollisionObject(_bvh(fcl, p), fcl.Transform()) for p in parts]
            self._part_centres = np.zeros((len(parts), 3))
            self._sweep = np.append(np.arange(0.0, config.approach_dist, SWEEP_STEP),
                                    config.approach_dist)
            self._vertices = np.concatenate([np.asarray(p.vertices, dtype=np.float64)
                                             for p in parts])
        else:
            # Box gripper: each box already swept over the whole approach, placed once.
            self.box_centres, self.box_half = swept_gripper_boxes(
                gripper, config.approach_dist, self.tip_depth
            )
            self._part_objs = [
                fcl.CollisionObject(fcl.Box(*(2.0 * h)), fcl.Transform()) for h in self.box_half
            ]
            self._part_centres = self.box_centres
            self._sweep = np.zeros(1)
            self._vertices = None

    def aligned(self, axes_table: np.ndarray) -> np.ndarray:
        """(n,) bool: table-frame jaw axes (n, 3) within table_alignment_deg of the table plane."""
        return np.abs(axes_table[:, 2]) <= np.sin(np.deg2rad(self.config.table_alignment_deg))

    def _hits_object(self, rotation: np.ndarray, translation: np.ndarray) -> bool:
        """Whether any gripper part at any sweep step from gripper pose (rotation (3, 3),
        translation (3,)) in the object frame touches the mesh."""
        fcl = self._fcl
        for back in self._sweep:
            origin = translation - back * rotation[:, 2]
            for obj, centre in zip(self._part_objs, self._part_centres):
                obj.setTransform(fcl.Transform(rotation, origin + rotation @ centre))
                if fcl.collide(obj, self._mesh_obj, self._request, fcl.CollisionResult()):
                    return True
        return False

    def _clears_table(self, rot_table: np.ndarray, centres_table: np.ndarray) -> np.ndarray:
        """(m, k) bool: the gripper at table-frame poses (m, k, 3, 3), centres (m, 3) stays above
        z = 0 over its whole approach."""
        rows_z = rot_table[..., 2, :]  # (m, k, 3): the table z of each gripper-frame axis
        if self._vertices is None:
            # Lowest point of each swept box: its centre's height minus its half extents
            # projected on z.
            box_z = centres_table[:, None, None, 2] + np.einsum("mkj,bj->mkb", rows_z,
                                                                self.box_centres)
            reach = np.einsum("mkj,bj->mkb", np.abs(rows_z), self.box_half)
            return np.all(box_z - reach >= 0.0, axis=2)
        # Mesh: the lowest vertex at the grasp pose and at the end of the approach (height
        # changes linearly along the approach, so one of the two ends is the lowest).
        lowest = centres_table[:, None, 2] + np.einsum("mkj,vj->mkv", rows_z,
                                                       self._vertices).min(axis=2)
        climb = -self.config.approach_dist * rot_table[..., 2, 2]
        return (lowest >= 0.0) & (lowest + climb >= 0.0)

    def check_pose(self, grasps: Grasps, T_obj_table: np.ndarray):
        """Alignment and collision of every grasp with the object resting in one stable pose.

        grasps : n grasps in the object frame. T_obj_table : (4, 4) object-to-table transform of
        the resting pose (table plane z = 0, normal +z); the object is lifted by table_clearance.
        Returns aligned (n,) bool and collision_free (n,) bool (False wherever not aligned).
        """
        n = len(grasps)
        R = np.asarray(T_obj_table, dtype=np.float64)[:3, :3]
        lift = [0.0, 0.0, self.config.table_clearance]
        t = np.asarray(T_obj_table, dtype=np.float64)[:3, 3] + lift
        axes_table = grasps.axes @ R.T
        aligned = self.aligned(axes_table)
        free = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(aligned)
        if len(idx) == 0:
            return aligned, free
        rot_table = gripper_rotations(axes_table[idx], self.offsets)  # (m, k, 3, 3)
        centres_table = grasps.centers[idx] @ R.T + t  # (m, 3)
        clears_table = self._clears_table(rot_table, centres_table)  # (m, k)
        # Gripper poses in the object frame, where the mesh BVH stays fixed.
        rot_obj = np.einsum("ji,mkjl->mkil", R, rot_table)
        centres_obj = grasps.centers[idx]
        for row, i in enumerate(idx):
            for k in np.flatnonzero(clears_table[row]):
                if not self._hits_object(rot_obj[row, k], centres_obj[row]):
                    free[i] = True
                    break
        return aligned, free

    def check_executed(self, centers: np.ndarray, rotations: np.ndarray,
                       T_obj_table: np.ndarray) -> np.ndarray:
        """Collision of grasps executed exactly as given: each gripper at its own orientation,
        swept back along its own approach, with no alignment test and no approach offsets (an
        image grasp, which the planner executes along the optical axis).

        centers : (n, 3) grasp centres and rotations : (n, 3, 3) gripper orientations (columns
        x = jaw axis, y = z cross x, z = approach), both in the object frame; T_obj_table :
        (4, 4) object-to-table transform, the object lifted by table_clearance as in
        `check_pose`. Returns collision_free (n,) bool: clears the table and the object.
        """
        clears_table, hits_object = self.executed_collisions(centers, rotations, T_obj_table)
        return clears_table & ~hits_object

    def executed_collisions(self, centers: np.ndarray, rotations: np.ndarray,
                            T_obj_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What `check_executed` meets, part by part: clears_table (n,) bool
        (`executed_clears_table`), and hits_object (n,) bool, tested only for the grasps that
        clear the table (False for the others)."""
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        clears_table = self.executed_clears_table(centers, rotations, T_obj_table)
        hits_object = np.zeros(len(centers), dtype=bool)
        for i in np.flatnonzero(clears_table):
            hits_object[i] = self._hits_object(rotations[i], centers[i])
        return clears_table, hits_object

    def executed_clears_table(self, centers: np.ndarray, rotations: np.ndarray,
                              T_obj_table: np.ndarray) -> np.ndarray:
        """(n,) bool: the gripper of each executed grasp (as `check_executed`) stays above the
        table over its whole approach; the cheap, vectorised half of the check."""
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        R = np.asarray(T_obj_table, dtype=np.float64)[:3, :3]
        t = np.asarray(T_obj_table, dtype=np.float64)[:3, 3] + [0.0, 0.0, self.config.table_clearance]
        rot_table = np.einsum("ij,njk->nik", R, rotations)[:, None]  # (n, 1, 3, 3)
        return self._clears_table(rot_table, centers @ R.T + t)[:, 0]


def _bvh(fcl, mesh):
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)
    )
    model.endModel()
    return model
