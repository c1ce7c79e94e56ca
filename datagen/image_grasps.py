"""Grasps in a depth image, their 3-D poses, and Dex-Net 2.0's antipodal depth-image sampler.

An image grasp is a centre pixel (row, col), the angle of its jaw axis in the image
(atan2(d row, d col), datagen's crop convention) and the depth z of its centre in metres. In 3-D
its centre lies on the pixel's ray at depth z and its jaw axis in the plane z = const; the gripper
approaches along the optical axis. Pixel coordinates are indices (pixel centres at integers); the
camera frame is OpenCV's (x right, y down, z forward).

One sampler for two users: the planner (`plan/`) proposes its candidates with it, and an
on-policy build (`onpolicy.enabled`, docs/pipeline.md) samples its image grasps with it, so the
training data hold the grasps the policy will meet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.config import WIDTH_DEPTHS, SamplerConfig

__all__ = ["WIDTH_DEPTHS", "ImageGrasps", "SurfaceCheck", "camera_grasps", "clear_of_surface",
           "depth_edges", "grasp_poses", "lift_grasps", "opening_depth", "sample_image_grasps",
           "surface_depth", "width_px"]


@dataclass
class ImageGrasps:
    """n grasps in one depth image.

    centers : (n, 2) float pixel indices (row, col); angles : (n,) radians (angle and angle + pi
    are the same grasp, but their crops are turned by 180 degrees, as datagen's crops of the two
    signs of a jaw axis are); depths : (n,) metres, camera-frame z of the grasp centre.
    """

    centers: np.ndarray
    angles: np.ndarray
    depths: np.ndarray

    def __len__(self) -> int:
        return len(self.depths)

    def subset(self, index) -> "ImageGrasps":
        index = np.asarray(index)
        return ImageGrasps(self.centers[index], self.angles[index], self.depths[index])

    @classmethod
    def make(cls, centers, angles, depths) -> "ImageGrasps":
        """Grasps from array-likes, as float64 of the documented shapes."""
        return cls(np.asarray(centers, dtype=np.float64).reshape(-1, 2),
                   np.asarray(angles, dtype=np.float64).reshape(-1),
                   np.asarray(depths, dtype=np.float64).reshape(-1))

    @classmethod
    def concat(cls, parts: list["ImageGrasps"]) -> "ImageGrasps":
        return cls(np.concatenate([p.centers for p in parts]),
                   np.concatenate([p.angles for p in parts]),
                   np.concatenate([p.depths for p in parts]))


def width_px(depths: np.ndarray, intr: np.ndarray, max_width: float) -> np.ndarray:
    """(n,) pixels spanned by a gripper opening of max_width metres at depths (n,) metres."""
    return max_width * float(intr[0]) / np.asarray(depths, dtype=np.float64)


def camera_grasps(grasps: ImageGrasps, intr: np.ndarray):
    """Centres (n, 3) metres and unit jaw axes (n, 3) in the camera frame.

    The axis lies in the plane of constant depth and projects to the image direction
    (cos angle, sin angle) in (col, row): (cos / fx, sin / fy, 0), normalised, so that
    datagen's `crop_grasps` recovers exactly this angle even when fx != fy.
    """
    fx, fy, cx, cy = (float(v) for v in intr)
    rows, cols = grasps.centers[:, 0], grasps.centers[:, 1]
    z = grasps.depths
    centers = np.stack([(cols - cx) / fx * z, (rows - cy) / fy * z, z], axis=1)
    axes = np.stack([np.cos(grasps.angles) / fx, np.sin(grasps.angles) / fy,
                     np.zeros(len(grasps))], axis=1)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return centers, axes


def grasp_poses(centers_cam: np.ndarray, axes_cam: np.ndarray) -> np.ndarray:
    """(n, 4, 4) gripper poses in the camera frame, in datagen's gripper-frame convention
    (datagen/collision.py: x = jaw axis, y = z cross x, z = approach, origin at the grasp centre);
    the approach is the optical axis +z."""
    n = len(centers_cam)
    approach = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    poses = np.zeros((n, 4, 4))
    poses[:, :3, 0] = axes_cam
    poses[:, :3, 1] = np.cross(approach, axes_cam)
    poses[:, :3, 2] = approach
    poses[:, :3, 3] = centers_cam
    poses[:, 3, 3] = 1.0
    return poses


def lift_grasps(grasps: ImageGrasps, intr: np.ndarray, camera_pose: np.ndarray,
                T_obj_table: np.ndarray):
    """Image grasps as the planner executes them, in the object frame of a resting object.

    intr : (4,) fx, fy, cx, cy; camera_pose : (4, 4) camera-to-table; T_obj_table : (4, 4)
    object-to-table (the stable pose). Returns centres (n, 3) metres, unit jaw axes (n, 3) and
    gripper rotations (n, 3, 3) (columns: jaw axis, z cross x, approach = the optical axis;
    `grasp_poses`), all in the object frame.
    """
    centers_cam, axes_cam = camera_grasps(grasps, intr)
    to_obj = np.linalg.inv(np.asarray(T_obj_table, dtype=np.float64)) @ camera_pose
    centers = centers_cam @ to_obj[:3, :3].T + to_obj[:3, 3]
    axes = axes_cam @ to_obj[:3, :3].T
    rotations = np.einsum("ij,njk->nik", to_obj[:3, :3],
                          grasp_poses(centers_cam, axes_cam)[:, :3, :3])
    return centers, axes, rotations


def clear_of_surface(depth: np.ndarray, intr: np.ndarray, grasps: ImageGrasps, gripper,
                     clearance: float = 0.0) -> np.ndarray:
    """(n,) bool: whether the open gripper, coming down the optical axis to each grasp, stays
    clear of every surface the depth image shows (`SurfaceCheck`, which see)."""
    return SurfaceCheck(depth, intr, gripper, clearance)(grasps)


class SurfaceCheck:
    """A free-space check of image grasps against one depth image alone.

    The gripper is datagen's box model (`swept_gripper_boxes` of `gripper`, a GripperConfig, at
    its tip_depth): two fingers and the palm. Each box is extended towards the camera, since the
    gripper arrives from there; a grasp collides when a pixel's 3-D point (its ray at the depth
    the image reads) lies inside the footprint of a box (the box's extent across the optical
    axis, about the grasp centre) and nearer the camera than that box's far face less
    `clearance` (metres; datagen's grasps.table_clearance, by which its collision check lifts the
    object off the table, so that fingertips may touch the table as they do there). Surfaces the
    camera cannot see (the far side of an object, a table hidden under it) are not checked, so
    a grasp that passes may still collide; one that fails meets a surface the camera sees.
    Every `stride`-th pixel of each grasp's neighbourhood is tested (2: a quarter of them; a
    YuMi finger is 9 pixels thick at 0.7 m with fx 525).

    depth : (H, W) metres without holes; intr : (4,) fx, fy, cx, cy. Calling it with
    ImageGrasps (n) returns (n,) bool, True where clear.
    """

    def __init__(self, depth: np.ndarray, intr: np.ndarray, gripper, clearance: float = 0.0,
                 stride: int = 2, chunk: int = 64):
        from datagen.collision import swept_gripper_boxes

        self.depth, self.intr, self.chunk = depth, intr, chunk
        self.centres, self.half = swept_gripper_boxes(gripper, 0.0, gripper.tip_depth)
        self.far = self.centres[:, 2] + self.half[:, 2] - clearance  # grasp-frame z of far faces
        fx, fy, cx, cy = (float(v) for v in intr)
        height, width = depth.shape
        rows, cols = np.mgrid[0:height, 0:width]
        self.cloud = np.stack([(cols - cx) / fx * depth, (rows - cy) / fy * depth, depth],
                              axis=-1).astype(np.float32)
        # the pixels around a centre that can show a point of a footprint, at the nearest depth
        reach = float(np.max(np.linalg.norm(np.abs(self.centres[:, :2]) + self.half[:, :2], axis=1)))
        nearest = float(depth[depth > 0].min()) if (depth > 0).any() else 1.0
        radius = int(np.ceil(reach * max(fx, fy) / nearest))
        d = np.arange(-radius, radius + 1, stride)
        offsets = np.stack(np.meshgrid(d, d, indexing="ij"), -1).reshape(-1, 2)
        self.offsets = offsets[np.linalg.norm(offsets, axis=1) <= radius]

    def __call__(self, grasps: ImageGrasps) -> np.ndarray:
        height, width = self.depth.shape
        centers_cam, axes_cam = camera_grasps(grasps, self.intr)
        clear = np.ones(len(grasps), dtype=bool)
        for start in range(0, len(grasps), self.chunk):
            part = slice(start, start + self.chunk)
            pixel = np.rint(grasps.centers[part]).astype(int)[:, None, :] + self.offsets
            inside = ((pixel[..., 0] >= 0) & (pixel[..., 0] < height)
                      & (pixel[..., 1] >= 0) & (pixel[..., 1] < width))
            r = np.clip(pixel[..., 0], 0, height - 1)
            c = np.clip(pixel[..., 1], 0, width - 1)
            points = self.cloud[r, c] - centers_cam[part, None, :].astype(np.float32)
            x_axis = axes_cam[part].astype(np.float32)  # jaw axis; y = optical axis x jaw axis
            x = points[..., 0] * x_axis[:, None, 0] + points[..., 1] * x_axis[:, None, 1]
            y = points[..., 1] * x_axis[:, None, 0] - points[..., 0] * x_axis[:, None, 1]
            z = points[..., 2]
            hit = np.zeros(x.shape, dtype=bool)
            for centre, extent, face in zip(self.centres, self.half, self.far):
                hit |= ((np.abs(x - centre[0]) <= extent[0]) & (np.abs(y - centre[1]) <= extent[1])
                        & (z < face))
            clear[part] = ~np.any(hit & inside & (self.depth[r, c] > 0), axis=1)
        return clear


def depth_edges(depth: np.ndarray, config: SamplerConfig, segmask: np.ndarray | None = None):
    """Edge pixels of a depth image and their image-plane normals (Dex-Net 2.0).

    The image is smoothed (Gaussian, depth_grad_gaussian_sigma), shrunk by downsample_rate, and
    a pixel whose depth gradient exceeds depth_grad_thresh (metres per shrunk pixel) is an edge;
    its coordinates are scaled back to the full image. The normal is the unit depth gradient of
    the smoothed full image (pointing to greater depth, so away from an object's top).
    Returns pixels (m, 2) int (row, col) and normals (m, 2) unit (d row, d col).
    """
    from scipy.ndimage import gaussian_filter

    smooth = gaussian_filter(depth.astype(np.float64), config.depth_grad_gaussian_sigma)
    rate = config.downsample_rate
    small = smooth[::rate, ::rate]
    grad_r, grad_c = np.gradient(small)
    edge = np.hypot(grad_r, grad_c) > config.depth_grad_thresh
    pixels = np.argwhere(edge) * rate
    full_r, full_c = np.gradient(smooth)
    normals = np.stack([full_r[pixels[:, 0], pixels[:, 1]], full_c[pixels[:, 0], pixels[:, 1]]], 1)
    norm = np.linalg.norm(normals, axis=1)
    keep = norm > 0
    if segmask is not None:
        keep &= segmask[pixels[:, 0], pixels[:, 1]]
    return pixels[keep], normals[keep] / norm[keep, None]


def sample_image_grasps(depth: np.ndarray, intr: np.ndarray, num_samples: int,
                        config: SamplerConfig, max_width: float, rng: np.random.Generator,
                        segmask: np.ndarray | None = None):
    """Up to num_samples antipodal grasps on the depth edges of one image (Dex-Net 2.0's sampler).

    Edge pixel pairs are candidates when their normals point within 2 atan(friction_coef) of
    opposite ways, they lie closer than the gripper's opening in pixels at the nearest depth, and
    the line between them lies inside both friction cones (each normal within atan(mu) of the
    outward line direction). Candidates are drawn in random order (at most max_rejection_samples);
    one is kept when its two edge points are at most max_width apart in 3-D, and it is at least
    min_grasp_dist from every kept grasp (pixels + angle_dist_weight (2/pi) arccos|a1.a2|). Its
    depth is the minimum depth within depth_window pixels of the centre plus U[min_depth_offset,
    max_depth_offset]. Edges must lie within max_dist_from_center of the image centre and
    min_dist_from_boundary from its border, and inside segmask (bool (H, W)) if given; beyond
    max_edge_pixels of them a random subset is used. The opening in pixels that bounds a pair
    is taken at `opening_depth` (sampler.width_depth).

    depth : (H, W) metres without holes (inpaint first); intr : (4,) fx, fy, cx, cy.
    Returns ImageGrasps (k <= num_samples) and contacts (k, 2, 2): the two edge pixels (row, col).
    """
    pixels, normals = _sampled_edges(depth, config, segmask, rng)
    empty = ImageGrasps.make(np.zeros((0, 2)), np.zeros(0), np.zeros(0)), np.zeros((0, 2, 2))
    if len(pixels) < 2 or num_samples < 1:
        return empty
    max_px = max_width * float(intr[0]) / opening_depth(depth, config, segmask)
    i, j = _antipodal_pairs(pixels, normals, max_px, np.cos(np.arctan(config.friction_coef)))
    if len(i) == 0:
        return empty
    order = rng.permutation(len(i))[: config.max_rejection_samples]
    i, j = i[order], j[order]
    p1, p2 = pixels[i].astype(np.float64), pixels[j].astype(np.float64)
    # 3-D distance of the two edge points, from their pixels and depths.
    fits = np.linalg.norm(_edge_points(depth, intr, p1) - _edge_points(depth, intr, p2),
                          axis=1) <= max_width
    centers = 0.5 * (p1 + p2)
    axis = p2 - p1
    angles = np.arctan2(axis[:, 0], axis[:, 1])
    surface = surface_depth(depth, centers, config.depth_window)
    depths = surface + rng.uniform(config.min_depth_offset, config.max_depth_offset, len(i))
    unit = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    kept = _spread_out(centers, unit, np.flatnonzero(fits & (surface > 0)), config, num_samples)
    grasps = ImageGrasps.make(centers[kept], angles[kept], depths[kept])
    return grasps, np.stack([p1[kept], p2[kept]], axis=1)


def opening_depth(depth: np.ndarray, config: SamplerConfig,
                  segmask: np.ndarray | None = None) -> float:
    """Metres: the depth at which the gripper opening in pixels bounds the sampler's edge pairs.
    width_depth "image": the nearest depth in the whole image; "object" (gqcnn's sampler): the
    nearest depth inside segmask plus min_depth_offset, the shallowest grasp depth on the
    object, so nearer clutter does not widen the pixel bound (the image's without a mask)."""
    valid = depth > 0
    if config.width_depth == "object" and segmask is not None and (valid & segmask).any():
        return float(depth[valid & segmask].min()) + config.min_depth_offset
    return float(depth[valid].min())


def _sampled_edges(depth: np.ndarray, config: SamplerConfig, segmask: np.ndarray | None,
                   rng: np.random.Generator):
    """The depth edges (pixels (m, 2), normals (m, 2)) the sampler may use: within
    max_dist_from_center of the image centre, min_dist_from_boundary from its border, and at
    most max_edge_pixels of them (a random subset beyond)."""
    height, width = depth.shape
    pixels, normals = depth_edges(depth, config, segmask)
    centre = np.array([(height - 1) / 2, (width - 1) / 2])
    border = config.min_dist_from_boundary
    inside = ((np.linalg.norm(pixels - centre, axis=1) <= config.max_dist_from_center)
              & (pixels[:, 0] >= border) & (pixels[:, 0] < height - border)
              & (pixels[:, 1] >= border) & (pixels[:, 1] < width - border))
    pixels, normals = pixels[inside], normals[inside]
    if len(pixels) > config.max_edge_pixels:
        pick = np.sort(rng.choice(len(pixels), config.max_edge_pixels, replace=False))
        pixels, normals = pixels[pick], normals[pick]
    return pixels, normals


def _antipodal_pairs(pixels: np.ndarray, normals: np.ndarray, max_px: float, cos_cone: float):
    """Index arrays (i, j), i < j, of the edge pairs whose normals point within the friction
    cones of opposite ways, closer than max_px pixels, with the line between them inside both
    cones (each normal within the cone of the outward line direction)."""
    normal_ip = normals @ normals.T
    diff = pixels[:, None, :] - pixels[None, :, :]  # p1 - p2
    dist = np.linalg.norm(diff, axis=2)
    i, j = np.nonzero((normal_ip < -cos_cone) & (dist < max_px) & (dist > 0) &
                      np.triu(np.ones_like(dist, dtype=bool), 1))
    v = diff[i, j] / dist[i, j, None]  # unit p1 - p2: contact 1's outward direction
    antipodal = ((np.einsum("ij,ij->i", normals[i], v) > cos_cone)
                 & (np.einsum("ij,ij->i", normals[j], -v) > cos_cone))
    return i[antipodal], j[antipodal]


def _edge_points(depth: np.ndarray, intr: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points of pixels (n, 2) (row, col) at the image's depth there."""
    fx, fy, cx, cy = (float(x) for x in intr)
    z = depth[pixels[:, 0].astype(int), pixels[:, 1].astype(int)]
    return np.stack([(pixels[:, 1] - cx) / fx * z, (pixels[:, 0] - cy) / fy * z, z], axis=1)


def surface_depth(depth: np.ndarray, centers: np.ndarray, window: int) -> np.ndarray:
    """(n,) the minimum depth within `window` pixels of each centre (n, 2) (row, col), rounded
    to the nearest pixel and clipped into the image."""
    height, width = depth.shape
    r = np.clip(np.rint(centers[:, 0]).astype(int), 0, height - 1)
    c = np.clip(np.rint(centers[:, 1]).astype(int), 0, width - 1)
    surface = np.full(len(centers), np.inf)
    for dr in range(-window, window + 1):
        for dc in range(-window, window + 1):
            rr, cc = np.clip(r + dr, 0, height - 1), np.clip(c + dc, 0, width - 1)
            surface = np.minimum(surface, depth[rr, cc])
    return surface


def _spread_out(centers: np.ndarray, unit: np.ndarray, candidates: np.ndarray,
                config: SamplerConfig, num_samples: int) -> np.ndarray:
    """Indices of up to num_samples of `candidates`, in order, each at least min_grasp_dist
    (pixels + angle_dist_weight (2/pi) arccos|a1.a2| of the unit jaw axes) from every one
    kept before it."""
    kept: list[int] = []
    for k in candidates:
        if kept:
            gap = np.linalg.norm(centers[kept] - centers[k], axis=1)
            cos = np.minimum(np.abs(unit[kept] @ unit[k]), 1.0)
            gap += config.angle_dist_weight * (2.0 / np.pi) * np.arccos(cos)
            if np.min(gap) <= config.min_grasp_dist:
                continue
        kept.append(k)
        if len(kept) == num_samples:
            break
    return np.asarray(kept, dtype=np.int64)
