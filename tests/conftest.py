"""Fixtures shared by the build and merge tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def meshes(tmp_path_factory) -> Path:
    """Three small bundled meshes and one file that is not a mesh (skipped with a reason; sorted,
    it is object 1, so part 1/3 of a 3-way split has no rows)."""
    folder = tmp_path_factory.mktemp("meshes")
    for name in ("bread.stl", "jenga.obj", "duck.obj"):
        shutil.copy(REPO / "meshes" / name, folder / name)
    (folder / "broken.obj").write_text("this is not a mesh\n")
    return folder
