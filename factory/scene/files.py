"""The files a scene's objects are made of, named by content: the mesh, what it references
(OBJ materials and textures) and a collision file, each as (relative name, sha256). Jobs carry
these names, so a worker fetches exactly the bytes the run was configured with."""

from __future__ import annotations

import hashlib
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

COLLISION_DIR = "_collision"  # where a user's collision file goes beside the mesh


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _referenced(mesh: Path) -> list[Path]:
    """Files a mesh needs beside it: its materials (OBJ mtllib) and their textures, and files
    of the same stem (materials and textures named after the mesh)."""
    out: list[Path] = []
    if mesh.suffix.lower() == ".obj":
        try:
            text = mesh.read_text(errors="replace")
        except OSError:
            text = ""
        for m in re.finditer(r"^\s*mtllib\s+(.+?)\s*$", text, re.M):
            mtl = mesh.parent / m.group(1)
            if mtl.is_file():
                out.append(mtl)
                for t in re.finditer(r"^\s*(?:map_\w+|bump|disp|decal)\s+(?:-\S+\s+\S+\s+)*(\S+)\s*$", mtl.read_text(errors="replace"), re.M):
                    tex = mtl.parent / t.group(1)
                    if tex.is_file():
                        out.append(tex)
    for sib in sorted(mesh.parent.glob(mesh.stem.split(".")[0] + "*")):
        if sib != mesh and sib.suffix.lower() in (".mtl", ".png", ".jpg") and sib.is_file():
            out.append(sib)
    return list(dict.fromkeys(p.resolve() for p in out))


def spec_files(spec: Any) -> tuple[tuple[str, str], ...]:
    """(name relative to the mesh's folder, sha256) of the mesh, what it references, and a
    collision file (under COLLISION_DIR)."""
    mesh = Path(spec.path).resolve()
    files = [(mesh.name, file_sha256(mesh))]
    for p in _referenced(mesh):
        try:
            name = p.relative_to(mesh.parent).as_posix()
        except ValueError:
            continue  # outside the mesh's folder: not addressable by a relative name
        files.append((name, file_sha256(p)))
    if spec.collision not in ("auto", "hull", "vhacd"):
        c = Path(spec.collision)
        files.append((f"{COLLISION_DIR}/{c.name}", file_sha256(c)))
    return tuple(files)


def with_asset_files(cfg: Any) -> Any:
    """The configuration with every object's and distractor's files named by content."""
    objs = tuple(replace(o, files=spec_files(o)) for o in cfg.objects)
    specs = tuple(replace(o, files=spec_files(o)) for o in cfg.distractors.specs)
    return replace(cfg, objects=objs, distractors=replace(cfg.distractors, specs=specs))
