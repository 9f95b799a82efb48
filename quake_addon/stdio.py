"""Keep stdout for our own result: Blender prints render and exporter messages on file descriptor 1."""
from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def stdout_to_stderr(enabled: bool = True):
    """Within the block, both C-level writes to fd 1 and Python's ``sys.stdout`` go to stderr.

    ``--json`` commands print exactly one JSON object on stdout after the
    block; whatever Blender or its add-ons print meanwhile lands on stderr.
    """
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
