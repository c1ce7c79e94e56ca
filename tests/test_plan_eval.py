"""`plan grasp` and `plan eval` end to end with a tiny model trained in the test."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.config import BuildConfig, RenderConfig
from datagen.ingest import object_id_for
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, sample_cameras
from plan.cli import main as plan_main
from plan.evaluate import EvalError, load_heldout, parse_policies, side_meshes, wilson_interval
from plan.grasps import ImageGrasps
from plan.images import write_intrinsics
from train.cli import main as train_main
from build_helpers import benchmark_module
from train_fixtures import make_rows, one_torch_thread, write_shards

_one_thread = pytest.fixture(autouse=True)(one_torch_thread)

# Dex-Net 2.0's cameras (tilt U[0.1, 5] deg, configs/dexnet2.yaml): these scenes assume a
# near-top-down view
CAMERAS = RenderConfig(polar_min_deg=0.1, polar_max_deg=5.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A GQ-CNN 2.0 on 16 px synthetic crops after a few steps (tests/train_fixtures.py)."""
    root = tmp_path_factory.mktemp("plan_run")
    data = write_shards(root / "data", make_rows(size=16), rows_per_shard=64)
    assert train_main(["fit", "--data", str(data), "--split", "object", "--arch", "gqcnn2",
                       "--batch-size", "16", "--workers", "0", "--device", "cpu", "--aug", "none",
                       "--steps", "3", "--out", str(root / "run")]) == 0
    return root / "run"


@pytest.fixture(scope="module")
def meshes(tmp_path_factory) -> Path:
    """Two small objects with a side under the 5 cm opening (after ingest's 4 cm rescale)."""
    folder = tmp_path_factory.mktemp("heldout")
    trimesh.creation.box(extents=(0.08, 0.045, 0.04)).export(folder / "box.stl")
    trimesh.creation.cylinder(radius=0.02, height=0.08, sections=24).export(folder / "can.stl")
    return folder


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A rendered box scene as a user would have it: depth .npy, .intr and a mask."""
    folder = tmp_path_factory.mktemp("scene")
    mesh = trimesh.creation.box(extents=(0.08, 0.03, 0.025))
    T = np.eye(4)
    T[2, 3] = 0.0125
    cams, intrs, _ = sample_cameras(np.random.default_rng(0), 1, CAMERAS)
    depth = render_depth(MeshRaycaster.from_trimesh(mesh), T, cams[0], intrs[0], 600, 600,
                         bounds=mesh.bounds)
    depth[100:110, 100:120] = 0.0  # a sensor hole, inpainted before planning
    np.save(folder / "depth.npy", depth)
    write_intrinsics(folder / "camera.intr", intrs[0], depth.shape)
    mask = (depth < np.median(depth) - 0.005).astype(np.uint8)
    np.save(folder / "mask.npy", mask)
    return folder


def test_plan_grasp_cli(run, scene, tmp_path, capsys):
    args = ["grasp", "--model", str(run), "--depth", str(scene / "depth.npy"),
            "--intr", str(scene / "camera.intr"), "--no-free-space"]  # Dex-Net 2.0's policy
    assert plan_main([*args, "--out", str(tmp_path / "grasp.png"), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert (tmp_path / "grasp.png").stat().st_size > 10_000
    assert plan["policy"] == "cem" and plan["evaluations"] == plan["candidates"] + 150
    assert 0.0 <= plan["quality"] <= 1.0 and plan["width_m"] == 0.05
    pose = np.array(plan["pose_camera"])
    assert np.allclose(pose[:3, 2], [0, 0, 1]) and np.isclose(pose[2, 3], plan["depth_m"])
    # the same plan twice (fixed seed), and rank/random with a mask and explicit intrinsics
    assert plan_main([*args, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["center_px"] == plan["center_px"]
    # by default the free-space check spares the network the grasps that meet the table
    assert plan_main([*args[:-1], "--json"]) == 0
    checked = json.loads(capsys.readouterr().out)
    assert checked["candidates"] == plan["candidates"]
    assert 0 < checked["evaluations"] <= checked["candidates"] + 150
    intr = json.loads((scene / "camera.intr").read_text())
    flags = ["--fx", str(intr["_fx"]), "--fy", str(intr["_fy"]), "--cx", str(intr["_cx"]),
             "--cy", str(intr["_cy"])]
    for policy, evaluations in (("rank", None), ("random", 0)):
        assert plan_main(["grasp", "--model", str(run), "--depth", str(scene / "depth.npy"),
                          *flags, "--segmask", str(scene / "mask.npy"), "--policy", policy,
                          "--json", "--no-free-space"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["evaluations"] == (out["candidates"] if evaluations is None else evaluations)


def test_plan_grasp_bad_input_is_one_sentence(run, scene, tmp_path, capsys):
    np.save(tmp_path / "rgb.npy", np.zeros((600, 600, 3), np.float32))
    np.save(tmp_path / "small_mask.npy", np.ones((10, 10), np.uint8))
    np.save(tmp_path / "empty_mask.npy", np.zeros((600, 600), np.uint8))
    depth, intr = str(scene / "depth.npy"), str(scene / "camera.intr")
    cases = [
        (["--depth", str(tmp_path / "rgb.npy"), "--intr", intr], "--depth", "shape (600, 600, 3)"),
        (["--depth", depth], "intrinsics", "--intr camera.intr"),
        (["--depth", depth, "--intr", intr, "--segmask", str(tmp_path / "small_mask.npy")],
         "--segmask", "same size"),
        (["--depth", depth, "--intr", intr, "--segmask", str(tmp_path / "empty_mask.npy")],
         "--segmask", "every pixel is 0"),
        (["--depth", depth, "--intr", intr, "--fx", "500"], "not both", "--intr"),
    ]
    for extra, names, fix in cases:
        assert plan_main(["grasp", "--model", str(run), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and names in err and fix in err and "Traceback" not in err
    assert plan_main(["grasp", "--model", str(tmp_path / "nothing"), "--depth", depth,
                      "--intr", intr]) == 2
    assert "no best.pt" in capsys.readouterr().err


def test_plan_eval_end_to_end(run, meshes, tmp_path, capsys):
    config = tmp_path / "eval.yaml"
    config.write_text("oracle_candidates: 60\ngrid_trials: 2\n"
                      "plan: {rank_samples: 30, cem: {num_seed_samples: 30, num_gmm_samples: 20}}\n")
    out = tmp_path / "eval"
    args = ["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "4",
            "--policy", "cem,rank10,random,oracle", "--out", str(out), "--config", str(config),
            "--quality-samples", "20", "--json"]
    assert plan_main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["objects"] == 2 and report["trials"] == 4
    s = report["policies"]
    assert all(s[p]["trials"] == 4 for p in s)
    assert s["cem"]["mean_network_evaluations"] <= 30 + 3 * 20
    assert s["rank10"]["mean_network_evaluations"] <= 10
    assert s["random"]["mean_network_evaluations"] == 0 and s["oracle"]["mean_network_evaluations"] == 0
    # the oracle picks the best analytic candidate: never worse than a random one (fixed seed)
    assert s["oracle"]["success_rate"] >= s["random"]["success_rate"]
    assert s["oracle"]["mean_robust_quality"] >= s["random"]["mean_robust_quality"]
    assert s["oracle"]["success_rate"] > 0
    for p in s.values():
        low, high = p["ci95"]
        assert low <= p["success_rate"] <= high
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert len(records) == 16 and {r["object"] for r in records} == {"box", "can"}
    for r in records:  # success is exactly collision-free and robust quality above threshold
        assert r["success"] == (r["collision_free"] and r["robust_quality"] > 0.002)
    assert (out / "grid.png").stat().st_size > 10_000
    # a rerun resumes: nothing is recomputed and the report is the same
    before = (out / "trials.jsonl").read_text()
    assert plan_main(args) == 0
    assert json.loads(capsys.readouterr().out)["policies"] == s
    assert (out / "trials.jsonl").read_text() == before
    # so does one whose settings predate a config key that keeps its default
    settings = json.loads((out / "settings.json").read_text())
    del settings["config"]["plan"]["free_space"]
    (out / "settings.json").write_text(json.dumps(settings))
    assert plan_main(args) == 0
    assert json.loads(capsys.readouterr().out)["policies"] == s
    assert (out / "trials.jsonl").read_text() == before


def test_plan_eval_refuses_training_objects(meshes):
    class Model:  # the part of PlanningModel load_heldout reads
        build = BuildConfig()

        @staticmethod
        def training_object_ids():
            return {object_id_for(meshes / "can.stl", BuildConfig().ingest)}

    with pytest.raises(EvalError, match="can.stl is an object of the model's training split"):
        load_heldout(meshes, Model())
    # a measurement on training objects asks for them (plan_candidates.py --training-meshes)
    objects, _ = load_heldout(meshes, Model(), training_meshes=True)
    assert sorted(o.name for o in objects) == ["box", "can"]


def test_split_side_plans_on_the_objects_of_one_side_of_the_models_split(run, meshes, tmp_path,
                                                                         capsys, monkeypatch):
    from dataclasses import replace

    from datagen.shards import DatasetError
    from plan.model import PlanningModel, load_planning_model

    ingest = BuildConfig().ingest
    box, can = (object_id_for(meshes / name, ingest) for name in ("box.stl", "can.stl"))

    class Model:  # the part of PlanningModel load_heldout reads
        build = BuildConfig()

        @staticmethod
        def split_object_ids(side):
            return {"val": {box}, "test": {can}}[side]

        @staticmethod
        def training_object_ids():
            return set()

    for side, name in (("val", "box"), ("test", "can")):
        paths = side_meshes(meshes, Model(), side)
        assert [p.name for p in paths] == [f"{name}.stl"]
        assert [o.name for o in load_heldout(meshes, Model(), paths=paths)[0]] == [name]
    # a real run's sides are its split.json's, apart from its training objects; an ensemble's
    # are those on that side of every run's split
    model = load_planning_model(run, "cpu")
    split = json.loads((run / "split.json").read_text())
    assert model.split_object_ids("val") == set(split["val_ids"]) and split["val_ids"]
    assert not model.split_object_ids("val") & model.training_object_ids()
    other = tmp_path / "other"
    other.mkdir()
    (other / "split.json").write_text(json.dumps({**split, "val_ids": split["val_ids"][:1]}))
    assert replace(model, members=(replace(model, run=other),)).split_object_ids("val") \
        == set(split["val_ids"][:1])
    # a run split by image has objects on both sides: refused
    (other / "split.json").write_text(json.dumps({**split, "id_field": "image_id"}))
    with pytest.raises(DatasetError, match="give a run trained with --split object"):
        replace(model, run=other).split_object_ids("val")
    # no mesh of the folder on the side asked: one sentence, nothing written
    out = tmp_path / "eval"
    args = ["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "2",
            "--policy", "rank10,random", "--out", str(out), "--quality-samples", "10",
            "--split-side", "val"]
    assert plan_main(args) == 2
    assert "--split-side val: no mesh of --meshes" in capsys.readouterr().err
    assert not out.exists()
    # with the box on the run's validation side, plan eval plans on it alone and says so
    monkeypatch.setattr(PlanningModel, "split_object_ids", lambda self, side: {box})
    assert plan_main(args + ["--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["objects"] == 1 and report["split_side"] == "val"
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert {r["object"] for r in records} == {"box"} and len(records) == 4
    # the folder holds that side's evaluation: the held-out one is refused there
    assert plan_main(args[:-2]) == 2
    assert "holds an evaluation with other settings" in capsys.readouterr().err


def test_policy_names_and_wilson():
    assert parse_policies("cem, rank50,oracle") == ["cem", "rank50", "oracle"]
    for bad in ("cem,greedy", "rank0", "cem,cem"):
        with pytest.raises(EvalError):
            parse_policies(bad)
    low, high = wilson_interval(8, 10)  # textbook value: 0.490 to 0.943
    assert np.allclose([low, high], [0.4902, 0.9433], atol=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0


def test_a_policy_added_to_the_registry_is_planned_and_evaluated(run, scene, meshes, tmp_path,
                                                                  capsys, monkeypatch):
    """One function and one line in POLICIES: `plan grasp --policy` and `plan eval --policy`
    take the new name with no other edit."""
    from plan.policy import POLICIES, Choice, Policy

    seen = []

    def first_candidate(candidates, score, config, rng):
        seen.append(candidates.grasps)
        return Choice(candidates.grasps.subset([0]), None, 0)

    monkeypatch.setitem(POLICIES, "first", Policy(first_candidate))
    assert plan_main(["grasp", "--model", str(run), "--depth", str(scene / "depth.npy"),
                      "--intr", str(scene / "camera.intr"), "--policy", "first", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["policy"] == "first" and plan["quality"] is None and plan["evaluations"] == 0
    assert plan["candidates"] == len(seen[0])
    assert [plan["center_px"]["row"], plan["center_px"]["col"]] == seen[0].centers[0].tolist()
    out = tmp_path / "eval"
    assert plan_main(["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "1",
                      "--policy", "first,random", "--out", str(out), "--quality-samples", "5",
                      "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["policies"]
    assert report["first"]["trials"] == 1 and report["first"]["mean_network_evaluations"] == 0
    record = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
    assert record["policy"] == "first" and record["center"] == seen[-1].centers[0].tolist()


def test_missing_files_are_the_projects_errors(run, scene, meshes, tmp_path, capsys):
    """plan's main catches only graspforge's errors: every missing file is one of them, with one
    sentence naming the flag (a builtin FileNotFoundError would be a traceback)."""
    missing = str(tmp_path / "missing")
    depth, intr = str(scene / "depth.npy"), str(scene / "camera.intr")
    grasp = ["grasp", "--model", str(run), "--depth", depth, "--intr", intr]
    cases = [
        (["grasp", "--model", missing, "--depth", depth, "--intr", intr], f"--model {missing}"),
        (["grasp", "--model", str(run), "--depth", missing, "--intr", intr], f"--depth {missing}"),
        (["grasp", "--model", str(run), "--depth", depth, "--intr", missing], f"--intr {missing}"),
        ([*grasp, "--segmask", missing], f"--segmask {missing}"),
        ([*grasp, "--config", missing], f"--config {missing}"),
        (["scene", "--mesh", missing, "--out", str(tmp_path / "scene")], f"--mesh {missing}"),
        (["eval", "--model", str(run), "--meshes", missing, "--trials", "1",
          "--out", str(tmp_path / "eval")], f"--meshes {missing}"),
        (["eval", "--model", missing, "--meshes", str(meshes), "--trials", "1",
          "--out", str(tmp_path / "eval")], f"--model {missing}"),
    ]
    for argv, names in cases:
        capsys.readouterr()
        assert plan_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"plan {argv[0]}: {names}") and "\n" not in err, err
        assert "Traceback" not in err and ("no such" in err or "no best.pt" in err), err
    # a picture into a folder that does not exist yet: the folder is made
    picture = tmp_path / "new" / "grasp.png"
    assert plan_main([*grasp, "--policy", "random", "--out", str(picture)]) == 0
    assert picture.stat().st_size > 10_000


def _small_eval(run, meshes, tmp_path, capsys, policies: str, yaml: str):
    """A 4-trial `plan eval` of `policies` with the config `yaml`: (report, trial records, the
    planning model, the held-out objects, the eval seed), to replay each trial's scene."""
    from plan.config import load_eval_config
    from plan.model import load_planning_model

    config = tmp_path / "eval.yaml"
    config.write_text(yaml)
    out = tmp_path / "eval"
    assert plan_main(["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "4",
                      "--policy", policies, "--out", str(out), "--config", str(config),
                      "--quality-samples", "10", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    model = load_planning_model(run, "cpu")
    objects, _ = load_heldout(meshes, model)
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    return report, records, model, objects, load_eval_config(config).seed


def test_plan_eval_with_the_segmask_keeps_fast_and_cem_draws_on_the_object(run, meshes,
                                                                            tmp_path, capsys):
    """segmask: true renders each trial's object mask and passes it; with segmask_tries the
    mixture draws off it are rejected, so every planned centre is on the object."""
    from plan.evaluate import object_mask, trial_scene
    from plan.policy import on_segmask

    report, records, model, objects, seed = _small_eval(
        run, meshes, tmp_path, capsys, "fast,cem,oracle",
        "oracle_candidates: 30\ngrid_trials: 1\nsegmask: true\n"
        "plan: {cem: {num_seed_samples: 30, num_gmm_samples: 20, segmask_tries: 100},"
        " fast: {num_seed_samples: 20, num_gmm_samples: 10}, sampler: {width_depth: object}}\n")
    assert report["policies"]["fast"]["mean_network_evaluations"] <= 20 + 2 * 10
    planned = [r for r in records if r["planned"] and r["policy"] in ("fast", "cem")]
    assert planned
    for r in planned:
        mask = object_mask(trial_scene(r["trial"], objects, model, seed))
        grasp = ImageGrasps.make([r["center"]], [r["angle"]], [r["depth"]])
        assert on_segmask(grasp, mask).all()


def test_plan_grasp_fast_policy(run, scene, capsys):
    assert plan_main(["grasp", "--model", str(run), "--depth", str(scene / "depth.npy"),
                      "--intr", str(scene / "camera.intr"), "--segmask", str(scene / "mask.npy"),
                      "--policy", "fast", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["policy"] == "fast" and 0 < plan["evaluations"] <= 100 + 2 * 50


def test_plan_eval_with_free_space_plans_only_grasps_clear_of_the_image(run, meshes, tmp_path,
                                                                        capsys):
    from plan.evaluate import trial_scene
    from plan.grasps import clear_of_surface

    report, records, model, objects, seed = _small_eval(
        run, meshes, tmp_path, capsys, "cem,rank,random",
        "oracle_candidates: 30\ngrid_trials: 1\n"
        "plan: {free_space: true, rank_samples: 40,"
        " cem: {num_seed_samples: 30, num_gmm_samples: 20}}\n")
    assert report["policies"]["rank"]["mean_network_evaluations"] <= 40
    scored = [r for r in records if r["planned"] and r["policy"] in ("cem", "rank")
              and r["predicted"] > 0]  # a grasp scored 0 is the check's: every candidate failed it
    assert scored
    clearance = model.build.grasps.table_clearance
    for r in scored:
        scene = trial_scene(r["trial"], objects, model, seed)
        grasp = ImageGrasps.make([r["center"]], [r["angle"]], [r["depth"]])
        assert clear_of_surface(scene.depth, scene.intr, grasp, model.build.gripper, clearance)[0]


def _second_run(run, tmp_path):
    """Another network on the run's dataset (3 steps, seed 1): an ensemble's second member."""
    data = json.loads((run / "config.json").read_text())["data"]
    other = tmp_path / "other"
    assert train_main(["fit", "--data", data, "--split", "object", "--arch", "gqcnn2",
                       "--batch-size", "16", "--workers", "0", "--device", "cpu", "--aug", "none",
                       "--steps", "3", "--seed", "1", "--out", str(other)]) == 0
    return other


def test_an_ensemble_scores_the_mean_of_its_runs(run, tmp_path, capsys):
    from plan.model import load_planning_model

    other = _second_run(run, tmp_path)
    one, two = load_planning_model(run, "cpu"), load_planning_model(other, "cpu")
    both = load_planning_model(f"{run},{other}", "cpu")
    assert both.name == f"{run},{other}" and one.name == str(run)
    rng = np.random.default_rng(0)
    images = rng.uniform(0.6, 0.7, (5, 16, 16)).astype(np.float32)
    z = rng.uniform(0.6, 0.7, 5).astype(np.float32)
    expected = (one.predict(images, z) + two.predict(images, z)) / 2
    np.testing.assert_allclose(both.predict(images, z), expected, rtol=1e-6)
    assert not np.allclose(one.predict(images, z), two.predict(images, z))  # two networks
    # the objects any run trained on are the ensemble's (the seeds' object splits differ)
    assert both.training_object_ids() == one.training_object_ids() | two.training_object_ids()


def _candidates_module():
    return benchmark_module("plan_candidates")


def test_candidate_tables_hold_rank50s_candidates_and_pick(run, meshes, tmp_path, capsys):
    """benchmarks/plan_candidates.py draws rank50's candidates: the best-scored of its first 50
    is the grasp `plan eval --policy rank50` planned, trial by trial; a rerun recomputes nothing."""
    from plan.evaluate import trial_scene
    from plan.grasps import lift_grasps
    from plan.model import load_planning_model

    candidates = _candidates_module()
    model = load_planning_model(run, "cpu")
    objects, _ = load_heldout(meshes, model)
    evaluated = tmp_path / "eval"
    assert plan_main(["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "4",
                      "--policy", "rank50", "--out", str(evaluated), "--quality-samples", "10",
                      "--no-free-space"]) == 0  # the network's own pick, unchecked
    out = tmp_path / "cands"
    args = ["--model", str(run), "--meshes", str(meshes), "--trials", "4", "--out", str(out),
            "--candidates", "70", "--samples", "10"]
    assert candidates.main(args) == 0
    records = [json.loads(line) for line in (evaluated / "trials.jsonl").read_text().splitlines()]
    for r in records:
        with np.load(out / "trials" / f"{r['trial']:05d}.npz") as t:
            assert len(t["scores"][0]) > 0
            best = int(np.argmax(t["scores"][0][:50]))
            np.testing.assert_allclose(t["centers"][best], r["center"])
            assert t["angles"][best] == pytest.approx(r["angle"])
            assert t["depths"][best] == pytest.approx(r["depth"])
            assert t["scores"][0][best] == pytest.approx(r["predicted"], rel=1e-5)
            # what a candidate meets, part by part, is what the checker finds part by part
            scene = trial_scene(r["trial"], objects, model, 0)
            obj = objects[scene.object_index]
            grasps = ImageGrasps.make(t["centers"], t["angles"], t["depths"])
            lifted, _, rotations = lift_grasps(grasps, scene.intr, scene.camera_pose,
                                               obj.transforms[scene.pose_index])
            clears_table, hits_object = obj.checker.executed_collisions(
                lifted, rotations, obj.transforms[scene.pose_index])
            np.testing.assert_array_equal(t["collides_with"] == candidates.TABLE, ~clears_table)
            np.testing.assert_array_equal(t["collides_with"] == candidates.OBJECT, hits_object)
            np.testing.assert_array_equal(t["collides_with"] == candidates.FREE,
                                          t["collision_free"])
    rep = json.loads((out / "report.json").read_text())
    for k, oracle in rep["oracle"].items():  # no scorer beats a success among the first K
        assert rep["models"][str(run)]["best_of"][k]["success"] <= oracle
    before = {p.name: p.stat().st_mtime_ns for p in (out / "trials").iterdir()}
    assert candidates.main(args) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "trials").iterdir()} == before
    assert json.loads((out / "report.json").read_text()) == rep
    capsys.readouterr()
    # other settings on the same --out, and a folder without meshes: one sentence, exit 2
    assert candidates.main([*args[:-1], "20"]) == 2
    assert candidates.main([*args[:2], "--meshes", str(tmp_path / "none"), *args[4:]]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 2 and "--out" in errors[0] and "--meshes" in errors[1]
    # a second run after the first scores the tables' candidates without judging them again
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("best.pt", "config.json", "normalisation.json", "split.json"):
        (copy / name).write_bytes((run / name).read_bytes())
    before = {}
    for path in (out / "trials").iterdir():
        with np.load(path) as t:
            before[path.name] = {k: t[k] for k in t.files}
    assert candidates.main(["--model", f"{run},{copy}", *args[2:]]) == 0
    for name, old in before.items():
        with np.load(out / "trials" / name) as t:
            assert len(t["scores"]) == 2
            np.testing.assert_allclose(t["scores"][1], t["scores"][0], atol=1e-6)  # one network
            for key, value in old.items():
                if key != "scores":
                    np.testing.assert_array_equal(t[key], value)
    capsys.readouterr()
    assert candidates.main(["--model", str(copy), *args[2:]]) == 2  # not the tables' first run
    assert f"scored with --model {run},{copy}; give those runs first" in capsys.readouterr().err
    # tables written before a config key existed resume while the key keeps its default
    stored = json.loads((out / "settings.json").read_text())
    del stored["config"]["plan"]["rerank"]
    (out / "settings.json").write_text(json.dumps(stored))
    assert candidates.main(["--model", f"{run},{copy}", *args[2:]]) == 0
    # a table written before the contact angle existed gets it, without judging it again
    from plan.rerank import jaw_contact_angles

    name = sorted(before)[0]
    with np.load(out / "trials" / name) as t:
        older = {k: t[k] for k in t.files if k != "contact_angle"}
    np.savez(out / "trials" / name, **older)
    assert candidates.main(["--model", f"{run},{copy}", *args[2:]]) == 0
    with np.load(out / "trials" / name) as t:
        scene = trial_scene(int(t["trial"]), objects, model, 0)
        grasps = ImageGrasps.make(t["centers"], t["angles"], t["depths"])
        np.testing.assert_allclose(t["contact_angle"], jaw_contact_angles(
            scene.depth, scene.intr, grasps, model.max_width))
        assert ((t["contact_angle"] >= 0) & (t["contact_angle"] <= 90)).all()
        np.testing.assert_array_equal(t["robust_quality"], older["robust_quality"])


def test_candidate_report_on_known_tables():
    """Two trials by hand: picks with and without the free-space check, the oracle and random
    at K, and the AUCs pooled and within a trial."""
    candidates = _candidates_module()

    def table(scores, free, quality, clear):
        return {"scores": np.array([scores]), "collision_free": np.array(free),
                "robust_quality": np.array(quality), "clear": np.array(clear)}

    tables = [table([0.9, 0.2, 0.5], [False, True, True], [0.0, 0.004, 0.001],
                    [False, True, True]),
              table([0.1, 0.8], [True, True], [0.0015, 0.003], [True, True])]
    rep = candidates.report(tables, ["net"], 0.002)
    m = rep["models"]["net"]
    # trial 1 picks the colliding 0.9 (the check turns it to the 0.5 that holds too little);
    # trial 2 picks the 0.8 that succeeds
    assert m["best_of"]["10"]["success"] == 0.5 and m["best_of"]["10"]["collides"] == 0.5
    assert m["best_of_with_check"]["10"]["success"] == 0.5
    assert m["best_of_with_check"]["10"]["holds_below"] == 0.5
    assert rep["oracle"]["10"] == 1.0
    assert rep["random"]["10"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    # successes score 0.2 and 0.8 against 0.9, 0.5, 0.1: 3 of 6 pairs in order
    assert m["auc_success"] == pytest.approx(0.5)
    assert m["mean_within_trial_auc"] == pytest.approx(0.5)  # trial 1: 0, trial 2: 1
    assert rep["candidate_success_rate"] == pytest.approx(2 / 5)


def test_a_fitted_reranker_picks_rank50s_grasp_by_its_weights(run, meshes, scene, tmp_path,
                                                               capsys):
    """plan_candidates.py --fit-rerank writes the planner's second stage for the model; `plan
    eval --rerank` then picks, of rank50's candidates, the one its weights put first (the
    candidate tables' scores and cues, recomputed by hand); another network refuses the file."""
    from plan.rerank import INPUTS, rerank_inputs

    candidates = _candidates_module()
    config = tmp_path / "mask.yaml"
    config.write_text("segmask: true\n")  # the planner's mask is then the tables' mask
    out, rerank = tmp_path / "cands", tmp_path / "rerank.json"
    assert candidates.main(["--model", str(run), "--meshes", str(meshes), "--trials", "4",
                            "--out", str(out), "--candidates", "70", "--samples", "10",
                            "--config", str(config), "--fit-rerank", str(rerank)]) == 0
    assert "rerank weights" in capsys.readouterr().out
    fitted = json.loads(rerank.read_text())
    assert fitted["inputs"] == list(INPUTS) and fitted["candidates"] > 0
    weights = np.array(fitted["weights"])
    evaluated = tmp_path / "eval"
    evaluate = ["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "4",
                "--policy", "rank50", "--out", str(evaluated), "--quality-samples", "10",
                "--no-free-space", "--rerank", str(rerank), "--config", str(config)]
    assert plan_main(evaluate) == 0
    for line in (evaluated / "trials.jsonl").read_text().splitlines():
        r = json.loads(line)
        with np.load(out / "trials" / f"{r['trial']:05d}.npz") as t:
            x = rerank_inputs(t["scores"][0][:50], t["centroid_distance"][:50],
                              t["axis_alignment"][:50], t["depth_offset"][:50],
                              t["contact_angle"][:50])
            best = int(np.argmax(x @ weights))
            np.testing.assert_allclose(t["centers"][best], r["center"])
            assert r["predicted"] == pytest.approx(1 / (1 + np.exp(-x[best] @ weights)), rel=1e-4)
    capsys.readouterr()
    # the same file resumes, also an evaluation written before the weights were recorded; the
    # file fitted again to other weights is another second stage
    assert plan_main(evaluate) == 0
    stored = json.loads((evaluated / "settings.json").read_text())
    assert stored["rerank_weights"]["weights"] == fitted["weights"]
    del stored["rerank_weights"]
    (evaluated / "settings.json").write_text(json.dumps(stored))
    assert plan_main(evaluate) == 0
    fitted["weights"][0] += 0.5
    rerank.write_text(json.dumps(fitted))
    capsys.readouterr()
    assert plan_main(evaluate) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "rerank file's weights" in err and "--out" in err
    other = tmp_path / "other"
    other.mkdir()
    for name in ("config.json", "normalisation.json", "split.json"):
        (other / name).write_bytes((run / name).read_bytes())
    (other / "best.pt").write_bytes((run / "best.pt").read_bytes() + b"\0")  # another network
    assert plan_main(["grasp", "--model", str(other), "--depth", str(scene / "depth.npy"),
                      "--intr", str(scene / "camera.intr"), "--rerank", str(rerank)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--model" in err and "fit one for this model" in err


def test_a_reranker_fitted_for_an_ensemble_serves_that_ensemble_only(run, meshes, tmp_path,
                                                                      capsys):
    """`--fit-for RUN,RUN` fits the second stage on the mean of the runs' probabilities (the
    ensemble's score) and records the ensemble's digest: `plan eval --model RUN,RUN` plans
    with it, either run alone refuses it."""
    from plan.rerank import rerank_inputs

    other = _second_run(run, tmp_path)
    candidates = _candidates_module()
    out, rerank = tmp_path / "cands", tmp_path / "rerank.json"
    both = f"{run},{other}"
    args = ["--model", both, "--meshes", str(meshes), "--trials", "3", "--out", str(out),
            "--candidates", "40", "--samples", "5"]
    assert candidates.main([*args, "--fit-for", f"{run},{tmp_path / 'nowhere'}",
                            "--fit-rerank", str(rerank)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--fit-for" in err and not rerank.exists()
    assert candidates.main([*args, "--fit-for", both, "--fit-rerank", str(rerank)]) == 0
    fitted = json.loads(rerank.read_text())
    assert fitted["run"] == both
    x, y = [], []
    for path in sorted((out / "trials").glob("*.npz")):
        with np.load(path) as t:
            clear = t["clear"]
            x.append(rerank_inputs(t["scores"].mean(0), t["centroid_distance"],
                                   t["axis_alignment"], t["depth_offset"],
                                   t["contact_angle"])[clear])
            y.append((t["collision_free"] & (t["robust_quality"] > fitted["threshold"]))[clear])
    assert fitted["candidates"] == sum(len(v) for v in y)
    expected = candidates.fit_logistic(np.concatenate(x), np.concatenate(y).astype(float))
    np.testing.assert_allclose(fitted["weights"], expected, rtol=1e-6, atol=1e-9)
    capsys.readouterr()
    evaluate = ["eval", "--meshes", str(meshes), "--trials", "2", "--policy", "rank50",
                "--quality-samples", "5", "--rerank", str(rerank)]
    assert plan_main([*evaluate, "--model", both, "--out", str(tmp_path / "eval")]) == 0
    for alone in (run, other):
        capsys.readouterr()
        assert plan_main([*evaluate, "--model", str(alone),
                          "--out", str(tmp_path / f"eval-{alone.name}")]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "fit one for this model" in err


def test_free_space_flag_sets_and_overrides_the_configs_key(run, scene, meshes, tmp_path,
                                                            capsys):
    """`--free-space` turns the check on (the grasp planned is clear of the image's surfaces, and
    fewer grasps reach the network than were drawn); `--no-free-space` wins over a config's
    free_space: true, and plan eval records the flag's value in settings.json."""
    from plan.grasps import clear_of_surface
    from plan.images import inpaint, read_intrinsics
    from plan.model import load_planning_model

    args = ["grasp", "--model", str(run), "--depth", str(scene / "depth.npy"),
            "--intr", str(scene / "camera.intr"), "--policy", "rank", "--json"]
    assert plan_main([*args, "--free-space"]) == 0
    checked = json.loads(capsys.readouterr().out)
    depth = inpaint(np.load(scene / "depth.npy"), 0.5)
    intr = read_intrinsics(scene / "camera.intr", None, depth.shape)
    model = load_planning_model(run, "cpu")
    grasp = ImageGrasps.make([[checked["center_px"]["row"], checked["center_px"]["col"]]],
                             [checked["angle_rad"]], [checked["depth_m"]])
    assert clear_of_surface(depth, intr, grasp, model.build.gripper,
                            model.build.grasps.table_clearance)[0]
    assert checked["evaluations"] < checked["candidates"]
    config = tmp_path / "fs.yaml"
    config.write_text("free_space: true\n")
    assert plan_main([*args, "--config", str(config), "--no-free-space"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["evaluations"] == plain["candidates"]
    for flag, expected in (("--no-free-space", False), ("--free-space", True)):
        out = tmp_path / f"eval{flag}"
        config.write_text(f"oracle_candidates: 10\ngrid_trials: 1\n"
                          f"plan: {{free_space: {str(not expected).lower()}, rank_samples: 10}}\n")
        assert plan_main(["eval", "--model", str(run), "--meshes", str(meshes), "--trials", "1",
                          "--policy", "rank", "--out", str(out), "--config", str(config),
                          "--quality-samples", "5", flag]) == 0
        settings = json.loads((out / "settings.json").read_text())
        assert settings["config"]["plan"]["free_space"] is expected
        assert settings["config"]["plan"]["rank_samples"] == 10  # the config's other keys stay
    capsys.readouterr()


def test_scoring_over_symmetric_views_is_the_mean_over_the_turned_crops(run, scene):
    from plan.config import PlanConfig
    from plan.grasps import sample_image_grasps
    from plan.images import inpaint, read_intrinsics
    from plan.model import load_planning_model, symmetric_views

    model = load_planning_model(run, "cpu")
    depth = inpaint(np.load(scene / "depth.npy"), 0.5)
    intr = read_intrinsics(scene / "camera.intr", None, depth.shape)
    grasps, _ = sample_image_grasps(depth, intr, 20, PlanConfig().sampler, model.max_width,
                                    np.random.default_rng(0))
    assert len(grasps) > 5
    images, z = model.crops(depth, intr, grasps)
    one = model.scorer(depth, intr)(grasps)
    two = model.scorer(depth, intr, views=2)(grasps)
    expected = (model.predict(images, z) + model.predict(images[:, ::-1, ::-1], z)) / 2
    np.testing.assert_allclose(two, expected, rtol=1e-5)
    np.testing.assert_allclose(one, model.predict(images, z), rtol=1e-6)
    four = model.scorer(depth, intr, views=4)(grasps)
    np.testing.assert_allclose(four, model.predict(symmetric_views(images, 4), np.tile(z, 4))
                               .reshape(4, -1).mean(0), rtol=1e-5)
    # the turned grasp (jaws swapped) scores alike with two views, up to interpolation
    swapped = ImageGrasps.make(grasps.centers, grasps.angles + np.pi, grasps.depths)
    assert np.median(np.abs(model.scorer(depth, intr, views=2)(swapped) - two)) < 1e-4


@pytest.mark.parametrize("tilt", [0.0, 12.0])
def test_plan_scene_tilts_the_camera_as_asked(tilt, tmp_path, capsys):
    """The table plane back-projected from `plan scene --tilt` depth is `tilt` degrees from the
    optical axis; a tilt past what sees the table is one sentence."""
    from plan.images import read_intrinsics

    out = tmp_path / "scene"
    mesh = str(Path(__file__).resolve().parents[1] / "meshes" / "jenga.obj")
    assert plan_main(["scene", "--mesh", mesh, "--out", str(out), "--tilt", str(tilt)]) == 0
    assert f"camera tilted {tilt:.1f} deg" in capsys.readouterr().out
    depth = np.load(out / "depth.npy")
    fx, fy, cx, cy = read_intrinsics(out / "camera.intr", None, depth.shape)
    import cv2

    table = cv2.imread(str(out / "segmask.png"), cv2.IMREAD_UNCHANGED) == 0
    v, u = np.nonzero(table)
    z = depth[v, u]
    points = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1)
    normal = np.linalg.svd(points - points.mean(0), full_matrices=False)[2][-1]
    assert abs(np.degrees(np.arccos(abs(normal[2]))) - tilt) < 0.05
    assert plan_main(["scene", "--mesh", mesh, "--out", str(out), "--tilt", "85"]) == 2
    assert "--tilt 85" in capsys.readouterr().err


def test_rank_rows_scores_rows_over_their_symmetric_views(run, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from rank_rows import scores

    rng = np.random.default_rng(1)
    rows = {"depth_ims": rng.uniform(0.6, 0.7, (600, 16, 16)).astype(np.float32),
            "grasp_depth": rng.uniform(0.6, 0.7, 600).astype(np.float32),
            "label": np.zeros(600, np.int64)}
    one = scores(run, rows, batch=256)
    turned = scores(run, dict(rows, depth_ims=np.ascontiguousarray(rows["depth_ims"][:, ::-1, ::-1])),
                    batch=256)
    two = scores(run, rows, batch=256, views=2)
    sigmoid = lambda x: 1 / (1 + np.exp(-x.astype(np.float64)))  # noqa: E731
    p = (sigmoid(one) + sigmoid(turned)) / 2
    assert two.shape == (600,)
    np.testing.assert_allclose(two, np.log(p / (1 - p)), rtol=1e-5, atol=1e-5)
