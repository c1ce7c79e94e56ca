"""Reading a grasp dataset: graspforge shards (datagen/schema.py) or a Dex-Net 2.0 tensors/ folder.

`open_dataset(path)` detects the format, checks the folder, loads the small per-row columns
(labels and ids) into memory and returns a `Dataset` whose `read` pulls a contiguous row range
of one file. The bulky depth images stay on disk; files are opened lazily in each process, so a
`Dataset` can be handed to loader workers. A graspforge folder is read through datagen's own
manifest and shard readers (`datagen.shards`); every problem with a folder, either format, is a
`datagen.shards.DatasetError` whose message names the file and the fix.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.schema import MANIFEST_NAME
from datagen.shards import DatasetError, iter_shards, read_manifest, require_fields, shard_files

DEXNET_LABEL_THRESHOLD = 0.002  # docs/references.md: robust epsilon > 0.002 is positive
DEXNET_METADATA = "metadata.json"  # written by `datagen export`; its label_threshold wins
SPLIT_ID_FIELDS = {"view": "image_id", "pose": "pose_id", "object": "object_id"}
ROW_SPLITS = ("image", "datapoint")  # random over datapoints; datapoint is image's old name
_READ_FIELDS = ("depth_ims", "grasp_depth", "label")
_DEXNET_IDS = {"object_id": ("object_labels", "obj_labels"), "pose_id": ("pose_labels",),
               "image_id": ("image_labels",)}



@dataclass
class Dataset:
    """A dataset folder opened for training.

    files : paths, one per shard (graspforge) or per file number (dexnet: the depth tensor file)
    offsets : (n_files + 1,) int64, global row index of each file's first row
    labels : (N,) uint8, 1 where robust quality > label_threshold
    ids : object_id, pose_id, image_id, each (N,) int64
    out_size : crop size in pixels (images are out_size x out_size)
    """

    root: Path
    format: str  # "graspforge" | "dexnet"
    files: list[Path]
    offsets: np.ndarray
    out_size: int
    label_threshold: float
    labels: np.ndarray
    ids: dict[str, np.ndarray]
    _handles: dict = field(default_factory=dict, repr=False)
    _pid: int = field(default=-1, repr=False)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getstate__(self):
        # open HDF5 handles must not cross a process boundary; each worker opens its own
        state = dict(self.__dict__)
        state["_handles"], state["_pid"] = {}, -1
        return state

    def file_rows(self, index: int) -> int:
        return int(self.offsets[index + 1] - self.offsets[index])

    def read(self, index: int, start: int, stop: int,
             fields: tuple[str, ...] = _READ_FIELDS) -> dict[str, np.ndarray]:
        """Rows [start, stop) of file `index`: depth_ims (n, S, S) float32 metres,
        grasp_depth (n,) float32 metres, label (n,) uint8, and robust_quality (n,) float32
        where `fields` names it."""
        if self.format == "dexnet":
            arrays = self._read_dexnet(index)
            return {name: arrays[name][start:stop] for name in fields}
        handle = self._h5(index)
        return {name: handle[name][start:stop] for name in fields}

    def read_rows(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Any global rows (n,) int: depth_ims, grasp_depth, label, object_id, pose_id, image_id,
        in the order given."""
        rows = np.asarray(rows, dtype=np.int64)
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        file_of = np.searchsorted(self.offsets, sorted_rows, side="right") - 1
        parts = []
        for index in np.unique(file_of):
            local = sorted_rows[file_of == index] - self.offsets[index]
            chunk = self.read(int(index), int(local[0]), int(local[-1]) + 1)
            parts.append({k: v[local - local[0]] for k, v in chunk.items()})
        out = {k: np.concatenate([p[k] for p in parts]) if parts else np.zeros(0) for k in _READ_FIELDS}
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        out = {k: v[inverse] for k, v in out.items()}
        out.update({k: v[rows] for k, v in self.ids.items()})
        return out

    def _h5(self, index: int):
        import h5py

        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        if index not in self._handles:
            self._handles[index] = h5py.File(self.files[index], "r")
        return self._handles[index]

    def _read_dexnet(self, index: int) -> dict[str, np.ndarray]:
        # npz members are compressed whole, so a file is always read entirely (and cached once)
        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        cached = self._handles.get("dexnet")
        if cached is not None and cached[0] == index:
            return cached[1]
        number = self.files[index].name.rsplit("_", 1)[1]
        tensors = self.files[index].parent
        depth = _npz(tensors / f"depth_ims_tf_table_{number}")
        poses = _npz(tensors / f"hand_poses_{number}")
        quality = _npz(tensors / f"robust_ferrari_canny_{number}")
        arrays = {
            "depth_ims": depth.reshape(depth.shape[0], depth.shape[1], depth.shape[2]).astype(np.float32),
            "grasp_depth": poses[:, 2].astype(np.float32),
            "label": (quality > self.label_threshold).astype(np.uint8),
            "robust_quality": quality.astype(np.float32),
        }
        self._handles["dexnet"] = (index, arrays)
        return arrays


def soft_labels(robust_quality: np.ndarray, threshold: float) -> np.ndarray:
    """The soft target of `train fit --target soft`: 1 - 2^(-q / threshold) of each robust
    quality q, float32: 0 for a colliding or unstable grasp (q = 0), 0.5 at the label threshold
    (so the soft and the hard label agree on which side of 0.5 a grasp lies), 0.75 at twice it,
    towards 1 with the margin. A network trained on it ranks a grasp far above the threshold
    over a marginal one, which the 0/1 label cannot tell apart."""
    q = np.maximum(np.asarray(robust_quality, dtype=np.float64), 0.0)
    return (1.0 - np.exp2(-q / threshold)).astype(np.float32)


def fingerprint(dataset: Dataset) -> str:
    """sha256 naming the dataset's content: of the shards' sha256 in the manifest (graspforge),
    or of config.json and every tensors/ file's name and size (Dex-Net). Moving or renaming the
    folder keeps it; rebuilding with other data changes it."""
    import hashlib

    digest = hashlib.sha256(dataset.format.encode())
    if dataset.format == "graspforge":
        for entry in read_manifest(dataset.root)["shards"]:
            digest.update(f"{entry['rows']}:{entry['sha256']};".encode())
    else:
        digest.update((dataset.root / "config.json").read_bytes())
        for path in sorted((dataset.root / "tensors").iterdir()):
            digest.update(f"{path.name}:{path.stat().st_size};".encode())
    return digest.hexdigest()


def open_dataset(path: str | Path) -> Dataset:
    """Open a graspforge dataset (manifest.json + shards/) or a Dex-Net 2.0 folder
    (config.json + tensors/<field>_NNNNN.npz); raise DatasetError saying what is wrong."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"--data {root}: no such folder; give a dataset folder from `datagen build`.")
    if (root / MANIFEST_NAME).is_file():
        return _open_graspforge(root)
    if (root / "tensors").is_dir():
        return _open_dexnet(root)
    raise DatasetError(
        f"--data {root}: neither {MANIFEST_NAME} nor tensors/ found; give a folder written by "
        "`datagen build` or `datagen export --format dexnet`."
    )


def _open_graspforge(root: Path) -> Dataset:
    # datagen's readers check the manifest (JSON, schema version) and that every listed shard exists
    manifest = read_manifest(root)
    manifest_path = root / MANIFEST_NAME
    try:
        entries = manifest["shards"]
        out_size = int(manifest["config"]["crops"]["out_size"])
        threshold = float(manifest["label_threshold"])
    except (KeyError, TypeError, ValueError):
        raise DatasetError(
            f"{manifest_path}: not a graspforge manifest (missing shards/config/label_threshold); "
            "rebuild the dataset with `datagen build`."
        ) from None
    if not entries:
        raise DatasetError(f"{manifest_path}: lists no shards; the build produced no datapoints.")
    files = shard_files(root, manifest)
    lengths = [_check_shard(shard, out_size) for shard in files]
    columns = list(iter_shards(root, ("label", *SPLIT_ID_FIELDS.values())))
    return Dataset(root, "graspforge", files, np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                   out_size, threshold, np.concatenate([c["label"] for c in columns]).astype(np.uint8),
                   {name: np.concatenate([c[name] for c in columns]).astype(np.int64)
                    for name in SPLIT_ID_FIELDS.values()})


def _check_shard(shard: Path, out_size: int) -> int:
    """The rows of `shard`, checked to hold what training reads, all of one length, with crops of
    out_size x out_size px; DatasetError naming the shard otherwise."""
    import h5py

    names = (*_READ_FIELDS, *SPLIT_ID_FIELDS.values())
    try:
        with h5py.File(shard, "r") as handle:
            require_fields(handle, shard, names)
            n = handle["label"].shape[0]
            shape = handle["depth_ims"].shape
            if shape[1:] != (out_size, out_size):
                raise DatasetError(
                    f"{shard}: depth_ims are {shape[1]}x{shape[2]} px but the manifest says "
                    f"crops.out_size {out_size}; rebuild the dataset so all crops match."
                )
            for name in names:
                if handle[name].shape[0] != n:
                    raise DatasetError(f"{shard}: field {name} has {handle[name].shape[0]} rows, "
                                       f"label has {n}; the shard is damaged, rebuild it.")
    except OSError:
        raise DatasetError(f"{shard}: not a readable HDF5 file; rebuild the dataset.") from None
    return n


def _npz(stem: Path) -> np.ndarray:
    path = stem.with_name(stem.name + ".npz")
    try:
        with np.load(path) as archive:
            return archive["arr_0"]
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing; every tensors/ file number needs all fields.") from None
    except (OSError, KeyError, ValueError):
        raise DatasetError(f"{path}: not an np.savez_compressed file with key arr_0; re-export it.") from None


def _npz_shape(stem: Path) -> tuple[int, ...]:
    """The shape of arr_0 in `stem`.npz from its .npy header: of a compressed member only the
    first few hundred bytes are inflated (numpy.lib.format.read_magic / read_array_header_*)."""
    import zipfile

    path = stem.with_name(stem.name + ".npz")
    try:
        with zipfile.ZipFile(path) as archive, archive.open("arr_0.npy") as member:
            version = np.lib.format.read_magic(member)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, _, _ = read_header(member)
            return tuple(int(v) for v in shape)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing; every tensors/ file number needs all fields.") from None
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        raise DatasetError(f"{path}: not an np.savez_compressed file with key arr_0; re-export it.") from None


def _dexnet_threshold(root: Path) -> float:
    """The label threshold of a Dex-Net folder: metadata.json's label_threshold when a
    `datagen export` wrote one (the dataset's own), else Dex-Net's 0.002."""
    path = root / DEXNET_METADATA
    if not path.is_file():
        return DEXNET_LABEL_THRESHOLD
    try:
        value = json.loads(path.read_text()).get("label_threshold")
        return DEXNET_LABEL_THRESHOLD if value is None else float(value)
    except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
        raise DatasetError(f"{path}: not JSON with a numeric label_threshold; fix or delete it "
                           "(without it the threshold is Dex-Net's 0.002).") from None


def _open_dexnet(root: Path) -> Dataset:
    tensors = root / "tensors"
    if not (root / "config.json").is_file():
        raise DatasetError(f"{root}/config.json: missing; a Dex-Net 2.0 folder has config.json and tensors/.")
    numbers = sorted(p.name[len("depth_ims_tf_table_"):-len(".npz")]
                     for p in tensors.glob("depth_ims_tf_table_*.npz"))
    if not numbers:
        raise DatasetError(f"{tensors}: no depth_ims_tf_table_NNNNN.npz files; the folder is empty.")
    threshold = _dexnet_threshold(root)
    files, lengths, labels = [], [], []
    ids = {name: [] for name in _DEXNET_IDS}
    out_size = None
    for number in numbers:
        # the images and poses are checked by their .npy headers alone: opening Dex-Net 2.0's
        # 6,729 files decompresses only the small label and id columns
        depth = _npz_shape(tensors / f"depth_ims_tf_table_{number}")
        if len(depth) != 4 or depth[1] != depth[2] or depth[3] != 1:
            raise DatasetError(f"{tensors}/depth_ims_tf_table_{number}.npz: shape {depth}, "
                               "expected (N, S, S, 1); re-export the dataset.")
        if out_size is None:
            out_size = depth[1]
        elif depth[1] != out_size:
            raise DatasetError(f"{tensors}/depth_ims_tf_table_{number}.npz: {depth[1]} px crops, "
                               f"earlier files have {out_size} px; export all files at one crop size.")
        n = depth[0]
        quality = _npz(tensors / f"robust_ferrari_canny_{number}")
        poses = _npz_shape(tensors / f"hand_poses_{number}")
        if len(quality) != n or len(poses) != 2 or poses[0] != n or poses[1] < 3:
            raise DatasetError(f"{tensors}: file number {number} has fields of different lengths "
                               "or hand_poses without a z column; re-export it.")
        labels.append((quality.reshape(-1) > threshold).astype(np.uint8))
        for name, candidates in _DEXNET_IDS.items():
            found = [c for c in candidates if (tensors / f"{c}_{number}.npz").is_file()]
            if not found:
                raise DatasetError(f"{tensors}: no {' or '.join(candidates)}_{number}.npz; "
                                   "the split needs object, pose and image labels.")
            values = _npz(tensors / f"{found[0]}_{number}").reshape(-1).astype(np.int64)
            if len(values) != n:
                raise DatasetError(f"{tensors}/{found[0]}_{number}.npz: {len(values)} rows, expected {n}.")
            ids[name].append(values)
        files.append(tensors / f"depth_ims_tf_table_{number}")
        lengths.append(n)
    return Dataset(root, "dexnet", files, np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                   int(out_size), threshold, np.concatenate(labels),
                   {k: np.concatenate(v) for k, v in ids.items()})
