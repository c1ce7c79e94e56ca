"""Datasets of schema version 1 (before robust_samples and robust_std_err) stay readable."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from train_fixtures import make_rows, write_shards

from datagen.stats import dataset_stats
from datagen.schema import ADDED_IN, FIELDS, SCHEMA_VERSION, fields_of
from datagen.shards import DatasetError, read_manifest


def _as_version_1(root):
    """Rewrite a dataset folder as schema 1: drop the fields version 2 added."""
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["schema_version"] = 1
    (root / "manifest.json").write_text(json.dumps(manifest))
    for entry in manifest["shards"]:
        with h5py.File(root / entry["file"], "a") as f:
            for name in ADDED_IN:
                del f[name]
            f.attrs["schema_version"] = 1
    return root


def test_field_lists_by_version():
    assert SCHEMA_VERSION == 3
    assert set(FIELDS) - set(fields_of(1)) == {"robust_samples", "robust_std_err"}
    assert fields_of(2) == fields_of(3) == tuple(FIELDS)  # 3 changed how grasp_id is derived


def test_train_reads_a_version_1_dataset(tmp_path):
    from train.data import open_dataset

    rows = make_rows()
    root = _as_version_1(write_shards(tmp_path / "v1", rows))
    assert read_manifest(root)["schema_version"] == 1
    data = open_dataset(root)
    assert len(data) == len(rows["label"])
    np.testing.assert_array_equal(data.labels, rows["label"])


def test_unknown_version_is_refused(tmp_path):
    root = write_shards(tmp_path / "v9", make_rows())
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["schema_version"] = 9
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 9"):
        read_manifest(root)


def test_stats_read_a_version_1_dataset(tmp_path):
    rows = make_rows()
    root = _as_version_1(write_shards(tmp_path / "v1", rows))
    manifest = json.loads((root / "manifest.json").read_text())
    manifest.update({"complete": True, "objects": [], "seed": 0, "out_size": 16,
                     "config_hash": "x"})
    (root / "manifest.json").write_text(json.dumps(manifest))
    stats = dataset_stats(root)
    assert stats["counts"]["datapoints"] == len(rows["label"])
