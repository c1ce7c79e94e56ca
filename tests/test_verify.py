"""`datagen verify` and the repair of damaged shards by a resumed `datagen build`."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

import datagen.build
import datagen.executors
from datagen.build import BuildRun, build_dataset
from datagen.cli import main
from datagen.config import from_dict
from datagen.manifest import Manifest
from datagen.schema import ADDED_IN
from datagen.seeding import derive_id
from datagen.shards import file_sha256, read_manifest
from datagen.verify import verify_dataset

# 100 rows per shard; the three meshes give some 350 rows (broken.obj is skipped), so 3 or more
# shards. How many rows each object gives depends on the CPU's floating-point kernels, so the
# expectations below come from the manifest of the build itself (`objects_in_shard`).
SMALL = {"render": {"images_per_pose": 3}, "grasps": {"target_num_grasps": 25},
         "shards": {"rows_per_shard": 100}}
SHARD_1 = "shards/shard-00001.h5"


def objects_in_shard(manifest: dict, index: int) -> list[str]:
    """The mesh files whose rows shard `index` holds, in order, from the manifest's counts."""
    start = sum(entry["rows"] for entry in manifest["shards"][:index])
    stop = start + manifest["shards"][index]["rows"]
    files, offset = [], 0
    for o in manifest["objects"]:
        if o["datapoints"] and offset < stop and offset + o["datapoints"] > start:
            files.append(o["file"])
        offset += o["datapoints"] or 0
    return files


@pytest.fixture(scope="module")
def reference(meshes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("verify") / "data"
    build_dataset(meshes, out, from_dict(SMALL), workers=1, progress=False)
    return out


@pytest.fixture
def copy(reference, tmp_path) -> Path:
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _rewrite_shard(folder: Path, index: int, change, version: int | None = None) -> None:
    """Write shard `index` again with its rows changed by `change(rows)` (and attrs
    schema_version set to `version`), and record the new file in the manifest, so that only the
    contents checks can find what changed."""
    manifest = Manifest.read(folder)
    entry = manifest.shards[index]
    with h5py.File(folder / entry.file, "r") as f:
        rows = {name: f[name][()] for name in f}
        version = version or int(f.attrs["schema_version"])
    change(rows)
    with h5py.File(folder / entry.file, "w") as f:
        f.attrs["schema_version"] = version
        f.attrs["label_threshold"] = manifest.label_threshold
        for name, arr in rows.items():
            f.create_dataset(name, data=arr)
    entry.sha256 = file_sha256(folder / entry.file)
    entry.bytes = (folder / entry.file).stat().st_size
    manifest.write(folder)


def test_clean_dataset_verifies(reference, capsys):
    manifest = read_manifest(reference)
    report = verify_dataset(reference)
    assert report.ok and report.damaged == [] and report.problems == []
    assert [s.file for s in report.shards] == [e["file"] for e in manifest["shards"]]
    rows = sum(o["datapoints"] or 0 for o in manifest["objects"])
    assert len(manifest["shards"]) >= 3
    assert report.rows == manifest["totals"]["datapoints"] == rows
    assert main(["verify", str(reference), "--quiet"]) == 0
    assert (f"{len(manifest['shards'])} shards, {rows} datapoints, schema 3: every shard matches"
            in capsys.readouterr().out)


def test_manifest_records_the_platform_and_verify_prints_it(reference, capsys):
    from datagen.machine import platform_key, platform_record

    manifest = read_manifest(reference)
    here = platform_key()
    assert manifest["platforms"] == {here: json.loads(json.dumps(platform_record()))}
    assert {o["platform"] for o in manifest["objects"]} == {here}
    assert all(o["node"] for o in manifest["objects"])
    assert "platform_record" not in manifest["objects"][0]  # moved into `platforms`
    assert main(["verify", str(reference), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"built on platform {here}: {platform_record()['cpu']}" in out
    assert f"{len(manifest['objects'])} objects on" in out


ELSEWHERE = "0123456789ab"


def _as_if_built_elsewhere(folder: Path) -> str:
    """Record every object as computed on another platform and shard 1 as holding other bytes
    than this machine computes (a sha256 nobody has); returns shard 1's true sha256."""
    record = json.loads((folder / "manifest.json").read_text())
    record["platforms"][ELSEWHERE] = {"cpu": "Another CPU", "simd": "x86-64-v3", "python": "3.11",
                                      "versions": {"numpy": "2.0.0"}}
    for o in record["objects"]:
        o["platform"] = ELSEWHERE
    entry = record["shards"][1]
    true_sha, entry["sha256"] = entry["sha256"], "0" * 64
    (folder / "manifest.json").write_text(json.dumps(record))
    return true_sha


def test_repair_on_another_platform_says_so_then_rewrites_behind_a_flag(meshes, reference, copy,
                                                                        capsys):
    from datagen.machine import platform_key

    true_sha = _as_if_built_elsewhere(copy)
    before = (copy / SHARD_1).read_bytes()
    with pytest.raises(datagen.build.BuildError, match="--repair-on-this-platform") as refused:
        build_dataset(meshes, copy, from_dict(SMALL), workers=1, progress=False)
    assert f"computed on another platform ({ELSEWHERE} (Another CPU" in str(refused.value)
    assert (copy / SHARD_1).read_bytes() == before  # nothing already written is lost
    assert not list((copy / "shards").glob("*.rebuilt"))

    config = copy.parent / "small.yaml"
    config.write_text(json.dumps(SMALL))  # JSON is YAML
    assert main(["build", "--meshes", str(meshes), "--out", str(copy), "--config", str(config),
                 "--workers", "1", "--repair-on-this-platform"]) == 0
    assert "with rows computed on this platform" in capsys.readouterr().out
    manifest, original = read_manifest(copy), read_manifest(reference)
    shard = manifest["shards"][1]
    assert shard["sha256"] == true_sha == _sha256(copy / SHARD_1)
    assert shard["history"] == [{"sha256": "0" * 64, "bytes": shard["bytes"],
                                 "platform": ELSEWHERE}]
    # The other shards holding those objects were rewritten with the same bytes: no history.
    assert [e["sha256"] for e in manifest["shards"]] == [e["sha256"] for e in original["shards"]]
    assert sum("history" in e for e in manifest["shards"]) == 1
    rebuilt = objects_in_shard(manifest, 1)
    assert {o["file"]: o["platform"] for o in manifest["objects"] if o["datapoints"]} == {
        o["file"]: platform_key() if o["file"] in rebuilt else ELSEWHERE
        for o in manifest["objects"] if o["datapoints"]}
    assert set(manifest["platforms"]) == {ELSEWHERE, platform_key()}
    assert manifest["totals"] == original["totals"]
    assert verify_dataset(copy).ok


def test_repair_with_other_bytes_on_the_same_platform_is_refused(meshes, copy):
    record = json.loads((copy / "manifest.json").read_text())
    record["shards"][1]["sha256"] = "0" * 64
    (copy / "manifest.json").write_text(json.dumps(record))
    with pytest.raises(datagen.build.BuildError, match="on the platform that built it"):
        build_dataset(meshes, copy, from_dict(SMALL), workers=1, progress=False,
                      repair_platform=True)
    assert not list((copy / "shards").glob("*.rebuilt"))


def test_manifest_records_mesh_files_relative_to_the_meshes_folder(reference):
    manifest = read_manifest(reference)
    assert manifest["meshes"] == ["bread.stl", "broken.obj", "duck.obj", "jenga.obj"]
    assert [o["file"] for o in manifest["objects"]] == manifest["meshes"]
    assert all("bytes" in entry for entry in manifest["shards"])


@pytest.mark.parametrize("damage, status", [(_truncate, "damaged"), (Path.unlink, "missing"),
                                            (_flip_byte, "damaged")])
def test_damaged_shard_is_named_then_rebuilt_byte_identical(meshes, reference, copy, damage,
                                                            status, capsys, monkeypatch):
    original = _sha256(reference / SHARD_1)
    damage(copy / SHARD_1)
    assert main(["verify", str(copy), "--quiet"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{SHARD_1}: {status}")
    assert not any(line.startswith(("shards/shard-00000", "shards/shard-00002")) for line in lines)
    shards = read_manifest(reference)["shards"]
    assert f"1 of {len(shards)} shards damaged or missing" in lines[-1]
    assert main(["verify", str(copy), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["damaged"] == [SHARD_1]
    assert [s["status"] for s in report["shards"]] == ["ok", status] + ["ok"] * (len(shards) - 2)

    # The rerun rebuilds exactly the objects whose rows shard 1 holds.
    staged = []
    stage = datagen.executors.stage_object
    monkeypatch.setattr(datagen.executors, "stage_object",
                        lambda path, *args: (staged.append(Path(path).name), stage(path, *args)))
    untouched = {e["file"]: (copy / e["file"]).stat().st_mtime_ns for e in shards
                 if e["file"] != SHARD_1}
    run = BuildRun()
    build_dataset(meshes, copy, from_dict(SMALL), workers=1, progress=False, run=run)
    assert staged == objects_in_shard(read_manifest(reference), 1)
    assert run.shards_repaired == [SHARD_1] and run.objects_built == 0
    assert _sha256(copy / SHARD_1) == original
    assert {name: (copy / name).stat().st_mtime_ns for name in untouched} == untouched
    assert read_manifest(copy)["shards"] == read_manifest(reference)["shards"]
    assert not (copy / ".staging").exists()
    assert verify_dataset(copy).ok


def test_every_shard_gone_is_rebuilt(meshes, reference, copy):
    shutil.rmtree(copy / "shards")
    assert verify_dataset(copy).damaged == [e["file"] for e in read_manifest(reference)["shards"]]
    run = BuildRun()
    build_dataset(meshes, copy, from_dict(SMALL), workers=2, progress=False, run=run)
    assert len(run.shards_repaired) == len(read_manifest(reference)["shards"])
    for entry in read_manifest(reference)["shards"]:
        assert _sha256(copy / entry["file"]) == _sha256(reference / entry["file"])


def test_cli_resume_reports_nothing_left_or_the_repair(meshes, copy, tmp_path, capsys):
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps(SMALL))  # JSON is YAML
    command = ["build", "--meshes", str(meshes), "--out", str(copy), "--config", str(config),
               "--workers", "1"]
    assert main(command) == 0
    out = capsys.readouterr().out
    shards = len(read_manifest(copy)["shards"])
    assert f"nothing left to do: {copy} is complete and its {shards} shards match" in out
    assert "datapoints/s" not in out
    _flip_byte(copy / "shards/shard-00002.h5")
    assert main(command) == 0
    out = capsys.readouterr().out
    assert "rebuilt 1 damaged or missing shard (shards/shard-00002.h5), byte-identical" in out
    assert "datapoints/s" not in out


def test_moved_dataset_and_meshes_verify_and_resume(meshes, reference, tmp_path):
    moved_meshes = tmp_path / "elsewhere" / "objects"
    moved = tmp_path / "shared" / "dataset"
    shutil.copytree(meshes, moved_meshes)
    shutil.copytree(reference, moved)
    (moved / "shards" / "shard-00000.h5").unlink(missing_ok=True)
    assert verify_dataset(moved).damaged == ["shards/shard-00000.h5"]
    run = BuildRun()
    build_dataset(moved_meshes, moved, from_dict(SMALL), workers=1, progress=False, run=run)
    assert run.shards_repaired == ["shards/shard-00000.h5"]
    assert _sha256(moved / "shards/shard-00000.h5") == _sha256(reference / "shards/shard-00000.h5")
    assert verify_dataset(moved).ok


def test_manifest_with_full_mesh_paths_still_resumes(meshes, copy):
    """Manifests written before relative paths hold the mesh paths as given to --meshes."""
    record = json.loads((copy / "manifest.json").read_text())
    record["meshes"] = [str(meshes / name) for name in record["meshes"]]
    for o in record["objects"]:
        o["file"] = str(meshes / o["file"])
    (copy / "manifest.json").write_text(json.dumps(record))
    assert verify_dataset(copy).ok
    _truncate(copy / SHARD_1)
    run = BuildRun()
    build_dataset(meshes, copy, from_dict(SMALL), workers=1, progress=False, run=run)
    assert run.shards_repaired == [SHARD_1]
    manifest = read_manifest(copy)
    assert manifest["meshes"] == ["bread.stl", "broken.obj", "duck.obj", "jenga.obj"]
    assert [o["file"] for o in manifest["objects"]] == manifest["meshes"]


def test_rebuilt_shard_of_a_changed_mesh_is_refused(meshes, copy, tmp_path):
    changed = tmp_path / "changed"
    shutil.copytree(meshes, changed)
    (changed / "duck.obj").write_text((changed / "duck.obj").read_text() + "\n# edited\n")
    _truncate(copy / SHARD_1)
    damaged = (copy / SHARD_1).read_bytes()
    with pytest.raises(datagen.build.BuildError, match="duck.obj is not the file"):
        build_dataset(changed, copy, from_dict(SMALL), workers=1, progress=False)
    assert (copy / SHARD_1).read_bytes() == damaged  # nothing already written is lost


def test_nan_values_are_found(copy):
    def poison(rows):
        rows["grasp_depth"][[3, 7, 11]] = [np.nan, np.inf, -np.inf]

    _rewrite_shard(copy, 1, poison)
    report = verify_dataset(copy)
    assert report.damaged == [SHARD_1]
    assert report.shards[1].problems == ["grasp_depth: 3 NaN or inf values"]


def test_ids_and_labels_are_checked_against_the_manifest(copy):
    def scramble(rows):
        rows["object_id"][0] = other  # a row claims to be another object's
        rows["pose_id"][5] = 12345
        rows["label"][[1, 2]] ^= 1

    manifest = read_manifest(copy)
    first = objects_in_shard(manifest, 1)[0]
    other = next(o["object_id"] for o in manifest["objects"]
                 if o["datapoints"] and o["file"] != first)
    _rewrite_shard(copy, 1, scramble)
    problems = verify_dataset(copy).shards[1].problems
    assert problems == [
        "label: 2 rows disagree with robust_quality > 0.002",
        "object_id: 1 rows (first: row 0) are not the object the manifest lists at that row",
        # Row 0's pose, grasp and image belong to its own object, not to the one it now claims.
        "pose_id: 2 rows carry an id that their object does not have",
        "grasp_id: 1 rows carry an id that their object does not have",
        "image_id: 1 rows carry an id that their object does not have",
    ]


def test_wrong_fields_are_named(copy):
    def reshape(rows):
        del rows["robust_std_err"]
        rows["hand_pose"] = rows["hand_pose"][:, :6]

    _rewrite_shard(copy, 2, reshape)
    problems = verify_dataset(copy).shards[2].problems
    n = read_manifest(copy)["shards"][2]["rows"]
    assert problems[0] == "missing fields robust_std_err"
    assert problems[1].startswith(f"hand_pose: float32 ({n}, 6), expected float32 ({n}, 7)")


def _positional_grasp_ids(folder: Path, record: dict) -> dict[int, int]:
    """Each schema-3 grasp id of the dataset -> the id schema 1 and 2 gave the same grasp:
    derive_id("grasp", object, place of the grasp among the object's grasps, by candidate)."""
    grasps = record["config"]["grasps"]
    candidates = grasps["num_surface_samples"] * grasps["num_cone_samples"]
    seen = set()
    for entry in record["shards"]:
        with h5py.File(folder / entry["file"], "r") as f:
            seen.update(zip(f["object_id"][()].tolist(), f["grasp_id"][()].tolist()))
    renamed = {}
    for oid in {oid for oid, _ in seen}:
        keys = {derive_id("grasp", oid, k): k for k in range(candidates)}
        mine = sorted((keys[g], g) for o, g in seen if o == oid)
        renamed.update({g: derive_id("grasp", oid, place) for place, (_, g) in enumerate(mine)})
    return renamed


def test_schema_1_dataset_verifies(copy):
    """A dataset of schema 1 (no robust_samples, robust_std_err) is checked against schema 1."""
    record = json.loads((copy / "manifest.json").read_text())
    record["schema_version"] = 1
    (copy / "manifest.json").write_text(json.dumps(record))
    # Schema 1 and 2 named a grasp by its place among the object's kept grasps (schema 3: by
    # its sampler candidate), so the ids are renamed too.
    positional = _positional_grasp_ids(copy, record)

    def as_schema_1(rows):
        for name in ADDED_IN:
            rows.pop(name)
        rows["grasp_id"] = np.array([positional[g] for g in rows["grasp_id"]], dtype=np.int64)

    for index in range(len(record["shards"])):
        _rewrite_shard(copy, index, as_schema_1, version=1)
    report = verify_dataset(copy)
    assert report.schema_version == 1 and report.ok, report.to_dict()
    # A schema-2 field in a schema-1 dataset, or a shard that says schema 2, is not what the
    # manifest says.
    n = record["shards"][0]["rows"]
    _rewrite_shard(copy, 0, lambda rows: rows.update(robust_samples=np.zeros(n, np.int32)),
                   version=2)
    assert verify_dataset(copy).shards[0].problems == [
        "attrs schema_version is 2, the manifest's is 1",
        "fields not in schema 1: robust_samples",
    ]


def test_verify_refuses_a_folder_without_manifest(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    assert "no manifest.json" in capsys.readouterr().err


def test_damaged_shard_of_an_interrupted_build_is_rebuilt_on_resume(meshes, tmp_path,
                                                                    monkeypatch):
    """A build stopped before jenga (the last mesh) has written the full shards of bread's and
    duck's rows; the cursor points into the object whose rows did not all fit. A damaged shard
    of it is rebuilt on resume from the objects whose rows it holds."""
    whole = tmp_path / "whole"
    for size in (100, 97):  # 97 only where bread's and duck's rows fill whole shards of 100
        config = from_dict({**SMALL, "shards": {"rows_per_shard": size}})
        shutil.rmtree(whole, ignore_errors=True)
        build_dataset(meshes, whole, config, workers=1, progress=False)
        complete = read_manifest(whole)
        counts = [o["datapoints"] or 0 for o in complete["objects"]]  # bread, broken, duck, jenga
        if (counts[0] + counts[2]) % size:
            break
    written = (counts[0] + counts[2]) // size * size
    assert written >= 2 * size and counts[0] < written, "the test needs two shards before jenga"
    cursor = (2, written - counts[0])  # in duck, which did not fit whole
    out = tmp_path / "data"
    stage = datagen.executors.stage_object

    def stop_at_jenga(path, *args):
        if Path(path).name == "jenga.obj":
            raise KeyboardInterrupt
        stage(path, *args)

    monkeypatch.setattr(datagen.executors, "stage_object", stop_at_jenga)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(meshes, out, config, workers=1, progress=False)
    manifest = read_manifest(out)
    assert manifest["cursor"] == {"object": cursor[0], "row": cursor[1]}
    assert [e["rows"] for e in manifest["shards"]] == [size] * (written // size)
    report = verify_dataset(out)
    assert report.damaged == [] and report.problems[0].startswith("the build is unfinished")

    _flip_byte(out / SHARD_1)
    assert verify_dataset(out).damaged == [SHARD_1]
    staged = []
    monkeypatch.setattr(datagen.executors, "stage_object",
                        lambda path, *args: (staged.append(Path(path).name), stage(path, *args)))
    run = BuildRun()
    build_dataset(meshes, out, config, workers=1, progress=False, run=run)
    # The objects of shard 1 but the cursor's (whose staging file, whole, is left from the
    # interrupted run), then jenga to finish.
    cursor_file = complete["objects"][cursor[0]]["file"]
    assert staged == [f for f in objects_in_shard(complete, 1) if f != cursor_file] + ["jenga.obj"]
    assert run.shards_repaired == [SHARD_1]
    assert run.objects_built == 2  # duck (read back from staging) and jenga
    assert read_manifest(out)["shards"] == complete["shards"]
    assert verify_dataset(out).ok


def test_train_fit_verify_trains_on_a_sound_dataset_and_refuses_a_damaged_one(copy, tmp_path, capsys):
    from train.cli import main as train_main

    args = ["fit", "--data", str(copy), "--verify", "--steps", "2", "--batch-size", "16",
            "--workers", "0", "--device", "cpu", "--arch", "gqcnn2"]
    assert train_main([*args, "--out", str(tmp_path / "sound")]) == 0
    assert "every shard matches the manifest" in capsys.readouterr().out
    assert (tmp_path / "sound" / "best.pt").is_file()

    _truncate(copy / SHARD_1)
    assert train_main([*args, "--out", str(tmp_path / "damaged")]) == 2
    err = capsys.readouterr().err
    assert f"{SHARD_1}: damaged" in err and "rerun the `datagen build` command" in err
    assert not (tmp_path / "damaged").exists()  # refused before the run folder is made
