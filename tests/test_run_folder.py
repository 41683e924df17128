"""``RunFolderLock.check_free``: who holds a run folder, asked without taking or creating anything."""

from __future__ import annotations

import os

import pytest

from gpa_adapt.adapt.run_folder import LOCK_NAME, RunFolderLock
from gpa_adapt.errors import ConfigError


def test_a_held_lock_is_reported_with_its_owner(tmp_path):
    run = tmp_path / "run"
    with (
        RunFolderLock(run),
        pytest.raises(
            ConfigError, match=rf"run folder {run} is in use by another gpa-adapt fit \(PID {os.getpid()}"
        ),
    ):
        RunFolderLock(run).check_free()
    RunFolderLock(run).check_free()  # released: free again


def test_a_folder_without_a_lock_file_is_free_and_left_untouched(tmp_path):
    run = tmp_path / "run"
    RunFolderLock(run).check_free()
    assert not run.exists()
    run.mkdir()
    (run / LOCK_NAME).write_text('{"pid": 1}\n')  # a stale lock file: nobody holds it
    RunFolderLock(run).check_free()
    assert (run / LOCK_NAME).read_text() == '{"pid": 1}\n'
