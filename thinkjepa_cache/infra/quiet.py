"""Third-party start-up noise kept off the terminal: what C libraries print straight to the process's
file descriptors while they start (pybullet's "pybullet build time" line, an SDL renderer's
XDG_RUNTIME_DIR warning) would land around our one-line errors. `--debug` shows it."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile

DEBUG_ENV = "THINKJEPA_DEBUG"  # set by the CLIs' --debug (errors.run_cli)


@contextlib.contextmanager
def quiet_fds():
    """Within the block, file descriptors 1 and 2 (C-level stdout and stderr, and Python's) go to a
    scratch file that is dropped afterwards; under --debug nothing is redirected."""
    if os.environ.get(DEBUG_ENV):
        yield
        return
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as scratch:
        os.dup2(scratch.fileno(), 1)
        os.dup2(scratch.fileno(), 2)
        try:
            yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
