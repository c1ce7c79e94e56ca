"""The planner's second stage (plan/rerank.py): the object's pixels without a mask, the image's
cues, the logistic fit, the file's tie to one network, and a policy that follows the cues."""

import json

import numpy as np
import pytest
import trimesh

from datagen.config import GripperConfig, RenderConfig
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, sample_cameras, table_depth
from plan.config import PlanConfig, load_plan_config
from plan.grasps import ImageGrasps
from plan.policy import plan_grasp
from plan.rerank import (INPUTS, Reranker, RerankError, RerankScore, checkpoint_digest,
                         fit_logistic, image_cues, jaw_contact_angles, load_reranker,
                         rerank_inputs, table_mask)

GRIPPER = GripperConfig()


def _box_scene(tilt_deg: float, seed: int = 1):
    mesh = trimesh.creation.box(extents=(0.08, 0.03, 0.025))
    T = np.eye(4)
    T[2, 3] = 0.0125
    cams, intrs, _ = sample_cameras(np.random.default_rng(seed), 1,
                                    RenderConfig(polar_min_deg=tilt_deg, polar_max_deg=tilt_deg))
    depth = render_depth(MeshRaycaster.from_trimesh(mesh), T, cams[0], intrs[0], 600, 600,
                         bounds=mesh.bounds)
    truth = depth < table_depth(cams[:1], intrs[:1], 600, 600)[0] - 1e-4
    return depth, intrs[0], truth


@pytest.mark.parametrize("tilt", [0.5, 15.0, 40.0])
def test_the_table_plane_fitted_to_the_depth_leaves_the_objects_pixels(tilt):
    depth, _, truth = _box_scene(tilt)
    mask = table_mask(depth)
    # the rendered truth counts every pixel above the table; the fit's 3 mm margin drops only
    # the box's sides where they meet the table
    assert (mask & truth).sum() / (mask | truth).sum() > 0.95
    assert not (mask & ~truth).any()


def test_image_cues_of_a_rectangle():
    mask = np.zeros((300, 300), bool)
    mask[100:140, 100:220] = True  # 40 rows x 120 columns: the major axis along the columns
    centroid = (119.5, 159.5)
    centers = np.array([centroid, centroid, [centroid[0], centroid[1] + 30.0]])
    cues = image_cues(mask, centers, np.array([0.0, np.pi / 2, np.pi / 2]))
    np.testing.assert_allclose(cues["centroid_distance"], [0.0, 0.0, 30.0 / np.sqrt(4800)],
                               atol=1e-12)
    # angle 0: the jaw axis along the columns, the long side (closing on the 120 px length)
    np.testing.assert_allclose(cues["axis_alignment"], [1.0, 0.0, 0.0], atol=1e-9)
    empty = image_cues(np.zeros((10, 10), bool), centers, np.zeros(3))
    assert np.isnan(empty["centroid_distance"]).all()
    # a cue the mask cannot give enters the ranker as 0; the contact angle enters in tens of
    # degrees, capped at 45
    x = rerank_inputs(np.full(3, 0.5), empty["centroid_distance"], empty["axis_alignment"],
                      np.full(3, 0.01), np.array([0.0, 30.0, 90.0]))
    np.testing.assert_allclose(x, [[0.0, 0.0, 0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0, 3.0, 1.0],
                                   [0.0, 0.0, 0.0, 1.0, 4.5, 1.0]])
    older = ("logit", "centroid_distance", "axis_alignment", "depth_offset_cm", "bias")
    x = rerank_inputs(np.full(3, 0.5), empty["centroid_distance"], empty["axis_alignment"],
                      np.full(3, 0.01), inputs=older)
    np.testing.assert_allclose(x, [[0.0, 0.0, 0.0, 1.0, 1.0]] * 3)
    with pytest.raises(ValueError, match="contact angle"):
        rerank_inputs(np.full(3, 0.5), centers[:, 0], centers[:, 0], np.full(3, 0.01))


def test_the_jaws_contact_angle_on_a_bar():
    """A bar 20 pixels wide and 2.5 cm tall on a table: jaws closing across it square on meet
    its sides at 0 degrees, jaws turned by 30 degrees at 30, whichever way the grasp points;
    jaws over the bare table meet nothing (90)."""
    depth = np.full((200, 300), 0.70)
    depth[90:110, 50:250] = 0.675  # rows 90-109: the bar's sides face +-rows
    intr = np.array([525.0, 525.0, 150.0, 100.0])
    # max_width 0.05 m: half the opening is 0.025 * 525 / 0.69 = 19 pixels at the grasp's depth
    centers = np.array([[99.5, 150.0]] * 4 + [[30.0, 150.0]])
    across = np.pi / 2  # the sampler's angles: axis (sin, cos) in (row, col)
    angles = np.array([across, -across, across - np.radians(30), across + np.radians(30), across])
    grasps = ImageGrasps.make(centers, angles, np.full(5, 0.69))
    angle = jaw_contact_angles(depth, intr, grasps, 0.05)
    np.testing.assert_allclose(angle, [0.0, 0.0, 30.0, 30.0, 90.0], atol=1.0)
    # jaws closing above the bar's top (nearer the camera than it) meet nothing
    too_deep = ImageGrasps.make(centers[:1], angles[:1], [0.66])
    assert jaw_contact_angles(depth, intr, too_deep, 0.05)[0] == 90.0


def test_the_logistic_fit_recovers_known_weights():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(size=(40_000, 2)), np.ones(40_000)])
    truth = np.array([1.5, -2.0, 0.5])
    y = (rng.random(40_000) < 1 / (1 + np.exp(-(x @ truth)))).astype(float)
    np.testing.assert_allclose(fit_logistic(x, y, l2=0.0), truth, atol=0.08)


def _runs(tmp_path):
    runs = []
    for name, payload in (("a", b"network a"), ("b", b"network b")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "best.pt").write_bytes(payload)
        runs.append(tmp_path / name)
    return runs


def test_a_rerank_file_serves_the_network_it_was_fitted_for_only(tmp_path):
    a, b = _runs(tmp_path)
    weights = np.arange(len(INPUTS), dtype=float)
    path = tmp_path / "rerank.json"
    path.write_text(json.dumps(Reranker(weights, checkpoint_digest([a]), str(a)).to_dict()))
    np.testing.assert_array_equal(load_reranker(path, [a]).weights, weights)
    with pytest.raises(RerankError, match=r"not for --model .*b; fit one"):
        load_reranker(path, [b])
    with pytest.raises(RerankError, match="not for --model"):
        load_reranker(path, [a, b])  # an ensemble is another network
    bad = tmp_path / "bad.json"
    for inputs, weights in ((["logit", "colour", "bias"], [1.0, 0.0, 0.0]),
                            (["centroid_distance", "bias"], [1.0, 0.0]),
                            (["logit", "bias"], [1.0])):
        bad.write_text(json.dumps({"inputs": inputs, "weights": weights}))
        with pytest.raises(RerankError, match="inputs"):
            load_reranker(bad, [a])
    # a file fitted before the contact angle existed is served with the inputs it names
    older = ("logit", "centroid_distance", "axis_alignment", "depth_offset_cm", "bias")
    path.write_text(json.dumps(Reranker(np.arange(5.0), checkpoint_digest([a]), str(a),
                                        older).to_dict()))
    assert load_reranker(path, [a]).inputs == older
    with pytest.raises(RerankError, match="no such file"):
        load_reranker(tmp_path / "missing.json", [a])
    # the config key takes the file's path
    assert load_plan_config(None, {"rerank": str(path)}).rerank == str(path)


def test_a_policy_behind_the_reranker_follows_its_cues():
    """With the network's score flat, a reranker that weighs only the centroid distance makes
    `rank` pick the candidate nearest the centroid of the object's pixels, on the mask the
    table-plane fit finds."""
    depth, intr, truth = _box_scene(5.0)
    seen = []

    def flat(grasps: ImageGrasps) -> np.ndarray:
        seen.append(grasps)
        return np.full(len(grasps), 0.5)

    weights = np.zeros(len(INPUTS))
    weights[INPUTS.index("logit")] = 1.0
    weights[INPUTS.index("centroid_distance")] = -20.0
    score = RerankScore(flat, Reranker(weights, "", ""), depth, table_mask(depth), 1, intr,
                        GRIPPER.max_width)
    plan = plan_grasp(depth, intr, score, PlanConfig(free_space=False), GRIPPER.max_width,
                      np.random.default_rng(0), policy="rank")
    candidates = ImageGrasps.concat(seen)
    distance = image_cues(truth, candidates.centers, candidates.angles)["centroid_distance"]
    assert len(candidates) > 20 and distance.max() > 2 * distance.min()
    np.testing.assert_allclose(plan.center, candidates.centers[int(np.argmin(distance))])
    assert plan.quality == pytest.approx(1 / (1 + np.exp(20 * distance.min())), rel=0.05)
