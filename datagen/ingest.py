"""Mesh ingest: any file trimesh reads -> one closed, centred, aligned, rescaled solid.

Parts that overlap (the convex decompositions in pybullet's random_urdfs, multi-body OBJ files)
are united into one manifold with manifold3d. A file that is empty, not a mesh, or cannot be
made watertight raises `MeshRejected` with one sentence saying why; the build skips it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .config import ConfigError, IngestConfig
from .seeding import derive_id

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


class MeshRejected(ValueError):
    """The mesh cannot be used; str(exc) is the reason, one sentence."""


@dataclass
class PreparedObject:
    name: str  # file stem
    path: str
    object_id: int  # stable for the same file content and ingest config
    mesh: trimesh.Trimesh  # watertight, metres, centre of mass at the origin, principal axes
    center_of_mass: np.ndarray  # (3,) metres (the origin, kept explicit for the physics)
    scale: float  # factor applied to the file's coordinates


def list_meshes(folder: str | Path) -> list[Path]:
    """Mesh files directly in `folder`, sorted by name (the build's object order)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"--meshes {folder}: no such folder; give a folder of mesh files.")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def object_id_for(path: str | Path, config: IngestConfig) -> int:
    content = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    settings = json.dumps(config.__dict__, sort_keys=True)
    return derive_id("object", content, settings)


def _load(path: Path) -> trimesh.Trimesh:
    if path.stat().st_size == 0:
        raise MeshRejected("the file is empty")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise MeshRejected(f"trimesh cannot read it as a mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshRejected("it holds no triangles")
    return loaded


def _close_part(part: trimesh.Trimesh) -> trimesh.Trimesh | None:
    """A watertight, outward-facing version of one connected part, or None."""
    if not part.is_watertight:
        trimesh.repair.fill_holes(part)
    if not part.is_watertight:
        return None
    trimesh.repair.fix_normals(part)
    return part if part.volume > 0 else None


def _closed_parts(mesh: trimesh.Trimesh, relative_merge: float | None):
    """Merge vertices, split into connected parts and close each; (parts, number still open)."""
    mesh = mesh.copy()
    if relative_merge is None:
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
    else:
        digits = int(-np.floor(np.log10(max(mesh.scale, 1e-12) * relative_merge)))
        mesh.merge_vertices(merge_tex=True, merge_norm=True, digits_vertex=digits)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    parts = mesh.split(only_watertight=False)
    closed = [_close_part(p) for p in parts]
    return closed, sum(c is None for c in closed)


def _voxel_remesh(mesh: trimesh.Trimesh, divisions: int = 128) -> trimesh.Trimesh | None:
    """Close small cracks (T-junctions, slivers) by filling a voxel grid and re-meshing it.

    The pitch is 1/divisions of the largest extent, so gaps narrower than that are bridged;
    a mesh with larger openings stays open and is rejected by the caller.
    """
    from scipy import ndimage

    pitch = mesh.extents.max() / divisions
    # Surface voxels from a dense, fixed-seed surface sample (far faster than subdividing).
    count = int(min(4e6, 8 * mesh.area / pitch**2)) + 1
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    points = np.concatenate([points, mesh.vertices])
    origin = mesh.bounds[0] - 2 * pitch
    index = np.floor((points - origin) / pitch).astype(np.int64)
    shape = index.max(axis=0) + 3
    grid = np.zeros(shape, dtype=bool)
    grid[index[:, 0], index[:, 1], index[:, 2]] = True
    # One voxel of dilation seals diagonal leaks between sampled surface voxels before filling;
    # the erosion afterwards gives the thickness back.
    grid = ndimage.binary_dilation(grid)
    grid = ndimage.binary_erosion(ndimage.binary_fill_holes(grid))
    # Marching cubes comes from scikit-image (a dependency); a failure here means no surface.
    solid = trimesh.voxel.ops.matrix_to_marching_cubes(grid, pitch=pitch)
    solid.apply_translation(origin + 0.5 * pitch)
    trimesh.repair.fix_normals(solid)
    if not solid.is_watertight or solid.volume <= 0:
        return None
    # Filling an open shell makes it solid all through; reject what was really an open surface
    # (a bowl, a sheet) whose filled volume dwarfs the volume enclosed by its convex hull.
    if solid.volume > 1.05 * mesh.convex_hull.volume:
        return None
    return solid


def make_solid(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge seams, close each connected part, and unite the parts into one manifold."""
    if len(mesh.nondegenerate_faces().nonzero()[0]) == 0:
        raise MeshRejected("every triangle is degenerate")
    # Texture and normal seams split vertices, and STL stores every triangle's corners apart with
    # rounding noise: try exact merging first, then merging within growing fractions of the size.
    for relative_merge in (None, 1e-6, 1e-5, 1e-4):
        closed, open_count = _closed_parts(mesh, relative_merge)
        if open_count == 0:
            break
    if open_count:
        solid = _voxel_remesh(mesh)
        if solid is None:
            raise MeshRejected(
                f"{open_count} of its {len(closed)} connected parts have holes that could not be "
                "closed, so it has no well-defined inside (export it as a closed surface)"
            )
        return solid
    if len(closed) == 1:
        solid = closed[0]
    else:
        try:
            solid = trimesh.boolean.union(closed, engine="manifold")
        except Exception as exc:
            raise MeshRejected(f"the union of its {len(closed)} parts failed ({exc})") from None
    if not solid.is_watertight or solid.volume <= 0:
        raise MeshRejected("the union of its parts is not a closed solid")
    return solid


def _simplify(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    import open3d as o3d

    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces)
    )
    simple = legacy.simplify_quadric_decimation(max_faces)
    out = trimesh.Trimesh(np.asarray(simple.vertices), np.asarray(simple.triangles), process=True)
    # Decimation may open the surface; keep the full mesh then.
    return out if out.is_watertight and out.volume > 0 else mesh


# Principal moments closer than this (relative to the largest) are one repeated moment: the
# eigenvectors inside its eigenspace are then whatever the eigensolver's last bits make them.
DEGENERATE_MOMENTS = 1e-9


def principal_frame(mesh: trimesh.Trimesh) -> np.ndarray:
    """(3, 3) rotation whose rows are the principal axes of inertia, chosen the same way on any
    machine: largest moment first (x), then the middle one (y), z = x cross y.

    An eigensolver returns each axis up to sign, and inside a repeated moment (a cylinder's, a
    cube's) any basis; which one it returns turns on the last bits of the inertia tensor, so a
    CPU with other SIMD kernels would get the object mirrored or spun. The sign is taken from
    the mesh itself: the first vertex (in file order) lying at least a quarter of the object's
    half-extent from the centre plane along the axis is put on its positive side. A repeated
    moment's eigenspace is given the file's own axes projected into it.
    mesh : watertight, centre of mass at the origin.
    """
    moments, vectors = np.linalg.eigh(mesh.moment_inertia)
    order = np.argsort(-moments, kind="stable")
    moments, axes = moments[order], vectors[:, order].T
    scale = max(abs(moments[0]), 1e-300)
    tied = [abs(moments[i] - moments[i + 1]) <= DEGENERATE_MOMENTS * scale for i in range(2)]
    if all(tied):
        axes = np.eye(3)
    elif any(tied):
        pair = [0, 1] if tied[0] else [1, 2]
        lone = axes[2 if tied[0] else 0]
        for reference in np.eye(3):
            first = reference - (reference @ lone) * lone
            if first @ first >= 0.5:
                break
        first /= np.linalg.norm(first)
        axes[pair[0]], axes[pair[1]] = first, np.cross(lone, first) if tied[0] else np.cross(first, lone)
    vertices = mesh.vertices - mesh.center_mass
    for row in (0, 1):
        along = vertices @ axes[row]
        far = np.flatnonzero(np.abs(along) >= 0.25 * np.abs(along).max())[0]
        if along[far] < 0:
            axes[row] = -axes[row]
    axes[2] = np.cross(axes[0], axes[1])
    return axes


def normalise(mesh: trimesh.Trimesh, config: IngestConfig) -> tuple[trimesh.Trimesh, float]:
    """Centre of mass to the origin, principal axes to x, y, z (`principal_frame`), rescale by
    config.scale_rule."""
    mesh = mesh.copy()
    mesh.apply_translation(-mesh.center_mass)
    transform = np.eye(4)
    transform[:3, :3] = principal_frame(mesh)
    mesh.apply_transform(transform)
    mesh.apply_translation(-mesh.center_mass)
    extents = mesh.extents
    # config.validate admits these three rules only.
    scale = {
        "min_extent": config.target_extent / extents.min(),
        "max_extent": config.target_extent / extents.max(),
        "none": 1.0,
    }[config.scale_rule]
    mesh.apply_scale(scale)
    return mesh, float(scale)


def canonical_faces(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The same mesh with its faces in one order: each face rotated (winding kept) to start at
    its lowest vertex index, the faces sorted by their indices.

    trimesh's grouping (connected parts, for one) orders faces with numpy's unstable argsort,
    whose order among ties differs between its AVX2 and AVX-512 kernels; the surface sampler
    draws faces by index, so that order must not depend on the CPU.
    """
    faces = np.asarray(mesh.faces)
    start = np.argmin(faces, axis=1)
    rotated = faces[np.arange(len(faces))[:, None], (start[:, None] + np.arange(3)) % 3]
    order = np.lexsort(rotated.T[::-1])
    return trimesh.Trimesh(mesh.vertices.copy(), rotated[order], process=False)


def prepare_mesh(path: str | Path, config: IngestConfig = IngestConfig()) -> PreparedObject:
    """Load, close, unite, normalise. Raises MeshRejected with the reason."""
    path = Path(path)
    raw = _load(path)
    solid = make_solid(raw)
    if config.max_faces and len(solid.faces) > config.max_faces:
        solid = _simplify(solid, config.max_faces)
    solid = canonical_faces(solid)
    mesh, scale = normalise(solid, config)
    if not np.all(np.isfinite(mesh.vertices)) or mesh.extents.min() <= 0:
        raise MeshRejected("it is flat (zero thickness along one axis)")
    return PreparedObject(
        name=path.stem,
        path=str(path),
        object_id=object_id_for(path, config),
        mesh=mesh,
        center_of_mass=np.asarray(mesh.center_mass, dtype=np.float64),
        scale=scale,
    )
