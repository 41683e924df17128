"""One ``fit`` per run folder: a lock file with the owner's PID, and the leftovers of killed runs.

:class:`RunFolderLock` holds ``RUN/.gpa-adapt.lock`` for the whole run. The file names the owner
(PID, host, start time) and is locked with ``flock``, which the kernel releases when the owner dies,
however it dies. A second ``fit`` into the same folder while the owner lives is refused with a
:class:`~gpa_adapt.errors.ConfigError` naming the folder and the owner; a lock file left by a dead
process (SIGKILL, power loss) is taken over with a warning. Lightning's DDP children share the run
of the launching process and take no lock.

While it holds the lock, a run removes the temporary files (``.*.partial``) that a killed writer
left in the run folder: nobody else writes there.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path
from types import TracebackType

from gpa_adapt.errors import ConfigError
from gpa_adapt.files import PARTIAL_SUFFIX, output_error

__all__ = ["LOCK_NAME", "RunFolderLock"]

LOCK_NAME = ".gpa-adapt.lock"
logger = logging.getLogger(__name__)


def _describe(owner: dict) -> str:
    host = owner.get("host")
    where = f" on {host}" if host and host != socket.gethostname() else ""
    since = owner.get("started")
    when = f", running since {since}" if since else ""
    return f"PID {owner.get('pid', '?')}{where}{when}"


class RunFolderLock:
    """Exclusive use of ``run_dir`` by this process (a context manager; the folder is created)."""

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None

    def _read_owner(self, fd: int) -> dict:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode("utf-8", "replace").strip()
        try:
            owner = json.loads(text) if text else {}
        except ValueError:
            owner = {"pid": text[:20]}
        return owner if isinstance(owner, dict) else {}

    def check_free(self) -> None:
        """Raise :class:`ConfigError` naming the owner if a live process holds the lock; creates nothing."""
        try:
            fd = os.open(self.path, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            return  # no lock file (or none we may open): nobody to report
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise self._in_use(fd) from None
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def _in_use(self, fd: int) -> ConfigError:
        owner = self._read_owner(fd)
        return ConfigError(
            f"run folder {self.run_dir} is in use by another gpa-adapt fit ({_describe(owner)}; "
            f"lock file {self.path}); wait for it to finish or choose another --out"
        )

    def acquire(self) -> RunFolderLock:
        """Take the lock or raise :class:`ConfigError` naming the process that holds it."""
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise output_error(self.path, err, existed=False) from None
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            except OSError as err:
                raise output_error(self.path, err, existed=self.path.exists()) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                error = self._in_use(fd)
                os.close(fd)
                raise error from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the previous owner removed the file between our open and flock: retry
        owner = self._read_owner(fd)
        if owner.get("pid") not in (None, os.getpid()):
            logger.warning(
                "run folder %s: taking over the stale lock of %s, which is no longer running",
                self.run_dir,
                _describe(owner),
            )
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(record) + "\n").encode())
        self._fd = fd
        self._remove_partials()
        return self

    def _remove_partials(self) -> None:
        for leftover in self.run_dir.rglob(f".*{PARTIAL_SUFFIX}"):
            if leftover.is_file():
                leftover.unlink(missing_ok=True)
                logger.info("removed %s, left by an interrupted write", leftover)

    def release(self) -> None:
        """Remove the lock file and unlock (the file is removed while still locked, then closed)."""
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.release()
