"""Grasps in a depth image and Dex-Net 2.0's antipodal depth-image sampler, as the planner uses them.

The sampler and the image-grasp geometry live in `datagen/image_grasps.py`, where an on-policy
build (`datagen build` with `onpolicy.enabled`) samples its training grasps with the very same
code; this module is the planner's name for them.
"""

from __future__ import annotations

from datagen.image_grasps import (WIDTH_DEPTHS, ImageGrasps, SurfaceCheck, camera_grasps,
                                  clear_of_surface, depth_edges, grasp_poses, lift_grasps,
                                  opening_depth, sample_image_grasps, surface_depth, width_px)

__all__ = ["WIDTH_DEPTHS", "ImageGrasps", "SurfaceCheck", "camera_grasps", "clear_of_surface",
           "depth_edges", "grasp_poses", "lift_grasps", "opening_depth", "sample_image_grasps",
           "surface_depth", "width_px"]
