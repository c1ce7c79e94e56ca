"""Dex-Net export, dataset stats and the crop montage, on small synthetic datasets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen.atomic import write_json_atomic
from datagen.export import EXPORT_FIELDS, export_dexnet
from datagen.montage import show_montage
from datagen.stats import dataset_stats, format_stats
from datagen.schema import FIELDS, empty_rows
from datagen.seeding import derive_id
from datagen.shards import DatasetError, write_shard

OUT_SIZE = 16
THRESHOLD = 0.002


def make_dataset(root: Path, shard_rows=(1500, 1200, 800), seed=0, complete=True) -> dict:
    """A valid dataset of random rows: two objects with data, one skipped; returns all rows."""
    rng = np.random.default_rng(seed)
    names = ["duck", "mug"]
    object_ids = [derive_id("object", name) for name in names]
    poses = {o: [derive_id("pose", o, p) for p in range(3)] for o in object_ids}
    images = {p: [derive_id("image", p, i) for i in range(4)] for ps in poses.values() for p in ps}
    grasps = {o: [derive_id("grasp", o, g) for g in range(12)] for o in object_ids}
    shards, parts = [], []
    for index, n in enumerate(shard_rows):
        rows = empty_rows(OUT_SIZE, n)
        obj = rng.integers(0, 2, n)
        pose = rng.integers(0, 3, n)
        image = rng.integers(0, 4, n)
        grasp = rng.integers(0, 12, n)
        rows["object_id"][:] = [object_ids[o] for o in obj]
        rows["pose_id"][:] = [poses[object_ids[o]][p] for o, p in zip(obj, pose)]
        rows["image_id"][:] = [images[pid][i] for pid, i in zip(rows["pose_id"], image)]
        rows["grasp_id"][:] = [grasps[object_ids[o]][g] for o, g in zip(obj, grasp)]
        rows["depth_ims"][:] = rng.uniform(0.6, 0.75, (n, OUT_SIZE, OUT_SIZE))
        rows["quality"][:] = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0, 0.006, n))
        rows["collision_free"][:] = rng.random(n) < 0.8
        # As a build writes them: robust quality 0 where the gripper collides, nominal kept.
        rows["robust_quality"][:] = rows["quality"] * rng.uniform(0.5, 1.0, n) * rows["collision_free"]
        rows["label"][:] = rows["robust_quality"] > THRESHOLD
        rows["grasp_depth"][:] = rng.uniform(0.6, 0.75, n)
        rows["hand_pose"][:] = rng.uniform(-100, 300, (n, 7))
        rows["hand_pose"][:, 2] = rows["grasp_depth"]
        rows["hand_pose"][:, 3] = rng.uniform(-np.pi, np.pi, n)  # crops give atan2's range
        rows["hand_pose"][:, 6] = rng.uniform(20, 40, n)
        rows["camera_intr"][:] = [525.0, 525.0, 299.5, 299.5]
        rows["camera_pose"][:] = rng.normal(size=(n, 4, 4))
        sha = write_shard(root / "shards" / f"shard-{index:05d}.h5", rows, OUT_SIZE, THRESHOLD)
        shards.append({"file": f"shards/shard-{index:05d}.h5", "rows": n, "sha256": sha})
        parts.append(rows)
    everything = {name: np.concatenate([p[name] for p in parts]) for name in FIELDS}
    objects = []
    for name, oid in zip(names, object_ids):
        mine = everything["object_id"] == oid
        objects.append({"name": name, "file": f"meshes/{name}.obj", "object_id": oid,
                        "status": "ok", "reason": None, "poses": 3, "grasps": 12,
                        "datapoints": int(mine.sum()),
                        "positives": int(everything["label"][mine].sum()),
                        "positive_rate": float(everything["label"][mine].mean()),
                        "seconds": 1.0})
    objects.append({"name": "broken_teapot", "file": "meshes/broken_teapot.stl",
                    "object_id": derive_id("object", "teapot"), "status": "skipped",
                    "reason": "not watertight after repair", "poses": 0, "grasps": 0,
                    "datapoints": 0, "positives": 0, "positive_rate": None, "seconds": 0.2})
    total, positives = len(everything["label"]), int(everything["label"].sum())
    write_json_atomic(root / "manifest.json", {
        "schema_version": 1, "graspforge_version": "0.1.0", "versions": {},
        "config": {"seed": 0, "crops": {"crop_size": 48, "out_size": OUT_SIZE},
                   "quality": {"label_threshold": THRESHOLD}},
        "config_hash": "test", "seed": 0, "label_threshold": THRESHOLD, "out_size": OUT_SIZE,
        "complete": complete, "objects": objects, "shards": shards,
        "totals": {"objects": 3, "objects_skipped": 1, "datapoints": total, "positives": positives,
                   "positive_rate": positives / total, "shards": len(shards)},
    })
    return everything


def _load_tensors(out: Path, field: str) -> list[np.ndarray]:
    files = sorted((out / "tensors").glob(f"{field}_[0-9][0-9][0-9][0-9][0-9].npz"))
    parts = []
    for path in files:
        with np.load(path) as archive:
            assert list(archive.keys()) == ["arr_0"]
            parts.append(archive["arr_0"])
    return parts


def test_export_round_trip_preserves_every_row(tmp_path):
    rows = make_dataset(tmp_path / "data")
    out = tmp_path / "dexnet"
    summary = export_dexnet(tmp_path / "data", out)
    assert summary["datapoints"] == 3500 and summary["files"] == 4

    config = json.loads((out / "config.json").read_text())
    assert config["datapoints_per_file"] == 1000
    assert config["fields"]["depth_ims_tf_table"] == {
        "dtype": "float32", "height": OUT_SIZE, "width": OUT_SIZE, "channels": 1}
    assert config["fields"]["hand_poses"] == {"dtype": "float32", "height": 7}
    assert config["fields"]["camera_poses"] == {"dtype": "float32", "height": 4, "width": 4}
    assert config["fields"]["robust_ferrari_canny"] == {"dtype": "float32"}

    loaded = {}
    for name in EXPORT_FIELDS:
        parts = _load_tensors(out, name)
        assert [len(p) for p in parts] == [1000, 1000, 1000, 500], name
        loaded[name] = np.concatenate(parts)
        spec = config["fields"][name]
        shape = tuple(spec[k] for k in ("height", "width", "channels") if k in spec)
        assert loaded[name].dtype == np.dtype(spec["dtype"]) and loaded[name].shape[1:] == shape

    np.testing.assert_array_equal(loaded["depth_ims_tf_table"][..., 0], rows["depth_ims"])
    # Dex-Net's angle range [0, 2 pi), the same direction; every other column as stored.
    angle = loaded["hand_poses"][:, 3]
    assert angle.min() >= 0.0 and angle.max() < 2 * np.pi and (rows["hand_pose"][:, 3] < 0).any()
    np.testing.assert_allclose(np.cos(angle), np.cos(rows["hand_pose"][:, 3]), atol=1e-6)
    np.testing.assert_allclose(np.sin(angle), np.sin(rows["hand_pose"][:, 3]), atol=1e-6)
    others = [0, 1, 2, 4, 5, 6]
    np.testing.assert_array_equal(loaded["hand_poses"][:, others], rows["hand_pose"][:, others])
    # Every quality metric of a colliding grasp is 0, as Dex-Net's generator wrote them.
    free = rows["collision_free"]
    assert (~free & (rows["quality"] > 0)).any()
    np.testing.assert_array_equal(loaded["robust_ferrari_canny"], rows["robust_quality"] * free)
    np.testing.assert_array_equal(loaded["ferrari_canny"], rows["quality"] * free)
    np.testing.assert_array_equal(loaded["force_closure"],
                                  ((rows["quality"] > 0) & free).astype(np.float32))
    np.testing.assert_array_equal(loaded["collision_free"], rows["collision_free"])
    np.testing.assert_array_equal(loaded["camera_intrs"], rows["camera_intr"])
    np.testing.assert_array_equal(loaded["camera_poses"], rows["camera_pose"])
    np.testing.assert_array_equal(loaded["hand_poses"][:, 2], rows["grasp_depth"])

    id_maps = json.loads((out / "id_maps.json").read_text())
    for label_field, id_field in [("object_labels", "object_id"), ("pose_labels", "pose_id"),
                                  ("image_labels", "image_id"), ("grasp_labels", "grasp_id")]:
        labels, ids = loaded[label_field], rows[id_field]
        assert labels.dtype == np.int32
        mapped = np.array(id_maps[label_field]["ids"], dtype=np.int64)
        np.testing.assert_array_equal(mapped[labels], ids)  # label -> id recovers every row
        # labels are 0..k-1 in order of first appearance
        _, first = np.unique(ids, return_index=True)
        expected_order = ids[np.sort(first)]
        np.testing.assert_array_equal(mapped, expected_order)
        assert summary["labels"][label_field] == len(np.unique(ids))
    assert id_maps["object_labels"]["names"] == [
        {derive_id("object", n): n for n in ("duck", "mug")}[i] for i in id_maps["object_labels"]["ids"]]
    assert len(id_maps["pose_labels"]["ids"]) == 6 and len(id_maps["image_labels"]["ids"]) == 24


def test_export_short_files_and_label_threshold_metadata(tmp_path):
    make_dataset(tmp_path / "data", shard_rows=(7, 5))
    summary = export_dexnet(tmp_path / "data", tmp_path / "out", rows_per_file=5)
    assert summary["files"] == 3
    assert [len(p) for p in _load_tensors(tmp_path / "out", "pose_labels")] == [5, 5, 2]
    metadata = json.loads((tmp_path / "out" / "metadata.json").read_text())
    assert metadata["label_threshold"] == THRESHOLD and metadata["num_datapoints"] == 12


def test_export_refuses_non_empty_target_and_incomplete_builds(tmp_path):
    make_dataset(tmp_path / "data", shard_rows=(10,))
    target = tmp_path / "target"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not an empty folder"):
        export_dexnet(tmp_path / "data", target)
    assert (target / "keep.txt").read_text() == "mine" and not (target / "tensors").exists()
    export_dexnet(tmp_path / "data", tmp_path / "empty_ok")  # a new folder is fine
    with pytest.raises(ValueError, match="rows_per_file"):
        export_dexnet(tmp_path / "data", tmp_path / "x", rows_per_file=0)
    make_dataset(tmp_path / "partial", shard_rows=(10,), complete=False)
    with pytest.raises(DatasetError, match="incomplete"):
        export_dexnet(tmp_path / "partial", tmp_path / "y")


def test_missing_manifest_is_a_clear_error(tmp_path):
    for call in (lambda: dataset_stats(tmp_path), lambda: export_dexnet(tmp_path, tmp_path / "o"),
                 lambda: show_montage(tmp_path, tmp_path / "m.png")):
        with pytest.raises(DatasetError, match="no manifest.json"):
            call()


def test_stats_counts_match_the_fixture(tmp_path):
    rows = make_dataset(tmp_path / "data")
    stats = dataset_stats(tmp_path / "data")
    assert stats["complete"] is True and stats["warnings"] == []
    counts = stats["counts"]
    assert counts["datapoints"] == 3500 and counts["shards"] == 3
    assert (counts["objects"], counts["objects_ok"], counts["objects_skipped"]) == (3, 2, 1)
    assert counts["objects_with_data"] == 2
    assert counts["poses"] == 6 and counts["images"] == 24 and counts["grasps"] == 24
    positives = int(rows["label"].sum())
    assert stats["labels"] == {"positives": positives, "negatives": 3500 - positives,
                               "positive_rate": positives / 3500}
    rq = rows["robust_quality"].astype(np.float64)
    assert stats["robust_quality"]["median"] == pytest.approx(np.median(rq))
    assert stats["robust_quality"]["q95"] == pytest.approx(np.quantile(rq, 0.95))
    assert stats["robust_quality"]["max"] == pytest.approx(rq.max())
    assert stats["grasp_depth"] == {"min": float(rows["grasp_depth"].min()),
                                    "max": float(rows["grasp_depth"].max())}
    json.dumps(stats)  # `datagen stats --json` prints it

    text = format_stats(stats)
    assert "3,500" in text and "2 ok, 1 skipped" in text
    assert "broken_teapot  skipped: not watertight after repair" in text
    duck = next(line for line in text.splitlines() if line.startswith("duck "))
    duck_rate = stats["objects"][0]["positive_rate"]
    assert duck.split()[1:4] == ["3", "12", f"{stats['objects'][0]['datapoints']:,}"]
    assert duck.endswith(f"{100 * duck_rate:.1f}%")


def test_stats_warns_when_manifest_and_shards_disagree(tmp_path):
    make_dataset(tmp_path / "data", shard_rows=(10, 20), complete=False)
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    manifest["shards"][1]["rows"] = 25
    manifest["totals"]["datapoints"] = 35
    write_json_atomic(tmp_path / "data" / "manifest.json", manifest)
    stats = dataset_stats(tmp_path / "data")
    assert stats["counts"]["datapoints"] == 30 and stats["complete"] is False
    assert len(stats["warnings"]) == 3
    assert "INCOMPLETE" in format_stats(stats)


def test_montage_is_a_balanced_png(tmp_path):
    rows = make_dataset(tmp_path / "data", shard_rows=(300, 200))
    out = tmp_path / "figs" / "montage.png"
    info = show_montage(tmp_path / "data", out, n=16, seed=3)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert info["shown"] == 16 and info["positives"] == 8 and info["negatives"] == 8
    lo, hi = info["depth_range"]
    assert 0.6 <= lo < hi <= 0.75
    from matplotlib.image import imread
    height, width = imread(out).shape[:2]
    assert height > 300 and width > 300
    # the same seed picks the same crops
    assert show_montage(tmp_path / "data", tmp_path / "b.png", n=16, seed=3) == {
        **info, "path": str(tmp_path / "b.png")}
    assert rows["label"].sum() > 8 and (rows["label"] == 0).sum() > 8


def test_montage_with_one_class_fills_from_it(tmp_path):
    make_dataset(tmp_path / "data", shard_rows=(12,))
    # relabel everything negative: the montage still shows n crops
    import h5py
    with h5py.File(tmp_path / "data" / "shards" / "shard-00000.h5", "r+") as f:
        f["label"][...] = 0
    info = show_montage(tmp_path / "data", tmp_path / "m.png", n=9)
    assert info["shown"] == 9 and info["negatives"] == 9
    # asking for more crops than rows shows every row once
    assert show_montage(tmp_path / "data", tmp_path / "all.png", n=100)["shown"] == 12
    with pytest.raises(ValueError, match="at least one"):
        show_montage(tmp_path / "data", tmp_path / "m.png", n=0)


def test_damaged_shard_is_a_clear_error(tmp_path):
    make_dataset(tmp_path / "data", shard_rows=(10,))
    (tmp_path / "data" / "shards" / "shard-00000.h5").write_bytes(b"not hdf5")
    for call in (lambda: dataset_stats(tmp_path / "data"),
                 lambda: export_dexnet(tmp_path / "data", tmp_path / "o")):
        with pytest.raises(DatasetError, match="shard-00000.h5: not a readable HDF5 shard"):
            call()


def test_export_reads_back_through_the_trainer(tmp_path):
    data = pytest.importorskip("train.data")
    if not hasattr(data, "open_dataset"):
        pytest.skip("train.data has no open_dataset reader yet")
    rows = make_dataset(tmp_path / "data", shard_rows=(1200, 900))
    export_dexnet(tmp_path / "data", tmp_path / "dexnet")
    dexnet = data.open_dataset(tmp_path / "dexnet")
    ours = data.open_dataset(tmp_path / "data")
    assert dexnet.format == "dexnet" and len(dexnet) == len(ours) == 2100
    assert dexnet.out_size == OUT_SIZE and list(dexnet.offsets) == [0, 1000, 2000, 2100]
    np.testing.assert_array_equal(dexnet.labels, rows["label"])
    # consecutive labels stand in for ids: equal ids <-> equal labels, row by row
    for name in ("object_id", "pose_id", "image_id"):
        pairs = set(zip(ours.ids[name].tolist(), dexnet.ids[name].tolist()))
        assert len(pairs) == len(set(ours.ids[name].tolist())) == len(set(dexnet.ids[name].tolist()))
    picked = np.array([5, 999, 1000, 2099, 3])
    a, b = dexnet.read_rows(picked), ours.read_rows(picked)
    for name in ("depth_ims", "grasp_depth", "label"):
        np.testing.assert_array_equal(a[name], b[name])
