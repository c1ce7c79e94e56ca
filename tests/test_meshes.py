"""Mesh folders: procedural objects (watertight, sized, deterministic, complexity ordered),
imports from a package tree or wheel, and the mesh grid picture."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.cli import main
from datagen.config import IngestConfig
from datagen.ingest import prepare_mesh
from datagen.meshes import sources
from datagen.meshes.folder import MeshFolderError
from datagen.meshes.show import show_meshes
from datagen.meshes.sources import MeshSourceError, import_meshes
from datagen.meshes.synth import (FILL, MAX_ASPECT, SynthError, complexity_score, obj_bytes,
                                  parse_levels, synth_meshes, synth_object)

REPO = Path(__file__).resolve().parents[1]
ZLIB = ("This software is provided 'as-is', without any express or implied warranty.\n"
        "Permission is granted to anyone to use this software for any purpose, subject to the\n"
        "following restrictions: ... 2. Altered source versions must be plainly marked as such.\n")
MIT = "MIT License\nPermission is hereby granted, free of charge, to any person obtaining a copy\n"


# ---- synth --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("synth")
    return out, synth_meshes(out, 10, seed=0, max_width=0.05, progress=False)


def test_synth_objects_are_watertight_and_fit_the_gripper(synth_folder):
    out, records = synth_folder
    files = sorted(out.glob("*.obj"))
    assert len(files) == 10
    assert sorted(r["level"] for r in records) == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert len({r["family"] for r in records}) == 5  # ten objects in a row cover every family
    for path in files:
        mesh = trimesh.load(path, process=False)
        assert mesh.is_watertight and mesh.is_volume and mesh.body_count == 1, path.name
        extents = np.sort(mesh.extents)
        # Smallest extent 80% of the 50 mm opening; the others at most 4 times that.
        assert extents[0] == pytest.approx(FILL * 0.05, rel=1e-4)
        assert extents[0] < 0.05 and extents[-1] <= MAX_ASPECT * extents[0] * (1 + 1e-4)
        # The build's ingest reads each as one solid without repairing it.
        obj = prepare_mesh(path, IngestConfig())
        assert obj.mesh.volume == pytest.approx(mesh.volume * obj.scale**3, rel=1e-6)


def test_synth_panda_gripper_gets_larger_objects():
    obj = synth_object(0, 3, 2, max_width=0.08)
    assert np.sort(obj.mesh.extents)[0] == pytest.approx(FILL * 0.08, rel=1e-4)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, synth_folder):
    first, _ = synth_folder
    again = tmp_path / "again"
    synth_meshes(again, 10, seed=0, max_width=0.05, progress=False)
    for path in sorted(first.glob("*.obj")):
        assert (again / path.name).read_bytes() == path.read_bytes()
    assert (again / "NOTICE").read_bytes() == (first / "NOTICE").read_bytes()
    # Another process (fresh interpreter, fresh manifold3d state) writes the same bytes.
    code = ("import hashlib, sys; from datagen.meshes.synth import synth_object, obj_bytes; "
            "print(hashlib.sha256(obj_bytes(synth_object(0, 7, 3, 0.05, 7 + 1).mesh)).hexdigest())")
    digest = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, cwd=REPO).stdout.strip()
    name = next(first.glob("synth_s0_0007_c3_*.obj"))
    assert digest == hashlib.sha256(name.read_bytes()).hexdigest()
    other = tmp_path / "other"
    synth_meshes(other, 10, seed=1, max_width=0.05, progress=False)
    seed0 = {p.read_bytes() for p in first.glob("*.obj")}
    seed1 = {p.read_bytes() for p in other.glob("*.obj")}
    assert not seed0 & seed1


def test_complexity_score_known_shapes_and_level_ordering():
    assert complexity_score(trimesh.creation.icosphere(subdivisions=4)) == 0.0  # one bin
    assert complexity_score(trimesh.creation.box((1, 2, 3))) < 0.5  # flat faces, 8 corners
    # A sphere and an ellipsoid of other sizes and tessellations: scale-free and mesh-robust.
    sphere = complexity_score(trimesh.creation.icosphere(subdivisions=5, radius=7.0))
    assert sphere < 1.0
    means = {}
    for level in (1, 3, 5):
        scores = [complexity_score(synth_object(0, i, level, 0.05, family_index=i).mesh)
                  for i in range(5)]
        means[level] = np.mean(scores)
    assert means[1] + 1.0 < means[3] < means[5]


def test_parse_levels():
    assert parse_levels("3") == (3,)
    assert parse_levels("2..4") == (2, 3, 4)
    for bad in ("0..2", "4..2", "1..6", "high"):
        with pytest.raises(SynthError, match="--complexity"):
            parse_levels(bad)


def test_synth_refuses_to_overwrite_other_content(tmp_path, capsys):
    out = tmp_path / "meshes"
    out.mkdir()
    name = synth_object(0, 0, 1, 0.05).name + ".obj"
    (out / name).write_text("mine\n")
    assert main(["meshes", "synth", "--count", "3", "--out", str(out), "--quiet"]) == 2
    assert f"{name} exists with other content" in capsys.readouterr().err
    assert (out / name).read_text() == "mine\n"
    assert sorted(p.name for p in out.iterdir()) == [name]  # nothing else written
    assert main(["meshes", "synth", "--count", "2", "--out", str(out), "--complexity", "7"]) == 2
    assert "--complexity 7" in capsys.readouterr().err
    assert main(["meshes", "synth", "--count", "2", "--out", str(out), "--seed", "-1"]) == 2
    assert "--seed -1" in capsys.readouterr().err


# ---- import ------------------------------------------------------------------------------------

def _two_cubes_obj() -> str:
    """Two unit cubes as two OBJ objects, the second shifted by 0.5 along x (union volume 1.5),
    with a material library that is not shipped beside it."""
    lines = ["mtllib 000.mtl"]
    for k, shift in enumerate((0.0, 0.5)):
        cube = trimesh.creation.box((1, 1, 1))
        lines.append(f"o convex_{k}")
        lines += [f"v {x + shift:.6f} {y:.6f} {z:.6f}" for x, y, z in cube.vertices]
        lines += [f"f {a + 1 + 8 * k} {b + 1 + 8 * k} {c + 1 + 8 * k}" for a, b, c in cube.faces]
    return "\n".join(lines) + "\n"


def _pybullet_files(licence: str = ZLIB) -> dict[str, bytes]:
    box = trimesh.creation.box((0.02, 0.03, 0.04))
    return {
        "pybullet_data/__init__.py": b"",
        "pybullet_data/duck_vhacd.obj": box.export(file_type="obj").encode(),
        "pybullet_data/random_urdfs/000/000.obj": _two_cubes_obj().encode(),
        "pybullet_data/random_urdfs/000/000.mtl": b"newmtl blockmat\n",
        "pybullet_data/random_urdfs/001/001.obj": box.export(file_type="obj").encode(),
        "pybullet-3.2.7.dist-info/METADATA": b"Name: pybullet\nVersion: 3.2.7\n",
        "pybullet-3.2.7.dist-info/LICENSE.txt": licence.encode(),
    }


def _wheel(path: Path, files: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return path


def test_import_from_a_wheel(tmp_path):
    wheel = _wheel(tmp_path / "pybullet-3.2.7-cp311-none-any.whl", _pybullet_files())
    out = tmp_path / "out"
    result = import_meshes("pybullet", out, wheel=wheel, progress=False)
    assert result["version"] == "3.2.7" and result["licence"] == "zlib"
    assert sorted(p.name for p in out.iterdir()) == ["NOTICE", "duck.obj", "random_000.obj",
                                                     "random_001.obj"]
    with zipfile.ZipFile(wheel) as archive:  # copied byte for byte
        assert (out / "random_000.obj").read_bytes() == archive.read(
            "pybullet_data/random_urdfs/000/000.obj")
    # The two-part OBJ is one solid to the build: the union of the cubes, volume 1.5.
    obj = prepare_mesh(out / "random_000.obj", IngestConfig())
    assert obj.mesh.is_watertight
    assert obj.mesh.volume / obj.scale**3 == pytest.approx(1.5, rel=1e-9)
    notice = (out / "NOTICE").read_text()
    assert "== pybullet 3.2.7 (pybullet_data), zlib licence ==" in notice
    assert "Altered source versions must be plainly marked" in notice
    assert "  random_000.obj <- pybullet_data/random_urdfs/000/000.obj" in notice
    # Again: nothing new, the files counted as present; NOTICE lists each file once.
    again = import_meshes("pybullet", out, wheel=wheel, progress=False)
    assert (again["written"], again["present"]) == (0, 3)
    assert (out / "NOTICE").read_text().count("random_001.obj <-") == 1


def test_import_carries_a_licence_file_found_beside_a_mesh(tmp_path):
    files = _pybullet_files()
    files["pybullet_data/domino/domino.obj"] = files["pybullet_data/duck_vhacd.obj"]
    files["pybullet_data/domino/license.txt"] = b"If you use the model, cite PyBullet.\n"
    out = tmp_path / "out"
    import_meshes("pybullet", out, wheel=_wheel(tmp_path / "p.whl", files), progress=False)
    notice = (out / "NOTICE").read_text()
    assert "pybullet_data/domino/, domino/license.txt says:\n    If you use the model" in notice
    assert notice.count("says:") == 1  # the random_urdfs folders hold no licence file


def test_import_count_and_shared_notice(tmp_path):
    wheel = _wheel(tmp_path / "p.whl", _pybullet_files())
    out = tmp_path / "out"
    import_meshes("pybullet", out, count=2, wheel=wheel, progress=False)
    assert sorted(p.name for p in out.glob("*.obj")) == ["duck.obj", "random_000.obj"]
    synth_meshes(out, 1, seed=0, progress=False)
    notice = (out / "NOTICE").read_text()
    assert notice.count("== ") == 2 and "== datagen meshes synth ==" in notice
    import_meshes("pybullet", out, wheel=wheel, progress=False)  # the rest joins its section
    notice = (out / "NOTICE").read_text()
    assert notice.count("== ") == 2 and "files (3):" in notice


def test_import_robosuite_composed_object_from_a_wheel(tmp_path):
    nut = ('<mujoco><worldbody><body><body name="object">'
           '<geom pos="0 0 0" size="0.01 0.02 0.005" type="box"/>'
           '<geom pos="0.01 0 0" size="0.01 0.02 0.005" type="box"/>'
           '<geom pos="0 0 0" size="0.005 0.02 0.005" type="box" axisangle="0 0 1 1.5707963"/>'
           '</body></body></worldbody></mujoco>')
    bottle = trimesh.creation.cylinder(0.03, 0.1)
    files = {
        "robosuite/models/assets/objects/meshes/bottle.stl": bottle.export(file_type="stl"),
        "robosuite/models/assets/objects/meshes/bottle.obj": b"o not used\n",
        "robosuite/models/assets/objects/meshes/bottle.mtl": b"newmtl glass\n",
        "robosuite/models/assets/objects/round-nut.xml": nut.encode(),
        "robosuite-1.5.2.dist-info/METADATA": b"Name: robosuite\nVersion: 1.5.2\n",
        "robosuite-1.5.2.dist-info/licenses/LICENSE": MIT.encode(),
    }
    out = tmp_path / "out"
    result = import_meshes("robosuite", out, wheel=_wheel(tmp_path / "r.whl", files),
                           progress=False)
    assert result["licence"] == "MIT"
    assert sorted(p.name for p in out.glob("*.*") if p.name != "NOTICE") == ["bottle.stl",
                                                                             "round_nut.obj"]
    nut_mesh = trimesh.load(out / "round_nut.obj", process=False)
    # Boxes 20 x 40 x 10 mm at x = 0 and x = 10 mm overlap by half (30 x 40 x 10 mm together);
    # the third, turned 90 degrees, is 40 x 10 x 10 mm and sticks out 5 mm on either side.
    assert nut_mesh.is_watertight and nut_mesh.is_volume
    assert nut_mesh.volume == pytest.approx(0.03 * 0.04 * 0.01 + 2 * 0.005 * 0.01 * 0.01, rel=1e-6)
    np.testing.assert_allclose(nut_mesh.bounds, [[-0.02, -0.02, -0.005], [0.02, 0.02, 0.005]],
                               atol=1e-9)


def test_import_refuses_a_wrong_licence_and_a_missing_wheel(tmp_path, capsys):
    wheel = _wheel(tmp_path / "p.whl", _pybullet_files(licence=MIT))
    with pytest.raises(MeshSourceError, match="not the zlib licence"):
        import_meshes("pybullet", tmp_path / "out", wheel=wheel, progress=False)
    assert not (tmp_path / "out").exists()
    code = main(["meshes", "import", "pybullet", "--out", str(tmp_path / "o"),
                 "--wheel", str(tmp_path / "missing.whl")])
    assert code == 2 and "--wheel" in capsys.readouterr().err


def test_import_without_package_or_wheel_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "_installed", lambda source: None)
    missing = dataclasses.replace(sources.SOURCES["robosuite"], version="0.0.0.999")
    monkeypatch.setitem(sources.SOURCES, "robosuite", missing)
    with pytest.raises(MeshSourceError, match=r"pip download --no-deps robosuite==0\.0\.0\.999.*"
                                              r"--wheel FILE"):
        import_meshes("robosuite", tmp_path / "out", progress=False)


def test_import_from_an_installed_package(tmp_path, monkeypatch):
    site = tmp_path / "site"
    files = _pybullet_files()
    record = "".join(f"{name},,\n" for name in files)
    files["pybullet-3.2.7.dist-info/RECORD"] = record.encode()
    for name, content in files.items():
        (site / name).parent.mkdir(parents=True, exist_ok=True)
        (site / name).write_bytes(content)
    if importlib.util.find_spec("pybullet_data") is not None:
        pytest.skip("a real pybullet_data is installed and would be found first")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    out = tmp_path / "out"
    result = import_meshes("pybullet", out, progress=False)
    assert result["from"] == f"installed package {site / 'pybullet_data'}"
    assert (out / "random_001.obj").read_bytes() == files["pybullet_data/random_urdfs/001/001.obj"]
    assert "Altered source versions" in (out / "NOTICE").read_text()


@pytest.mark.skipif(importlib.util.find_spec("pybullet_data") is None,
                    reason="pybullet is not installed")
def test_import_from_the_real_installed_pybullet(tmp_path):
    result = import_meshes("pybullet", tmp_path, progress=False)
    assert result["licence"] == "zlib" and result["objects"] >= 1000
    for name in ("random_000.obj", "random_043.obj", "duck.obj", "mug.obj"):  # as bundled
        assert (tmp_path / name).read_bytes() == (REPO / "meshes" / name).read_bytes()


def test_mesh_folder_refuses_a_file_as_out(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(MeshFolderError, match="not a folder"):
        synth_meshes(tmp_path / "file", 1, progress=False)


# ---- show-meshes -------------------------------------------------------------------------------

def test_show_meshes_grid_size(tmp_path, capsys):
    import matplotlib.image

    folder = tmp_path / "meshes"
    folder.mkdir()
    for k in range(4):
        box = trimesh.creation.box((0.02, 0.03, 0.04 + k / 100))
        (folder / f"box{k}.obj").write_bytes(obj_bytes(box))
    (folder / "zz_broken.obj").write_text("not a mesh\n")
    out = tmp_path / "grid.png"
    result = show_meshes(folder, out, count=5)
    assert (result["columns"], result["rows"], result["rejected"]) == (3, 2, 1)
    # 200 px per column, 220 px per row.
    assert matplotlib.image.imread(out).shape[:2] == (440, 600)
    two = tmp_path / "two.png"
    assert main(["show-meshes", str(folder), "--out", str(two), "--count", "2"]) == 0
    assert matplotlib.image.imread(two).shape[:2] == (220, 400)
    assert "2 meshes" in capsys.readouterr().out
    assert main(["show-meshes", str(tmp_path / "none"), "--out", str(out)]) == 2
