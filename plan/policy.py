"""Grasping policies on one depth image: rank, cross-entropy method (Dex-Net 2.0), fast, random.

A policy takes the antipodal candidates `sample_image_grasps` found on an image (`Candidates`), a
`score` function (image grasps -> (n,) predicted probability of a robust grasp; a GQ-CNN, or an
analytic oracle in evaluation), the plan config and a Generator, and returns a `Choice`: the
grasp it picks, its score and the number of grasps it scored. `POLICIES` names every policy;
`plan grasp --policy`, `plan eval --policy` and the config's `policy` key read it, so a new
policy is one function and one line there. `plan_grasp` runs the whole thing on an image and
reports the chosen grasp with its 3-D pose, time and number of scored grasps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, NamedTuple

import numpy as np
from scipy.special import logsumexp

from plan.grasps import (ImageGrasps, SurfaceCheck, camera_grasps, grasp_poses,
                         sample_image_grasps, width_px)

if TYPE_CHECKING:  # annotations only: plan/config.py reads POLICIES from here
    from plan.config import CEMConfig, PlanConfig

Score = Callable[[ImageGrasps], np.ndarray]


class NoGraspFound(RuntimeError):
    """The sampler found no antipodal pair on the image's depth edges; str says what to try."""


@dataclass
class PlannedGrasp:
    """The chosen grasp. center (row, col) pixels, angle radians, depth metres, width_px and
    width_m the gripper opening, quality the score of the chosen grasp (None for a policy that
    scores nothing, as `random`),
    pose (4, 4) gripper pose in the camera frame (x jaw axis, z approach), seconds of planning,
    evaluations the number of grasps scored, candidates the antipodal samples drawn."""

    policy: str
    center: tuple[float, float]
    angle: float
    depth: float
    width_px: float
    width_m: float
    quality: float | None
    pose: np.ndarray
    seconds: float
    evaluations: int
    candidates: int

    def grasps(self) -> ImageGrasps:
        return ImageGrasps.make([self.center], [self.angle], [self.depth])

    def to_dict(self) -> dict:
        return {"policy": self.policy, "center_px": {"row": self.center[0], "col": self.center[1]},
                "angle_rad": self.angle, "depth_m": self.depth, "width_px": self.width_px,
                "width_m": self.width_m, "quality": self.quality,
                "pose_camera": np.asarray(self.pose).tolist(), "seconds": self.seconds,
                "evaluations": self.evaluations, "candidates": self.candidates}


# ---- a Gaussian mixture, fitted by EM (the few lines of sklearn's GaussianMixture that CEM needs)

def fit_gmm(x: np.ndarray, k: int, reg_covar: float, rng: np.random.Generator,
            max_iter: int = 50, tol: float = 1e-4):
    """Full-covariance Gaussian mixture of k components fitted to x (n, d) by EM.

    Initialised like sklearn's default: a hard assignment of each point to the nearest of k
    means (k distinct points drawn from rng; one Lloyd step), then EM with reg_covar added to
    every covariance diagonal; stops when the mean log-likelihood gains less than tol.
    Returns weights (k,), means (k, d), covariances (k, d, d).
    """
    n, d = x.shape
    k = max(1, min(k, n))
    means = x[rng.choice(n, k, replace=False)]
    nearest = ((x[:, None, :] - means[None]) ** 2).sum(-1).argmin(1)
    resp = np.zeros((n, k))
    resp[np.arange(n), nearest] = 1.0
    eye = np.eye(d)
    previous = -np.inf
    for _ in range(max_iter):
        counts = resp.sum(0) + 10 * np.finfo(float).eps
        weights = counts / n
        means = resp.T @ x / counts[:, None]
        diff = x[:, None, :] - means[None]  # (n, k, d)
        covs = np.einsum("nk,nki,nkj->kij", resp, diff, diff) / counts[:, None, None] + reg_covar * eye
        log_prob = _log_gaussian(x, means, covs) + np.log(weights)
        log_norm = logsumexp(log_prob, axis=1)
        resp = np.exp(log_prob - log_norm[:, None])
        likelihood = log_norm.mean()
        if likelihood - previous < tol:
            break
        previous = likelihood
    return weights, means, covs


def _log_gaussian(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(n, k) log densities of points x (n, d) under k Gaussians."""
    chol = np.linalg.cholesky(covs)  # (k, d, d)
    diff = x[None, :, :] - means[:, None, :]  # (k, n, d)
    solved = np.linalg.solve(chol, diff.transpose(0, 2, 1))  # (k, d, n)
    maha = (solved ** 2).sum(1).T  # (n, k)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
    return -0.5 * (x.shape[1] * np.log(2 * np.pi) + log_det[None] + maha)


def sample_gmm(weights, means, covs, m: int, rng: np.random.Generator) -> np.ndarray:
    """(m, d) draws from the mixture."""
    comp = rng.choice(len(weights), m, p=weights / weights.sum())
    chol = np.linalg.cholesky(covs)
    noise = rng.standard_normal((m, means.shape[1], 1))
    return means[comp] + (chol[comp] @ noise)[..., 0]


# ---- grasp features for the mixture: the two jaw endpoints in pixels and the depth (Dex-Net 2.0)

def grasp_features(grasps: ImageGrasps, intr: np.ndarray, max_width: float) -> np.ndarray:
    """(n, 5): jaw endpoint pixels p1 (row, col), p2 (row, col) and depth (metres), with the
    angle taken in [-pi/2, pi/2) so that a grasp and its half-turn share one feature vector."""
    half = 0.5 * width_px(grasps.depths, intr, max_width)[:, None]
    angles = np.mod(grasps.angles + np.pi / 2, np.pi) - np.pi / 2
    axis = np.stack([np.sin(angles), np.cos(angles)], axis=1)
    return np.concatenate([grasps.centers - half * axis, grasps.centers + half * axis,
                           grasps.depths[:, None]], axis=1)


def grasps_from_features(features: np.ndarray, shape: tuple[int, int]) -> ImageGrasps:
    """Image grasps from (n, 5) features; centres clipped into the image, depths kept positive."""
    p1, p2, depth = features[:, 0:2], features[:, 2:4], features[:, 4]
    centers = 0.5 * (p1 + p2)
    centers[:, 0] = np.clip(centers[:, 0], 0, shape[0] - 1)
    centers[:, 1] = np.clip(centers[:, 1], 0, shape[1] - 1)
    axis = p2 - p1
    return ImageGrasps.make(centers, np.arctan2(axis[:, 0], axis[:, 1]), np.maximum(depth, 1e-3))


# cem.final_choice: "last", the best of the last draw (Dex-Net 2.0); "elite", the best scored
FINAL_CHOICES = ("last", "elite")


def on_segmask(grasps: ImageGrasps, segmask: np.ndarray) -> np.ndarray:
    """(n,) bool: the grasp's centre, rounded to the nearest pixel, is inside the image and on a
    nonzero pixel of segmask (H, W)."""
    rows, cols = np.rint(grasps.centers[:, 0]), np.rint(grasps.centers[:, 1])
    inside = (rows >= 0) & (rows < segmask.shape[0]) & (cols >= 0) & (cols < segmask.shape[1])
    keep = np.zeros(len(grasps), dtype=bool)
    keep[inside] = segmask[rows[inside].astype(int), cols[inside].astype(int)] != 0
    return keep


def draw_on_segmask(weights, means, covs, config: CEMConfig, mean: np.ndarray, std: np.ndarray,
                    shape: tuple[int, int], segmask: np.ndarray | None,
                    rng: np.random.Generator) -> ImageGrasps:
    """num_gmm_samples grasps drawn from the mixture (normalised features, `mean` and `std`
    undo it). With a segmask and segmask_tries > 0, draws whose centre is off the mask are
    dropped and drawn again, up to segmask_tries batches in all (gqcnn's rejection), so fewer may
    come back (none when the mixture has left the object)."""
    def draw():
        features = sample_gmm(weights, means, covs, config.num_gmm_samples, rng) * std + mean
        return grasps_from_features(features, shape)

    if segmask is None or config.segmask_tries == 0:
        return draw()
    kept, count = [], 0
    for _ in range(config.segmask_tries):
        grasps = draw()
        grasps = grasps.subset(np.flatnonzero(on_segmask(grasps, segmask)))
        kept.append(grasps.subset(np.arange(min(len(grasps), config.num_gmm_samples - count))))
        count += len(kept[-1])
        if count == config.num_gmm_samples:
            break
    return ImageGrasps.concat(kept)


def cross_entropy(candidates: ImageGrasps, score: Score, intr: np.ndarray, max_width: float,
                  shape: tuple[int, int], config: CEMConfig, rng: np.random.Generator,
                  segmask: np.ndarray | None = None):
    """Dex-Net 2.0's cross-entropy method: score the candidates, then num_iters times fit a
    Gaussian mixture to the elite_frac best (features normalised by the elite's mean and std;
    ceil(gmm_component_frac * elites) components), draw num_gmm_samples grasps from it (on the
    segmask, `draw_on_segmask`) and score them. Returns the best grasp of the last draw
    (final_choice "last"; the last round that drew any) or of all scored (final_choice
    "elite"), as ImageGrasps of 1, its score, and the number of grasps scored."""
    grasps, q = candidates, score(candidates)
    evaluations = len(grasps)
    scored, scores = [grasps], [q]
    for _ in range(config.num_iters):
        num_elite = max(1, int(np.ceil(config.elite_frac * len(grasps))))
        elite = grasps.subset(np.argsort(-q, kind="stable")[:num_elite])
        features = grasp_features(elite, intr, max_width)
        mean, std = features.mean(0), features.std(0)
        std = np.where(std > 1e-9, std, 1.0)
        k = int(np.ceil(config.gmm_component_frac * num_elite))
        weights, means, covs = fit_gmm((features - mean) / std, k, config.gmm_reg_covar, rng,
                                       config.gmm_em_iters)
        draws = draw_on_segmask(weights, means, covs, config, mean, std, shape, segmask, rng)
        if len(draws) == 0:
            break  # every draw fell off the object: the last round's grasps stand
        grasps, q = draws, score(draws)
        evaluations += len(grasps)
        scored.append(grasps)
        scores.append(q)
    if config.final_choice == "elite":
        grasps, q = ImageGrasps.concat(scored), np.concatenate(scores)
    best = int(np.argmax(q))
    return grasps.subset([best]), float(q[best]), evaluations


# ---- the policies: each picks one grasp of the candidates; POLICIES names them

@dataclass(frozen=True)
class Candidates:
    """What a policy chooses from: the antipodal candidates on one depth image, with the
    image's intrinsics (4,), its (H, W), the gripper opening in metres and the object's mask
    (bool (H, W)) where one was given."""

    grasps: ImageGrasps
    intr: np.ndarray
    shape: tuple[int, int]
    max_width: float
    segmask: np.ndarray | None = None


class Choice(NamedTuple):
    """A policy's pick: one grasp (ImageGrasps of 1), its score (None if it scored none) and
    the number of grasps it scored."""

    grasp: ImageGrasps
    quality: float | None
    evaluations: int


def random_policy(candidates: Candidates, score: Score, config: PlanConfig,
                  rng: np.random.Generator) -> Choice:
    """A candidate drawn at random, unscored: the baseline."""
    return Choice(candidates.grasps.subset([rng.integers(len(candidates.grasps))]), None, 0)


def rank_policy(candidates: Candidates, score: Score, config: PlanConfig,
                rng: np.random.Generator) -> Choice:
    """The candidate of best score."""
    q = score(candidates.grasps)
    best = int(np.argmax(q))
    return Choice(candidates.grasps.subset([best]), float(q[best]), len(candidates.grasps))


def cem_policy(candidates: Candidates, score: Score, config: PlanConfig,
               rng: np.random.Generator) -> Choice:
    """Dex-Net 2.0's cross-entropy method seeded with the candidates (`cross_entropy`)."""
    return Choice(*cross_entropy(candidates.grasps, score, candidates.intr, candidates.max_width,
                                 candidates.shape, config.cem, rng, candidates.segmask))


def fast_policy(candidates: Candidates, score: Score, config: PlanConfig,
                rng: np.random.Generator) -> Choice:
    """The cross-entropy method with the `fast` section's settings (half of cem's evaluations,
    draws kept on the segmask, the best of all scored returned); its network runs by
    config.fast_inference (bfloat16 where the CPU has it: Policy.inference)."""
    return Choice(*cross_entropy(candidates.grasps, score, candidates.intr, candidates.max_width,
                                 candidates.shape, config.fast, rng, candidates.segmask))


def rank_samples(config: PlanConfig) -> int:
    return config.rank_samples


def config_inference(config: PlanConfig) -> str:
    return config.inference


@dataclass(frozen=True)
class Policy:
    """choose(candidates, score, config, rng) -> Choice; samples(config): the antipodal
    candidates drawn for it when `plan_grasp` is not given a number; inference(config): the
    inference path (plan/inference.py) of the network its `score` runs."""

    choose: Callable[[Candidates, Score, PlanConfig, np.random.Generator], Choice]
    samples: Callable[[PlanConfig], int] = rank_samples
    inference: Callable[[PlanConfig], str] = config_inference


POLICIES: dict[str, Policy] = {
    "cem": Policy(cem_policy, samples=lambda config: config.cem.num_seed_samples),
    "rank": Policy(rank_policy),
    "random": Policy(random_policy),
    "fast": Policy(fast_policy, samples=lambda config: config.fast.num_seed_samples,
                   inference=lambda config: config.fast_inference),
}


class FreeSpaceScore:
    """`score` behind the image's free-space check (`SurfaceCheck`, config.free_space): a
    grasp whose gripper would meet a surface the image shows scores 0 without reaching the
    network; `evaluations` counts the grasps that did."""

    def __init__(self, score: Score, depth: np.ndarray, intr: np.ndarray, gripper,
                 clearance: float):
        self.score, self.check = score, SurfaceCheck(depth, intr, gripper, clearance)
        self.evaluations = 0

    def __call__(self, grasps: ImageGrasps) -> np.ndarray:
        clear = np.flatnonzero(self.check(grasps))
        q = np.zeros(len(grasps))
        if len(clear):
            q[clear] = self.score(grasps.subset(clear))
            self.evaluations += len(clear)
        return q


def plan_grasp(depth: np.ndarray, intr: np.ndarray, score: Score, config: PlanConfig,
               max_width: float, rng: np.random.Generator, segmask: np.ndarray | None = None,
               policy: str | None = None, num_candidates: int | None = None,
               gripper=None, clearance: float = 0.0) -> PlannedGrasp:
    """Plan one grasp on a hole-free depth image (H, W) metres with intrinsics (4,).

    policy : a name in POLICIES (default config.policy); num_candidates: antipodal samples drawn
    (default the policy's `samples`: config.rank_samples, cem's seed set cem.num_seed_samples);
    gripper, clearance : the GripperConfig the free-space check (config.free_space) places, and
    how far its fingertips may reach past a surface (the dataset's grasps.table_clearance).
    Raises NoGraspFound when the sampler finds no candidate.
    """
    policy = policy or config.policy
    if policy not in POLICIES:
        raise ValueError(f"policy {policy!r}: choose one of {', '.join(POLICIES)}.")
    if config.free_space:
        if gripper is None:
            raise ValueError("free_space: give plan_grasp the gripper (a GripperConfig).")
        score = FreeSpaceScore(score, depth, intr, gripper, clearance)
    start = time.perf_counter()
    if num_candidates is None:
        num_candidates = POLICIES[policy].samples(config)
    candidates, _ = sample_image_grasps(depth, intr, num_candidates, config.sampler, max_width,
                                        rng, segmask)
    if len(candidates) == 0:
        raise NoGraspFound("no antipodal pair on the image's depth edges; check the depth units "
                           "(metres), the segmentation mask, or lower sampler.depth_grad_thresh.")
    chosen, quality, evaluations = POLICIES[policy].choose(
        Candidates(candidates, intr, depth.shape, max_width, segmask), score, config, rng)
    if isinstance(score, FreeSpaceScore) and evaluations:
        evaluations = score.evaluations  # the grasps the network scored (none for `random`)
    centers, axes = camera_grasps(chosen, intr)
    return PlannedGrasp(
        policy=policy, center=(float(chosen.centers[0, 0]), float(chosen.centers[0, 1])),
        angle=float(chosen.angles[0]), depth=float(chosen.depths[0]),
        width_px=float(width_px(chosen.depths, intr, max_width)[0]), width_m=float(max_width),
        quality=quality, pose=grasp_poses(centers, axes)[0],
        seconds=time.perf_counter() - start, evaluations=int(evaluations),
        candidates=len(candidates))
