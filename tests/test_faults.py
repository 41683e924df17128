"""Faults an unlucky operator meets: interrupted writes, exhausted disks, concurrent runs, hostile
checkpoints. A command either finishes or leaves what the user had exactly as it was, with a
one-line error (exit 2: input, 1: the environment, 143: SIGTERM) naming the file, key or value.

The fast checks run in this process (a file-size limit is set and lifted around one call; SIGTERM is
sent to this process from inside a training step); the checks with real child processes and signals
from outside are marked slow.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import resource
import signal
import stat
import struct
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
import torch

from gpa_adapt.adapt.checkpointing import AtomicCheckpointIO
from gpa_adapt.adapt.run_folder import LOCK_NAME, RunFolderLock
from gpa_adapt.cli import main
from gpa_adapt.errors import CheckpointError, Interrupted, OutputError
from gpa_adapt.files import atomic_open, atomic_write_text
from gpa_adapt.losses import register_loss_term

SPEC = "synth:clear?frames=6&seed=2&size=28x56"
CLI = [sys.executable, "-m", "gpa_adapt.cli"]


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().err.strip()


def last_line(err: str) -> str:
    """The command's own message: the last stderr line (Lightning's INFO lines may come first)."""
    return err.splitlines()[-1] if err else ""


def one_line(err: str, *needles: str) -> None:
    assert "Traceback" not in err, err
    line = last_line(err)
    assert line.startswith("gpa-adapt "), err
    for needle in needles:
        assert needle in line, (needle, line)


@contextlib.contextmanager
def file_size_limit(nbytes: int):
    """``ulimit -f`` for this process (Python ignores SIGXFSZ, so a write past it fails with EFBIG)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


@contextlib.contextmanager
def umask(mask: int):
    previous = os.umask(mask)
    try:
        yield
    finally:
        os.umask(previous)


def dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def partials(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".partial") or p.name.startswith(".predict-")]


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


# --- the atomic writer ----------------------------------------------------------------------------


def test_writer_modes_follow_the_umask_and_a_replaced_file_keeps_its_mode(tmp_path):
    with umask(0o022):
        fresh = atomic_write_text(tmp_path / "a.txt", "one")
        with open(tmp_path / "plain.txt", "w") as handle:  # what a plain open() gives
            handle.write("x")
    assert (
        stat.S_IMODE(fresh.stat().st_mode) == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode) == 0o644
    )
    with umask(0o077):
        assert stat.S_IMODE(atomic_write_text(tmp_path / "b.txt", "two").stat().st_mode) == 0o600
        os.chmod(fresh, 0o640)
        atomic_write_text(fresh, "replaced")  # --overwrite keeps the existing file's mode
    assert fresh.read_text() == "replaced" and stat.S_IMODE(fresh.stat().st_mode) == 0o640


def test_writer_failures_leave_the_earlier_file_and_no_temporary_file(tmp_path, monkeypatch):
    target = atomic_write_text(tmp_path / "summary.json", "earlier")
    with pytest.raises(RuntimeError), atomic_open(target, "w") as handle:
        handle.write("half of the new")
        raise RuntimeError("interrupted while writing")
    assert target.read_text() == "earlier" and partials(tmp_path) == []
    with file_size_limit(4096), pytest.raises(OutputError) as info:
        atomic_write_text(target, "x" * 100_000)
    assert str(target) in str(info.value) and "EFBIG" in str(info.value) and "unchanged" in str(info.value)
    assert target.read_text() == "earlier" and partials(tmp_path) == []

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("gpa_adapt.files.os.fsync", full_disk)
    with pytest.raises(
        OutputError, match=r"cannot write .*summary\.json: No space left on device \[ENOSPC\]"
    ):
        atomic_write_text(target, "new")
    assert target.read_text() == "earlier" and partials(tmp_path) == []
    with pytest.raises(OutputError, match=r"new\.txt was not written"):
        atomic_write_text(tmp_path / "new.txt", "new")
    assert not (tmp_path / "new.txt").exists()


def test_checkpoint_write_past_a_file_size_limit_keeps_the_earlier_checkpoint(tmp_path):
    io_plugin = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io_plugin.save_checkpoint({"global_step": 1, "w": torch.zeros(8)}, path)
    before = path.read_bytes()
    with file_size_limit(64 << 10), pytest.raises(OutputError, match=r"last\.ckpt: File too large"):
        io_plugin.save_checkpoint({"global_step": 2, "w": torch.zeros(1 << 16)}, path)
    assert path.read_bytes() == before and partials(tmp_path) == []
    assert torch.load(path, weights_only=True)["global_step"] == 1


def test_export_past_a_file_size_limit_exits_1_and_keeps_the_file(exported, tmp_path, capsys):
    target = tmp_path / "model.safetensors"
    target.write_bytes((exported / "adapted.safetensors").read_bytes())
    before = target.read_bytes()
    last = str(exported / "checkpoints" / "last.ckpt")
    with file_size_limit(64 << 10):
        code, err = run(capsys, "export", "--checkpoint", last, "--out", str(target), "--overwrite")
    assert code == 1
    one_line(err, str(target), "File too large", "unchanged")
    assert target.read_bytes() == before and partials(tmp_path) == []


def test_a_full_disk_met_by_another_writer_is_one_line_with_exit_1(capsys, monkeypatch):
    from gpa_adapt import cli

    def lightning_logger_write(args):
        try:
            raise OSError(errno.ENOSPC, "No space left on device", "runs/x/logs/metrics.csv")
        except OSError as err:
            raise RuntimeError("logger failed") from err

    monkeypatch.setattr(cli.COMMANDS["list-terms"], "run", lightning_logger_write)
    code, err = run(capsys, "list-terms")
    assert code == 1
    assert err == "gpa-adapt list-terms: error: cannot write runs/x/logs/metrics.csv: No space left on device"


# --- fit: SIGTERM, resume, the run-folder lock ---------------------------------------------------

_SIGTERM_AT = {"call": 0, "at": 0}


@register_loss_term("sigterm_for_test", kind="scalar", override=True)
def _sigterm_for_test(ctx):
    """Sends SIGTERM to this process in the middle of training step ``_SIGTERM_AT["at"]``."""
    _SIGTERM_AT["call"] += 1
    if _SIGTERM_AT["call"] == _SIGTERM_AT["at"]:
        os.kill(os.getpid(), signal.SIGTERM)
    return ctx.batch.images.sum() * 0.0


def test_sigterm_stops_fit_at_a_step_boundary_and_resume_continues(tmp_path, capsys, caplog):
    out = tmp_path / "run"
    argv = ["fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=4"]
    argv += ["loss.terms.sigterm_for_test.weight=1"]
    _SIGTERM_AT.update(call=0, at=2)
    code, err = run(capsys, *argv)
    assert code == 128 + signal.SIGTERM
    last = out / "checkpoints" / "last.ckpt"
    one_line(err, "stopped by SIGTERM at step 2", str(last), "--resume")
    assert torch.load(last, weights_only=False)["global_step"] == 2  # the step that was running finished
    assert not (out / "summary.json").exists() and not (out / "adapted.safetensors").exists()
    assert not (out / LOCK_NAME).exists() and partials(out) == []
    logged = (out / "logs" / "metrics.csv").read_text()
    assert {int(r["step"]) for r in rows(out / "logs" / "metrics.csv")} >= {0, 1}

    (out / LOCK_NAME).write_text(json.dumps({"pid": dead_pid()}))  # as if the run had been SIGKILLed
    code, err = run(capsys, *argv, "--resume")
    assert code == 0, err
    assert any("taking over the stale lock" in r.getMessage() for r in caplog.records)
    assert (out / "logs" / "metrics.csv").read_text() == logged  # the earlier rows are kept
    resumed = {int(r["step"]) for r in rows(out / "logs" / "resume-1" / "metrics.csv") if r.get("step")}
    assert min(resumed) >= 2 and max(resumed) == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["global_step"] == 4 and not (out / LOCK_NAME).exists()


def test_a_second_fit_into_a_live_run_folder_is_refused_naming_the_owner(tmp_path, capsys):
    out = tmp_path / "run"
    with RunFolderLock(out):  # another fit holds the folder (here: this process, another descriptor)
        code, err = run(capsys, "fit", "--recipe", "tiny", "--out", str(out))
    assert code == 2
    one_line(err, f"run folder {out} is in use", f"PID {os.getpid()}", "choose another --out")
    assert sorted(p.name for p in out.iterdir()) == []  # nothing written, the owner's lock removed


# --- predict: staged outputs, only its own files replaced ----------------------------------------


def test_predict_overwrite_replaces_only_its_files_and_keeps_their_modes(exported, tmp_path, capsys):
    out = tmp_path / "pred"
    checkpoint = str(exported / "adapted.safetensors")
    argv = ["predict", "--checkpoint", checkpoint, "--sequence", SPEC, "--out", str(out)]
    with umask(0o022):
        assert main(argv) == 0
    assert stat.S_IMODE((out / "poses.txt").stat().st_mode) == 0o644
    assert stat.S_IMODE((out / "depth" / "000000.png").stat().st_mode) == 0o644
    listed = json.loads((out / "prediction.json").read_text())["files"]
    assert "poses.txt" in listed and "depth/000005.png" in listed
    (out / "notes.txt").write_text("mine")
    (out / "depth" / "mine.txt").write_text("also mine")
    (out / "depth" / "000099.png").write_bytes(b"a user's file named like a frame")
    os.chmod(out / "poses.txt", 0o600)
    short = SPEC.replace("frames=6", "frames=4")
    assert (
        main(["predict", "--checkpoint", checkpoint, "--sequence", short, "--out", str(out), "--overwrite"])
        == 0
    )
    assert (out / "notes.txt").read_text() == "mine" and (
        out / "depth" / "mine.txt"
    ).read_text() == "also mine"
    assert (out / "depth" / "000099.png").read_bytes() == b"a user's file named like a frame"
    assert not (out / "depth" / "000005.png").exists()  # the earlier prediction's own, now stale
    assert len((out / "poses.txt").read_text().splitlines()) == 4
    assert stat.S_IMODE((out / "poses.txt").stat().st_mode) == 0o600 and partials(out) == []


def test_interrupted_predict_keeps_the_earlier_prediction_and_a_killed_one_is_cleaned_up(
    exported, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "pred"
    checkpoint = str(exported / "adapted.safetensors")
    argv = ["predict", "--checkpoint", checkpoint, "--sequence", SPEC, "--out", str(out)]
    assert main(argv) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    from gpa_adapt.inference import predict as predict_module

    calls = {"n": 0}
    real = predict_module.write_depth

    def stopped_on_the_third_frame(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise Interrupted("stopped by SIGTERM", signum=signal.SIGTERM)
        return real(*args, **kwargs)

    monkeypatch.setattr(predict_module, "write_depth", stopped_on_the_third_frame)
    code, err = run(capsys, *argv, "--overwrite")
    assert code == 143 and last_line(err) == "gpa-adapt predict: stopped by SIGTERM"
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing of the new prediction, nothing of the old one lost
    monkeypatch.undo()

    fresh = tmp_path / "fresh"
    (fresh / f".predict-{dead_pid()}-0badcafe" / "depth").mkdir(parents=True)  # left by a SIGKILLed run
    assert main(["predict", "--checkpoint", checkpoint, "--sequence", SPEC, "--out", str(fresh)]) == 0
    assert (fresh / "poses.txt").is_file() and partials(fresh) == []

    live = out / f".predict-{os.getppid()}-0badcafe"  # another predict (a live process) writes there
    live.mkdir()
    code, err = run(capsys, *argv, "--overwrite")
    assert code == 2
    one_line(err, f"is being written by another predict (PID {os.getppid()}")
    live.rmdir()
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before


# --- hostile and mismatched checkpoints ----------------------------------------------------------


def test_absurd_safetensors_header_is_refused_before_allocating(tmp_path, capsys):
    from gpa_adapt.backbone import load_backbone

    hostile = tmp_path / "hostile.safetensors"
    hostile.write_bytes(struct.pack("<Q", 2**62) + b'{"a": 1}' + bytes(64))
    tracemalloc.start()
    try:
        with pytest.raises(
            CheckpointError, match=r"hostile\.safetensors .*header length 4611686018427387904"
        ):
            load_backbone(hostile)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    code, err = run(
        capsys, "predict", "--checkpoint", str(hostile), "--sequence", SPEC, "--out", str(tmp_path / "p")
    )
    assert code == 2
    one_line(err, str(hostile))
    assert not (tmp_path / "p").exists()


def test_unknown_keys_and_wrong_shapes_are_reported_by_the_command_line(exported, tmp_path, capsys):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    source = str(exported / "adapted.safetensors")
    state = load_file(source)
    with safe_open(source, framework="pt") as handle:
        metadata = handle.metadata()  # the network config and the recipe
    extra = tmp_path / "extra.safetensors"
    save_file({**state, "aggregator.extra_adapter.weight": torch.zeros(3)}, str(extra), metadata=metadata)
    out = tmp_path / "p"
    code, err = run(capsys, "predict", "--checkpoint", str(extra), "--sequence", SPEC, "--out", str(out))
    assert code == 2
    one_line(err, "1 unexpected keys", "aggregator.extra_adapter.weight")
    argv = ["predict", "--recipe", "tiny", f"backbone.source={extra}", "backbone.strict=false"]
    code, err = run(capsys, *argv, "--sequence", SPEC, "--out", str(out))
    assert code == 0 and "aggregator.extra_adapter.weight" in err  # tolerated, and said so
    wrong = tmp_path / "wrong.safetensors"
    key = "aggregator.camera_token"
    save_file({**state, key: torch.zeros(1, 2, 1, 47)}, str(wrong), metadata=metadata)
    code, err = run(
        capsys, "predict", "--checkpoint", str(wrong), "--sequence", SPEC, "--out", str(out) + "2"
    )
    assert code == 2
    one_line(err, f"{key}: expected {tuple(state[key].shape)}, found (1, 2, 1, 47)")


def test_hostile_recipe_files_are_refused_without_running_or_expanding_anything(tmp_path, capsys):
    marker = tmp_path / "payload-ran"
    tagged = tmp_path / "tagged.yaml"
    tagged.write_text(f'seed: !!python/object/apply:os.system ["touch {marker}"]\n')
    lines = ['a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for name, below in zip("bcdefgh", "abcdefg"):
        lines.append(f"{name}: &{name} [{', '.join([f'*{below}'] * 10)}]")  # 10**8 strings if expanded
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    for path in (tagged, bomb):
        code, err = run(capsys, "fit", "--recipe", str(path), "--out", str(tmp_path / "run"))
        assert code == 2
        one_line(err, f"cannot read recipe {path}")
    assert not marker.exists() and not (tmp_path / "run").exists()


# --- the same with real processes and signals (slow) ---------------------------------------------


def _wait_for(path: Path, process: subprocess.Popen, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert process.poll() is None, process.communicate()[1][-3000:]
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.1)


@pytest.mark.slow
def test_sigterm_from_outside_during_fit_then_resume(tmp_path):
    out = tmp_path / "run"
    argv = [*CLI, "fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=400"]
    argv += ["data.windows_per_epoch=1000"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _wait_for(out / "logs" / "metrics.csv", child)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=240)
    assert child.returncode == 143, err[-3000:]
    one_line(err, "stopped by SIGTERM at step", "--resume")
    step = torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)["global_step"]
    assert 0 < step < 400 and not (out / "summary.json").exists()
    done = subprocess.run([*argv[:-2], f"trainer.max_steps={step + 2}", argv[-1], "--resume"],
                          capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["global_step"] == step + 2


def _limit_file_size(nbytes: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, resource.RLIM_INFINITY))


@pytest.mark.slow
def test_file_size_limit_during_a_checkpoint_write_keeps_the_earlier_checkpoint(tmp_path):
    out = tmp_path / "run"
    argv = [*CLI, "fit", "--recipe", "tiny", "--out", str(out)]
    assert subprocess.run(argv, capture_output=True, timeout=300).returncode == 0
    last = out / "checkpoints" / "last.ckpt"
    before = last.read_bytes()
    limited = subprocess.run(
        [*argv, "--resume", "trainer.max_steps=4"],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=_limit_file_size(len(before) // 2),
    )
    assert limited.returncode == 1, limited.stderr[-3000:]
    one_line(limited.stderr, f"cannot write {last.parent}", "File too large", "last.ckpt is unchanged")
    assert last.read_bytes() == before and partials(out) == [] and not (out / LOCK_NAME).exists()


@pytest.mark.slow
def test_two_concurrent_fits_into_one_folder(tmp_path):
    out = tmp_path / "run"
    argv = [*CLI, "fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=200"]
    first = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(out / LOCK_NAME, first)
    second = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err[-3000:]
    assert second.returncode == 2
    one_line(second.stderr, f"run folder {out} is in use", f"PID {first.pid}")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.ckpt"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["global_step"] == 200


@pytest.mark.slow
def test_sigterm_and_sigkill_during_predict_leave_the_earlier_prediction(exported, tmp_path):
    out = tmp_path / "pred"
    spec = "synth:clear?frames=30&seed=2&size=28x56"
    argv = [*CLI, "predict", "--checkpoint", str(exported / "adapted.safetensors"), "--sequence", spec]
    argv += ["--out", str(out), "--window", "3"]
    assert subprocess.run(argv, capture_output=True, timeout=300).returncode == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for signum in (signal.SIGTERM, signal.SIGKILL):
        child = subprocess.Popen(
            [*argv, "--overwrite"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        deadline = time.monotonic() + 240
        while not list(out.glob(".predict-*/depth/*.png")):  # the new prediction is being written
            assert child.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        child.send_signal(signum)
        _, err = child.communicate(timeout=120)
        assert child.returncode == (143 if signum == signal.SIGTERM else -signal.SIGKILL), err[-2000:]
        after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
        kept = {k: v for k, v in after.items() if not str(k).startswith(".predict-")}
        assert kept == before
    assert subprocess.run([*argv, "--overwrite"], capture_output=True, timeout=300).returncode == 0
    assert partials(out) == []
