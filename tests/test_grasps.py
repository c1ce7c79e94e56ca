"""Antipodal grasp sampling: friction cones, widths, surface contacts, coverage, determinism."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.config import GraspsConfig, GripperConfig
from datagen.grasps import Grasps, coverage_prune, sample_antipodal, sample_surface
from datagen.raycast import MeshRaycaster, jaw_contacts

MESHES = Path(__file__).resolve().parent.parent / "meshes"
GRIPPER = GripperConfig()
CONFIG = GraspsConfig()


@pytest.fixture(scope="module")
def bunny():
    mesh = trimesh.load(MESHES / "bunny.obj", force="mesh")
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(0.04 / mesh.extents.min())
    assert mesh.is_watertight
    return mesh


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=3, radius=0.02)


@pytest.fixture(scope="module")
def meshes(bunny, sphere):
    return {"bunny": bunny, "sphere": sphere}


@pytest.fixture(scope="module")
def sampled(meshes):
    return {
        name: sample_antipodal(mesh, GRIPPER, np.random.default_rng(7), CONFIG)
        for name, mesh in meshes.items()
    }


@pytest.mark.parametrize("name", ["bunny", "sphere"])
def test_grasps_are_antipodal_within_width(sampled, name):
    g = sampled[name]
    assert 50 <= len(g) <= CONFIG.target_num_grasps
    cos_cone = np.cos(np.arctan(CONFIG.friction_coef))
    np.testing.assert_allclose(np.linalg.norm(g.axes, axis=1), 1.0, atol=1e-12)
    # jaw 0 closes along +axis onto contact 0, jaw 1 along -axis onto contact 1
    assert np.all(np.einsum("ij,ij->i", g.axes, g.normals_in[:, 0]) >= cos_cone)
    assert np.all(np.einsum("ij,ij->i", -g.axes, g.normals_in[:, 1]) >= cos_cone)
    assert np.all((g.widths >= GRIPPER.min_width) & (g.widths <= GRIPPER.max_width))
    span = g.contacts[:, 1] - g.contacts[:, 0]
    np.testing.assert_allclose(np.linalg.norm(span, axis=1), g.widths, atol=1e-12)
    np.testing.assert_allclose(span / g.widths[:, None], g.axes, atol=1e-5)
    np.testing.assert_allclose(g.centers, g.contacts.mean(axis=1), atol=1e-12)


@pytest.mark.parametrize("name", ["bunny", "sphere"])
def test_contacts_lie_on_surface(meshes, sampled, name):
    import open3d as o3d

    mesh, g = meshes[name], sampled[name]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    pts = o3d.core.Tensor(g.contacts.reshape(-1, 3).astype(np.float32))
    assert scene.compute_distance(pts).numpy().max() < 1e-5


def test_normals_point_inward(sphere, sampled):
    g = sampled["sphere"]
    # On a sphere about the origin the inward normal is close to -contact / radius.
    radial = -g.contacts / np.linalg.norm(g.contacts, axis=2, keepdims=True)
    assert np.all(np.einsum("ijk,ijk->ij", radial, g.normals_in) > 0.99)


@pytest.mark.parametrize("name", ["bunny", "sphere"])
def test_coverage_holds_pairwise(sampled, name):
    g = sampled[name]
    dc = np.linalg.norm(g.centers[:, None] - g.centers[None], axis=2)
    cos = np.minimum(np.abs(g.axes @ g.axes.T), 1.0)
    dist = dc + CONFIG.coverage_angle_weight * (2 / np.pi) * np.arccos(cos)
    off_diag = ~np.eye(len(g), dtype=bool)
    assert np.all(dist[off_diag] >= CONFIG.coverage_dist - 1e-12)


def test_contacts_match_the_labelling_definition(bunny, sampled):
    """Jaws closing from the returned centre +- max_width/2 find the returned contacts."""
    g = sampled["bunny"]
    contacts, normals_in, found = jaw_contacts(
        MeshRaycaster.from_trimesh(bunny), g.centers, g.axes, GRIPPER.max_width
    )
    assert found.all()
    np.testing.assert_allclose(contacts, g.contacts, atol=1e-6)
    np.testing.assert_allclose(normals_in, g.normals_in, atol=1e-5)  # float32 normals


def test_same_seed_same_grasps_different_seed_different(sphere, sampled):
    again = sample_antipodal(sphere, GRIPPER, np.random.default_rng(7), CONFIG)
    first = sampled["sphere"]
    for field in dataclasses.fields(Grasps):
        np.testing.assert_array_equal(getattr(again, field.name), getattr(first, field.name))
    other = sample_antipodal(sphere, GRIPPER, np.random.default_rng(8), CONFIG)
    assert not np.allclose(other.centers[:10], first.centers[:10])


def test_box_is_grasped_across_its_width():
    # Only the 3 cm side fits a 5 cm gripper; 8 cm and 10 cm do not.
    box = trimesh.creation.box((0.03, 0.08, 0.1))
    g = sample_antipodal(box, GRIPPER, np.random.default_rng(0), CONFIG)
    assert len(g) == CONFIG.target_num_grasps
    cos_cone = np.cos(np.arctan(CONFIG.friction_coef))
    assert np.all(np.abs(g.axes[:, 0]) >= cos_cone)
    assert np.all((g.widths >= 0.03 - 1e-6) & (g.widths <= 0.03 / cos_cone + 1e-6))
    np.testing.assert_allclose(np.abs(g.contacts[..., 0]), 0.015, atol=1e-6)
    # Both axis signs occur: which contact is contact 0 is random.
    assert 20 < np.sum(g.axes[:, 0] > 0) < 80


def test_friction_coef_narrows_axes():
    box = trimesh.creation.box((0.03, 0.08, 0.1))
    config = dataclasses.replace(CONFIG, friction_coef=0.1)
    g = sample_antipodal(box, GRIPPER, np.random.default_rng(0), config)
    assert len(g) > 0
    assert np.all(np.abs(g.axes[:, 0]) >= np.cos(np.arctan(0.1)))
    assert np.all(g.widths <= 0.03 / np.cos(np.arctan(0.1)) + 1e-6)


def test_width_limits_reject_grasps():
    box = trimesh.creation.box((0.03, 0.08, 0.1))
    rng = np.random.default_rng(0)
    too_narrow = dataclasses.replace(GRIPPER, max_width=0.025)
    assert len(sample_antipodal(box, too_narrow, rng, CONFIG)) == 0
    too_wide = dataclasses.replace(GRIPPER, min_width=0.035)
    assert len(sample_antipodal(box, too_wide, rng, CONFIG)) == 0
    # A 9 cm gripper reaches the 8 cm side too.
    wide = dataclasses.replace(GRIPPER, max_width=0.09)
    g = sample_antipodal(box, wide, rng, CONFIG)
    assert np.any(np.abs(g.axes[:, 1]) > 0.9)


def test_target_and_coverage_dist_limit_the_count(sphere):
    few = dataclasses.replace(CONFIG, target_num_grasps=10)
    assert len(sample_antipodal(sphere, GRIPPER, np.random.default_rng(1), few)) == 10
    sparse = dataclasses.replace(CONFIG, coverage_dist=0.02)
    n_sparse = len(sample_antipodal(sphere, GRIPPER, np.random.default_rng(1), sparse))
    assert 0 < n_sparse < CONFIG.target_num_grasps


def test_coverage_prune_is_greedy_in_order():
    centers = np.array([[0, 0, 0], [0.001, 0, 0], [0.003, 0, 0], [0, 0, 0.0]])
    axes = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]])
    # 1 is 1 mm from 0 (< 2.5 mm); 2 is 3 mm away; 3 shares 0's centre but is at 90 degrees:
    # 0 + 0.05 * (2/pi) * (pi/2) = 0.05 m >= 2.5 mm.
    np.testing.assert_array_equal(coverage_prune(centers, axes, CONFIG, 100), [0, 2, 3])
    np.testing.assert_array_equal(coverage_prune(centers, axes, CONFIG, 2), [0, 2])


def test_surface_samples_are_area_weighted():
    box = trimesh.creation.box((0.01, 0.02, 0.04))
    points, face_index = sample_surface(box, 20000, np.random.default_rng(0))
    on_x = np.isclose(np.abs(points[:, 0]), 0.005)
    expected = 2 * 0.02 * 0.04 / box.area
    assert abs(on_x.mean() - expected) < 0.015
    # Each point lies in the plane of the face it was drawn from.
    normals = box.face_normals[face_index]
    np.testing.assert_allclose(
        np.einsum("ij,ij->i", points, normals), np.abs(normals) @ (0.5 * box.extents), atol=1e-9
    )


def test_subset_and_len(sampled):
    g = sampled["sphere"]
    mask = np.zeros(len(g), dtype=bool)
    mask[[1, 4]] = True
    picked = g.subset(mask)
    assert len(picked) == 2
    np.testing.assert_array_equal(picked.contacts, g.contacts[[1, 4]])
    np.testing.assert_array_equal(g.subset(np.array([3])).widths, g.widths[[3]])


@pytest.fixture(scope="module")
def cube_and_wall():
    """A 4 cm cube at the origin and, 3 cm behind its +y face, a wall 1 cm thick
    (y in [0.05, 0.06]) and 12 cm across, wide enough for every line that leaves the cube's
    middle nearly along +y to meet it."""
    wall = trimesh.creation.box([0.12, 0.01, 0.12])
    wall.apply_translation([0.0, 0.055, 0.0])
    mesh = trimesh.util.concatenate([trimesh.creation.box([0.04, 0.04, 0.04]), wall])
    assert mesh.is_watertight
    return mesh


def test_approach_line_blocked_by_another_part(cube_and_wall):
    from datagen.grasps import approach_blocked, sampling_approaches

    caster = MeshRaycaster.from_trimesh(cube_and_wall)
    axes = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]])
    # Axis +x comes in from +y (approach (0, -1, 0)), across the wall; axis -x from -y, open;
    # axis +y from -x, open; the last grasp's jaws start inside the wall.
    np.testing.assert_allclose(sampling_approaches(axes)[:3], [[0, -1, 0], [0, 1, 0], [1, 0, 0]])
    centers = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [0.0, 0.055, 0]])
    blocked = approach_blocked(caster, centers, axes, GRIPPER.max_width, 0.2)
    assert blocked.tolist() == [True, False, False, True]
    # The wall is 5 cm from the jaws: a 4 cm line stops short of it, a 6 cm one reaches it.
    assert not approach_blocked(caster, centers[:1], axes[:1], GRIPPER.max_width, 0.04)[0]
    assert approach_blocked(caster, centers[:1], axes[:1], GRIPPER.max_width, 0.06)[0]


def test_approach_check_drops_blocked_candidates_only(cube_and_wall):
    from datagen.grasps import approach_blocked

    # No coverage pruning and no cap, so every valid candidate is kept and the two sets differ
    # by the check alone.
    loose = dataclasses.replace(CONFIG, coverage_dist=0.0, target_num_grasps=10**6,
                                num_surface_samples=1000)
    checked = dataclasses.replace(loose, approach_check_dist=0.2)
    plain = sample_antipodal(cube_and_wall, GRIPPER, np.random.default_rng(3), loose)
    kept = sample_antipodal(cube_and_wall, GRIPPER, np.random.default_rng(3), checked)
    caster = MeshRaycaster.from_trimesh(cube_and_wall)
    blocked = approach_blocked(caster, plain.centers, plain.axes, GRIPPER.max_width, 0.2)
    assert set(kept.keys) == set(plain.keys[~blocked])
    # Known answers on the cube: a grasp across x near its middle comes in from +y when its
    # axis is +x (blocked by the wall), from -y when its axis is -x (open).
    on_cube = np.all(np.abs(plain.centers) < 0.01, axis=1)
    along_x = np.abs(plain.axes[:, 0]) > 0.98
    toward_wall = on_cube & along_x & (plain.axes[:, 0] > 0)
    away = on_cube & along_x & (plain.axes[:, 0] < 0)
    assert toward_wall.any() and away.any()
    assert not np.isin(plain.keys[toward_wall], kept.keys).any()
    assert np.isin(plain.keys[away], kept.keys).all()
