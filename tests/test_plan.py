"""The planner on rendered scenes: sampler, crops, policies, 3-D poses, inputs and inpainting."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.ndimage import gaussian_filter

from datagen.collision import CollisionChecker
from datagen.config import GraspsConfig, GripperConfig, QualityConfig, RenderConfig, SamplerConfig
from datagen.crops import crop_grasps, project
from datagen.grasps import Grasps, sample_antipodal
from datagen.ingest import prepare_mesh
from datagen.poses import stable_poses
from datagen.quality import robust_quality
from datagen.raycast import MeshRaycaster, jaw_contacts
from datagen.render import render_depth, sample_cameras
from plan.config import PlanConfig
from plan.grasps import ImageGrasps, camera_grasps, clear_of_surface, lift_grasps, sample_image_grasps
from plan.images import InputError, inpaint, read_depth, read_intrinsics, read_segmask, write_intrinsics
from plan.model import planning_crops
from plan.policy import fit_gmm, plan_grasp

REPO = Path(__file__).resolve().parents[1]
GRIPPER = GripperConfig()
BOX = (0.08, 0.03, 0.025)  # metres: long side along x, short side (3 cm) along y, height

# Dex-Net 2.0's cameras (tilt U[0.1, 5] deg, configs/dexnet2.yaml), which these scenes were made with
CAMERAS = RenderConfig(polar_min_deg=0.1, polar_max_deg=5.0)

@pytest.fixture(scope="module")
def box_scene():
    """A box resting on the table at the origin, seen from a datagen camera."""
    mesh = trimesh.creation.box(extents=BOX)
    T = np.eye(4)
    T[2, 3] = BOX[2] / 2
    caster = MeshRaycaster.from_trimesh(mesh)
    cams, intrs, _ = sample_cameras(np.random.default_rng(4), 1, CAMERAS)
    depth = render_depth(caster, T, cams[0], intrs[0], 600, 600, bounds=mesh.bounds)
    return mesh, T, caster, cams[0], intrs[0], depth


def _to_table(grasps, cam, intr):
    centers, axes = camera_grasps(grasps, intr)
    return centers @ cam[:3, :3].T + cam[:3, 3], axes @ cam[:3, :3].T


def test_box_grasp_spans_short_side_near_middle_and_round_trips(box_scene):
    mesh, T, caster, cam, intr, depth = box_scene
    checker = CollisionChecker(mesh, GRIPPER, GraspsConfig())
    quality = QualityConfig(sampling="fixed", num_samples=10)

    def analytic(grasps):  # robust quality of collision-free grasps: an exact scorer
        centers, axes = _to_table(grasps, cam, intr)
        centers_obj = centers - T[:3, 3]  # the box frame is the table frame shifted up
        contacts, normals, _ = jaw_contacts(caster, centers_obj, axes, GRIPPER.max_width)
        g = Grasps(centers_obj, axes, np.zeros(len(grasps)), contacts, normals)
        _, free = checker.check_pose(g, T)
        robust, _ = robust_quality(caster, centers_obj, axes, np.zeros(3), quality,
                                   GRIPPER.max_width, GRIPPER.finger_radius,
                                   np.random.default_rng(0))
        return np.where(free, robust, 0.0)

    plan = plan_grasp(depth, intr, analytic, PlanConfig(free_space=False), GRIPPER.max_width,
                      np.random.default_rng(0), policy="cem")
    assert plan.evaluations == plan.candidates + 3 * 50  # seeds, then 3 draws of 50
    centre, axis = _to_table(plan.grasps(), cam, intr)
    # across the 3 cm side (the 8 cm side does not fit the 5 cm opening), near the middle
    assert abs(axis[0, 1]) > np.cos(np.radians(10))
    assert np.hypot(centre[0, 0], centre[0, 1]) < 0.015
    assert 0.0 < centre[0, 2] < BOX[2]
    contacts, _, found = jaw_contacts(caster, centre - T[:3, 3], axis, GRIPPER.max_width)
    assert found[0]
    assert np.allclose(np.abs(contacts[0, :, 1]), BOX[1] / 2, atol=1e-6)
    # the 3-D pose projects back to the planned pixel, depth and angle...
    rows, cols, z = project(centre, cam, intr)
    assert np.allclose([rows[0], cols[0], z[0]], [*plan.center, plan.depth], atol=1e-6)
    _, _, hand = crop_grasps(depth, intr, cam, centre, axis, GRIPPER.max_width)
    assert np.isclose(np.mod(hand[0, 3] - plan.angle + np.pi / 2, np.pi), np.pi / 2, atol=1e-5)
    # ...its camera pose is the gripper frame (x jaw axis, z optical axis) at the centre...
    centers_cam, axes_cam = camera_grasps(plan.grasps(), intr)
    assert np.allclose(plan.pose[:3, 3], centers_cam[0]) and np.allclose(plan.pose[:3, 0], axes_cam[0])
    assert np.allclose(plan.pose[:3, :3] @ plan.pose[:3, :3].T, np.eye(3))
    # ...and datagen labels it a robust, collision-free grasp
    assert analytic(plan.grasps())[0] > QualityConfig().label_threshold


def test_planner_crop_equals_datagen_crop():
    """A datagen grasp, given by its row's hand_pose (float32 as stored in a shard), cut by the
    planner's path, gives the crop datagen's build cuts for that row."""
    obj = prepare_mesh(REPO / "meshes" / "jenga.obj")
    transforms, _ = stable_poses(obj.mesh)
    caster = MeshRaycaster.from_trimesh(obj.mesh)
    grasps = sample_antipodal(obj.mesh, GRIPPER, np.random.default_rng(0),
                              GraspsConfig(target_num_grasps=20), caster)
    T = transforms[0]
    cams, intrs, offsets = sample_cameras(np.random.default_rng(1), 1, CAMERAS)
    cam = cams[0].copy()
    cam[:2, 3] -= offsets[0]
    depth = render_depth(caster, T, cam, intrs[0], 600, 600, bounds=obj.mesh.bounds)
    centers = grasps.centers @ T[:3, :3].T + T[:3, 3]
    axes = grasps.axes @ T[:3, :3].T
    images, z, hand = crop_grasps(depth, intrs[0], cam, centers, axes, GRIPPER.max_width, 96, 32)
    hand = hand.astype(np.float32)  # as stored in a shard
    planned = ImageGrasps.make(hand[:, :2], hand[:, 3], hand[:, 2])
    ours, our_z = planning_crops(depth, intrs[0].astype(np.float32), planned, GRIPPER.max_width, 96, 32)
    assert np.allclose(our_z, z, atol=1e-6)
    err = np.abs(ours - images)
    # float32 pixel positions move samples by ~1e-4 px: equal but at the sharpest depth edges
    assert np.median(err) < 1e-6 and np.mean(err < 1e-4) > 0.995


def test_every_candidate_is_antipodal_on_depth_edges():
    obj = prepare_mesh(REPO / "meshes" / "duck.obj")
    transforms, _ = stable_poses(obj.mesh)
    caster = MeshRaycaster.from_trimesh(obj.mesh)
    cams, intrs, _ = sample_cameras(np.random.default_rng(2), 1, CAMERAS)
    intr = intrs[0]
    depth = render_depth(caster, transforms[0], cams[0], intr, 600, 600, bounds=obj.mesh.bounds)
    config = PlanConfig().sampler
    grasps, contacts = sample_image_grasps(depth, intr, 100, config, GRIPPER.max_width,
                                           np.random.default_rng(0))
    assert len(grasps) >= 10
    rate = config.downsample_rate
    smooth = gaussian_filter(depth.astype(np.float64), config.depth_grad_gaussian_sigma)
    g_small = np.hypot(*np.gradient(smooth[::rate, ::rate]))
    normal = np.stack(np.gradient(smooth), -1)
    cone = np.cos(np.arctan(config.friction_coef))
    for k in range(len(grasps)):
        p1, p2 = contacts[k].astype(int)
        for p in (p1, p2):  # an edge pixel of the shrunk image
            assert p[0] % rate == 0 and p[1] % rate == 0
            assert g_small[p[0] // rate, p[1] // rate] > config.depth_grad_thresh
        line = (p1 - p2) / np.linalg.norm(p1 - p2)
        n1 = normal[p1[0], p1[1]] / np.linalg.norm(normal[p1[0], p1[1]])
        n2 = normal[p2[0], p2[1]] / np.linalg.norm(normal[p2[0], p2[1]])
        assert n1 @ line > cone and n2 @ -line > cone  # both in the friction cone
        assert np.allclose(grasps.centers[k], (p1 + p2) / 2)
        assert np.isclose(np.abs(np.cos(grasps.angles[k] - np.arctan2(*(p2 - p1)))), 1.0)
        surface = depth[int(round(grasps.centers[k, 0])) - 1:int(round(grasps.centers[k, 0])) + 2,
                        int(round(grasps.centers[k, 1])) - 1:int(round(grasps.centers[k, 1])) + 2].min()
        assert (surface + config.min_depth_offset - 1e-9 <= grasps.depths[k]
                <= surface + config.max_depth_offset + 1e-9)
    # no two candidates closer than min_grasp_dist
    d = np.linalg.norm(grasps.centers[:, None] - grasps.centers[None], axis=2)
    a = np.stack([np.cos(grasps.angles), np.sin(grasps.angles)], 1)
    d += config.angle_dist_weight * 2 / np.pi * np.arccos(np.minimum(np.abs(a @ a.T), 1))
    assert np.all(d[np.triu_indices(len(grasps), 1)] > config.min_grasp_dist)
    # a mask elsewhere leaves nothing to sample
    mask = np.zeros(depth.shape, bool)
    mask[:50, :50] = True
    none, _ = sample_image_grasps(depth, intr, 100, config, GRIPPER.max_width,
                                  np.random.default_rng(0), mask)
    assert len(none) == 0


def test_gmm_recovers_two_clusters():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(-3, 0.5, (200, 2)), rng.normal(4, 1.0, (100, 2))])
    weights, means, covs = fit_gmm(x, 2, 1e-6, np.random.default_rng(1))
    order = np.argsort(means[:, 0])
    assert np.allclose(weights[order], [2 / 3, 1 / 3], atol=0.02)
    assert np.allclose(means[order], [[-3, -3], [4, 4]], atol=0.2)
    assert np.allclose(np.sqrt(np.diagonal(covs[order], axis1=1, axis2=2)), [[0.5] * 2, [1.0] * 2],
                       atol=0.15)


def test_intr_file_reading(tmp_path):
    # the layout of gqcnn's test images' primesense.intr
    path = tmp_path / "primesense.intr"
    path.write_text(json.dumps({"_fx": 525.0, "_fy": 525.0, "_cx": 319.5, "_cy": 239.5,
                                "_skew": 0.0, "_height": 480, "_width": 640, "_frame": "primesense"}))
    assert read_intrinsics(path, None, (480, 640)).tolist() == [525.0, 525.0, 319.5, 239.5]
    write_intrinsics(tmp_path / "b.intr", np.array([600.0, 610.0, 300.0, 200.0]), (400, 600))
    assert read_intrinsics(tmp_path / "b.intr", None, (400, 600)).tolist() == [600, 610, 300, 200]
    assert read_intrinsics(None, (1.0, 2.0, 3.0, 4.0), (5, 5)).tolist() == [1, 2, 3, 4]
    with pytest.raises(InputError, match="480x640 images but the depth image is 600x600"):
        read_intrinsics(path, None, (600, 600))
    (tmp_path / "bad.intr").write_text(json.dumps({"fx": 525}))
    with pytest.raises(InputError, match="needs numeric keys _fx, _fy, _cx, _cy"):
        read_intrinsics(tmp_path / "bad.intr", None, (480, 640))
    with pytest.raises(InputError, match="no camera intrinsics"):
        read_intrinsics(None, None, (480, 640))
    with pytest.raises(InputError, match="must be given together"):
        read_intrinsics(None, (525.0, None, 3.0, 4.0), (480, 640))


def test_inpainting_fills_holes():
    rows, cols = np.mgrid[0:120, 0:160]
    truth = (0.7 + 0.0002 * rows + 0.0001 * cols).astype(np.float32)
    depth = truth.copy()
    depth[30:40, 50:70] = 0.0
    depth[80:84, 10:14] = np.nan
    depth[np.random.default_rng(0).random(depth.shape) < 0.02] = 0.0  # speckle
    filled = inpaint(depth)
    assert np.all(np.isfinite(filled)) and np.all(filled > 0)
    holes = ~(depth > 0)
    assert np.abs(filled - truth)[holes].max() < 0.003
    assert np.array_equal(filled[~holes], truth[~holes])  # readings are kept as they were


def test_depth_and_mask_inputs(tmp_path):
    import cv2

    depth = np.full((60, 80, 1), 0.7, np.float32)
    np.save(tmp_path / "d.npy", depth)
    assert read_depth(tmp_path / "d.npy").shape == (60, 80)
    cv2.imwrite(str(tmp_path / "d.png"), np.full((60, 80), 700, np.uint16))
    assert np.allclose(read_depth(tmp_path / "d.png"), 0.7)
    cases = {
        "rgb.npy": (np.zeros((60, 80, 3)), "give one depth image of shape"),
        "mm.npy": (np.full((60, 80), 700.0), "looks like millimetres"),
        "empty.npy": (np.zeros((60, 80)), "holds no valid depth"),
    }
    for name, (array, message) in cases.items():
        np.save(tmp_path / name, array)
        with pytest.raises(InputError, match=message):
            read_depth(tmp_path / name)
    cv2.imwrite(str(tmp_path / "eight.png"), np.zeros((60, 80), np.uint8))
    with pytest.raises(InputError, match="single-channel 16-bit in millimetres"):
        read_depth(tmp_path / "eight.png")
    with pytest.raises(InputError, match="no such file"):
        read_depth(tmp_path / "missing.npy")
    mask = np.zeros((60, 80), np.uint8)
    mask[10:20, 10:20] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    assert read_segmask(tmp_path / "m.png", (60, 80)).sum() == 100
    with pytest.raises(InputError, match="give a mask of the same size"):
        read_segmask(tmp_path / "m.png", (61, 80))
    cv2.imwrite(str(tmp_path / "zero.png"), np.zeros((60, 80), np.uint8))
    with pytest.raises(InputError, match="every pixel is 0"):
        read_segmask(tmp_path / "zero.png", (60, 80))


def _box_mask(depth):
    return depth < np.median(depth) - 0.005


def _cem_on_box(box_scene, **cem):
    """cem on the box scene with its mask, scored by a function that prefers grasps ever further
    right (larger column), which pulls the mixture off the object; returns the choice and every
    grasp scored after the seeds."""
    from plan.policy import Candidates, cem_policy

    _, _, _, _, intr, depth = box_scene
    mask = _box_mask(depth)
    config = PlanConfig()
    for key, value in cem.items():
        setattr(config.cem, key, value)
    candidates, _ = sample_image_grasps(depth, intr, 100, config.sampler, GRIPPER.max_width,
                                        np.random.default_rng(0), mask)
    scored = []

    def score(grasps):
        scored.append(grasps)
        return 1.0 / (1.0 + np.exp(-(grasps.centers[:, 1] - 300.0) / 5.0))

    choice = cem_policy(Candidates(candidates, intr, depth.shape, GRIPPER.max_width, mask),
                        score, config, np.random.default_rng(1))
    return choice, ImageGrasps.concat(scored[1:]), scored, mask


def test_cem_rejects_mixture_draws_off_the_segmask(box_scene):
    from plan.policy import on_segmask

    _, drawn, _, mask = _cem_on_box(box_scene, segmask_tries=0)
    assert not on_segmask(drawn, mask).all()  # the score pulls draws off the box
    for final_choice in ("last", "elite"):
        choice, drawn, _, mask = _cem_on_box(box_scene, segmask_tries=100,
                                             final_choice=final_choice)
        assert len(drawn) > 0 and on_segmask(drawn, mask).all()
        assert on_segmask(choice.grasp, mask).all()


def test_on_segmask_rounds_centres_and_treats_outside_as_off():
    from plan.policy import on_segmask

    mask = np.zeros((10, 10), dtype=bool)
    mask[4:6, 4:6] = True
    grasps = ImageGrasps.make([[4.4, 5.4], [3.6, 4.0], [3.4, 4.0], [-1, 5], [5, 12]], np.zeros(5),
                              np.ones(5))
    assert on_segmask(grasps, mask).tolist() == [True, True, False, False, False]


def test_cem_final_choice_last_or_elite(box_scene):
    choice, _, scored, _ = _cem_on_box(box_scene, final_choice="last")
    last = scored[-1]
    q_last = 1.0 / (1.0 + np.exp(-(last.centers[:, 1] - 300.0) / 5.0))
    assert choice.quality == q_last.max()
    choice, _, scored, _ = _cem_on_box(box_scene, final_choice="elite")
    everything = ImageGrasps.concat(scored)
    q_all = 1.0 / (1.0 + np.exp(-(everything.centers[:, 1] - 300.0) / 5.0))
    assert choice.quality == q_all.max()
    assert choice.evaluations == len(everything)


def test_opening_depth_is_the_objects_with_width_depth_object():
    from plan.config import SamplerConfig
    from plan.grasps import opening_depth

    depth = np.full((60, 60), 0.70)
    depth[20:30, 20:30] = 0.65  # the object
    depth[40:50, 40:50] = 0.50  # clutter, nearer than the object
    mask = depth == 0.65
    assert opening_depth(depth, SamplerConfig(width_depth="image"), mask) == 0.50
    assert opening_depth(depth, SamplerConfig(width_depth="object"), mask) == 0.65 + 0.005
    assert opening_depth(depth, SamplerConfig(width_depth="object"), None) == 0.50


def _table_and_block(top=0.67, table=0.70, half_x=0.015, half_y=0.03, size=241, f=525.0):
    """A depth image (size, size) of a table plane facing the camera at `table` metres and a
    block centred on the optical axis whose top, at `top` metres, spans |x| <= half_x and
    |y| <= half_y (camera frame, metres); the block's walls are out of sight."""
    c = (size - 1) / 2
    rows, cols = np.mgrid[0:size, 0:size]
    on_top = (np.abs((cols - c) / f * top) <= half_x) & (np.abs((rows - c) / f * top) <= half_y)
    return np.where(on_top, top, table), np.array([f, f, c, c])


def test_free_space_check_knows_the_block_and_the_table():
    depth, intr = _table_and_block()
    c = float(intr[2])
    grasps = ImageGrasps.make(
        [[c, c], [c, c], [c, c], [c, c - 80], [c, c - 80]],
        # across the 3 cm side, 1 cm and 2.5 cm below the top; along the 6 cm side; on the bare
        # table 100 mm off the block, tips 8 mm above it and 7 mm into it
        [0.0, 0.0, np.pi / 2, 0.0, 0.0],
        [0.68, 0.695, 0.68, 0.68, 0.695])
    # YuMi: fingers 25 to 37.5 mm from the centre, tips 12 mm past it; the palm 60 mm above them
    np.testing.assert_array_equal(clear_of_surface(depth, intr, grasps, GRIPPER),
                                  [True, False, False, True, False])
    # the dataset's table clearance lets the tips touch the table by that much
    np.testing.assert_array_equal(
        clear_of_surface(depth, intr, grasps.subset([1, 4]), GRIPPER, clearance=0.005),
        [False, False])
    np.testing.assert_array_equal(
        clear_of_surface(depth, intr, grasps.subset([1, 4]), GRIPPER, clearance=0.008),
        [True, True])
    # the palm's face is 60 mm above the grasp centre: it meets a tall block's top when the
    # grasp is 70 mm below it, not when 50 mm
    tall, _ = _table_and_block(top=0.60, table=0.70, half_x=0.015, half_y=0.015)
    deep = ImageGrasps.make([[c, c], [c, c]], [0.0, 0.0], [0.65, 0.67])
    np.testing.assert_array_equal(clear_of_surface(tall, intr, deep, GRIPPER), [True, False])


def test_free_space_check_agrees_with_the_collision_checker(box_scene):
    mesh, T, caster, cam, intr, depth = box_scene
    grasps, _ = sample_image_grasps(depth, intr, 300, SamplerConfig(max_depth_offset=0.04),
                                    GRIPPER.max_width, np.random.default_rng(0))
    image = clear_of_surface(depth, intr, grasps, GRIPPER, GraspsConfig().table_clearance)
    centers, _, rotations = lift_grasps(grasps, intr, cam, T)
    executed = CollisionChecker(mesh, GRIPPER, GraspsConfig()).check_executed(centers, rotations, T)
    assert len(grasps) > 50 and 0 < executed.sum() < len(grasps)
    # what the image rejects meets the box or the table (the box hides nothing but its own
    # underside); a few it passes still collide where only a pixel of an edge showed the box
    assert (~image & executed).sum() <= 0.02 * len(grasps)
    assert (image == executed).mean() >= 0.9


def test_free_space_planning_never_scores_a_grasp_that_meets_the_block():
    depth, intr = _table_and_block()
    scored = []

    def network(grasps):  # prefers the deepest grasp, as a careless network might
        scored.append(grasps)
        return grasps.depths - grasps.depths.min()

    config = PlanConfig(free_space=True, sampler=SamplerConfig(max_depth_offset=0.04,
                                                               min_dist_from_boundary=20))
    plan = plan_grasp(depth, intr, network, config, GRIPPER.max_width, np.random.default_rng(0),
                      policy="rank", gripper=GRIPPER, clearance=0.0)
    seen = ImageGrasps.concat(scored)
    assert clear_of_surface(depth, intr, seen, GRIPPER).all()
    assert plan.evaluations == len(seen) < plan.candidates
    assert clear_of_surface(depth, intr, plan.grasps(), GRIPPER)[0]
    with pytest.raises(ValueError, match="gripper"):
        plan_grasp(depth, intr, network, config, GRIPPER.max_width, np.random.default_rng(0))


def test_a_crop_turned_by_180_degrees_is_the_same_grasp_with_its_jaws_swapped(box_scene):
    """symmetric_views' second view is physically the same grasp: the crop of the grasp at angle
    + pi (its jaws exchanged) equals the crop turned by 180 degrees."""
    from plan.model import symmetric_views

    _, _, _, _, intr, depth = box_scene
    rng = np.random.default_rng(3)
    grasps = ImageGrasps.make(rng.uniform(250, 350, (12, 2)), rng.uniform(-np.pi, np.pi, 12),
                              np.full(12, float(depth[300, 300]) + 0.01))
    swapped = ImageGrasps.make(grasps.centers, grasps.angles + np.pi, grasps.depths)
    images, z = planning_crops(depth, intr, grasps, GRIPPER.max_width, 96, 32)
    turned, z_turned = planning_crops(depth, intr, swapped, GRIPPER.max_width, 96, 32)
    views = symmetric_views(images, 4)
    assert views.shape == (48, 32, 32) and np.array_equal(views[:12], images)
    assert np.allclose(z_turned, z)
    err = np.abs(views[12:24] - turned)
    assert np.median(err) < 1e-6 and np.mean(err < 1e-4) > 0.99  # interpolation at the edges
    assert np.array_equal(views[24:36], images[:, ::-1, :])  # the mirror images
    assert np.array_equal(views[36:], images[:, :, ::-1])
    with pytest.raises(ValueError, match="views 3"):
        symmetric_views(images, 3)
