"""ShardWriter and the manifest records: exact shard cuts, hashes, atomic writes, JSON."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from datagen.manifest import DatasetError, Manifest, ObjectSummary, ShardEntry, STAGES
from datagen.schema import FIELDS, SCHEMA_VERSION, empty_rows
from datagen.shards import ShardWriter, read_fields, write_shard

OUT_SIZE = 4
THRESHOLD = 0.002


def _rows(start: int, n: int) -> dict[str, np.ndarray]:
    """n rows whose ids and crops encode their position start, start + 1, ... in the stream."""
    rows = empty_rows(OUT_SIZE, n)
    index = np.arange(start, start + n)
    for name in ("object_id", "pose_id", "image_id", "grasp_id"):
        rows[name][:] = index
    rows["depth_ims"][:] = index[:, None, None] * 1e-3
    rows["robust_quality"][:] = (index % 5) * 1e-3
    rows["label"][:] = rows["robust_quality"] > THRESHOLD
    return rows


def _write_stream(out: Path, chunks: list[int], rows_per_shard: int) -> ShardWriter:
    writer = ShardWriter(out, rows_per_shard, OUT_SIZE, THRESHOLD, "lzf")
    at = 0
    for n in chunks:
        writer.append(_rows(at, n))
        at += n
    writer.close()
    return writer


def _manifest_for(writer: ShardWriter) -> dict:
    return {"shards": [{"file": e.file, "rows": e.rows, "sha256": e.sha256}
                       for e in writer.entries], "schema_version": SCHEMA_VERSION}


def test_rows_are_cut_into_full_shards_and_a_shorter_last_one(tmp_path):
    writer = _write_stream(tmp_path, [7, 0, 23, 50, 7], rows_per_shard=20)  # 87 rows
    assert [e.rows for e in writer.entries] == [20, 20, 20, 20, 7]
    assert [e.file for e in writer.entries] == [f"shards/shard-{i:05d}.h5" for i in range(5)]
    assert sorted(p.name for p in (tmp_path / "shards").iterdir()) == \
        [f"shard-{i:05d}.h5" for i in range(5)]
    (tmp_path / "manifest.json").write_text(json.dumps(_manifest_for(writer)))
    ids = read_fields(tmp_path, ("object_id", "label"))
    np.testing.assert_array_equal(ids["object_id"], np.arange(87))  # every row once, in order
    for entry in writer.entries:
        with h5py.File(tmp_path / entry.file) as f:
            assert set(f) == set(FIELDS)
            assert {len(f[name]) for name in FIELDS} == {entry.rows}
            assert f.attrs["label_threshold"] == pytest.approx(THRESHOLD)


def test_an_exact_multiple_leaves_no_empty_last_shard(tmp_path):
    writer = _write_stream(tmp_path, [30, 10], rows_per_shard=20)
    assert [e.rows for e in writer.entries] == [20, 20]
    writer.close()  # a second close writes nothing either
    assert len(writer.entries) == 2 and len(list((tmp_path / "shards").iterdir())) == 2


def test_full_shards_are_written_as_soon_as_their_rows_are_in(tmp_path):
    seen = []
    writer = ShardWriter(tmp_path, 10, OUT_SIZE, THRESHOLD, "none",
                         on_shard=lambda e: seen.append((e, (tmp_path / e.file).is_file())))
    writer.append(_rows(0, 9))
    assert seen == [] and not (tmp_path / "shards").exists()
    writer.append(_rows(9, 25))  # rows 0-33: three whole shards, four rows pending
    assert [(e.rows, exists) for e, exists in seen] == [(10, True)] * 3
    writer.close()
    assert [e.rows for e, _ in seen] == [10, 10, 10, 4]
    assert [e for e, _ in seen] == writer.entries


def test_entries_hold_the_sha256_of_their_files(tmp_path):
    writer = _write_stream(tmp_path, [13, 13, 13], rows_per_shard=10)
    for entry in writer.entries:
        assert entry.sha256 == hashlib.sha256((tmp_path / entry.file).read_bytes()).hexdigest()


def test_the_same_rows_give_the_same_bytes_however_they_are_appended(tmp_path):
    # The merge appends a part's rows shard by shard, the build object by object.
    one = _write_stream(tmp_path / "one", [87], rows_per_shard=20)
    many = _write_stream(tmp_path / "many", [1, 19, 3, 30, 2, 32], rows_per_shard=20)
    assert one.entries == many.entries  # names, rows and sha256


def test_a_writer_continues_after_the_shards_of_an_earlier_run(tmp_path):
    first = _write_stream(tmp_path, [40], rows_per_shard=20)
    writer = ShardWriter(tmp_path, 20, OUT_SIZE, THRESHOLD, "lzf", entries=first.entries)
    writer.append(_rows(40, 25))
    writer.close()
    assert [e.file for e in writer.entries] == [f"shards/shard-{i:05d}.h5" for i in range(4)]
    assert writer.entries[:2] == first.entries
    assert [e.rows for e in writer.entries] == [20, 20, 20, 5]


def test_a_failed_shard_write_leaves_no_temporary_file_and_the_old_shard(tmp_path, monkeypatch):
    path = tmp_path / "shards" / "shard-00000.h5"
    before = write_shard(path, _rows(0, 5), OUT_SIZE, THRESHOLD)
    calls = []

    def fail_on_third(self, name, *args, **kwargs):
        calls.append(name)
        if len(calls) == 3:
            raise OSError("disk full")
        return original(self, name, *args, **kwargs)

    original = h5py.Group.create_dataset
    monkeypatch.setattr(h5py.Group, "create_dataset", fail_on_third)
    with pytest.raises(OSError, match="disk full"):
        write_shard(path, _rows(100, 5), OUT_SIZE, THRESHOLD)
    assert len(calls) == 3  # it failed mid-file, after two fields were written
    assert sorted(p.name for p in path.parent.iterdir()) == ["shard-00000.h5"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before


def _manifest() -> Manifest:
    ok = ObjectSummary(name="duck", file="meshes/duck.obj", object_id=2**62 + 3, status="ok",
                       poses=2, grasps=10, datapoints=30, positives=12, positive_rate=0.4,
                       seconds=1.5, stage_seconds={stage: 0.1 for stage in STAGES})
    skipped = ObjectSummary(name="broken", file="meshes/broken.obj", seconds=0.25,
                            reason="it holds no triangles",
                            stage_seconds={**dict.fromkeys(STAGES, 0.0), "ingest": 0.25})
    return Manifest(schema_version=SCHEMA_VERSION, graspforge_version="0.1.0",
                    versions={"numpy": "2"}, config={"seed": 3}, config_hash="abc", seed=3,
                    label_threshold=THRESHOLD, out_size=OUT_SIZE,
                    meshes=["meshes/broken.obj", "meshes/duck.obj"], complete=True,
                    cursor=(2, 0), objects=[skipped, ok],
                    shards=[ShardEntry("shards/shard-00000.h5", 30, "f" * 64)], part=(1, 4))


def test_manifest_json_round_trip_keeps_keys_order_and_values(tmp_path):
    manifest = _manifest()
    manifest.update_totals()
    assert manifest.totals == {"objects": 1, "objects_skipped": 1, "datapoints": 30,
                               "positives": 12, "positive_rate": 0.4, "shards": 1,
                               "stage_seconds": {**dict.fromkeys(STAGES, 0.1), "ingest": 0.35}}
    manifest.write(tmp_path)
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert list(on_disk) == ["schema_version", "graspforge_version", "versions", "config",
                             "config_hash", "seed", "label_threshold", "out_size", "meshes",
                             "complete", "cursor", "objects", "shards", "totals",
                             "platforms", "part"]
    assert on_disk["cursor"] == {"object": 2, "row": 0} and on_disk["part"] == [1, 4]
    assert list(on_disk["objects"][0]) == ["name", "file", "object_id", "status", "reason",
                                           "poses", "grasps", "datapoints", "positives",
                                           "positive_rate", "seconds", "stage_seconds",
                                           "platform", "node"]
    assert [o["object_id"] for o in on_disk["objects"]] == [None, 2**62 + 3]
    assert on_disk["shards"] == [{"file": "shards/shard-00000.h5", "rows": 30, "sha256": "f" * 64}]
    assert Manifest.read(tmp_path) == manifest
    whole = Manifest(**{**manifest.__dict__, "part": None})
    whole.write(tmp_path)
    assert "part" not in json.loads((tmp_path / "manifest.json").read_text())


def test_a_manifest_missing_keys_is_refused_naming_the_file(tmp_path):
    record = _manifest().to_dict()
    del record["cursor"]
    (tmp_path / "manifest.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=r"manifest.json: not a whole graspforge manifest "
                                           r"\(missing keys \['cursor'\]"):
        Manifest.read(tmp_path)
    # A manifest written before platforms were recorded reads as one without them.
    record = _manifest().to_dict()
    del record["platforms"]
    (tmp_path / "manifest.json").write_text(json.dumps(record))
    assert Manifest.read(tmp_path).platforms == {}
