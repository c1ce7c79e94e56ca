"""Rendering and crop throughput: 600x600 depth images and 96 -> 32 grasp crops.

Run: .venv/bin/python benchmarks/bench_render.py [--mesh meshes/bunny.obj] [--images 200]
Prints renders/s (one image per call and 50 per batched call), crops/s for 32/64/96 px
outputs, and how far the one-gather crop is from rotate -> crop -> 3x3 area-average resize.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh
from scipy import ndimage

from datagen.config import RenderConfig
from datagen.crops import crop_grasps
from datagen.raycast import MeshRaycaster
from datagen.render import render_depth, render_depth_batch, sample_cameras


def best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="meshes/bunny.obj")
    parser.add_argument("--images", type=int, default=200)
    parser.add_argument("--grasps", type=int, default=50, help="crops per image")
    args = parser.parse_args()

    mesh = trimesh.load(args.mesh, force="mesh")
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(0.04 / mesh.extents.min())  # Dex-Net scale: smallest extent 4 cm
    caster = MeshRaycaster.from_trimesh(mesh)
    config = RenderConfig()
    rng = np.random.default_rng(0)
    poses, intr, offsets = sample_cameras(rng, args.images, config)
    T = np.eye(4)
    T[:3, 3] = [offsets[0, 0], offsets[0, 1], -mesh.bounds[0, 2]]
    H, W = config.height, config.width
    render_depth(caster, T, poses[0], intr[0], H, W, bounds=mesh.bounds)  # builds the BVH

    t_single = best_of(lambda: [render_depth(caster, T, p, k, H, W, bounds=mesh.bounds)
                                for p, k in zip(poses, intr)])
    batch = 50
    t_batch = best_of(lambda: [render_depth_batch(caster, T, poses[i:i + batch], intr[i:i + batch],
                                                  H, W, bounds=mesh.bounds)
                               for i in range(0, args.images, batch)])
    print(f"mesh {args.mesh}: {len(mesh.faces)} faces, extents {np.round(mesh.extents * 100, 1)} cm")
    print(f"render 600x600, one per call : {args.images / t_single:8.0f} images/s "
          f"({1e3 * t_single / args.images:.2f} ms/image)")
    print(f"render 600x600, {batch} per call  : {args.images / t_batch:8.0f} images/s "
          f"({1e3 * t_batch / args.images:.2f} ms/image)")

    depths = render_depth_batch(caster, T, poses[:20], intr[:20], H, W, bounds=mesh.bounds)
    points, _ = trimesh.sample.sample_surface(mesh, args.grasps, seed=1)
    centers = points + T[:3, 3]
    theta = rng.uniform(0, 2 * np.pi, args.grasps)
    axes = np.column_stack([np.cos(theta), np.sin(theta), np.zeros(args.grasps)])
    for out_size in (32, 64, 96):
        t_crop = best_of(lambda: [crop_grasps(d, k, p, centers, axes, 0.05, 96, out_size)
                                  for d, k, p in zip(depths, intr, poses)])
        n = len(depths) * args.grasps
        print(f"crops 96->{out_size:<3d} ({args.grasps}/image)  : {n / t_crop:8.0f} crops/s "
              f"({1e3 * t_crop / n:.4f} ms/crop)")

    # The documented deviation: one bilinear sample per output pixel vs Dex-Net's order
    # (rotate the image bilinearly, crop 96, average each 3x3 block when resizing to 32).
    images, _, hand = crop_grasps(depths[0], intr[0], poses[0], centers, axes, 0.05, 96, 32)
    full, _, _ = crop_grasps(depths[0], intr[0], poses[0], centers, axes, 0.05, 96, 96)
    area = full.reshape(-1, 32, 3, 32, 3).mean(axis=(2, 4))
    diff = np.abs(images - area)
    print(f"one gather vs rotate->crop->3x3 area resize: mean |d| {1e3 * diff.mean():.3f} mm, "
          f"p99 {1e3 * np.percentile(diff, 99):.2f} mm, max {1e3 * diff.max():.1f} mm (depth edges)")
    # Check the rotation itself against scipy's bilinear affine warp at full resolution.
    g = 0
    a = hand[g, 3]
    rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # (i, j) -> (row, col)
    offset = hand[g, :2] - rot @ np.array([47.5, 47.5])
    warped = ndimage.affine_transform(depths[0], rot, offset=offset, output_shape=(96, 96),
                                      order=1, mode="nearest")
    print(f"96->96 crop vs scipy.ndimage.affine_transform (order 1): max |d| "
          f"{1e3 * np.abs(warped - full[g]).max():.4f} mm")


if __name__ == "__main__":
    main()
