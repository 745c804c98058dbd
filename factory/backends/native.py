"""What native libraries print themselves (pybullet's build time at import, the EGL plugin's
device choice and GL strings at load) is no message for a user: silenced at the file
descriptors, unless the log level is INFO or more verbose (`factory -v`)."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def quiet_native(fds: tuple[int, ...] = (1, 2), *, unless_verbose: bool = True) -> Iterator[None]:
    """Native prints on `fds` (stdout and stderr) go nowhere while the block runs (with
    `unless_verbose`, only below the INFO log level). Python's own errors still surface: they
    are raised, not printed, and the descriptors are back by then. Keep the block short:
    another thread's log line in it is lost too."""
    if unless_verbose and logging.getLogger().getEffectiveLevel() <= logging.INFO:
        yield
        return
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        for fd, copy in zip(fds, saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def quiet_native_stdout() -> contextlib.AbstractContextManager[None]:
    """Silence what native code (vhacd, the EGL plugin's frames and exit) prints on file
    descriptor 1, at every log level: it is never a message."""
    return quiet_native((1,), unless_verbose=False)
