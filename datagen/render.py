"""Depth images of an object resting on the table, from cameras sampled on a sphere (Dex-Net 2.0).

The table plane z = 0 is rendered analytically (one ray/plane intersection per pixel); rays are
cast against the object only for the pixels inside the projection of its bounding box. Camera
frame is OpenCV's (x right, y down, z forward); depth is camera-frame z in metres, float32.
"""

from __future__ import annotations

import numpy as np

from .config import RenderConfig
from .raycast import MeshRaycaster


def sample_cameras(rng: np.random.Generator, n: int, config: RenderConfig):
    """Random cameras looking at the table origin, with the ranges of docs/references.md#rendering-and-crops.

    The camera sits at radius r ~ U[radius_min, radius_max] from the table origin, polar angle
    ~ U[polar_min, polar_max] from the table normal +z, azimuth ~ U[azimuth_min, azimuth_max];
    its optical axis points at the origin and it is rolled about that axis by U[roll_min,
    roll_max]. Before roll, image x (columns) is the azimuthal direction e_phi and image y (rows)
    the polar direction e_theta, which is well defined even straight above the table.

    rng : numpy Generator; n : number of cameras.
    Returns camera_poses : (n, 4, 4) float64 camera-to-table transforms,
    intrinsics : (n, 4) float64 (fx, fy, cx, cy) in pixels, fx = fy ~ U[focal_min, focal_max],
    principal point at the image centre ((width - 1) / 2, (height - 1) / 2) in pixel-index units,
    object_offsets : (n, 2) float64 metres, the object's table x, y ~ U[-object_offset, +].
    """
    radius = rng.uniform(config.radius_min, config.radius_max, n)
    polar = np.deg2rad(rng.uniform(config.polar_min_deg, config.polar_max_deg, n))
    azimuth = np.deg2rad(rng.uniform(config.azimuth_min_deg, config.azimuth_max_deg, n))
    roll = np.deg2rad(rng.uniform(config.roll_min_deg, config.roll_max_deg, n))
    focal = rng.uniform(config.focal_min, config.focal_max, n)
    offsets = rng.uniform(-config.object_offset, config.object_offset, (n, 2))

    st, ct = np.sin(polar), np.cos(polar)
    sp, cp = np.sin(azimuth), np.cos(azimuth)
    e_r = np.stack([st * cp, st * sp, ct], axis=1)
    e_theta = np.stack([ct * cp, ct * sp, -st], axis=1)
    e_phi = np.stack([-sp, cp, np.zeros(n)], axis=1)
    # (e_phi, e_theta, -e_r) is right-handed; roll turns the image axes about the optical axis.
    sr, cr = np.sin(roll)[:, None], np.cos(roll)[:, None]
    x_cam = cr * e_phi + sr * e_theta
    y_cam = -sr * e_phi + cr * e_theta

    poses = np.zeros((n, 4, 4))
    poses[:, :3, 0] = x_cam
    poses[:, :3, 1] = y_cam
    poses[:, :3, 2] = -e_r
    poses[:, :3, 3] = radius[:, None] * e_r
    poses[:, 3, 3] = 1.0
    intrinsics = np.stack(
        [focal, focal, np.full(n, (config.width - 1) / 2), np.full(n, (config.height - 1) / 2)],
        axis=1,
    )
    return poses, intrinsics, offsets


def table_depth(camera_poses: np.ndarray, intrinsics: np.ndarray, height: int, width: int,
                region: tuple[int, int, int, int] | None = None):
    """Depth of the table plane z = 0 at every pixel (0 where a pixel's ray misses it).

    camera_poses : (n, 4, 4) camera-to-table; intrinsics : (n, 4) fx, fy, cx, cy.
    region : (r0, r1, c0, c1), inclusive, to compute only that pixel rectangle; each of its
    pixels gets the value the whole image gives it (the same float32 operations on the same
    pixel indices).
    Returns (n, height, width) float32 metres of camera-frame z, or (n, r1 - r0 + 1,
    c1 - c0 + 1) for a region.
    """
    r0, r1, c0, c1 = (0, height - 1, 0, width - 1) if region is None else region
    camera_poses = np.asarray(camera_poses, dtype=np.float64).reshape(-1, 4, 4)
    intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 4)
    fx, fy, cx, cy = (intrinsics[:, j, None].astype(np.float32) for j in range(4))
    slope_x, slope_y, slope_z = (camera_poses[:, 2, j, None].astype(np.float32) for j in range(3))
    cam_height = camera_poses[:, 2, 3, None, None].astype(np.float32)
    # A pixel's ray (u, v, 1) in the camera frame has table-frame z-slope R[2] . (u, v, 1);
    # with camera-frame z = 1 per unit of ray, the plane's hit parameter is its depth directly.
    u = (np.arange(c0, c1 + 1, dtype=np.float32)[None, :] - cx) / fx * slope_x + slope_z
    v = (np.arange(r0, r1 + 1, dtype=np.float32)[None, :] - cy) / fy * slope_y
    slope = v[:, :, None] + u[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.divide(-cam_height, slope, out=slope)
    depth[~(depth > 0)] = 0.0  # misses: looking away from the plane, or parallel to it
    return depth


def _bbox_pixels(bounds, T_obj_cam, intrinsics, height, width):
    """Pixel rectangle (r0, r1, c0, c1), inclusive, covering the projected bounding box."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), axis=-1).reshape(8, 3)
    p = corners @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
    if np.any(p[:, 2] <= 1e-6):
        # The box reaches behind the camera: its projection is unbounded, cast every pixel.
        return 0, height - 1, 0, width - 1
    fx, fy, cx, cy = intrinsics
    cols = fx * p[:, 0] / p[:, 2] + cx
    rows = fy * p[:, 1] / p[:, 2] + cy
    r0 = max(int(np.floor(rows.min())), 0)
    r1 = min(int(np.ceil(rows.max())), height - 1)
    c0 = max(int(np.floor(cols.min())), 0)
    c1 = min(int(np.ceil(cols.max())), width - 1)
    return r0, r1, c0, c1


def crop_region(centers: np.ndarray, radius: float, height: int, width: int):
    """(r0, r1, c0, c1), inclusive: the smallest pixel rectangle holding every pixel within
    `radius` (per axis) of the (k, 2) (row, col) centres, and for a centre outside the image the
    two nearest rows or columns inside it, which is what a bilinear read clamped to the image
    touches there. None for no centres."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    if len(centers) == 0:
        return None
    rows, cols = centers[:, 0], centers[:, 1]
    r0 = int(np.clip(np.floor(rows.min() - radius), 0, max(height - 2, 0)))
    r1 = int(np.clip(np.ceil(rows.max() + radius), min(1, height - 1), height - 1))
    c0 = int(np.clip(np.floor(cols.min() - radius), 0, max(width - 2, 0)))
    c1 = int(np.clip(np.ceil(cols.max() + radius), min(1, width - 1), width - 1))
    return r0, r1, c0, c1


def _object_rays(T_cam_obj: np.ndarray, intrinsics: np.ndarray, r0: int, r1: int, c0: int,
                 c1: int):
    """Origins, directions (object frame) and length per unit of camera z of the rays of the
    pixel rectangle, element by element (no matrix product, whose kernel can change with the
    batch size), so a pixel's ray is the same whatever rectangle it is cast in."""
    fx, fy, cx, cy = intrinsics
    x = ((np.arange(c0, c1 + 1, dtype=np.float64) - cx) / fx)[None, :]
    y = ((np.arange(r0, r1 + 1, dtype=np.float64) - cy) / fy)[:, None]
    R = T_cam_obj[:3, :3]
    directions = np.stack([x * R[j, 0] + y * R[j, 1] + R[j, 2] for j in range(3)],
                          axis=-1).reshape(-1, 3)
    origins = np.broadcast_to(T_cam_obj[:3, 3], directions.shape)
    return origins, directions, np.sqrt(x * x + y * y + 1.0).reshape(-1)


def render_depth_batch(
    caster: MeshRaycaster,
    T_obj_table: np.ndarray,
    camera_poses: np.ndarray,
    intrinsics: np.ndarray,
    height: int,
    width: int,
    *,
    bounds: np.ndarray,
    regions: list | None = None,
) -> np.ndarray:
    """Depth images of one object pose from several cameras, with one batched ray cast.

    caster : MeshRaycaster holding the mesh in object coordinates.
    T_obj_table : (4, 4) object-to-table transform: the stable pose with the object's table
        offset composed.
    camera_poses : (n, 4, 4) camera-to-table; intrinsics : (n, 4) fx, fy, cx, cy in pixels.
    bounds : (2, 3) metres, the mesh's axis-aligned bounding box in object coordinates
        (trimesh's `mesh.bounds`); only pixels inside its projection are cast against the mesh.
    regions : None for whole images, or per image a pixel rectangle (r0, r1, c0, c1)
        (`crop_region`, None for nothing) to render; the other pixels are left 0. A rendered
        pixel has the same value either way (the table's closed form and each pixel's ray are
        computed element by element), so crops that read inside the rectangles equal crops of
        the whole images.
    Returns depth : (n, height, width) float32 metres of camera-frame z = min(table, object);
    0 where a pixel sees neither.
    """
    camera_poses = np.asarray(camera_poses, dtype=np.float64).reshape(-1, 4, 4)
    intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 4)
    T_obj_table = np.asarray(T_obj_table, dtype=np.float64)
    T_table_obj = np.linalg.inv(T_obj_table)
    n = len(camera_poses)
    if regions is None:
        depth = table_depth(camera_poses, intrinsics, height, width)
        regions = [(0, height - 1, 0, width - 1)] * n
    else:
        depth = np.zeros((n, height, width), dtype=np.float32)
        for i, region in enumerate(regions):
            if region is not None:
                r0, r1, c0, c1 = region
                depth[i, r0:r1 + 1, c0:c1 + 1] = table_depth(
                    camera_poses[i], intrinsics[i], height, width, region)[0]

    origins, directions, spans, blocks = [], [], [], []
    for i in range(n):
        if regions[i] is None:
            continue
        T_cam_obj = T_table_obj @ camera_poses[i]  # camera frame -> object frame
        T_obj_cam = np.linalg.inv(T_cam_obj)
        r0, r1, c0, c1 = _bbox_pixels(bounds, T_obj_cam, intrinsics[i], height, width)
        w0, w1, v0, v1 = regions[i]
        r0, r1, c0, c1 = max(r0, w0), min(r1, w1), max(c0, v0), min(c1, v1)
        if r1 < r0 or c1 < c0:
            continue  # the object is outside this image (or the region)
        o, d, span = _object_rays(T_cam_obj, intrinsics[i], r0, r1, c0, c1)
        origins.append(o)
        directions.append(d)
        spans.append(span)
        blocks.append((i, r0, r1 + 1, c0, c1 + 1))
    if not blocks:
        return depth

    t, _, hit = caster.cast(np.concatenate(origins), np.concatenate(directions))
    object_depth = np.where(hit, t / np.concatenate(spans), np.inf).astype(np.float32)
    start = 0
    for i, r0, r1, c0, c1 in blocks:
        size = (r1 - r0) * (c1 - c0)
        block = object_depth[start:start + size].reshape(r1 - r0, c1 - c0)
        start += size
        view = depth[i, r0:r1, c0:c1]
        table = np.where(view > 0, view, np.inf)  # 0 marks "no table", not "at the camera"
        nearest = np.minimum(table, block)
        view[...] = np.where(np.isfinite(nearest), nearest, 0.0)
    return depth


def render_depth(
    caster: MeshRaycaster,
    T_obj_table: np.ndarray,
    camera_pose: np.ndarray,
    intrinsics: np.ndarray,
    height: int,
    width: int,
    *,
    bounds: np.ndarray,
) -> np.ndarray:
    """One depth image: (height, width) float32 metres; see `render_depth_batch`."""
    poses = np.asarray(camera_pose)[None]
    intrinsics = np.asarray(intrinsics)[None]
    return render_depth_batch(caster, T_obj_table, poses, intrinsics, height, width, bounds=bounds)[0]
