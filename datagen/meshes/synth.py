"""Procedural objects with controllable shape complexity (`datagen meshes synth`).

In the spirit of EGAD's complexity grid: five levels, 1 (a rounded convex solid) to 5 (many
parts, holes, thin walls, bumpy surfaces), drawn from five families of solids: superquadric
blobs with radial bumps, unions of random convex parts, extrusions of random polygons (with
holes and twist), solids of revolution (cups, vases, with handles) and frames with holes.
Booleans are manifold3d's, so every output is a closed, oriented manifold; each object is
aligned to its principal axes and scaled so that its smallest extent is `FILL` of the gripper's
opening, the direction a parallel jaw closes on it.

`complexity_score` measures the result: the Shannon entropy (bits) of the distribution of
integrated Gaussian curvature (the angular deficit of the vertices) in balls around points
sampled uniformly by area. A sphere has one value everywhere (0 bits); a box has flat faces
and eight corners (little); a bumpy, many-part object spreads over the whole range.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..config import ConfigError

LEVELS = (1, 2, 3, 4, 5)
FAMILIES = ("blob", "parts", "extrusion", "lathe", "frame")
FILL = 0.8  # smallest extent as a fraction of the gripper's max_width (YuMi 50 mm -> 40 mm)
MAX_ASPECT = 4.0  # largest extent at most this many times the smallest (long axes squeezed)
MAX_TRIES = 8  # a draw that fails a check (a part left apart, a self-touching sweep) is redrawn


@dataclass
class SynthObject:
    name: str  # file stem, e.g. synth_s0_0007_c3_lathe
    family: str
    level: int
    mesh: trimesh.Trimesh  # watertight, metres, centred, principal axes along x, y, z


class SynthError(ConfigError):
    """A flag of `datagen meshes synth` is wrong; the message says how."""


def parse_levels(text: str) -> tuple[int, ...]:
    """'3' -> (3,); '2..4' -> (2, 3, 4); anything else raises SynthError."""
    low, dots, high = text.partition("..")
    try:
        low_i, high_i = int(low), int(high if dots else low)
    except ValueError:
        raise SynthError(f"--complexity {text}: give a level or a range LOW..HIGH of levels "
                         f"{LEVELS[0]} to {LEVELS[-1]}, e.g. --complexity 2..4.") from None
    if not (LEVELS[0] <= low_i <= high_i <= LEVELS[-1]):
        raise SynthError(f"--complexity {text}: levels run from {LEVELS[0]} to {LEVELS[-1]} "
                         "with LOW <= HIGH, e.g. --complexity 2..4.")
    return tuple(range(low_i, high_i + 1))


# ---- shape families: (rng, level) -> manifold3d.Manifold of roughly unit size -----------------

def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation, uniform over SO(3) (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _from_trimesh(mesh: trimesh.Trimesh):
    from manifold3d import Manifold, Mesh

    return Manifold(Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                         tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))


def _blob(rng: np.random.Generator, level: int):
    """A superquadric, star-shaped about its centre, with 0 (level 1) to 32 radial bumps."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    d = sphere.vertices
    e1, e2 = rng.uniform(0.35, 1.2, 2)  # squareness along z and in the xy plane
    axes = rng.uniform(0.55, 1.0, 3)
    x, y, z = (np.abs(d) + 1e-12).T / axes[:, None]
    # Inside-outside function F is homogeneous of degree 2/e1, so the surface along d is at
    # radius F(d)^(-e1/2).
    f = (x ** (2 / e2) + y ** (2 / e2)) ** (e2 / e1) + z ** (2 / e1)
    radius = f ** (-e1 / 2)
    waves = (0, 3, 8, 16, 32)[level - 1]
    if waves:
        omega = rng.normal(size=(waves, 3))
        omega *= (rng.uniform(1.5, 1.5 + level, waves) / np.linalg.norm(omega, axis=1))[:, None]
        amp = rng.uniform(0.02, 0.03 + 0.025 * level, waves) / np.sqrt(waves / 3)
        phase = rng.uniform(0, 2 * np.pi, waves)
        radius = radius * np.exp(np.sin(d @ omega.T * np.pi + phase) @ amp)
    return _from_trimesh(trimesh.Trimesh(d * radius[:, None], sphere.faces, process=False))


def _convex_part(rng: np.random.Generator, thin: bool):
    from manifold3d import Manifold

    semi = rng.uniform(0.25, 0.55, 3)
    if thin:  # a plate or fin: one semi-axis about a tenth of the others
        semi[rng.integers(3)] = rng.uniform(0.04, 0.08)
    points = rng.normal(size=(int(rng.integers(10, 24)), 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return Manifold.hull_points(points * semi @ _random_rotation(rng).T)


def _parts(rng: np.random.Generator, level: int):
    """A union of 1-2 (level 1) to 9-10 (level 5) random convex parts, each centred inside one
    placed before it so the union is connected; from level 4 some parts are thin plates."""
    from manifold3d import Manifold, OpType

    count = 2 * level - 1 + int(rng.integers(0, 2))
    parts, placed = [], []  # placed: (centre, hull vertices) of each part
    for _ in range(count):
        centre = np.zeros(3)
        if placed:  # 70% of the way from an earlier part's centre to one of its corners
            anchor, corners = placed[int(rng.integers(len(placed)))]
            centre = anchor + 0.7 * (corners[int(rng.integers(len(corners)))] - anchor)
        part = _convex_part(rng, thin=level >= 4 and rng.random() < 0.3).translate(centre)
        parts.append(part)
        placed.append((centre, part.to_mesh().vert_properties[:, :3].astype(np.float64)))
    return Manifold.batch_boolean(parts, OpType.Add)


def _polygon(rng: np.random.Generator, corners: int, jitter: float) -> np.ndarray:
    """(corners, 2) counter-clockwise star polygon around the origin, radii in [1 - jitter, 1]."""
    angles = np.sort(rng.uniform(0, 2 * np.pi, corners))
    # Spread the angles out so no two corners nearly coincide.
    angles = 0.5 * angles + 0.5 * np.linspace(0, 2 * np.pi, corners, endpoint=False) + angles[0]
    radii = rng.uniform(1 - jitter, 1, corners)
    return np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


def _holes(rng: np.random.Generator, section, count: int, wall: float):
    """`section` minus up to `count` round holes, each at least `wall` from every edge."""
    from manifold3d import CrossSection, JoinType

    inner = section.offset(-wall, JoinType.Round)
    for _ in range(count):
        for _try in range(20):
            radius = rng.uniform(0.1, 0.3)
            centre = rng.uniform(-0.8, 0.8, 2)
            hole = CrossSection.circle(radius, 32).translate(centre)
            if abs((hole - inner).area()) < 1e-9:  # inside the inset outline
                section = section - hole
                inner = inner - hole.offset(wall, JoinType.Round)
                break
    return section


def _extrusion(rng: np.random.Generator, level: int):
    """A random polygon (3 + 2 level corners, deeper notches with level) extruded; from level 3
    it twists, from level 4 it has one or two round holes."""
    from manifold3d import CrossSection

    outline = _polygon(rng, 3 + 2 * level, jitter=0.08 * level)
    section = CrossSection([outline])
    if level >= 4:
        section = _holes(rng, section, level - 3, wall=0.12)
    height = rng.uniform(0.5, 1.4)
    twist = rng.uniform(-25, 25) * (level - 2) if level >= 3 else 0.0
    top = float(rng.uniform(0.6, 1.0)) if level >= 2 else 1.0
    return section.extrude(height, n_divisions=16 if twist else 0, twist_degrees=twist,
                           scale_top=(top, top)).translate((0, 0, -height / 2))


def _lathe(rng: np.random.Generator, level: int):
    """A solid of revolution from a random profile (2 + level knots); from level 3 a cup with a
    wall, from level 4 with a handle (a half torus on its side)."""
    from manifold3d import CrossSection

    knots = 2 + level
    z = np.linspace(-0.6, 0.6, knots) * rng.uniform(0.8, 1.3)
    r = rng.uniform(0.3, 0.55, knots)
    profile = np.concatenate([[[0, z[0]]], np.stack([r, z], axis=1), [[0, z[-1]]]])
    body = CrossSection([profile]).revolve(64)
    if level >= 3:
        wall = rng.uniform(0.06, 0.1)
        inner = np.stack([np.maximum(r - wall, 0.02), z], axis=1)
        floor = z[0] + rng.uniform(0.1, 0.2)
        inner = inner[z > floor]
        cavity = np.concatenate([[[0, floor]], [[inner[0, 0], floor]], inner,
                                 [[inner[-1, 0], z[-1] + 0.1]], [[0, z[-1] + 0.1]]])
        body = body - CrossSection([cavity]).revolve(64)
    if level >= 4:
        side = float(r[len(r) // 2])
        grip = rng.uniform(0.2, 0.3)
        thick = rng.uniform(0.04, 0.07)
        handle = (CrossSection.circle(thick, 24).translate((grip, 0)).revolve(48, 180)
                  .rotate((90, 0, 0)).rotate((0, 0, -90)).translate((side - thick, 0, 0)))
        body = body + handle
    return body


def _frame(rng: np.random.Generator, level: int):
    """A closed frame: a random polygon minus its inset, extruded (a ring with one hole); from
    level 4 a crossbar splits the hole in two, at level 5 a torus handle is joined on."""
    from manifold3d import CrossSection, JoinType

    outline = CrossSection([_polygon(rng, 4 + level, jitter=0.05 * level)])
    wall = rng.uniform(0.12, 0.2)
    section = outline - outline.offset(-wall, JoinType.Round)
    if level >= 4:
        bar = CrossSection.square((2.2, wall), center=True).rotate(float(rng.uniform(0, 180)))
        section = section + (bar ^ outline)
    height = rng.uniform(0.5, 1.0)
    solid = section.extrude(height).translate((0, 0, -height / 2))
    if level >= 5:
        ring = CrossSection.circle(0.05, 24).translate((0.3, 0)).revolve(48)
        solid = solid + ring.rotate((90, 0, 0)).translate((0.9, 0, 0))
    return solid


def _warp(solid, rng: np.random.Generator, level: int):
    """Bend and dent `solid` with a smooth random displacement u(x), stronger with level.

    u is a sum of sine waves whose Lipschitz constant is at most WARP_LIPSCHITZ[level] < 1, so
    x -> x + u(x) is one-to-one: the warped solid cannot touch itself and stays a manifold.
    """
    lipschitz = WARP_LIPSCHITZ[level - 1]
    if lipschitz == 0:
        return solid
    waves = 6
    omega = rng.normal(size=(waves, 3))
    omega *= (rng.uniform(2.0, 2.0 + 1.5 * level, waves) / np.linalg.norm(omega, axis=1))[:, None]
    direction = rng.normal(size=(waves, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    amp = lipschitz / waves / np.linalg.norm(omega, axis=1)
    phase = rng.uniform(0, 2 * np.pi, waves)

    def displace(points):
        points = np.asarray(points, dtype=np.float64)
        return points + (np.sin(points @ omega.T + phase) * amp) @ direction

    return solid.refine_to_length(WARP_EDGE).warp_batch(displace)


WARP_LIPSCHITZ = (0.0, 0.15, 0.3, 0.5, 0.75)  # per level; below 1 keeps the warp one-to-one
WARP_EDGE = 0.06  # edges are split to this length (object size about 1) before warping


GENERATORS = {"blob": _blob, "parts": _parts, "extrusion": _extrusion, "lathe": _lathe,
              "frame": _frame}


# ---- checks, sizing, files --------------------------------------------------------------------

def _to_trimesh(manifold) -> trimesh.Trimesh:
    data = manifold.to_mesh64()
    return trimesh.Trimesh(np.asarray(data.vert_properties)[:, :3], np.asarray(data.tri_verts),
                           process=False)


def fit_to_gripper(mesh: trimesh.Trimesh, max_width: float) -> trimesh.Trimesh:
    """Centre of mass to the origin, principal axes to x, y, z, smallest extent to FILL *
    max_width (metres) and every other extent squeezed to at most MAX_ASPECT times it."""
    mesh = mesh.copy()
    mesh.apply_translation(-mesh.center_mass)
    mesh.apply_transform(mesh.principal_inertia_transform)
    extents = mesh.extents
    smallest = FILL * max_width
    scale = smallest / extents.min() * np.minimum(1.0, MAX_ASPECT * extents.min() / extents)
    mesh.apply_transform(np.diag(np.append(scale, 1.0)))
    mesh.apply_translation(-mesh.center_mass)
    return mesh


def obj_bytes(mesh: trimesh.Trimesh, header: str = "datagen meshes synth") -> bytes:
    """The mesh as OBJ text (vertices to 0.1 micrometre, faces 1-based) under a `header`
    comment; the same mesh always gives the same bytes."""
    out = io.StringIO()
    out.write(f"# {header}\n")
    np.savetxt(out, mesh.vertices, fmt="v %.7f %.7f %.7f")
    np.savetxt(out, mesh.faces + 1, fmt="f %d %d %d")
    return out.getvalue().encode()


def _sound(mesh: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound, positive volume, one connected piece."""
    return (len(mesh.faces) > 0 and mesh.is_watertight and mesh.is_volume
            and mesh.body_count == 1)


def synth_object(seed: int, index: int, level: int, max_width: float,
                 family_index: int = 0) -> SynthObject:
    """Object `index` of the stream of `seed`, at complexity `level` (1..5), of the family
    FAMILIES[family_index % 5], sized for a gripper opening `max_width` metres. The same
    arguments give the same mesh bit for bit."""
    if level not in LEVELS:
        raise SynthError(f"complexity level {level}: give one of {LEVELS[0]} to {LEVELS[-1]}.")
    rng = np.random.default_rng([seed, index, level])
    family = FAMILIES[family_index % len(FAMILIES)]
    for _ in range(MAX_TRIES):
        solid = GENERATORS[family](rng, level)
        if family != "blob":  # blobs have their own bumps
            solid = _warp(solid, rng, level)
        solid = _to_trimesh(solid)
        if not _sound(solid):
            continue
        mesh = fit_to_gripper(solid, max_width)
        # Check what a reader of the file will see, not only the mesh in memory.
        text = obj_bytes(mesh)
        mesh = trimesh.load(trimesh.util.wrap_as_stream(text), file_type="obj", process=False)
        if _sound(mesh):
            name = f"synth_s{seed}_{index:04d}_c{level}_{family}"
            return SynthObject(name=name, family=family, level=level, mesh=mesh)
    raise RuntimeError(f"synth object {index} (seed {seed}, level {level}, {family}) failed "
                       f"its checks {MAX_TRIES} times")


# ---- complexity ---------------------------------------------------------------------------------

SCORE_SAMPLES = 2000  # surface points, uniform by area, fixed seed
SCORE_RADIUS = 0.2  # ball radius as a fraction of the radius of the sphere of equal area
SCORE_BINS = np.linspace(-2.0, 2.0, 81)  # integrated Gaussian curvature, radians; outside: clipped


def complexity_score(mesh: trimesh.Trimesh) -> float:
    """Shape complexity in bits: entropy of the integrated Gaussian curvature around surface points.

    The angular deficit (2 pi minus the angles meeting at a vertex) is the Gaussian curvature
    concentrated at that vertex; summed over the vertices inside a ball it is the curvature of
    that patch, whatever the tessellation (Gauss-Bonnet). Balls of radius SCORE_RADIUS * R
    (R = sqrt(area / 4 pi)) around SCORE_SAMPLES surface points give a distribution of patch
    curvatures; its histogram on SCORE_BINS has entropy 0 for a sphere and grows with the
    variety of corners, saddles, bumps and holes. Scale-free: depends on shape only.
    """
    from scipy.spatial import cKDTree

    radius = SCORE_RADIUS * np.sqrt(mesh.area / (4 * np.pi))
    points, _ = trimesh.sample.sample_surface(mesh, SCORE_SAMPLES, seed=0)
    pairs = cKDTree(points).sparse_distance_matrix(cKDTree(mesh.vertices), radius,
                                                   output_type="coo_matrix")
    patch = np.bincount(pairs.row, weights=mesh.vertex_defects[pairs.col], minlength=len(points))
    counts, _ = np.histogram(np.clip(patch, SCORE_BINS[0], SCORE_BINS[-1]), bins=SCORE_BINS)
    p = counts[counts > 0] / counts.sum()
    return float(max(0.0, -(p * np.log2(p)).sum()))  # max: no "-0.0" for a single bin


SYNTH_NOTICE = ("source: generated by `datagen meshes synth` (graspforge), no third-party content\n"
                "licence: none needed; the generated files may be used for any purpose")


def synth_meshes(out: str | Path, count: int, seed: int = 0, levels: tuple[int, ...] = LEVELS,
                 max_width: float = 0.05, progress: bool = True) -> list[dict]:
    """Write `count` objects into `out`, with NOTICE: object i at level levels[i % L] (L levels),
    of family FAMILIES[(i + i // L) % 5], so any L * 5 objects in a row hold every pair.

    Objects depend only on (seed, i, level), so a longer run repeats a shorter one's files.
    Returns one {"name", "family", "level", "faces", "extents", "complexity"} per object
    (extents in metres, complexity in bits).
    """
    from tqdm import tqdm

    from .folder import check_writable, update_notice, write_file

    if count < 1:
        raise SynthError(f"--count {count}: give a positive number of objects.")
    if seed < 0:
        raise SynthError(f"--seed {seed}: give a seed of at least 0.")
    out = Path(out)
    records, files = [], {}
    for index in tqdm(range(count), unit="obj", desc="synth", disable=not progress):
        obj = synth_object(seed, index, levels[index % len(levels)], max_width,
                           family_index=index + index // len(levels))
        files[obj.name + ".obj"] = obj_bytes(obj.mesh)
        records.append({"name": obj.name, "family": obj.family, "level": obj.level,
                        "faces": int(len(obj.mesh.faces)),
                        "extents": [round(float(e), 5) for e in sorted(obj.mesh.extents)],
                        "complexity": round(complexity_score(obj.mesh), 3)})
    todo = check_writable(out, files)
    out.mkdir(parents=True, exist_ok=True)
    for name, content in todo.items():
        write_file(out, name, content)
    listed = {f"{r['name']}.obj": f"{r['family']}, level {r['level']}, complexity "
              f"{r['complexity']:.2f} bits" for r in records}
    update_notice(out, "datagen meshes synth", SYNTH_NOTICE, listed)
    return records
