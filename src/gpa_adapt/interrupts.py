"""SIGTERM as an exception, so that a command stopped by its operator cleans up as on Ctrl-C.

Inside :func:`raise_on_sigterm` (the command line runs every command in it) SIGTERM raises
:class:`~gpa_adapt.errors.Interrupted` in the main thread: temporary files, staging folders and the
run-folder lock are then released by the ordinary ``finally`` blocks, and what was already written
stays complete (every file goes through :mod:`gpa_adapt.files`). While Lightning trains, the handler
is silent inside :func:`lightning_stops_on_sigterm`: Lightning's own handler (which calls the one it
found installed) records the signal and stops the loop at the next step boundary, where
:class:`~gpa_adapt.adapt.checkpointing.CheckpointOnSigterm` saves the checkpoint to resume from.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

from gpa_adapt.errors import Interrupted

__all__ = ["lightning_stops_on_sigterm", "raise_on_sigterm"]

_deferred = 0
_pending: int | None = None


def _interrupted(signum: int) -> Interrupted:
    return Interrupted(f"stopped by {signal.Signals(signum).name}", signum=signum)


def _raise(signum: int, frame: FrameType | None) -> None:
    global _pending
    if _deferred:
        _pending = signum  # Lightning stops at the step boundary; raised at the block's end otherwise
        return
    raise _interrupted(signum)


@contextlib.contextmanager
def raise_on_sigterm() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Interrupted` (main thread only; elsewhere a no-op); the
    handler that was installed before comes back at the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def lightning_stops_on_sigterm() -> Iterator[None]:
    """Within the block a SIGTERM is left to Lightning's step-boundary stop instead of raising at once;
    one that Lightning did not act on (it came before training started or after it ended) raises
    :class:`Interrupted` when the block ends."""
    global _deferred, _pending
    _deferred += 1
    try:
        yield
    except BaseException:
        _deferred -= 1
        _pending = None
        raise
    _deferred -= 1
    if _pending is not None:
        signum, _pending = _pending, None
        raise _interrupted(signum)
