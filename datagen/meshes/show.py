"""`datagen show-meshes`: a grid of a mesh folder's objects, ray-cast, with names, so a person
sees the variety of a folder before building from it.

Each mesh goes through the build's own ingest (`prepare_mesh`), so a tile shows what the build
will see: the united, closed solid at its build scale, or the reason it will be skipped. Tiles
are shaded ray-cast images (open3d, no GPU or OpenGL).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..atomic import atomic_write
from ..config import ConfigError, IngestConfig
from ..ingest import MeshRejected, list_meshes, prepare_mesh
from ..raycast import MeshRaycaster

TILE_PX = 200  # tile width in pixels; a tile is TILE_PX wide and TILE_PX * 1.1 high (title)
VIEW = np.array([1.0, -1.3, 0.9]) / np.linalg.norm([1.0, -1.3, 0.9])  # towards the camera
LIGHT = np.array([0.4, -0.6, 1.0]) / np.linalg.norm([0.4, -0.6, 1.0])


def shaded_view(mesh, pixels: int = TILE_PX) -> np.ndarray:
    """(pixels, pixels) float image in [0, 1] of `mesh` seen along -VIEW (orthographic), lit
    by LIGHT (Lambert) with white background; the mesh fills the frame."""
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(up, VIEW)
    right /= np.linalg.norm(right)
    up = np.cross(VIEW, right)
    centre = mesh.bounds.mean(axis=0)
    half = 0.55 * np.linalg.norm(mesh.extents)
    s = np.linspace(-half, half, pixels)
    u, v = np.meshgrid(s, -s)  # image rows go down
    origins = centre + 2 * half * VIEW + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up
    directions = np.broadcast_to(-VIEW, origins.shape)
    _, normals, hit = MeshRaycaster.from_trimesh(mesh).cast(origins, directions)
    shade = 0.25 + 0.75 * np.clip(normals @ LIGHT, 0.0, 1.0)
    return np.where(hit, shade, 1.0).reshape(pixels, pixels)


def pick(paths: list[Path], count: int) -> list[Path]:
    """`count` paths spread evenly over the sorted list (all when it is shorter)."""
    if count >= len(paths):
        return paths
    return [paths[i] for i in np.linspace(0, len(paths) - 1, count).round().astype(int)]


def show_meshes(folder: str | Path, out_png: str | Path, count: int = 16,
                config: IngestConfig = IngestConfig()) -> dict:
    """Draw `count` meshes of `folder` in a grid of ceil(sqrt(count)) columns; returns
    {"path", "shown", "rejected", "columns", "rows"}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .synth import complexity_score

    if not Path(folder).is_dir():
        raise ConfigError(f"{folder}: no such folder; give a folder of mesh files.")
    paths = list_meshes(folder)
    if not paths:
        raise ConfigError(f"{folder}: no mesh files (.obj .stl .ply .off .glb .gltf) in it; "
                          "give a folder of meshes.")
    chosen = pick(paths, count)
    columns = math.ceil(math.sqrt(len(chosen)))
    rows = math.ceil(len(chosen) / columns)
    inches = TILE_PX / 100
    fig, axes = plt.subplots(rows, columns, figsize=(columns * inches, rows * inches * 1.1),
                             dpi=100, squeeze=False)
    rejected = 0
    for ax, path in zip(axes.flat, chosen):
        try:
            obj = prepare_mesh(path, config)
        except MeshRejected as exc:
            rejected += 1
            ax.text(0.5, 0.5, f"skipped:\n{exc}", ha="center", va="center", wrap=True,
                    fontsize=6, color="#b00020", transform=ax.transAxes)
            title = path.name
        else:
            ax.imshow(shaded_view(obj.mesh), cmap="gray", vmin=0, vmax=1)
            size = " x ".join(f"{e * 1000:.0f}" for e in sorted(obj.mesh.extents))
            title = f"{path.name}\n{size} mm, {complexity_score(obj.mesh):.1f} bits"
        ax.set_title(title, fontsize=6)
    for ax in axes.flat:
        ax.set_axis_off()
    height = rows * inches * 1.1
    # Room at the top (inches) for the figure title above the first row's two-line titles.
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=1 - 0.55 / height,
                        wspace=0.05, hspace=0.3)
    fig.suptitle(f"{len(chosen)} of {len(paths)} meshes in {Path(folder).name} (build scale; "
                 "complexity in bits)", fontsize=8, y=1 - 0.05 / height, va="top")
    out_png = Path(out_png)
    with atomic_write(out_png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return {"path": str(out_png), "shown": len(chosen), "rejected": rejected,
            "columns": columns, "rows": rows}
