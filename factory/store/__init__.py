"""The dataset store: MCAP shards (layout, writer, reader, index, raw records), the channels written to them, and dataset access.
`from factory.store import open_run` reads a run from Python (factory/store/views.py, docs/python_api.md)."""

from __future__ import annotations

from typing import Any

__all__ = ["ObjectLabel", "Run", "View", "open_run"]


def __getattr__(name: str) -> Any:  # the reading API loads OpenCV: only when asked for, not with every store module
    if name in __all__:
        from factory.store import views

        return getattr(views, name)
    raise AttributeError(f"module 'factory.store' has no attribute {name!r}")
