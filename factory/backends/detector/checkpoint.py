"""Detector checkpoints: a dict {model, optimizer, args, classes, step} saved with torch and
loaded weights-only (tensors and plain data, never unpickled objects), from an MCAP attachment
of a training run or a .pt file."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from factory.backends.detector.model import build_detector
from factory.errors import ConfigError
from factory.store.reader import latest_checkpoint_bytes


def checkpoint_bytes(obj: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def latest_checkpoint(folder: Path) -> dict[str, Any] | None:
    """The newest checkpoint attachment of a training run (None if there is none)."""
    found = latest_checkpoint_bytes(folder)
    return None if found is None else load_checkpoint_bytes(found[1], f"{folder}/{found[0]}")


def load_checkpoint_bytes(data: bytes, name: str) -> dict[str, Any]:
    """A checkpoint from bytes: tensors and plain data only, never unpickled objects."""
    try:
        ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds here
        raise ConfigError(name, "checkpoint", f"not a loadable weights-only checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or not {"model", "args", "classes"} <= set(ckpt):
        raise ConfigError(name, "checkpoint", "must be a dict with model, args and classes")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any]) -> tuple[torch.nn.Module, list[str]]:
    """The detector (eval mode, CPU) and its class names from a loaded checkpoint."""
    args = ckpt["args"]
    model = build_detector(args["arch"], len(ckpt["classes"]) + 1, min_size=args["min_size"], max_size=args["max_size"],
                           pretrained="none", trainable_from_block=int(args.get("trainable_from_block", 5)))
    model.load_state_dict(ckpt["model"])
    return model.eval(), list(ckpt["classes"])


def load_model(path: Path) -> tuple[torch.nn.Module, list[str], dict[str, Any]]:
    """A model from a training run folder (its latest checkpoint) or a .pt file."""
    path = Path(path)
    ckpt = latest_checkpoint(path) if path.is_dir() else (load_checkpoint_bytes(path.read_bytes(), str(path)) if path.is_file() else None)
    if ckpt is None:
        raise ConfigError(str(path), "--model", "no checkpoint found (a training run folder or a .pt file)")
    model, classes = model_from_checkpoint(ckpt)
    return model, classes, ckpt
