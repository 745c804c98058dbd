from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PHYSIM_CACHE", str(ROOT / ".cache"))


def table_config(**over: Any) -> dict[str, Any]:
    """A small table-top configuration as a TOML-shaped dict."""
    cfg: dict[str, Any] = {
        "name": "test-table",
        "seed": 1,
        "num_scenes": 3,
        "objects": [{"builtin": n} for n in ("duck", "mug", "lego", "jenga", "soccerball", "random_000")],
        "surface": {"kind": "table", "size": [0.5, 0.5, 0.05]},
        "camera": {"fx": 615.0, "fy": 615.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480, "near": 0.05, "far": 3.0},
        "cameras": {"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}, {"eye": [0.0, -0.5, 0.5], "target": [0, 0, 0]}]},
        "scene": {"objects": [3, 5]},
    }
    cfg.update(over)
    return cfg


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data beside the checkout (always there, CI included): a missing folder is a
    failure, not a skip."""
    if not SHARED.is_dir():
        pytest.fail(f"{SHARED} is missing: the real-data tests need ../shared/data beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def renderer():  # type: ignore[no-untyped-def]
    from workers.render.renderer import Renderer

    r = Renderer("auto")
    yield r
    r.close()
