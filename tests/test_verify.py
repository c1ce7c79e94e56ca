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
from datagen.shards import file_sha256, read_manifest
from datagen.verify import verify_dataset

# 150 rows per shard: bread (150 rows) fills shard 0, duck (93) and the first 57 rows of jenga
# (126) make shard 1, the rest of jenga is shard 2 (broken.obj is skipped).
SMALL = {"render": {"images_per_pose": 3}, "grasps": {"target_num_grasps": 25},
         "shards": {"rows_per_shard": 150}}
SHARD_1 = "shards/shard-00001.h5"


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
    assert report.rows == manifest["totals"]["datapoints"] == 369
    assert main(["verify", str(reference), "--quiet"]) == 0
    assert "3 shards, 369 datapoints, schema 2: every shard matches" in capsys.readouterr().out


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
    assert "1 of 3 shards damaged or missing" in lines[-1]
    assert main(["verify", str(copy), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["damaged"] == [SHARD_1]
    assert [s["status"] for s in report["shards"]] == ["ok", status, "ok"]

    # The rerun rebuilds exactly the objects whose rows shard 1 holds.
    staged = []
    stage = datagen.executors.stage_object
    monkeypatch.setattr(datagen.executors, "stage_object",
                        lambda path, *args: (staged.append(Path(path).name), stage(path, *args)))
    untouched = {name: (copy / name).stat().st_mtime_ns
                 for name in ("shards/shard-00000.h5", "shards/shard-00002.h5")}
    run = BuildRun()
    build_dataset(meshes, copy, from_dict(SMALL), workers=1, progress=False, run=run)
    assert staged == ["duck.obj", "jenga.obj"]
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
    assert len(run.shards_repaired) == 3
    for entry in read_manifest(reference)["shards"]:
        assert _sha256(copy / entry["file"]) == _sha256(reference / entry["file"])


def test_cli_resume_reports_nothing_left_or_the_repair(meshes, copy, tmp_path, capsys):
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps(SMALL))  # JSON is YAML
    command = ["build", "--meshes", str(meshes), "--out", str(copy), "--config", str(config),
               "--workers", "1"]
    assert main(command) == 0
    out = capsys.readouterr().out
    assert f"nothing left to do: {copy} is complete and its 3 shards match" in out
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
        rows["object_id"][0] = rows["object_id"][-1]  # a duck row claims to be jenga's
        rows["pose_id"][5] = 12345
        rows["label"][[1, 2]] ^= 1

    _rewrite_shard(copy, 1, scramble)
    problems = verify_dataset(copy).shards[1].problems
    assert problems == [
        "label: 2 rows disagree with robust_quality > 0.002",
        "object_id: 1 rows (first: row 0) are not the object the manifest lists at that row",
        # Row 0's pose, grasp and image belong to duck, not to the object it now claims.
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
    assert problems[0] == "missing fields robust_std_err"
    assert problems[1].startswith("hand_pose: float32 (69, 6), expected float32 (69, 7)")


def test_schema_1_dataset_verifies(copy):
    """A dataset of schema 1 (no robust_samples, robust_std_err) is checked against schema 1."""
    record = json.loads((copy / "manifest.json").read_text())
    record["schema_version"] = 1
    (copy / "manifest.json").write_text(json.dumps(record))
    for index in range(3):
        _rewrite_shard(copy, index, lambda rows: [rows.pop(name) for name in ADDED_IN], version=1)
    report = verify_dataset(copy)
    assert report.schema_version == 1 and report.ok, report.to_dict()
    # A schema-2 field in a schema-1 dataset, or a shard that says schema 2, is not what the
    # manifest says.
    _rewrite_shard(copy, 0, lambda rows: rows.update(robust_samples=np.zeros(150, np.int32)),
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
    """100 rows per shard: shard 0 is bread's first 100 rows, shard 1 bread's last 50 and duck's
    first 50; the build stops before jenga, so the cursor is at duck, row 50."""
    config = from_dict({**SMALL, "shards": {"rows_per_shard": 100}})
    whole = tmp_path / "whole"
    build_dataset(meshes, whole, config, workers=1, progress=False)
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
    assert manifest["cursor"] == {"object": 2, "row": 50}
    assert [e["rows"] for e in manifest["shards"]] == [100, 100]
    report = verify_dataset(out)
    assert report.damaged == [] and report.problems[0].startswith("the build is unfinished")

    _flip_byte(out / SHARD_1)
    assert verify_dataset(out).damaged == [SHARD_1]
    staged = []
    monkeypatch.setattr(datagen.executors, "stage_object",
                        lambda path, *args: (staged.append(Path(path).name), stage(path, *args)))
    run = BuildRun()
    build_dataset(meshes, out, config, workers=1, progress=False, run=run)
    # bread for shard 1 (duck's staging file, whole, is left from the interrupted run), then
    # jenga to finish.
    assert staged == ["bread.stl", "jenga.obj"]
    assert run.shards_repaired == [SHARD_1] and run.objects_built == 2  # duck and jenga
    assert read_manifest(out)["shards"] == read_manifest(whole)["shards"]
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
