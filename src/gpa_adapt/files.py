"""The one atomic file writer: a file appears under its name only when it is complete.

Everything gpa-adapt writes (checkpoints, exported networks, trajectories, depth maps, run summaries,
configs, plots) goes through :func:`atomic_open`: the data is written to a temporary file in the same
folder (``.<name>.<random>.partial``), flushed to disk and renamed over the destination at the end. A
crash, a signal or a full disk therefore never leaves a half-written file under a final name, and an
existing file is replaced only by a complete new one.

Permissions follow what a plain ``open(path, "w")`` would give: a new file gets ``0o666`` minus the
umask, a replaced file keeps its mode. A write that fails for lack of space, a quota, a file-size
limit or permissions is an :class:`~gpa_adapt.errors.OutputError` naming the path; the temporary file
is removed and the destination is left as it was.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from gpa_adapt.errors import OutputError

__all__ = [
    "PARTIAL_SUFFIX",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "fsync_folder",
    "output_error",
    "resource_failure",
    "write_image",
]

PARTIAL_SUFFIX = ".partial"
"""Suffix of the writer's temporary files; one left behind was cut off by SIGKILL or a power loss."""

_RESOURCE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}


def _reason(err: OSError) -> str:
    name = errno.errorcode.get(err.errno or 0, "")
    text = err.strerror or str(err)
    if err.errno == errno.EFBIG:
        text += " (a file-size limit, e.g. ulimit -f, or the file system's maximum)"
    return f"{text} [{name}]" if name else text


def output_error(target: Path, err: OSError, existed: bool) -> OutputError:
    """The one-line :class:`OutputError` for a failed write of ``target``."""
    kept = f"the existing {target.name} is unchanged" if existed else f"{target.name} was not written"
    return OutputError(f"cannot write {target}: {_reason(err)}; {kept}")


def resource_failure(err: BaseException) -> OSError | None:
    """The OSError of running out of space, a quota or a file-size limit anywhere in the chain of
    ``err`` (serialisers such as ``torch.save`` raise their own error while handling it), else None."""
    seen: BaseException | None = err
    for _ in range(8):
        if seen is None:
            break
        if isinstance(seen, OSError) and seen.errno in _RESOURCE_ERRNOS:
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def _write_failure(err: BaseException, tmp: Path) -> OSError | None:
    """The OSError behind a failed write: :func:`resource_failure`, or any OSError about the
    temporary file itself."""
    found = resource_failure(err)
    if found is not None:
        return found
    if isinstance(err, OSError) and (err.filename is None or os.fsdecode(err.filename) == str(tmp)):
        return err
    return None


def _create_temp(target: Path) -> tuple[int, Path]:
    """A new temporary file beside ``target``, created like ``open()`` does (mode 0o666 & ~umask)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    while True:
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}{PARTIAL_SUFFIX}")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries (a rename is durable only then); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb", **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; rename it to ``path`` when the block ends.

    ``mode`` is ``"wb"`` or ``"w"`` (``kwargs`` go to :func:`open`, e.g. ``encoding``). If the block
    raises, the temporary file is removed and ``path`` is left as it was. Parent folders are created.
    Running out of space or hitting a file-size limit raises :class:`OutputError` naming ``path``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    existing = None
    try:
        existing = target.stat()
    except FileNotFoundError:
        pass
    except OSError as err:
        raise output_error(target, err, existed=False) from None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(target)
    except OSError as err:
        raise output_error(target, err, existed=existing is not None) from None
    try:
        if existing is not None and stat.S_ISREG(existing.st_mode):
            os.fchmod(fd, stat.S_IMODE(existing.st_mode))
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        cause = _write_failure(err, tmp)
        if cause is not None:
            raise output_error(target, cause, existed=existing is not None) from None
        raise
    fsync_folder(target.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write(text)
    return Path(path)


def write_image(path: str | os.PathLike[str], image: Any) -> Path:
    """Encode an OpenCV image array (BGR, or single-channel uint8/uint16) by ``path``'s suffix and
    write it atomically; returns the path."""
    import cv2

    target = Path(path)
    ok, encoded = cv2.imencode(target.suffix or ".png", image)
    if not ok:
        raise OutputError(f"cannot encode {target}: OpenCV has no encoder for {target.suffix!r} images")
    return atomic_write_bytes(target, encoded.tobytes())
