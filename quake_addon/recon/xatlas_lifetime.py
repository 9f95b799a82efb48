"""xatlas atlases whose destruction cannot deadlock.

xatlas (0.0.11, the library behind ``xatlas.Atlas``) gives every atlas a task scheduler with worker
threads.  Its destructor sets the workers' wake-up flag and notifies their condition variables
without holding the workers' mutex, then joins them.  A worker that has just finished the last task
of ``generate()`` and is between checking that flag and going to sleep misses the notification and
sleeps for ever: the join never returns and the process hangs inside ``Py_DECREF`` of the atlas
(seen once in a full test run on 2 busy cores: ``xatlas::Destroy`` -> ``~TaskScheduler`` ->
``std::thread::join``, its worker in ``condition_variable::wait``).

The window is only open right after the atlas' last work.  So atlases are not dropped when their
user is done with them but *retired* (:func:`retire`): kept alive for ``SETTLE_S`` seconds, by which
time every worker sleeps on its condition variable and the notification reaches it.  Retired atlases
are released by later calls and at interpreter exit (after the same delay).
"""
from __future__ import annotations

import atexit
import threading
import time
from collections import deque

#: Seconds an atlas is kept after its last use before it may be destroyed (a worker thread needs
#: microseconds to go to sleep; this covers being descheduled on a loaded machine many times over).
SETTLE_S = 1.0

_retired: deque = deque()          # (time retired, atlas), oldest first
_lock = threading.Lock()


def new_atlas():
    """A fresh ``xatlas.Atlas`` (hand it to :func:`retire` instead of dropping it)."""
    import xatlas
    release_settled()
    return xatlas.Atlas()


def retire(atlas) -> None:
    """Keep ``atlas`` alive until its worker threads are asleep; the caller drops its references."""
    with _lock:
        _retired.append((time.monotonic(), atlas))
    release_settled()


def release_settled(now: float | None = None) -> int:
    """Destroy the atlases retired at least ``SETTLE_S`` ago; returns how many are still held."""
    now = time.monotonic() if now is None else now
    done = []
    with _lock:
        while _retired and now - _retired[0][0] >= SETTLE_S:
            done.append(_retired.popleft())
        held = len(_retired)
    del done                            # destroyed here, outside the lock
    return held


def retired_count() -> int:
    with _lock:
        return len(_retired)


@atexit.register
def _release_all_at_exit() -> None:
    with _lock:
        newest = _retired[-1][0] if _retired else None
    if newest is not None:
        time.sleep(max(0.0, SETTLE_S - (time.monotonic() - newest)))
    with _lock:
        _retired.clear()
