"""`datagen build --part I/N` and `datagen merge`: a split build merges into the single build."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from datagen.atomic import write_json_atomic
from datagen.build import BuildError, build_dataset
from datagen.cli import main
from datagen.config import from_dict
from datagen.merge import merge_parts
from datagen.shards import DatasetError, read_manifest

REPO = Path(__file__).resolve().parents[1]
# 100 rows per shard: shards of the merged dataset cut across objects and across parts.
SMALL = {"render": {"images_per_pose": 3}, "grasps": {"target_num_grasps": 25},
         "shards": {"rows_per_shard": 100}}
PARTS = 3


@pytest.fixture(scope="module")
def single(meshes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("single") / "data"
    build_dataset(meshes, out, from_dict(SMALL), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def parts(meshes, tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("parts")
    folders = [root / f"part{i}" for i in range(PARTS)]
    for i, folder in enumerate(folders):
        build_dataset(meshes, folder, from_dict(SMALL), workers=1, progress=False,
                      part=(i, PARTS))
    return folders


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _without_timing(objects: list[dict]) -> list[dict]:
    return [{k: v for k, v in o.items() if k not in ("seconds", "stage_seconds")} for o in objects]


def test_part_builds_take_every_nth_mesh_and_share_the_config_hash(single, parts):
    whole = read_manifest(single)
    assert "part" not in whole
    for i, folder in enumerate(parts):
        manifest = read_manifest(folder)
        assert manifest["part"] == [i, PARTS]
        assert manifest["config_hash"] == whole["config_hash"]
        assert manifest["meshes"] == whole["meshes"]
        assert [o["file"] for o in manifest["objects"]] == whole["meshes"][i::PARTS]
    assert read_manifest(parts[1])["shards"] == []  # broken.obj alone: complete, no rows


def test_merged_parts_are_byte_identical_to_the_single_build(single, parts, tmp_path):
    out = tmp_path / "merged"
    # Parts may be given in any order.
    assert main(["merge", str(out), *map(str, reversed(parts)), "--quiet"]) == 0
    merged, whole = read_manifest(out), read_manifest(single)
    assert len(whole["shards"]) >= 3
    assert merged["shards"] == whole["shards"]  # names, rows and sha256 in order
    for entry in whole["shards"]:
        assert _sha256(out / entry["file"]) == _sha256(single / entry["file"])
    assert sorted(p.name for p in (out / "shards").iterdir()) == \
        sorted(p.name for p in (single / "shards").iterdir())
    assert "part" not in merged and merged["complete"]
    assert list(merged) == list(whole)
    for key in ("config", "config_hash", "seed", "meshes", "cursor", "label_threshold"):
        assert merged[key] == whole[key], key
    assert _without_timing(merged["objects"]) == _without_timing(whole["objects"])
    counts = lambda m: {k: v for k, v in m["totals"].items() if k != "stage_seconds"}  # noqa: E731
    assert counts(merged) == counts(whole)


def test_missing_part_is_refused_or_merged_with_allow_partial(single, parts, tmp_path, capsys):
    out = tmp_path / "merged"
    assert main(["merge", str(out), str(parts[0]), str(parts[1])]) == 2
    assert "part 2/3 missing" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())

    manifest = merge_parts(out, [parts[0], parts[1]], allow_partial=True, warn=print)
    assert "part 2/3 missing" in capsys.readouterr().out
    kept = [o for i, o in enumerate(read_manifest(single)["objects"]) if i % PARTS != 2]
    assert _without_timing(manifest["objects"]) == _without_timing(kept)
    assert manifest["meshes"] == [o["file"] for o in kept]
    assert manifest["totals"]["datapoints"] == sum(o["datapoints"] for o in kept)
    assert sum(entry["rows"] for entry in manifest["shards"]) == manifest["totals"]["datapoints"]
    assert all(entry["rows"] == 100 for entry in manifest["shards"][:-1])


def test_parts_of_another_config_are_refused(meshes, parts, tmp_path):
    other = tmp_path / "other"
    build_dataset(meshes, other, from_dict({**SMALL, "seed": 7}), workers=1, progress=False,
                  part=(1, PARTS))
    with pytest.raises(DatasetError, match=f"PART_DIR {other} was built with another config"):
        merge_parts(tmp_path / "merged", [parts[0], other, parts[2]])
    assert not (tmp_path / "merged").exists()


def test_duplicate_unfinished_and_whole_folders_are_refused(single, parts, tmp_path):
    with pytest.raises(DatasetError, match="both part 0/3"):
        merge_parts(tmp_path / "m1", [parts[0], parts[0], parts[1], parts[2]])
    with pytest.raises(DatasetError, match="a whole dataset, not a part"):
        merge_parts(tmp_path / "m2", [single, parts[1]])
    unfinished = tmp_path / "unfinished"
    shutil.copytree(parts[2], unfinished)
    manifest = read_manifest(unfinished)
    write_json_atomic(unfinished / "manifest.json", {**manifest, "complete": False})
    with pytest.raises(DatasetError, match="unfinished build.*--part 2/3"):
        merge_parts(tmp_path / "m3", [parts[0], parts[1], unfinished])
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine\n")
    with pytest.raises(DatasetError, match=f"OUT {busy} exists and is not empty"):
        merge_parts(busy, parts)
    assert (busy / "notes.txt").read_text() == "mine\n"


def test_resuming_a_part_with_another_part_is_refused(meshes, parts, tmp_path):
    out = tmp_path / "part0"
    shutil.copytree(parts[0], out)
    before = json.loads((out / "manifest.json").read_text())
    with pytest.raises(BuildError, match="--part 0/3, not --part 1/3"):
        build_dataset(meshes, out, from_dict(SMALL), workers=1, progress=False, part=(1, PARTS))
    with pytest.raises(BuildError, match="--part 0/3, not no --part"):
        build_dataset(meshes, out, from_dict(SMALL), workers=1, progress=False)
    assert json.loads((out / "manifest.json").read_text()) == before  # nothing lost


def test_cli_refuses_a_bad_part(meshes, tmp_path, capsys):
    for bad in ("3/3", "1", "a/b", "0/5"):
        assert main(["build", "--meshes", str(meshes), "--out", str(tmp_path / "o"),
                     "--part", bad, "--quiet"]) == 2
        assert f"--part {bad}" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_interrupted_merge_resumes_to_the_uninterrupted_result(single, parts, tmp_path,
                                                               monkeypatch):
    import datagen.shards
    from datagen.verify import verify_dataset

    out = tmp_path / "merged"
    write, written = datagen.shards.write_shard, []

    def write_two_then_stop(path, *args, **kwargs):
        if len(written) == 2:
            raise KeyboardInterrupt  # as Ctrl-C would, between two shards
        written.append(Path(path).name)
        return write(path, *args, **kwargs)

    monkeypatch.setattr(datagen.shards, "write_shard", write_two_then_stop)
    with pytest.raises(KeyboardInterrupt):
        merge_parts(out, parts)
    assert not (out / "manifest.json").exists()
    record = json.loads((out / ".merge.json").read_text())
    assert [e["file"] for e in record["shards"]] == ["shards/shard-00000.h5",
                                                     "shards/shard-00001.h5"]
    # What a kill -9 can leave besides: a temporary, and a shard renamed before it was recorded.
    (out / "shards" / "shard-00002.h5.tmp").write_bytes(b"partial")
    shutil.copy(out / "shards" / "shard-00001.h5", out / "shards" / "shard-00002.h5")
    kept = {e["file"]: (out / e["file"]).stat().st_mtime_ns for e in record["shards"]}
    with pytest.raises(DatasetError, match="unfinished merge of other parts"):
        merge_parts(out, [parts[0], parts[2]], allow_partial=True)

    written.clear()
    monkeypatch.setattr(datagen.shards, "write_shard",
                        lambda path, *a, **k: (written.append(Path(path).name),
                                               write(path, *a, **k))[1])
    assert main(["merge", str(out), *map(str, parts), "--quiet"]) == 0
    whole = read_manifest(single)
    assert len(written) == len(whole["shards"]) - 2  # the recorded shards are kept, not redone
    assert {f: (out / f).stat().st_mtime_ns for f in kept} == kept
    assert read_manifest(out)["shards"] == whole["shards"]
    for entry in whole["shards"]:
        assert _sha256(out / entry["file"]) == _sha256(single / entry["file"])
    assert sorted(p.name for p in (out / "shards").iterdir()) == \
        sorted(p.name for p in (single / "shards").iterdir())
    assert not (out / ".merge.json").exists()
    assert verify_dataset(out).ok


def test_parts_with_full_mesh_paths_merge_into_relative_ones(single, parts, tmp_path):
    """Part manifests written before relative mesh paths hold the paths as given."""
    old = []
    for folder in parts:
        copy = tmp_path / folder.name
        shutil.copytree(folder, copy)
        manifest = read_manifest(copy)
        manifest["meshes"] = [f"/mnt/node/meshes/{name}" for name in manifest["meshes"]]
        for o in manifest["objects"]:
            o["file"] = f"/mnt/node/meshes/{o['file']}"
        write_json_atomic(copy / "manifest.json", manifest)
        old.append(copy)
    merged = merge_parts(tmp_path / "merged", old)
    whole = read_manifest(single)
    assert merged["meshes"] == whole["meshes"] == ["bread.stl", "broken.obj", "duck.obj",
                                                   "jenga.obj"]
    assert [o["file"] for o in merged["objects"]] == whole["meshes"]
    assert merged["shards"] == whole["shards"]
