"""Every configurable value of `datagen build`, with its Dex-Net 2.0 reference default.

One dataclass per pipeline stage, nested in `BuildConfig`. A YAML file given with `--config`
overrides any subset (same nesting); command-line flags override the file. The resolved config
is written into the dataset manifest, and its hash guards against mixing builds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class IngestConfig:
    scale_rule: str = "min_extent"  # "min_extent" | "max_extent" | "none": which extent is rescaled
    target_extent: float = 0.04  # metres; Dex-Net rescales the smallest bbox extent to 4 cm
    max_faces: int = 500000  # meshes above this are simplified (quadric decimation) after repair


@dataclass
class PosesConfig:
    min_prob: float = 0.01  # stable poses with a lower probability are dropped


@dataclass
class GripperConfig:
    max_width: float = 0.05  # metres, YuMi opening
    min_width: float = 0.0  # metres
    finger_radius: float = 0.01  # metres, soft-finger contact patch radius (torsion)
    finger_thickness: float = 0.008  # metres, finger size along the jaw axis
    finger_breadth: float = 0.02  # metres, finger size across the jaw axis and approach
    finger_length: float = 0.03  # metres, finger size along the approach direction
    tip_depth: float = 0.005  # metres the fingertips reach past the grasp centre (along approach)
    palm_thickness: float = 0.01  # metres, palm size along the approach direction
    palm_breadth: float = 0.02  # metres, palm size across the jaw axis


@dataclass
class GraspsConfig:
    friction_coef: float = 0.5  # friction used to sample antipodal pairs
    target_num_grasps: int = 100  # grasps kept per object after coverage pruning
    num_surface_samples: int = 2000  # surface points tried as first contact
    num_cone_samples: int = 2  # jaw axes drawn inside the friction cone per surface point
    coverage_dist: float = 0.0025  # metres; Dex-Net pruning threshold
    coverage_angle_weight: float = 0.05  # metres per unit of (2/pi) arccos|a1.a2|
    table_alignment_deg: float = 5.0  # jaw axis within this angle of parallel to the table
    approach_offset_deg: float = 10.0  # approach angles tried in [-a, +a] about the jaw axis
    num_approach_offsets: int = 5
    approach_dist: float = 0.1  # metres of approach path checked for collision
    table_clearance: float = 0.005  # metres the object is lifted in the collision check


@dataclass
class QualityConfig:
    friction_coef: float = 0.5  # friction for the unperturbed Ferrari-Canny metric
    num_cone_faces: int = 8
    torque_scaling: float = 1000.0  # metres -> wrench units (Dex-Net)
    soft_fingers: bool = True
    num_samples: int = 25  # Monte-Carlo perturbations per robust label
    sigma_grasp_trans: float = 0.001  # metres
    sigma_grasp_rot: float = 0.001  # radians
    sigma_obj_trans: float = 0.005  # metres
    sigma_obj_rot: float = 0.01  # radians
    friction_mean: float = 0.5
    friction_std: float = 0.1  # truncated to [0, 1]
    label_threshold: float = 0.002  # label = robust_quality > threshold


@dataclass
class RenderConfig:
    height: int = 600  # pixels
    width: int = 600  # pixels
    focal_min: float = 520.0  # pixels
    focal_max: float = 530.0
    radius_min: float = 0.65  # metres, camera distance to the object
    radius_max: float = 0.75
    polar_min_deg: float = 0.1
    polar_max_deg: float = 5.0
    azimuth_min_deg: float = 0.0
    azimuth_max_deg: float = 360.0
    roll_min_deg: float = -0.2
    roll_max_deg: float = 0.2
    object_offset: float = 0.1  # metres; object placed at U[-a, a] in table x and y
    images_per_pose: int = 50


@dataclass
class CropsConfig:
    crop_size: int = 96  # pixels cut from the full image around the grasp centre
    out_size: int = 32  # pixels after bilinear resize (64 and 96 also supported)


@dataclass
class ShardsConfig:
    rows_per_shard: int = 10000
    compression: str = "lzf"  # "lzf" | "gzip" | "none"


@dataclass
class BuildConfig:
    seed: int = 0
    max_objects: int = 0  # 0: every mesh in the folder
    ingest: IngestConfig = field(default_factory=IngestConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    grasps: GraspsConfig = field(default_factory=GraspsConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    crops: CropsConfig = field(default_factory=CropsConfig)
    shards: ShardsConfig = field(default_factory=ShardsConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def content_hash(self) -> str:
        """sha256 of the resolved config; two builds may share a folder only if equal."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


class ConfigError(ValueError):
    """A config file or override a user wrote is wrong; the message says how."""


def merge_config(instance: Any, values: dict[str, Any], where: str) -> Any:
    """A copy of the config dataclass `instance` with `values` (nested dict) applied."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(values).__name__}.")
    known = {f.name: f for f in dataclasses.fields(instance)}
    changes = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(
                f"{where}: unknown key '{key}'; valid keys are {', '.join(sorted(known))}."
            )
        current = getattr(instance, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge_config(current, value, f"{where}.{key}")
        else:
            expected = type(current)
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
                raise ConfigError(
                    f"{where}.{key}: expected {expected.__name__}, got {value!r}."
                )
            changes[key] = value
    return dataclasses.replace(instance, **changes)


def from_dict(values: dict[str, Any], base: BuildConfig | None = None) -> BuildConfig:
    return merge_config(base or BuildConfig(), values, "config")


def load_yaml_config(base: Any, path: str | Path | None,
                     overrides: dict[str, Any] | None = None) -> Any:
    """`base` (a config dataclass), then the YAML file at `path` (if any), then `overrides`."""
    import yaml

    config = base
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"--config {path}: no such file; give the path of a YAML file.")
        try:
            values = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"--config {path}: not valid YAML ({exc}).") from None
        try:
            config = merge_config(config, values, "config")
        except ConfigError as exc:
            raise ConfigError(f"--config {path}: {exc}") from None
    if overrides:
        config = merge_config(config, overrides, "flags")
    return config


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> BuildConfig:
    """Defaults, then the YAML file at `path` (if any), then `overrides` (nested dict)."""
    return load_yaml_config(BuildConfig(), path, overrides)
