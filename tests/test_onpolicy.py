"""On-policy builds: image grasps from the planner's own sampler, lifted to 3-D and labelled."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from build_helpers import kill_after_first_shard, shard_contents
from datagen.build import build_dataset
from datagen.collision import CollisionChecker
from datagen.config import (BuildConfig, GraspsConfig, GripperConfig, RenderConfig, SamplerConfig,
                            from_dict)
from datagen.crops import crop_grasps
from datagen.grasps import Grasps
from datagen.image_grasps import lift_grasps, sample_image_grasps
from datagen.ingest import prepare_mesh
from datagen.onpolicy import image_grasp_count, image_grasp_ids
from datagen.pipeline import object_datapoints
from datagen.poses import stable_poses
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, sample_cameras
from datagen.schema import FIELDS
from datagen.seeding import derive_id
from datagen.shards import read_manifest

REPO = Path(__file__).resolve().parents[1]
SMALL = {"render": {"images_per_pose": 2}, "grasps": {"target_num_grasps": 25}}
ON = {**SMALL, "onpolicy": {"enabled": True}}


@pytest.fixture(scope="module")
def duck_rows():
    """The duck's rows without and with image grasps (same seed and cameras)."""
    off = object_datapoints(REPO / "meshes" / "duck.obj", from_dict(SMALL))
    on = object_datapoints(REPO / "meshes" / "duck.obj", from_dict(ON))
    return off, on


def _mesh_rows(rows: dict, mesh_ids: set) -> np.ndarray:
    return np.isin(rows["grasp_id"], list(mesh_ids))


def test_image_grasp_count_gives_the_guiding_share():
    assert image_grasp_count(25, 0.5) == 25
    assert image_grasp_count(25, 0.2) == 100  # 20% mesh rows, 80% image rows
    assert image_grasp_count(30, 0.75) == 10
    assert image_grasp_count(3, 0.8) == 1 and image_grasp_count(1, 0.8) == 0  # 0.75, 0.25
    assert image_grasp_count(40, 1.0) == 0 and image_grasp_count(0, 0.5) == 0


def test_lifted_image_grasps_project_back_to_their_pixels_and_angles():
    """A grasp sampled on a tilted camera's image, lifted to the object frame and cropped as any
    build row, sits at its own pixel, angle and depth."""
    mesh = prepare_mesh(REPO / "meshes" / "duck.obj").mesh
    T_pose = stable_poses(mesh, 0.01, 15.0)[0][0]
    caster = MeshRaycaster.from_trimesh(mesh)
    tilted = RenderConfig(polar_min_deg=12.8, polar_max_deg=12.8, object_offset=0.0)
    cams, intrs, _ = sample_cameras(np.random.default_rng(3), 1, tilted)
    depth = render_depth(caster, T_pose, cams[0], intrs[0], 600, 600, bounds=mesh.bounds)
    grasps, _ = sample_image_grasps(depth, intrs[0], 20, SamplerConfig(), 0.05,
                                    np.random.default_rng(0))
    assert len(grasps) > 0
    centers, axes, rotations = lift_grasps(grasps, intrs[0], cams[0], T_pose)
    _, z, hand_pose = crop_grasps(depth, intrs[0], cams[0], centers @ T_pose[:3, :3].T
                                  + T_pose[:3, 3], axes @ T_pose[:3, :3].T, 0.05)
    np.testing.assert_allclose(hand_pose[:, :2], grasps.centers, atol=1e-3)
    turn = np.angle(np.exp(1j * (hand_pose[:, 3] - grasps.angles)))
    np.testing.assert_allclose(turn, 0.0, atol=1e-5)
    np.testing.assert_allclose(z, grasps.depths, rtol=1e-6)
    # The jaw axis lies parallel to the image plane and the approach is the optical axis.
    optical = (T_pose[:3, :3].T @ cams[0][:3, :3])[:, 2]
    np.testing.assert_allclose(axes @ optical, 0.0, atol=1e-12)
    np.testing.assert_allclose(rotations[:, :, 2], np.broadcast_to(optical, axes.shape), atol=1e-12)
    np.testing.assert_allclose(rotations[:, :, 0], axes, atol=1e-12)


def test_executed_collision_check_known_answers():
    """A 4 cm cube on the table: a top-down grasp at its middle clears it; the same grasp 2 cm
    lower puts the fingertips into the table; one approaching sideways drives the palm into it.
    Straight down, the executed check agrees with the per-pose check at one approach offset."""
    cube = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    T_pose = np.eye(4)
    T_pose[2, 3] = 0.02
    config = GraspsConfig(num_approach_offsets=1, approach_offset_deg=0.0)
    checker = CollisionChecker(cube, GripperConfig(), config)
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x jaw, z approach = -z
    side = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]])  # jaw along z, approach along +y
    centers = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.02], [0.0, 0.0, 0.0]])
    free = checker.check_executed(centers, np.stack([down, down, side]), T_pose)
    assert free.tolist() == [True, False, False]
    # part by part: the lowered grasp meets the table; one 15 mm off the middle clears the
    # table and puts a finger through the cube (the 50 mm opening is then 10 mm inside it); the
    # object is not tested where the table already stops a grasp
    clears_table, hits_object = checker.executed_collisions(
        np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.02], [0.015, 0.0, 0.0]]),
        np.stack([down, down, down]), T_pose)
    assert clears_table.tolist() == [True, False, True]
    assert hits_object.tolist() == [False, False, True]
    grasps = Grasps(centers=centers[:2], axes=np.array([[1.0, 0, 0]] * 2), widths=np.zeros(2),
                    contacts=np.zeros((2, 2, 3)), normals_in=np.zeros((2, 2, 3)))
    aligned, per_pose = checker.check_pose(grasps, T_pose)
    assert aligned.all() and per_pose.tolist() == free[:2].tolist()


def test_mesh_rows_are_the_rows_of_a_build_without_image_grasps(duck_rows):
    """Turning the option on adds rows: the mesh-sampled ones are unchanged, bit for bit (the
    whole-image render the sampler needs gives the crops the region render gives)."""
    (_, off), (summary, on) = duck_rows
    mesh = _mesh_rows(on, set(off["grasp_id"].tolist()))
    assert mesh.sum() == len(off["label"]) and summary.onpolicy["image_datapoints"] == (~mesh).sum()
    for name in FIELDS:
        np.testing.assert_array_equal(on[name][mesh], off[name], err_msg=name)


def test_image_grasp_ids_are_per_image_and_disjoint_from_mesh_grasps(duck_rows):
    (_, off), (_, on) = duck_rows
    image = ~_mesh_rows(on, set(off["grasp_id"].tolist()))
    ids = on["grasp_id"][image]
    assert len(np.unique(ids)) == len(ids)  # one row per image grasp
    assert not set(ids.tolist()) & set(off["grasp_id"].tolist())
    # The documented derivation: ("image_grasp", object, pose, view, k).
    oid = int(on["object_id"][0])
    expected = {derive_id("image_grasp", oid, p, v, k) for p in range(20) for v in range(2)
                for k in range(200)}
    assert set(ids.tolist()) <= expected
    assert image_grasp_ids(oid, 0, 1, 3).tolist() == [derive_id("image_grasp", oid, 0, 1, k)
                                                       for k in range(3)]


def test_each_image_holds_at_most_its_share_of_image_grasps(duck_rows):
    (_, off), (_, on) = duck_rows
    mesh = _mesh_rows(on, set(off["grasp_id"].tolist()))
    for image_id in np.unique(on["image_id"]):
        rows = on["image_id"] == image_id
        assert 0 < (rows & mesh).sum()
        assert (rows & ~mesh).sum() <= image_grasp_count(int((rows & mesh).sum()), 0.5)
    assert (~mesh).sum() > 0


def test_image_rows_are_labelled_by_the_build_physics(duck_rows):
    (_, off), (_, on) = duck_rows
    image = ~_mesh_rows(on, set(off["grasp_id"].tolist()))
    rows = {name: on[name][image] for name in FIELDS}
    np.testing.assert_array_equal(rows["label"], rows["robust_quality"] > 0.002)
    # Colliding grasps and grasps whose jaws meet nothing: negatives, no perturbations drawn.
    unlabelled = rows["robust_samples"] == 0
    assert np.all(rows["robust_quality"][unlabelled] == 0)
    assert np.all(unlabelled[~rows["collision_free"]])
    assert np.all(rows["quality"][unlabelled & rows["collision_free"]] == 0)  # no contacts
    assert np.all(rows["robust_samples"][~unlabelled] >= BuildConfig().quality.min_samples)
    np.testing.assert_allclose(rows["hand_pose"][:, 2], rows["grasp_depth"])
    # The sampler's depths: 5-40 mm beyond the surface at the centre, so within a camera's range.
    assert np.all(rows["grasp_depth"] > 0.5) and np.all(rows["grasp_depth"] < 0.8)


def test_guiding_fraction_one_adds_no_image_grasps():
    config = from_dict({**SMALL, "onpolicy": {"enabled": True, "guiding_fraction": 1.0}})
    summary, rows = object_datapoints(REPO / "meshes" / "jenga.obj", config)
    assert summary.onpolicy["image_datapoints"] == 0
    _, plain = object_datapoints(REPO / "meshes" / "jenga.obj", from_dict(SMALL))
    np.testing.assert_array_equal(rows["grasp_id"], plain["grasp_id"])


def test_on_policy_build_resumes_to_the_uninterrupted_build(meshes, tmp_path):
    """Killed with SIGKILL mid-build and resumed with one worker, it equals a two-worker build
    byte for byte; the manifest records the configured and the realised mix."""
    config = {**ON, "shards": {"rows_per_shard": 100}}
    reference = tmp_path / "reference"
    build_dataset(meshes, reference, from_dict(config), workers=2, progress=False)
    out = tmp_path / "data"
    path = tmp_path / "onpolicy.yaml"
    path.write_text(json.dumps(config))  # JSON is YAML
    command = [sys.executable, "-m", "datagen.cli", "build", "--meshes", str(meshes),
               "--out", str(out), "--config", str(path), "--workers", "1", "--quiet"]
    kill_after_first_shard(command, out)
    assert subprocess.run(command, cwd=REPO).returncode == 0
    a, b = shard_contents(reference), shard_contents(out)
    for name in FIELDS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    shas = lambda d: [s["sha256"] for s in read_manifest(d)["shards"]]  # noqa: E731
    assert shas(out) == shas(reference)
    manifest = read_manifest(out)
    assert manifest["config"]["onpolicy"]["enabled"] and \
        manifest["config"]["onpolicy"]["guiding_fraction"] == 0.5
    mix = manifest["totals"]["onpolicy"]
    assert mix["mesh_datapoints"] + mix["image_datapoints"] == manifest["totals"]["datapoints"]
    assert mix["image_datapoints"] == sum(o["onpolicy"]["image_datapoints"]
                                          for o in manifest["objects"] if o["status"] == "ok")
    assert mix["image_datapoints"] > 0 and mix["mesh_share"] >= 0.5
    # train reads it as any dataset: same fields, same loader.
    from train.data import open_dataset

    dataset = open_dataset(out)
    np.testing.assert_array_equal(dataset.labels, b["label"])

    # and `datagen verify` knows the image grasps' ids: the dataset is whole.
    from datagen.verify import verify_dataset

    assert verify_dataset(out).ok

    # the benchmarks tell its image-sampled rows from the mesh ones by their ids alone
    sys.path.insert(0, str(REPO / "benchmarks"))
    from onpolicy_report import image_sampled_rows

    rows = image_sampled_rows(out, ("grasp_id", "image_id"))
    assert len(rows["grasp_id"]) == mix["image_datapoints"]
    assert np.isin(rows["grasp_id"], b["grasp_id"]).all()


def test_rank_rows_scores_each_images_best_row(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from rank_rows import report, top_one

    # image 5: its best-scored row succeeds; image 6: it collides; image 7 has no success at all
    label = np.array([1, 0, 0, 0, 1, 0, 0])
    score = np.array([2.0, 1.0, 0.0, 3.0, 1.0, -1.0, 0.5])
    image = np.array([5, 5, 5, 6, 6, 7, 7])
    free = np.array([True, True, False, False, True, True, True])
    assert top_one(label, score, image) == pytest.approx(1 / 3)
    got = report({"label": label, "image_id": image, "collision_free": free}, score)
    # within: image 5 ranks its positive first (1.0), image 6 last (0.0); among collision-free
    # rows image 6 keeps its positive alone and drops out
    assert got["auc_within_image"] == 0.5 and got["images_ranked"] == 2
    assert got["auc_within_image_collision_free"] == 1.0
    assert got["images_ranked_collision_free"] == 1 and got["top1"] == pytest.approx(1 / 3)
