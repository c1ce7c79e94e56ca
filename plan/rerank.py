"""A second stage behind the network: the score's logit and what the image says of a grasp's place
on the object, combined by a logistic regression fitted on the judged candidates of training
objects (`benchmarks/plan_candidates.py --fit-rerank`).

Every candidate of every image scored by the network and judged by the physics showed that the
image holds cues the networks do not use (docs/planning.md, "Where the picks go wrong"): grasps
near the centroid of the object's pixels hold far more often than grasps at its rim, and jaws
that close across the object's major axis more often than along it, and jaws that meet the
surface square on far more often than at a slant (`jaw_contact_angles`). `plan.rerank: FILE`
makes the policy's score P(success | logit, cues) with the weights of FILE; every policy that
scores (rank, cem, fast) then optimises it instead of the network's probability.

The object's pixels are the segmentation mask when one is given, else the pixels nearer the
camera than the table plane fitted to the depth image (`table_mask`), so no camera pose is
needed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from datagen.image_grasps import ImageGrasps, surface_depth

# Every input a rerank file may weigh, in the order a fit writes them. A file names the inputs
# it weighs: one fitted before the contact angle existed names the others and is served as it is.
INPUTS = ("logit", "centroid_distance", "axis_alignment", "depth_offset_cm",
          "contact_angle_10deg", "bias")
CONTACT_ANGLE_CAP = 45.0  # degrees: past the cone of friction 1, any slant slips alike
GRADIENT_SIGMA = 1.0  # pixels: the smoothing of the depth gradient (the sampler's default)
ABOVE_TABLE = 3e-3  # m: a pixel nearer than the fitted table plane by more is the object's
LOGIT_CLIP = 1e-4  # probabilities are clipped to [this, 1 - this] before the logit


class RerankError(ValueError):
    """A rerank file that cannot serve the model it is given with."""


def table_mask(depth: np.ndarray, above: float = ABOVE_TABLE, iterations: int = 4) -> np.ndarray:
    """bool (H, W): the pixels nearer the camera than the dominant plane of the depth image by
    more than `above` metres. A plane's inverse depth is affine in the pixel coordinates, so the
    plane is a least-squares fit of 1/depth = a row + b col + c: first to the farther half of
    the pixels (the table lies behind the object), then refitted `iterations` times to the pixels
    within `above` of the last fit. Deterministic; works for any camera tilt at which the table
    fills most of the image."""
    height, width = depth.shape
    step = max(1, min(height, width) // 150)  # about 150 x 150 pixels take part in the fit
    rows, cols = np.mgrid[0:height:step, 0:width:step]
    z = depth[::step, ::step]
    valid = np.isfinite(z) & (z > 0)
    rows, cols, z = rows[valid].astype(float), cols[valid].astype(float), z[valid]
    design = np.stack([rows, cols, np.ones_like(rows)], 1)
    keep = z >= np.median(z)
    coef = np.zeros(3)
    for _ in range(iterations + 1):
        if keep.sum() < 3:
            break
        coef = np.linalg.lstsq(design[keep], 1.0 / z[keep], rcond=None)[0]
        keep = np.abs(z - 1.0 / (design @ coef)) < above
    inverse = (coef[0] * np.arange(height))[:, None] + coef[1] * np.arange(width) + coef[2]
    plane = np.where(inverse > 0, 1.0 / np.maximum(inverse, 1e-12), np.inf)
    return np.isfinite(depth) & (depth > 0) & (depth < plane - above)


@dataclass(frozen=True)
class MaskShape:
    """What a grasp's cues need of the object's pixels: their centroid (row, col), the square
    root of their count, and their major axis (unit (row, col))."""

    centroid: np.ndarray
    scale: float
    major_axis: np.ndarray


def mask_shape(mask: np.ndarray) -> MaskShape | None:
    """The MaskShape of the pixels of `mask` (bool (H, W)); None with fewer than 2 of them."""
    rows, cols = np.nonzero(mask)
    if len(rows) < 2:
        return None
    _, vectors = np.linalg.eigh(np.cov(np.stack([rows, cols])))
    return MaskShape(np.array([rows.mean(), cols.mean()]), float(np.sqrt(len(rows))),
                     vectors[:, -1])


def image_cues(mask: np.ndarray | MaskShape | None, centers: np.ndarray,
               angles: np.ndarray) -> dict[str, np.ndarray]:
    """What the image alone says of each grasp's place on the object (mask: bool (H, W), its
    pixels, or their `mask_shape`): the distance of its centre from the centroid of the pixels
    over the square root of their count (0 at the centre, about 0.5 at the rim of a round
    object), and |cos| of the angle between its jaw axis and the pixels' major axis (0: the jaws
    close across the object's long side). NaN where the mask has fewer than 2 pixels."""
    shape = mask if mask is None or isinstance(mask, MaskShape) else mask_shape(mask)
    if shape is None:
        return {"centroid_distance": np.full(len(centers), np.nan),
                "axis_alignment": np.full(len(centers), np.nan)}
    jaw = np.stack([np.sin(angles), np.cos(angles)], 1)  # (row, col), as the sampler's angles
    return {"centroid_distance": np.linalg.norm(centers - shape.centroid, axis=1) / shape.scale,
            "axis_alignment": np.abs(jaw @ shape.major_axis)}


def depth_gradient(depth: np.ndarray, sigma: float = GRADIENT_SIGMA) -> np.ndarray:
    """(2, H, W): d depth / d row and d depth / d col of the depth image smoothed by a Gaussian
    of `sigma` pixels (the sampler's edge normals are this gradient, normalised)."""
    from scipy.ndimage import gaussian_filter

    return np.stack(np.gradient(gaussian_filter(np.asarray(depth, np.float64), sigma)))


def jaw_contact_angles(depth: np.ndarray, intr: np.ndarray, grasps: ImageGrasps,
                       max_width: float, gradient: np.ndarray | None = None) -> np.ndarray:
    """(n,) degrees: for each image grasp, the larger of the angles at which its two jaws meet
    the object, as the depth image shows it.

    Each jaw closes at the grasp's depth along its axis, from half the gripper's opening
    (`max_width` metres, in pixels at that depth) towards the centre, and meets the first pixel
    nearer the camera than the grasp's depth. The surface's outward normal there is the
    image-plane depth gradient (`depth_gradient`, pointing away from the object's top), and the
    angle is the one between it and the direction the jaw comes from: 0 when the jaw meets the
    surface square on, above atan(friction) when a jaw of that friction slips. A jaw that meets
    nothing, or a surface without a gradient, counts as 90."""
    n = len(grasps)
    if n == 0:
        return np.zeros(0)
    grad = depth_gradient(depth) if gradient is None else gradient
    height, width = depth.shape
    half = 0.5 * max_width * float(intr[0]) / np.maximum(grasps.depths, 1e-6)
    steps = np.arange(int(np.ceil(half.max())) + 1)
    axis = np.stack([np.sin(grasps.angles), np.cos(grasps.angles)], 1)  # (row, col)
    worst = np.zeros(n)
    rows = np.arange(n)
    for sign in (1.0, -1.0):
        points = grasps.centers[:, None, :] + sign * steps[None, :, None] * axis[:, None, :]
        r = np.clip(np.rint(points[..., 0]).astype(int), 0, height - 1)
        c = np.clip(np.rint(points[..., 1]).astype(int), 0, width - 1)
        z = depth[r, c]
        solid = (z > 0) & (z < grasps.depths[:, None]) & (steps[None, :] <= half[:, None])
        met = solid.any(axis=1)
        first = len(steps) - 1 - np.argmax(solid[:, ::-1], axis=1)  # the outermost solid pixel
        rr, cc = r[rows, first], c[rows, first]
        normal = np.stack([grad[0][rr, cc], grad[1][rr, cc]], 1)
        length = np.linalg.norm(normal, axis=1)
        cos = np.einsum("ij,ij->i", normal, sign * axis) / np.maximum(length, 1e-300)
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        worst = np.maximum(worst, np.where(met & (length > 0), angle, 90.0))
    return worst


def rerank_inputs(score: np.ndarray, centroid_distance: np.ndarray,
                  axis_alignment: np.ndarray, depth_offset: np.ndarray,
                  contact_angle: np.ndarray | None = None,
                  inputs: tuple[str, ...] = INPUTS) -> np.ndarray:
    """(n, len(inputs)), the columns of `inputs` (names of INPUTS): the score's logit, the two
    cues, the depth offset below the surface in cm, the jaws' contact angle in tens of degrees
    (`jaw_contact_angles`, capped at CONTACT_ANGLE_CAP; needed only when `inputs` name it), and
    1. A cue that is NaN (no object pixels) is taken as 0."""
    p = np.clip(np.asarray(score, float), LOGIT_CLIP, 1 - LOGIT_CLIP)
    columns = {"logit": np.log(p / (1 - p)), "centroid_distance": centroid_distance,
               "axis_alignment": axis_alignment,
               "depth_offset_cm": 100 * np.asarray(depth_offset, float), "bias": np.ones(len(p))}
    if "contact_angle_10deg" in inputs:
        if contact_angle is None:
            raise ValueError("rerank_inputs: the inputs weigh the contact angle; pass it.")
        columns["contact_angle_10deg"] = np.minimum(contact_angle, CONTACT_ANGLE_CAP) / 10
    return np.nan_to_num(np.stack([columns[name] for name in inputs], 1))


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-3) -> np.ndarray:
    """Weights of a logistic regression of y (0/1) on x (its last column the bias, not
    penalised), by L-BFGS on the mean log loss + l2 |w|^2."""
    from scipy.optimize import minimize

    def loss(w):
        z = x @ w
        return np.mean(np.logaddexp(0, z) - y * z) + l2 * float(w[:-1] @ w[:-1])

    def grad(w):
        g = x.T @ (1 / (1 + np.exp(-(x @ w))) - y) / len(y)
        g[:-1] += 2 * l2 * w[:-1]
        return g

    return minimize(loss, np.zeros(x.shape[1]), jac=grad, method="L-BFGS-B").x


def checkpoint_digest(runs) -> str:
    """The networks a rerank file's weights belong to: sha256 of a run's best.pt (what
    `sha256sum best.pt` prints), or for an ensemble's runs, of their digests joined."""
    digests = [hashlib.sha256((Path(run) / "best.pt").read_bytes()).hexdigest() for run in runs]
    if len(digests) == 1:
        return digests[0]
    return hashlib.sha256(" ".join(digests).encode()).hexdigest()


def model_runs(model) -> list[Path]:
    """The run folders of a PlanningModel, an ensemble's members after the first."""
    return [Path(model.run), *(Path(m.run) for m in model.members)]


@dataclass(frozen=True)
class Reranker:
    """The weights of `inputs` (names of INPUTS; a rerank file's), for the run whose best.pt has
    `digest`."""

    weights: np.ndarray
    digest: str
    run: str
    inputs: tuple[str, ...] = INPUTS

    def logits(self, inputs: np.ndarray) -> np.ndarray:
        return inputs @ self.weights

    def to_dict(self) -> dict:
        return {"inputs": list(self.inputs), "weights": [float(w) for w in self.weights],
                "checkpoint_sha256": self.digest, "run": self.run}


@lru_cache(maxsize=8)
def _digest(runs: tuple[str, ...], mtimes: tuple[float, ...]) -> str:
    # hashed once per process and checkpoint (plan eval checks the file every trial); the
    # modification times are in the key so that a rewritten best.pt is hashed again
    return checkpoint_digest(runs)


def load_reranker(path: str | Path, runs: list[Path]) -> Reranker:
    """The rerank file at `path` for the network of the run folders `runs` (`model_runs`);
    RerankError if it is not one, or was fitted for another network."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RerankError(f"plan.rerank {path}: no such file; write one with "
                          "`python benchmarks/plan_candidates.py --fit-rerank FILE`.") from None
    except json.JSONDecodeError as exc:
        raise RerankError(f"plan.rerank {path}: not JSON ({exc}); give a file written by "
                          "benchmarks/plan_candidates.py --fit-rerank.") from None
    inputs = tuple(data.get("inputs", ())) if isinstance(data, dict) else ()
    if not {"logit", "bias"} <= set(inputs) or not set(inputs) <= set(INPUTS) \
            or len(set(inputs)) != len(inputs) or len(data.get("weights", ())) != len(inputs):
        raise RerankError(f"plan.rerank {path}: its inputs are not logit and bias with some of "
                          f"{', '.join(INPUTS[1:-1])}, one weight each; fit it again with "
                          "benchmarks/plan_candidates.py --fit-rerank.")
    mtimes = tuple((Path(run) / "best.pt").stat().st_mtime for run in runs)
    if data.get("checkpoint_sha256") != _digest(tuple(map(str, runs)), mtimes):
        model = ",".join(map(str, runs))
        raise RerankError(f"plan.rerank {path}: fitted for the network of {data.get('run')}, not "
                          f"for --model {model}; fit one for this model (benchmarks/"
                          "plan_candidates.py --model RUN --fit-rerank FILE).")
    return Reranker(np.asarray(data["weights"], float), data["checkpoint_sha256"],
                    str(data.get("run")), inputs)


class RerankScore:
    """`score` (the network's P(robust)) turned into the reranker's P(success) on one image:
    logistic(w . rerank_inputs) with the cues of the object's pixels (`mask`), the depth offset
    of each grasp below the surface at its centre (`depth_window` pixels around it) and, where
    the file weighs it, the jaws' contact angle (`intr`, the gripper's `max_width`)."""

    def __init__(self, score: Callable[[ImageGrasps], np.ndarray], reranker: Reranker,
                 depth: np.ndarray, mask: np.ndarray, depth_window: int,
                 intr: np.ndarray | None = None, max_width: float = 0.0):
        self.score, self.reranker = score, reranker
        self.depth, self.depth_window = depth, depth_window
        self.shape = mask_shape(mask)  # once an image: the policies score it several times
        self.angles = "contact_angle_10deg" in reranker.inputs
        if self.angles and (intr is None or max_width <= 0):
            raise ValueError("RerankScore: the reranker weighs the contact angle; give intr "
                             "and max_width.")
        self.intr, self.max_width = intr, max_width
        self.gradient = depth_gradient(depth) if self.angles else None

    def __call__(self, grasps: ImageGrasps) -> np.ndarray:
        p = self.score(grasps)
        if len(grasps) == 0:
            return np.zeros(0)
        cues = image_cues(self.shape, grasps.centers, grasps.angles)
        offset = grasps.depths - surface_depth(self.depth, grasps.centers, self.depth_window)
        angle = (jaw_contact_angles(self.depth, self.intr, grasps, self.max_width, self.gradient)
                 if self.angles else None)
        z = self.reranker.logits(rerank_inputs(p, cues["centroid_distance"],
                                               cues["axis_alignment"], offset, angle,
                                               self.reranker.inputs))
        return 1 / (1 + np.exp(-z))


def rerank_score(score, path: str, model, depth: np.ndarray, intr: np.ndarray,
                 segmask: np.ndarray | None, depth_window: int):
    """`score` as the policy should use it: unchanged when `path` (plan.rerank) is "", else behind
    the rerank file's second stage for the PlanningModel `model`, on the mask given or the one
    `table_mask` finds."""
    if not path:
        return score
    reranker = load_reranker(path, model_runs(model))
    mask = segmask.astype(bool) if segmask is not None else table_mask(depth)
    return RerankScore(score, reranker, depth, mask, depth_window, intr, model.max_width)
