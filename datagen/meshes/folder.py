"""Writing a mesh folder: files added without overwriting, and a NOTICE of their sources.

`datagen meshes import` and `datagen meshes synth` may fill one folder in turn (a large build's
pybullet, robosuite and synthetic objects side by side). Each run checks every name it will
write before writing any: a file already there with other content is refused, never replaced.
NOTICE keeps one section per source; a later run of the same source adds its files to it.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..atomic import atomic_write, write_text_atomic
from ..config import ConfigError

NOTICE_HEAD = ("Mesh sources and licences\n"
               "=========================\n"
               "Written by `datagen meshes import` and `datagen meshes synth`; one section per "
               "source.\n")
_SECTION = re.compile(r"^== (.+) ==$", re.M)
_LISTED = re.compile(r"^  (\S+) <- (.+)$", re.M)


class MeshFolderError(ConfigError):
    """The output folder cannot take the files; the message names the file and the fix."""


def check_writable(out: Path, files: dict[str, bytes]) -> dict[str, bytes]:
    """The subset of `files` (name -> content) not yet in `out` with that content; raises
    MeshFolderError, before anything is written, for a name that holds other content."""
    if out.exists() and not out.is_dir():
        raise MeshFolderError(f"--out {out}: not a folder; give a new or existing folder.")
    todo = {}
    for name, content in files.items():
        path = out / name
        if not path.exists():
            todo[name] = content
        elif not path.is_file() or path.read_bytes() != content:
            raise MeshFolderError(f"--out {out}: {name} exists with other content; give another "
                                  "folder, or move that file away (nothing was written).")
    return todo


def write_file(out: Path, name: str, content: bytes) -> None:
    with atomic_write(out / name) as tmp:
        tmp.write_bytes(content)


def update_notice(out: Path, title: str, preamble: str, listed: dict[str, str]) -> None:
    """Add or extend the NOTICE section `title`: `preamble` (source, version, licence text),
    then one line `  NAME <- ORIGIN` per file, merged with the lines a previous run wrote."""
    path = out / "NOTICE"
    text = path.read_text() if path.is_file() else NOTICE_HEAD
    sections = {m.group(1): m for m in _SECTION.finditer(text)}
    old_lines: dict[str, str] = {}
    if title in sections:
        start = sections[title].start()
        later = [m.start() for m in _SECTION.finditer(text) if m.start() > start]
        end = later[0] if later else len(text)
        old_lines = {m.group(1): m.group(2) for m in _LISTED.finditer(text[start:end])}
        text = text[:start].rstrip("\n") + "\n" + text[end:]
    lines = {**old_lines, **listed}
    body = "\n".join(f"  {name} <- {lines[name]}" for name in sorted(lines))
    section = f"\n== {title} ==\n{preamble.rstrip()}\n\nfiles ({len(lines)}):\n{body}\n"
    write_text_atomic(path, text.rstrip("\n") + "\n" + section)
