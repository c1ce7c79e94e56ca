"""Dataset readers, splits, normalisation and the streaming loader of the train package."""

import json

import numpy as np
import pytest
import torch

from datagen.shards import DatasetError
from train.data import open_dataset, soft_labels
from train.loader import BlockShuffleStream, _round_robin_resume, grouped_permutation, make_loader
from train.normalisation import compute_normalisation
from train.split import make_split, split_rows, split_sides
from train_fixtures import make_rows, write_dexnet, write_shards


@pytest.fixture(scope="module")
def rows():
    return make_rows(n_objects=5, poses_per_object=3, images_per_pose=2, grasps_per_image=4, size=8)


@pytest.fixture(scope="module")
def shards(rows, tmp_path_factory):
    return open_dataset(write_shards(tmp_path_factory.mktemp("g"), rows, rows_per_shard=25))


def test_graspforge_reader_returns_the_written_rows(rows, shards):
    assert shards.format == "graspforge" and len(shards) == 120 and shards.out_size == 8
    assert len(shards.files) == 5  # 120 rows in shards of 25
    picked = np.array([119, 3, 50, 24, 25])
    got = shards.read_rows(picked)
    for name in ("depth_ims", "grasp_depth", "label", "object_id", "pose_id", "image_id"):
        np.testing.assert_array_equal(got[name], rows[name][picked])


@pytest.mark.parametrize("object_key", ["object_labels", "obj_labels"])
def test_dexnet_reader(rows, tmp_path, object_key):
    rows = dict(rows)
    quality = np.full(len(rows["label"]), 0.001, dtype=np.float32)
    quality[:3] = [0.002, 0.0021, 0.05]  # the threshold itself is negative: label is q > 0.002
    rows["robust_quality"] = quality
    ds = open_dataset(write_dexnet(tmp_path, rows, per_file=50, object_key=object_key))
    assert ds.format == "dexnet" and len(ds) == 120 and ds.out_size == 8 and len(ds.files) == 3
    np.testing.assert_array_equal(ds.labels[:4], [0, 1, 1, 0])
    assert ds.labels[3:].sum() == 0
    got = ds.read_rows(np.arange(120)[::-7])
    np.testing.assert_array_equal(got["depth_ims"], rows["depth_ims"][::-7])
    np.testing.assert_array_equal(got["grasp_depth"], rows["hand_pose"][::-7, 2])
    np.testing.assert_array_equal(ds.ids["object_id"], rows["object_id"])
    np.testing.assert_array_equal(ds.ids["image_id"], rows["image_id"])


def test_dexnet_reader_honours_an_exported_label_threshold(rows, tmp_path):
    rows = dict(rows)
    quality = np.full(len(rows["label"]), 0.001, dtype=np.float32)
    quality[:3] = [0.003, 0.0045, 0.006]
    rows["robust_quality"] = quality
    root = write_dexnet(tmp_path, rows, per_file=50)
    np.testing.assert_array_equal(open_dataset(root).labels[:4], [1, 1, 1, 0])  # Dex-Net's 0.002
    # `datagen export` writes the dataset's own threshold into metadata.json
    (root / "metadata.json").write_text(json.dumps({"label_threshold": 0.004}))
    ds = open_dataset(root)
    assert ds.label_threshold == 0.004 and ds.labels.sum() == 2
    np.testing.assert_array_equal(ds.labels[:4], [0, 1, 1, 0])
    np.testing.assert_array_equal(ds.read(0, 0, 4)["label"], [0, 1, 1, 0])  # what training reads
    (root / "metadata.json").write_text(json.dumps({"label_threshold": None}))
    assert open_dataset(root).label_threshold == 0.002
    (root / "metadata.json").write_text("{oops")
    with pytest.raises(DatasetError, match="metadata.json"):
        open_dataset(root)


@pytest.mark.parametrize("kind", ["image", "view", "pose", "object", "datapoint"])
def test_split_never_leaks(shards, kind):
    split = make_split(shards, kind, 0.1, 0.1, seed=3)
    sides = split_sides(shards, split)
    train, val, test = sides["train"], sides["val"], sides["test"]
    assert split_rows(shards, split)[0].tolist() == train.tolist()
    assert split_rows(shards, split)[1].tolist() == val.tolist()
    for a, b in ((train, val), (train, test), (val, test)):
        assert len(np.intersect1d(a, b)) == 0
    assert len(train) + len(val) + len(test) == len(shards)
    if kind in ("image", "datapoint"):  # Dex-Net's image-wise split: random over datapoints
        assert (len(train), len(val), len(test)) == (96, 12, 12) and split["id_field"] == "row"
        # Crops of one rendered image fall on several sides, as in Dex-Net's benchmark.
        ids = shards.ids["image_id"]
        assert len(np.intersect1d(ids[train], ids[val])) > 0
    else:
        field = {"view": "image_id", "pose": "pose_id", "object": "object_id"}[kind]
        ids = shards.ids[field]
        for a, b in ((train, val), (train, test), (val, test)):
            assert len(np.intersect1d(ids[a], ids[b])) == 0
        n_ids = len(np.unique(ids))  # view 30, pose 15, object 5
        expected = {30: (24, 3, 3), 15: (11, 2, 2), 5: (3, 1, 1)}[n_ids]  # 10% of 5 rounds to 0:
        # each side keeps at least one id
        assert tuple(len(split[f"{s}_ids"]) for s in ("train", "val", "test")) == expected
        assert sorted(split["train_ids"] + split["val_ids"] + split["test_ids"]) == np.unique(ids).tolist()


@pytest.mark.parametrize("val, test", [(0.2, 0.1), (0.15, 0.25), (0.3, 0.0)])
def test_split_fractions_are_respected(shards, val, test):
    split = make_split(shards, "image", val, test, seed=0)  # 120 rows
    assert len(split["val_ids"]) == round(val * 120) and len(split["test_ids"]) == round(test * 120)
    assert len(split["train_ids"]) == 120 - round(val * 120) - round(test * 120)
    assert split["train_fraction"] == pytest.approx(1 - val - test)


def test_an_older_two_way_split_reads_with_an_empty_test_side(shards):
    split = make_split(shards, "pose", 0.2, 0.0, seed=1)
    old = {k: v for k, v in split.items() if k not in ("test_ids", "val_fraction", "test_fraction")}
    old["train_fraction"] = 0.8
    sides = split_sides(shards, old)
    assert len(sides["test"]) == 0 and len(sides["train"]) + len(sides["val"]) == len(shards)
    assert sides["val"].tolist() == split_sides(shards, split)["val"].tolist()


def test_image_and_datapoint_are_one_split(shards):
    a, b = make_split(shards, "image", 0.1, 0.1, 5), make_split(shards, "datapoint", 0.1, 0.1, 5)
    assert a["train_ids"] == b["train_ids"] and a["val_ids"] == b["val_ids"]
    assert a["test_ids"] == b["test_ids"]


def test_fingerprint_names_the_content(rows, tmp_path):
    from train.data import fingerprint

    a = open_dataset(write_shards(tmp_path / "a", rows))
    b = open_dataset(write_shards(tmp_path / "b", rows))  # same content, another folder
    other = {k: v[:-8] for k, v in rows.items()}
    c = open_dataset(write_shards(tmp_path / "c", other))
    assert fingerprint(a) == fingerprint(b) != fingerprint(c)
    assert make_split(a, "pose", 0.1, 0.1, 0)["fingerprint"] == fingerprint(a)


def test_split_is_seeded(shards):
    a = make_split(shards, "pose", 0.1, 0.1, seed=1)
    assert a == make_split(shards, "pose", 0.1, 0.1, seed=1)
    assert a["val_ids"] != make_split(shards, "pose", 0.1, 0.1, seed=2)["val_ids"]
    json.dumps(a)  # written as split.json


def test_split_of_one_object_is_an_error(rows, tmp_path):
    one = {k: v[:24] for k, v in rows.items()}  # the first object only
    ds = open_dataset(write_shards(tmp_path, one))
    with pytest.raises(DatasetError, match="--split object"):
        make_split(ds, "object", 0.1, 0.1, 0)


def test_normalisation_uses_training_rows_only(rows, tmp_path):
    rows = {k: v.copy() for k, v in rows.items()}
    val = np.arange(60, 120)
    rows["depth_ims"][val] += 5.0  # validation rows far off: they must not move the statistics
    rows["grasp_depth"][val] -= 3.0
    ds = open_dataset(write_shards(tmp_path, rows, rows_per_shard=25))
    train = np.r_[np.arange(0, 60, 2), np.arange(1, 60, 2)[:10]]
    norm = compute_normalisation(ds, np.sort(train))
    d = rows["depth_ims"][np.sort(train)].astype(np.float64)
    assert norm["pixel_mean"] == pytest.approx(d.mean(), rel=1e-9)
    assert norm["pixel_std"] == pytest.approx(d.std(), rel=1e-6)
    assert norm["z_mean"] == pytest.approx(rows["grasp_depth"][np.sort(train)].mean(), rel=1e-6)
    assert norm["z_std"] == pytest.approx(rows["grasp_depth"][np.sort(train)].std(), rel=1e-4)


@pytest.fixture(scope="module")
def numbered(rows, tmp_path_factory):
    """A dataset whose grasp_depth is the row number, to trace rows through the loader."""
    rows = dict(rows)
    rows["grasp_depth"] = np.arange(120, dtype=np.float32)
    return open_dataset(write_shards(tmp_path_factory.mktemp("n"), rows, rows_per_shard=25))


def _epoch(stream, workers=0):
    return [z.numpy().astype(int) for _, z, _ in make_loader(stream, workers)]


def test_loader_epoch_shuffles_across_shards_and_covers_rows_once(numbered):
    train = np.arange(0, 120, 3)[:37]  # 37 rows spread over all 5 shards
    stream = BlockShuffleStream(numbered, train, 8, shuffle=True, seed=0, block_rows=5,
                                window_batches=2)
    batches = _epoch(stream)
    assert len(batches) == len(stream) == 4  # 37 // 8, the partial batch dropped
    seen = np.concatenate(batches)
    assert len(np.unique(seen)) == 32 and set(seen) <= set(train)
    assert max(len(np.unique(b // 25)) for b in batches) >= 2  # a batch mixes shards
    other = BlockShuffleStream(numbered, train, 8, shuffle=True, seed=0, block_rows=5, window_batches=2)
    other.set_epoch(1)
    assert not np.array_equal(np.concatenate(_epoch(other)), seen)  # a new order per epoch
    # validation streams read every row once, in order, with the last partial batch
    val = BlockShuffleStream(numbered, train, 8, shuffle=False)
    np.testing.assert_array_equal(np.concatenate(_epoch(val)), train)


@pytest.mark.parametrize("workers,skip", [(0, 7), (2, 7), (3, 8), (3, 28)])
def test_loader_skip_resumes_mid_epoch(numbered, workers, skip):
    stream = BlockShuffleStream(numbered, np.arange(120), 4, shuffle=True, seed=5, block_rows=6,
                                window_batches=3)
    stream.set_epoch(2)
    full = _epoch(stream, workers)
    stream.set_epoch(2, skip_batches=skip)
    rest = _epoch(stream, workers)
    assert len(full) == 30 and len(rest) == 30 - skip
    for a, b in zip(full[skip:], rest):
        np.testing.assert_array_equal(a, b)


def test_round_robin_resume():
    # counts 3, 1, 2 are yielded as streams 0 1 2 0 2 0
    taken, order = _round_robin_resume(np.array([3, 1, 2]), 5)
    np.testing.assert_array_equal(taken, [2, 1, 2])
    np.testing.assert_array_equal(order, [0])
    taken, order = _round_robin_resume(np.array([3, 1, 2]), 4)
    np.testing.assert_array_equal(taken, [2, 1, 1])
    np.testing.assert_array_equal(order, [2, 0])
    taken, order = _round_robin_resume(np.array([4, 4]), 3)
    np.testing.assert_array_equal(taken, [2, 1])
    np.testing.assert_array_equal(order, [1, 0])
    taken, order = _round_robin_resume(np.array([2, 0, 1]), 0)
    np.testing.assert_array_equal(order, [0, 2])


def test_loader_shards_ranks_disjointly_and_evenly(numbered):
    parts = []
    for rank in range(3):
        stream = BlockShuffleStream(numbered, np.arange(110), 4, shuffle=True, seed=1,
                                    block_rows=5, window_batches=4, rank=rank, world=3)
        parts.append(np.concatenate(_epoch(stream)))
    assert len({len(p) for p in parts}) == 1 and len(parts[0]) >= 32
    all_rows = np.concatenate(parts)
    assert len(np.unique(all_rows)) == len(all_rows)


def test_loader_yields_model_ready_dtypes(shards):
    depth, z, label = next(iter(make_loader(
        BlockShuffleStream(shards, np.arange(120), 16, shuffle=True), 0)))
    assert depth.shape == (16, 8, 8) and depth.dtype == torch.float32
    assert z.shape == (16,) and label.dtype == torch.int64


def test_dexnet_open_reads_only_the_image_headers(rows, tmp_path, monkeypatch):
    # Dex-Net 2.0 has 6,729 compressed files: opening must not inflate the depth images or poses
    import train.data as data_module

    root = write_dexnet(tmp_path, rows, per_file=50)
    loaded = []
    real_npz = data_module._npz
    monkeypatch.setattr(data_module, "_npz", lambda stem: loaded.append(stem.name) or real_npz(stem))
    ds = open_dataset(root)
    assert len(ds) == 120 and ds.out_size == 8
    assert sorted(loaded) == sorted(f"{field}_{k:05d}" for k in range(3) for field in
                                    ("robust_ferrari_canny", "object_labels", "pose_labels",
                                     "image_labels"))
    loaded.clear()
    got = ds.read(1, 0, 2)  # the images of a file are inflated when training first reads it
    assert loaded == ["depth_ims_tf_table_00001", "hand_poses_00001", "robust_ferrari_canny_00001"]
    np.testing.assert_array_equal(got["depth_ims"], rows["depth_ims"][50:52])
    np.testing.assert_array_equal(got["grasp_depth"], rows["hand_pose"][50:52, 2])


def test_dexnet_open_checks_image_shapes_from_headers(rows, tmp_path):
    root = write_dexnet(tmp_path, rows, per_file=50)
    np.savez_compressed(root / "tensors" / "depth_ims_tf_table_00001.npz",
                        np.zeros((50, 8, 9, 1), np.float32))
    with pytest.raises(DatasetError, match=r"depth_ims_tf_table_00001.npz: shape \(50, 8, 9, 1\)"):
        open_dataset(root)
    np.savez_compressed(root / "tensors" / "depth_ims_tf_table_00001.npz",
                        np.zeros((50, 16, 16, 1), np.float32))
    with pytest.raises(DatasetError, match="16 px crops, earlier files have 8 px"):
        open_dataset(root)
    (root / "tensors" / "depth_ims_tf_table_00001.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not an np.savez_compressed file"):
        open_dataset(root)


def test_soft_labels_are_half_at_the_threshold_and_rise_with_the_margin():
    q = np.array([-1e-3, 0.0, 0.001, 0.002, 0.004, 0.006, 0.1])
    np.testing.assert_allclose(soft_labels(q, 0.002), [0, 0, 1 - 2 ** -0.5, 0.5, 0.75, 0.875, 1],
                               atol=1e-6)
    # the soft and the hard label agree on which side of one half a grasp lies
    q = np.random.default_rng(0).uniform(0, 0.01, 1000)
    np.testing.assert_array_equal(soft_labels(q, 0.002) > 0.5, q > 0.002)


@pytest.mark.parametrize("workers", [0, 2])
def test_a_soft_stream_adds_each_rows_soft_target_to_the_same_batches(rows, numbered, workers):
    hard = BlockShuffleStream(numbered, np.arange(120), 8, shuffle=True, seed=2, block_rows=5,
                              window_batches=2)
    soft = BlockShuffleStream(numbered, np.arange(120), 8, shuffle=True, seed=2, block_rows=5,
                              window_batches=2, soft=True)
    for (d, z, label), (ds, zs, ls, target) in zip(make_loader(hard, workers),
                                                   make_loader(soft, workers), strict=True):
        assert torch.equal(d, ds) and torch.equal(z, zs) and torch.equal(label, ls)
        assert target.dtype == torch.float32
        row = z.numpy().astype(int)  # the numbered dataset's grasp_depth is the row number
        np.testing.assert_allclose(target.numpy(), soft_labels(rows["robust_quality"][row], 0.002))
        np.testing.assert_array_equal(target.numpy() > 0.5, label.numpy() == 1)


def test_the_dexnet_reader_reads_robust_quality(rows, tmp_path):
    rows = dict(rows)
    ds = open_dataset(write_dexnet(tmp_path, rows, per_file=50))
    got = ds.read(1, 0, 50, ("robust_quality", "label"))
    np.testing.assert_allclose(got["robust_quality"], rows["robust_quality"][50:100])
    np.testing.assert_array_equal(got["label"], rows["robust_quality"][50:100] > 0.002)


def test_a_grouped_permutation_deals_runs_of_one_image():
    rng = np.random.default_rng(0)
    images = np.repeat([10, 11, 12, 13, 14], [9, 3, 5, 1, 6])[rng.permutation(24)]
    perm = grouped_permutation(images, 4, np.random.default_rng(1))
    np.testing.assert_array_equal(np.sort(perm), np.arange(24))  # every position once
    # an image of n rows comes as ceil(n / 4) runs, 3 + 1 + 2 + 1 + 2 = 9 in all; two runs of
    # one image dealt side by side read as one here, so a draw shows at most 9 segments, and
    # over 50 draws some show all 9 (whole images, uncut, would always show 5)
    def segments(dealt):
        return len(np.split(dealt, np.flatnonzero(dealt[1:] != dealt[:-1]) + 1))

    counts = [segments(images[grouped_permutation(images, 4, np.random.default_rng(s))])
              for s in range(50)]
    assert max(counts) == 9 and min(counts) > 5
    whole = grouped_permutation(images, 24, np.random.default_rng(1))  # runs hold whole images
    assert len(np.split(images[whole], np.flatnonzero(np.diff(images[whole])) + 1)) == 5


def _rows_sharing_an_image(stream, image_ids, workers=0):
    """Rows of each batch whose image another row of the batch shares, summed over an epoch."""
    shared = 0
    for _, z, *_ in make_loader(stream, workers):
        images = image_ids[z.numpy().astype(int)]  # grasp_depth is the row number
        shared += len(images) - len(np.unique(images))
    return shared


@pytest.mark.parametrize("workers", [0, 2])
def test_a_grouped_stream_yields_each_rows_image_and_resumes(rows, numbered, workers):
    settings = dict(shuffle=True, seed=2, block_rows=5, window_batches=3)
    stream = BlockShuffleStream(numbered, np.arange(120), 8, **settings, group_rows=4)
    batches = list(make_loader(stream, workers))
    assert len(batches) == len(stream) == 15
    for depth, z, label, image in batches:
        row = z.numpy().astype(int)  # the numbered dataset's grasp_depth is the row number
        np.testing.assert_array_equal(image.numpy(), rows["image_id"][row])
        np.testing.assert_array_equal(label.numpy(), rows["label"][row])
    # 4 rows an image, dealt together: half again as many rows meet one of their image in a batch
    plain = BlockShuffleStream(numbered, np.arange(120), 8, **settings)
    assert _rows_sharing_an_image(stream, rows["image_id"], workers) >= \
        1.5 * _rows_sharing_an_image(plain, rows["image_id"], workers)
    stream.set_epoch(0, skip_batches=6)
    rest = list(make_loader(stream, workers))
    for a, b in zip(batches[6:], rest, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
