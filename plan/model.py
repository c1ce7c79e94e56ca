"""A trained run as a grasp scorer: its network, normalisation and the dataset settings it saw.

The network is rebuilt from best.pt the way `train eval` does it (`train.checkpoint.load_network`,
which reads the lean best.pt and the full one of older runs) and fed the run's normalisation
(kept in a lean best.pt, else the run's normalisation.json). Crop sizes, gripper, label threshold,
camera ranges and physics come from the manifest of the dataset the run was trained on, so a
planning crop is cut exactly as a training crop was (datagen.crops.crop_grasps).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from datagen.config import BuildConfig, ConfigError, from_dict
from datagen.crops import crop_grasps
from datagen.schema import MANIFEST_NAME
from datagen.shards import DatasetError, read_manifest
from plan.grasps import ImageGrasps, camera_grasps
from train.checkpoint import load_network, pick_device
from train.config import read_run_config
from train.normalisation import load_normalisation, network_inputs


@dataclass
class PlanningModel:
    """A run's network and what planning needs to feed it.

    build : the BuildConfig of the training dataset (defaults for a Dex-Net 2.0 folder, whose
    settings they are); crop_size, out_size : pixels; data : the training dataset folder.
    """

    run: Path
    network: torch.nn.Module
    norm: dict
    arch: str
    crop_size: int
    out_size: int
    build: BuildConfig
    data: Path
    device: torch.device
    # plan/inference.py paths built so far, by name (an export is made once per model)
    paths: dict = field(default_factory=dict, repr=False)
    # an ensemble (`--model RUN,RUN,...`): the other runs, whose predictions are averaged with
    # this one's; they share its dataset settings (crops, gripper, threshold)
    members: tuple = ()

    @property
    def name(self) -> str:
        """The run folder, or the comma list of an ensemble's."""
        return ",".join(str(m.run) for m in (self, *self.members))

    def inference(self, path: str = "eager"):
        """The network's forward pass by inference path `path` (plan/inference.py
        INFERENCE_PATHS, BatchNorm folded), built on first use: an InferencePath whose note says
        why it runs eager instead, if it must."""
        from plan.inference import inference_network

        if path not in self.paths:
            self.paths[path] = inference_network(self.network, path, self.out_size)
        return self.paths[path]

    @property
    def max_width(self) -> float:
        return self.build.gripper.max_width

    @property
    def label_threshold(self) -> float:
        return self.build.quality.label_threshold

    def crops(self, depth: np.ndarray, intr: np.ndarray, grasps: ImageGrasps):
        """Network crops (n, S, S) metres and z (n,) of image grasps (see `planning_crops`)."""
        return planning_crops(depth, intr, grasps, self.max_width, self.crop_size, self.out_size)

    @torch.no_grad()
    def predict(self, images: np.ndarray, z: np.ndarray, batch_size: int = 256,
                inference: str | None = None) -> np.ndarray:
        """(n,) probability of a robust grasp for crops (n, S, S) and z (n,) in metres; by the
        network as loaded (inference None or "eager": unfolded, so that today's plans stay
        bit for bit what they were), or by inference path `inference` (see `inference`). An
        ensemble's is the mean of its runs' probabilities."""
        if self.members:
            alone = [m.predict(images, z, batch_size, inference)
                     for m in (replace(self, members=()), *self.members)]
            return np.mean(alone, axis=0)
        loaded = inference in (None, "eager")
        forward = self.network if loaded else self.inference(inference).forward
        out = []
        for start in range(0, len(z), batch_size):
            depth = torch.from_numpy(np.ascontiguousarray(images[start:start + batch_size]))
            zt = torch.from_numpy(np.ascontiguousarray(z[start:start + batch_size]))
            image, zn = network_inputs(depth.to(self.device), zt.to(self.device), self.norm)
            image = image.contiguous(memory_format=torch.channels_last)
            logits = forward(image, zn).float()
            out.append(torch.softmax(logits, dim=1)[:, 1].cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)

    def scorer(self, depth: np.ndarray, intr: np.ndarray, batch_size: int = 256,
               inference: str | None = None, views: int = 1):
        """score(grasps) -> (n,) for one image, for the policies in plan/policy.py; the network
        runs by inference path `inference` (None or "eager": as loaded, float32). With `views`
        2 or 4 a grasp's score is the mean probability over its crop's symmetric views
        (`symmetric_views`)."""
        def score(grasps: ImageGrasps) -> np.ndarray:
            images, z = self.crops(depth, intr, grasps)
            if views == 1:
                return self.predict(images, z, batch_size, inference)
            p = self.predict(symmetric_views(images, views), np.tile(z, views), batch_size,
                             inference)
            return p.reshape(views, len(z)).mean(axis=0)
        return score

    def split_object_ids(self, side: str) -> set[int]:
        """object_id of every object on `side` (SPLIT_SIDES: "val" or "test") of the run's object
        split, for an ensemble on that side of every run's: objects the network never trained
        on, whose scenes can choose a policy or fit a second stage before the held-out objects
        are evaluated once. DatasetError for a run split otherwise (its val objects have rows in
        training too)."""
        if side not in SPLIT_SIDES:
            raise ValueError(f"side {side!r}: give one of {', '.join(SPLIT_SIDES)}.")
        if self.members:
            return set.intersection(*(m.split_object_ids(side)
                                      for m in (replace(self, members=()), *self.members)))
        from train.split import load_split

        split = load_split(self.run)
        if split.get("id_field") != "object_id":
            raise DatasetError(f"--split-side {side}: {self.run} was split by "
                               f"{split.get('id_field')}, so the objects of its {side} side have "
                               "rows in training too; give a run trained with --split object.")
        return set(map(int, split.get(f"{side}_ids") or ()))

    def training_object_ids(self) -> set[int]:
        """object_id of every object with a row on the training side of the run's split (of
        any run of an ensemble)."""
        if self.members:
            return set().union(*(m.training_object_ids()
                                 for m in (replace(self, members=()), *self.members)))
        from train.data import open_dataset
        from train.split import check_same_dataset, load_split, split_rows

        try:
            dataset = open_dataset(self.data)
        except DatasetError as exc:
            raise DatasetError(f"{self.run}: its training dataset is needed to know which objects "
                               f"it saw, and cannot be read ({exc})") from None
        split = load_split(self.run)
        check_same_dataset(split, dataset, self.run)
        train_rows, _ = split_rows(dataset, split)
        return set(np.unique(dataset.ids["object_id"][train_rows]).tolist())


VIEWS = (1, 2, 4)
SPLIT_SIDES = ("val", "test")  # plan eval --split-side


def symmetric_views(images: np.ndarray, views: int) -> np.ndarray:
    """(views * n, S, S): crops (n, S, S) (each centred on its grasp, the jaw axis along the
    rows), then each turned by 180 degrees (views >= 2: the same grasp with its jaws swapped),
    then mirrored across the jaw axis and across the axis between the jaws (views 4: the
    grasp on the mirror image of the scene, which has the same robust quality). The networks are
    trained without the `sym` augmentation unless asked, so the views score a grasp
    differently; their mean is a free ensemble (docs/planning.md measures it)."""
    if views not in VIEWS:
        raise ValueError(f"views {views}: give one of {', '.join(map(str, VIEWS))}.")
    turned = [images, images[:, ::-1, ::-1], images[:, ::-1, :], images[:, :, ::-1]][:views]
    return np.ascontiguousarray(np.concatenate(turned))


def planning_crops(depth: np.ndarray, intr: np.ndarray, grasps: ImageGrasps, max_width: float,
                   crop_size: int, out_size: int):
    """Crops (n, out_size, out_size) metres and z (n,) metres of image grasps, cut by datagen's
    own crop function with the camera frame as its "table" frame (camera pose = identity), so a
    grasp given by a dataset row's hand_pose gets that row's crop."""
    centers, axes = camera_grasps(grasps, intr)
    images, z, _ = crop_grasps(depth, intr, np.eye(4), centers, axes, max_width, crop_size,
                               out_size)
    return images, z


def load_planning_model(run: str | Path, device: str = "auto") -> PlanningModel:
    """The run's best checkpoint in eval mode on `device` (train.config DEVICES: auto picks
    cuda where available, as train does), with its dataset's settings. A comma list of runs is
    an ensemble: their mean probability scores a grasp; they must have been trained on datasets
    of the same settings (crops, gripper, label threshold, physics)."""
    runs = [r for r in str(run).split(",") if r.strip()] if "," in str(run) else [run]
    if len(runs) > 1:
        first, *others = (load_planning_model(r, device) for r in runs)
        for other in others:
            if other.build != first.build or other.out_size != first.out_size:
                raise DatasetError(f"--model {other.run}: trained on a dataset of other settings "
                                   f"than {first.run}'s; an ensemble's runs must share crops, "
                                   "gripper and labels.")
        return replace(first, members=tuple(others))
    run = Path(run)
    if not (run / "best.pt").is_file():
        raise DatasetError(f"--model {run}: no best.pt in it; give a run folder written by "
                           "`train fit` (it writes best.pt at its first validation).")
    config = read_run_config(run)
    torch_device = pick_device(device)
    network, checkpoint = load_network(run / "best.pt", torch_device)  # lean, or an older full one
    norm = checkpoint.get("norm") or load_normalisation(run)
    data = Path(config.data)
    build = dataset_build_config(data)
    if (data / MANIFEST_NAME).is_file() and build.crops.out_size != checkpoint["out_size"]:
        raise DatasetError(f"--model {run}: trained on {checkpoint['out_size']} px crops but its "
                           f"dataset {data} has {build.crops.out_size} px; the run folder is "
                           "damaged.")
    return PlanningModel(run=run, network=network, norm=norm, arch=checkpoint["arch"],
                         crop_size=build.crops.crop_size, out_size=checkpoint["out_size"],
                         build=build, data=data, device=torch_device)


def dataset_build_config(data: Path) -> BuildConfig:
    """The BuildConfig recorded in a graspforge dataset's manifest; the defaults (Dex-Net 2.0's
    settings) for a Dex-Net folder or a dataset no longer on disk."""
    if not (Path(data) / MANIFEST_NAME).is_file():
        return BuildConfig()
    manifest = read_manifest(data)
    try:
        return from_dict(manifest["config"])
    except (KeyError, ConfigError) as exc:
        raise DatasetError(f"{data}/{MANIFEST_NAME}: its config cannot be read with this "
                           f"graspforge ({exc}); rebuild the dataset or train a new run.") from None
