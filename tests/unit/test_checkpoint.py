"""Checkpoints a peer sends are stored only when their pickle names tensors and plain data."""

from __future__ import annotations

import io
import os
import pickle
import zipfile

import pytest

from factory.errors import DecodeError
from factory.pipelines.generate import check_checkpoint
from factory.queue.jobs import JobRow

ROW = JobRow("train-000000", "train", 0, 0, b"", "leased", 1, None, None)


class _Shell:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (os.system, ("echo forged",))


def _archive(payload: bytes, name: str = "ckpt/data.pkl") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(name, payload)
        z.writestr("ckpt/version", "3\n")
    return buf.getvalue()


def test_a_real_torch_checkpoint_is_accepted() -> None:
    import torch

    buf = io.BytesIO()
    torch.save({"model": {"w": torch.zeros(3, 2)}, "args": {"arch": "x"}, "classes": ["duck"], "step": 3}, buf)
    check_checkpoint(ROW, buf.getvalue())


@pytest.mark.parametrize("payload", [pickle.dumps(_Shell(), protocol=2), pickle.dumps(_Shell(), protocol=4)])
def test_a_pickle_that_calls_into_os_is_refused(payload: bytes) -> None:
    with pytest.raises(DecodeError, match="system|posix|nt"):
        check_checkpoint(ROW, _archive(payload))


def test_not_a_zip_or_no_pickle_is_refused() -> None:
    with pytest.raises(DecodeError, match="not a torch archive"):
        check_checkpoint(ROW, b"PK\x03\x04garbage")
    with pytest.raises(DecodeError, match="data.pkl"):
        check_checkpoint(ROW, _archive(b"", name="ckpt/other"))
