"""Built-in objects from pybullet_data: models that need no files, for the embedded demo, and
the random shapes used as distractors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from factory.errors import ConfigError
from factory.scene.spec import ObjectSpec

BUILTINS: dict[str, dict[str, Any]] = {
    "duck": {"file": "duck.obj", "scale": 0.05, "collision": "duck_vhacd.obj", "mass": 0.08},
    "teddy": {"file": "teddy2_VHACD_CHs.obj", "scale": 0.1, "collision": "teddy2_VHACD_CHs.obj", "mass": 0.1,
              "color": (0.62, 0.42, 0.25, 1.0)},
    "mug": {"file": "objects/mug.obj", "scale": 0.8, "collision": "objects/mug_col.obj", "mass": 0.2},
    "lego": {"file": "lego/lego.obj", "scale": 0.1, "collision": "hull", "mass": 0.05, "color": (0.85, 0.1, 0.1, 1.0)},
    "jenga": {"file": "jenga/jenga.obj", "scale": (0.15, 0.05, 0.03), "collision": "hull", "mass": 0.05},
    "soccerball": {"file": "soccerball.obj", "scale": 0.07, "collision": "hull", "mass": 0.1},
    "random_000": {"file": "random_urdfs/000/000.obj", "scale": 0.012, "collision": "hull", "mass": 0.1,
                   "color": (0.2, 0.5, 0.9, 1.0)},
    "random_001": {"file": "random_urdfs/001/001.obj", "scale": 0.012, "collision": "hull", "mass": 0.1,
                   "color": (0.2, 0.75, 0.3, 1.0)},
    "random_002": {"file": "random_urdfs/002/002.obj", "scale": 0.012, "collision": "hull", "mass": 0.1,
                   "color": (0.95, 0.75, 0.1, 1.0)},
}


def builtin_object(name: str, source: str = "<builtin>", fieldname: str = "builtin") -> ObjectSpec:
    import pybullet_data  # a path only; does not load pybullet

    if name not in BUILTINS:
        raise ConfigError(source, fieldname, f"unknown built-in object {name!r}; known: {', '.join(BUILTINS)}")
    b = BUILTINS[name]
    root = Path(pybullet_data.getDataPath())
    scale = b["scale"]
    collision = b["collision"]
    if collision not in ("hull", "vhacd", "auto"):
        collision = str(root / collision)
    return ObjectSpec(
        name=name,
        path=str(root / b["file"]),
        class_name=name,
        scale=tuple(scale) if isinstance(scale, tuple) else (scale, scale, scale),
        mass_kg=b["mass"],
        collision=collision,
        color=b.get("color"),
    )


RANDOM_SHAPES = 1000  # pybullet_data/random_urdfs/000 .. 999
