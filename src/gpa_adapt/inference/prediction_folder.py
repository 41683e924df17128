"""The output folder of ``predict``: the new prediction is staged, then moved in file by file.

:func:`~gpa_adapt.inference.run_prediction` writes everything into a hidden staging folder inside the
output folder (``.predict-<pid>-<random>``, same file system) and only when the prediction is complete
moves each file over its final name (an atomic rename per file; ``poses.txt`` and ``prediction.json``
last). Until then the earlier prediction is untouched and readable; an interrupted or failed run
leaves it exactly as it was.

Only predict's own files are ever replaced or removed: those listed under ``files`` in the earlier
``prediction.json`` (for outputs of older versions: the fixed names and frame-numbered files in
``depth/`` and ``conf/``), and only names that predict writes. Anything else in the folder, a user's
file inside ``depth/`` included, is never touched. A replaced file keeps its permissions. A staging
folder left behind by a killed run (its process is gone) is removed by the next run; one whose
process is alive means another ``predict`` is writing into the folder, which is refused.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import stat
from pathlib import Path
from types import TracebackType

from gpa_adapt.errors import DataError
from gpa_adapt.files import fsync_folder, output_error

__all__ = ["MANIFEST", "OUTPUT_DIRS", "OUTPUT_FILES", "PredictionFolder"]

MANIFEST = "prediction.json"
"""Settings of the prediction and, under ``files``, every file it wrote (relative paths)."""

OUTPUT_FILES = (
    "poses.txt",
    "poses_tum.txt",
    "frame_ids.txt",
    "points.ply",
    MANIFEST,
    "loops.txt",
    "trajectory.png",
)
OUTPUT_DIRS = ("depth", "conf")
_FRAME_FILE = re.compile(r"^(depth|conf)/\d+\.(png|npy)$")
_STAGE = re.compile(r"^\.predict-(\d+)-[0-9a-f]+$")
_COMMIT_LAST = ("poses.txt", MANIFEST)


def _is_output_name(relative: str) -> bool:
    return relative in OUTPUT_FILES or bool(_FRAME_FILE.match(relative))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class PredictionFolder:
    """Stage a prediction inside ``out_dir`` and :meth:`commit` it; used as a context manager.

    A non-empty ``out_dir`` is refused unless ``overwrite``. The staging folder is removed on exit,
    committed or not.
    """

    def __init__(self, out_dir: str | os.PathLike[str], overwrite: bool) -> None:
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        self.stage: Path | None = None
        self._check()

    def _check(self) -> None:
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise DataError(f"output folder {out} exists and is not a folder")
        if not out.is_dir():
            return
        entries = []
        for entry in out.iterdir():
            found = _STAGE.match(entry.name)
            if found and entry.is_dir():
                pid = int(found.group(1))
                if pid != os.getpid() and _pid_alive(pid):
                    raise DataError(
                        f"output folder {out} is being written by another predict (PID {pid}, staging in "
                        f"{entry.name}); wait for it to finish or choose another folder"
                    )
                shutil.rmtree(entry, ignore_errors=True)  # left by a killed run
                continue
            entries.append(entry)
        if entries and not self.overwrite:
            raise DataError(
                f"output folder {out} is not empty; choose an empty folder or pass overwrite=True"
                " (--overwrite) to replace its prediction files"
            )
        for name in OUTPUT_DIRS:
            if (out / name).exists() and not (out / name).is_dir():
                raise DataError(f"{out / name} is not a folder; predict writes its {name} maps there")
        for name in OUTPUT_FILES:
            if (out / name).is_dir():
                raise DataError(f"{out / name} is a folder; predict writes its file {name} there")

    def __enter__(self) -> PredictionFolder:
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            stage = self.out_dir / f".predict-{os.getpid()}-{secrets.token_hex(4)}"
            stage.mkdir()
        except OSError as err:
            raise output_error(self.out_dir, err, existed=True) from None
        self.stage = stage
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        if self.stage is not None:
            shutil.rmtree(self.stage, ignore_errors=True)
            self.stage = None

    def path(self, relative: str) -> Path:
        """Where a file of the prediction is written while staged (its folder is created)."""
        if self.stage is None:
            raise RuntimeError("PredictionFolder.path is used inside its with-block")
        target = self.stage / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def staged(self) -> list[str]:
        """Relative paths of the files staged so far, sorted."""
        assert self.stage is not None
        return sorted(p.relative_to(self.stage).as_posix() for p in self.stage.rglob("*") if p.is_file())

    def previous(self) -> set[str]:
        """predict's own files of the earlier prediction in ``out_dir`` (see the module docstring)."""
        out = self.out_dir
        try:
            listed = json.loads((out / MANIFEST).read_text(encoding="utf-8")).get("files")
        except (OSError, ValueError, AttributeError):
            listed = None
        if isinstance(listed, list):
            names = {str(n) for n in listed if isinstance(n, str)}
        else:
            names = {n for n in OUTPUT_FILES if (out / n).is_file()}
            for folder in OUTPUT_DIRS:
                if (out / folder).is_dir():
                    names |= {f"{folder}/{p.name}" for p in (out / folder).iterdir() if p.is_file()}
        return {n for n in names if _is_output_name(n) and (out / n).is_file()}

    def commit(self) -> list[str]:
        """Move the staged files over their final names (``poses.txt``, ``prediction.json`` last) and
        remove predict's own files of the earlier prediction that the new one does not have."""
        assert self.stage is not None
        new = self.staged()
        old = self.previous()
        order = [n for n in new if n not in _COMMIT_LAST] + [n for n in _COMMIT_LAST if n in new]
        folders = {self.out_dir}
        for relative in order:
            source, target = self.stage / relative, self.out_dir / relative
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                if target.is_file():
                    os.chmod(source, stat.S_IMODE(target.stat().st_mode))
                os.replace(source, target)
            except OSError as err:
                raise output_error(target, err, existed=target.exists()) from None
            folders.add(target.parent)
        for relative in sorted(old - set(new)):
            (self.out_dir / relative).unlink(missing_ok=True)
        for folder in folders:
            fsync_folder(folder)
        return new
