"""Grasp-centred depth crops (Dex-Net 2.0): centre the grasp, turn its jaw axis horizontal, resize.

Translate, rotate, crop and resize compose into one affine map from output pixel to source
pixel, so all crops of an image come from one vectorised bilinear gather. Pixel coordinates are
pixel indices (pixel centres at integers); camera frame is OpenCV's; depths are metres.
"""

from __future__ import annotations

import numpy as np


def project(points_table: np.ndarray, camera_pose: np.ndarray, intrinsics: np.ndarray):
    """Pixel coordinates and depth of table-frame points.

    points_table : (k, 3) metres; camera_pose : (4, 4) camera-to-table; intrinsics : (4,)
    fx, fy, cx, cy. Returns rows, cols : (k,) float64 pixel indices (col = fx x / z + cx,
    row = fy y / z + cy) and z : (k,) float64 camera-frame depth in metres.
    """
    p_cam = _camera_points(points_table, camera_pose)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        cols = fx * p_cam[:, 0] / z + cx
        rows = fy * p_cam[:, 1] / z + cy
    return rows, cols, z


def _camera_points(points_table: np.ndarray, camera_pose: np.ndarray) -> np.ndarray:
    """(k, 3) camera-frame coordinates of table-frame points: R^T (p - t), row-wise."""
    points = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    camera_pose = np.asarray(camera_pose, dtype=np.float64)
    return (points - camera_pose[:3, 3]) @ camera_pose[:3, :3]


def crop_reach(crop_size: int) -> float:
    """Pixels (per axis) from a grasp's projected centre within which `crop_grasps` reads the
    image: half the crop's diagonal, plus the bilinear neighbour and a pixel of margin."""
    return float(np.ceil(crop_size / 2 * np.sqrt(2.0))) + 2.0


def crop_grasps(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    camera_pose: np.ndarray,
    centers_table: np.ndarray,
    axes_table: np.ndarray,
    max_width: float,
    crop_size: int = 96,
    out_size: int = 32,
):
    """Depth crops centred on each grasp with its projected jaw axis along +columns.

    depth : (H, W) float metres, the full image; intrinsics : (4,) fx, fy, cx, cy;
    camera_pose : (4, 4) camera-to-table; centers_table : (k, 3) metres, grasp centres (midpoint
    of the contacts); axes_table : (k, 3) jaw axes (any length); max_width : metres, the
    gripper opening; crop_size : source pixels per crop side; out_size : output pixels per side.

    Output pixel (i, j) samples the bilinear interpolation of `depth` at
        (row, col) = (row_g, col_g) + s * R(angle) ((i, j) - (out_size - 1) / 2),   s = crop / out,
    i.e. rotate the image by -angle about the grasp centre, cut crop_size x crop_size around it,
    and resize to out_size with each output pixel taking the value at its centre. The grasp
    centre therefore lies at the centre of the crop, between the four middle pixels for even
    sizes, so left-right and up-down flips map the grasp onto itself. Rotate-then-resize
    interpolates twice and a resize with antialiasing (Pillow's bilinear) averages over its
    s x s footprint; this point-samples once, so it is sharper at depth edges and equal on
    smooth surfaces. For out_size == crop_size and angle 0 it returns the pixels themselves.
    Source positions outside the image take the nearest edge value.

    Returns images : (k, out_size, out_size) float32 metres, grasp_depth : (k,) float32
    camera-frame z of each centre in metres, hand_pose : (k, 7) float32 Dex-Net 2.0 columns:
    row, col (projected centre in the full image, pixels), z (metres), angle (radians, of the
    projected jaw axis: atan2(d row, d col)), row - cy, col - cx, gripper width in pixels
    (max_width * fx / z).
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"crop_grasps: depth must be one (H, W) image, got shape {depth.shape}.")
    centers = np.asarray(centers_table, dtype=np.float64).reshape(-1, 3)
    axes = np.asarray(axes_table, dtype=np.float64).reshape(-1, 3)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    rows, cols, z = project(centers, camera_pose, intrinsics)
    if np.any(~(z > 0)):
        raise ValueError("crop_grasps: a grasp centre lies behind the camera; check camera_pose "
                         "is the camera-to-table transform.")

    # Image direction of the jaw axis at the centre: derivative of the projection along it.
    a_cam = axes @ np.asarray(camera_pose, dtype=np.float64)[:3, :3]
    p_cam = _camera_points(centers, camera_pose)
    d_col = fx * (a_cam[:, 0] * z - p_cam[:, 0] * a_cam[:, 2]) / z**2
    d_row = fy * (a_cam[:, 1] * z - p_cam[:, 1] * a_cam[:, 2]) / z**2
    angle = np.arctan2(d_row, d_col)

    scale = crop_size / out_size
    offsets = (np.arange(out_size, dtype=np.float32) - (out_size - 1) / 2) * np.float32(scale)
    cos_a = np.cos(angle).astype(np.float32)[:, None, None]
    sin_a = np.sin(angle).astype(np.float32)[:, None, None]
    du = offsets[None, None, :]  # along output columns: the jaw axis
    dv = offsets[None, :, None]  # along output rows
    src_col = cols.astype(np.float32)[:, None, None] + cos_a * du - sin_a * dv
    src_row = rows.astype(np.float32)[:, None, None] + sin_a * du + cos_a * dv
    images = bilinear_sample(depth, src_row, src_col)

    hand_pose = np.stack(
        [rows, cols, z, angle, rows - cy, cols - cx, max_width * fx / z], axis=1
    ).astype(np.float32)
    return images, z.astype(np.float32), hand_pose


def bilinear_sample(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of image (H, W) at float pixel indices rows, cols (any shape).

    Positions outside the image are clamped to its edge (the nearest edge value).
    Returns float32 of the shape of rows.
    """
    height, width = image.shape
    r = np.clip(rows, 0, height - 1)
    c = np.clip(cols, 0, width - 1)
    # Upper-left neighbour at most one before the last row/col, so +1 stays inside the image.
    r0 = np.minimum(r.astype(np.int32), max(height - 2, 0))
    c0 = np.minimum(c.astype(np.int32), max(width - 2, 0))
    fr = (r - r0).astype(np.float32)
    fc = (c - c0).astype(np.float32)
    flat = image.reshape(-1)
    idx = r0 * width + c0
    step_r = 1 if height > 1 else 0
    step_c = 1 if width > 1 else 0
    top = flat[idx] * (1 - fc) + flat[idx + step_c] * fc
    bottom = flat[idx + step_r * width] * (1 - fc) + flat[idx + step_r * width + step_c] * fc
    return (top * (1 - fr) + bottom * fr).astype(np.float32)
