"""The catalogue of bad inputs a new user produces: each gets a one-line error that names the file, key
or value at fault, exit status 2, no traceback, and nothing the user already had is changed."""

from __future__ import annotations

import csv
import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import pytest
import torch

from gpa_adapt.cli import main
from gpa_adapt.errors import CheckpointError, ConfigError
from gpa_adapt.losses import register_loss_term

FAST = ["trainer.max_steps=2"]
SPEC = "synth:clear?frames=6&seed=2&size=28x56"


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    err = capsys.readouterr().err.strip()
    return code, err


def one_line_error(err: str, *needles: str) -> None:
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)


class _Payload:
    """Unpickling this would create a marker file: the refused pickle must never run it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_truncated_safetensors_to_predict(exported, tmp_path, capsys):
    data = (exported / "adapted.safetensors").read_bytes()
    broken = tmp_path / "trunc.safetensors"
    broken.write_bytes(data[: len(data) // 2])
    code, err = run(
        capsys, "predict", "--checkpoint", str(broken), "--sequence", SPEC, "--out", str(tmp_path / "p")
    )
    assert code == 2
    one_line_error(err, str(broken))
    assert not (tmp_path / "p").exists()


def test_refused_pickle_ckpt_to_export(tmp_path, capsys):
    marker = tmp_path / "payload-ran"
    bad = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": _Payload(marker)}, bad)
    code, err = run(capsys, "export", "--checkpoint", str(bad), "--out", str(tmp_path / "x.safetensors"))
    assert code == 2
    one_line_error(err, str(bad))
    assert not marker.exists() and not (tmp_path / "x.safetensors").exists()


def test_truncated_zip_ckpt_to_export(exported, tmp_path, capsys):
    data = (exported / "checkpoints" / "last.ckpt").read_bytes()
    bad = tmp_path / "trunc.ckpt"
    bad.write_bytes(data[: len(data) // 3])
    code, err = run(capsys, "export", "--checkpoint", str(bad), "--out", str(tmp_path / "x.safetensors"))
    assert code == 2
    one_line_error(err, str(bad))


def test_plain_pickle_file_is_refused(tmp_path, capsys):
    bad = tmp_path / "notzip.ckpt"
    bad.write_bytes(pickle.dumps({"a": 1}))
    code, err = run(capsys, "export", "--checkpoint", str(bad), "--out", str(tmp_path / "x.safetensors"))
    assert code == 2
    one_line_error(err, str(bad))


def test_checkpoint_that_is_an_empty_folder(tmp_path, capsys):
    folder = tmp_path / "empty"
    folder.mkdir()
    code, err = run(
        capsys, "predict", "--checkpoint", str(folder), "--sequence", SPEC, "--out", str(tmp_path / "p")
    )
    assert code == 2
    one_line_error(err, str(folder), "is a folder")


def test_trainer_value_of_the_wrong_type_fails_before_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = run(capsys, "fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=abc")
    assert code == 2
    one_line_error(err, "trainer.max_steps")
    assert not out.exists()


def test_unknown_trainer_key_suggests_and_other_trainer_arguments_pass(tmp_path, capsys):
    code, err = run(capsys, "fit", "--recipe", "tiny", "--out", str(tmp_path / "r"), "trainer.max_stepz=3")
    assert code == 2
    one_line_error(err, "trainer.max_stepz", "max_steps")
    from gpa_adapt.recipe import load_recipe

    recipe = load_recipe("tiny", ["trainer.fast_dev_run=true", "trainer.checkpoint_every_n_steps=1"])
    assert recipe.trainer.trainer_kwargs()["fast_dev_run"] is True
    assert recipe.trainer.checkpoint_every_n_steps == 1


def test_checkpoint_every_n_steps_keeps_numbered_checkpoints(tmp_path):
    out = tmp_path / "run"
    assert main(["fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=2",
                 "trainer.checkpoint_every_n_steps=1"]) == 0  # fmt: skip
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert "last.ckpt" in names and any(n.startswith("step") for n in names)


def _rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def test_resume_keeps_the_logs_of_the_interrupted_run(tmp_path):
    out = tmp_path / "run"
    assert main(["fit", "--recipe", "tiny", "--out", str(out), *FAST]) == 0
    before = (out / "logs" / "metrics.csv").read_text()
    assert _rows(out / "logs" / "metrics.csv")
    assert main(["fit", "--recipe", "tiny", "--out", str(out), "--resume", "trainer.max_steps=4"]) == 0
    assert (out / "logs" / "metrics.csv").read_text() == before  # history intact
    resumed = _rows(out / "logs" / "resume-1" / "metrics.csv")
    assert resumed and max(int(r["step"]) for r in resumed if r.get("step")) >= 2


def test_predict_refuses_a_non_empty_folder_then_overwrites_only_its_files(exported, tmp_path, capsys):
    out = tmp_path / "pred"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    checkpoint = str(exported / "adapted.safetensors")
    code, err = run(capsys, "predict", "--checkpoint", checkpoint, "--sequence", SPEC, "--out", str(out))
    assert code == 2
    one_line_error(err, str(out), "--overwrite")
    argv = ["predict", "--checkpoint", checkpoint, "--sequence", SPEC, "--out", str(out), "--overwrite"]
    assert main(argv) == 0
    assert (out / "poses.txt").is_file() and (out / "notes.txt").read_text() == "mine"


def test_unknown_layout_prefix_names_the_layouts(tmp_path, capsys):
    code, err = run(
        capsys, "predict", "--recipe", "tiny", "--sequence", "kittii:/data/07", "--out", str(tmp_path / "p")
    )
    assert code == 2
    one_line_error(err, "'kittii'", "kitti", "synth")


def test_skipped_steps_are_reported_with_the_effective_count(tmp_path):
    @register_loss_term("always_nan_for_test", kind="scalar", override=True)
    def always_nan(ctx):
        return ctx.batch.images.sum() * float("nan")

    out = tmp_path / "run"
    assert (
        main(["fit", "--recipe", "tiny", "--out", str(out), *FAST, "loss.terms.always_nan_for_test.weight=1"])
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["global_step"] == 2 and summary["skipped_steps"] == 2 and summary["effective_steps"] == 0


def test_export_refuses_to_overwrite_and_to_write_into_a_folder(exported, tmp_path):
    from gpa_adapt.adapt import load_module

    module = load_module(exported / "adapted.safetensors")
    with pytest.raises(CheckpointError, match="already exists"):
        module.export(exported / "adapted.safetensors")
    folder = tmp_path / "folder.safetensors"
    folder.mkdir()
    with pytest.raises(CheckpointError, match="is a folder"):
        module.export(folder, overwrite=True)


def test_bad_ckpt_path_and_corrupt_zip_raise_checkpoint_errors(tmp_path):
    from gpa_adapt.adapt import load_module

    with pytest.raises(CheckpointError, match="does not exist"):
        load_module(tmp_path / "missing.ckpt")
    bad = tmp_path / "junk.ckpt"
    with zipfile.ZipFile(bad, "w") as archive:
        archive.writestr("junk/data.pkl", b"not a pickle")
    with pytest.raises(CheckpointError, match=r"junk\.ckpt"):
        load_module(bad)


RECIPES_THAT_CANNOT_WORK = [
    # (recipe, override, what the one-line error must contain)
    ("tiny", "loss.terms.photo.weight=-0.5", "loss.terms.photo.weight=-0.5"),
    ("tiny", "loss.terms.geo.weight=nan", "loss.terms.geo.weight=nan"),
    (
        "tiny",
        "loss.terms.photoo.weight=1",
        "loss.terms.photoo: unknown loss term 'photoo'; did you mean 'photo'?",
    ),
    ("tiny", "loss.terms.photo.ssim_weigth=0.5", "loss.terms.photo.ssim_weigth; did you mean 'ssim_weight'?"),
    ("tiny", "loss.sampling.num_anchor=2", "loss.sampling.num_anchor; did you mean 'num_anchors'?"),
    ("tiny", "loss.blur_sigmas=[0]", "loss.blur_sigmas: 0 is not a positive number of pixels"),
    ("tiny", "loss.blur_sigmas=2", "loss.blur_sigmas must be a list of positive numbers (pixels), got 2"),
    ("tiny", "eval.window=1", "eval.window=1"),
    (
        "tiny",
        "eval.overlap=3",
        "eval.overlap=3: expected shared frames between windows in [1, eval.window - 1]",
    ),
    ("tiny", "eval.resize=[0,56]", "eval.resize=[0, 56]"),
    ("tiny", "data.resize=[28.5,56]", "data.resize=[28.5, 56]: expected [H, W]: two positive integers"),
    ("tiny", "data.resize=keep_aspct", "did you mean 'keep_aspect'?"),
    ("tiny", "eval.align=sim4", "eval.align='sim4'"),
    ("tiny", "eval.baselines=[opencv_v0]", "eval.baselines[0]='opencv_v0'"),
    ("tiny", "optim.lr=-1e-4", "optim.lr=-0.0001"),
    ("kitti", "data.window=2", "data.window=2 and loss.sampling.num_anchors=3 contradict each other"),
]


@pytest.mark.parametrize(("recipe", "override", "needle"), RECIPES_THAT_CANNOT_WORK)
def test_recipes_that_cannot_work_fail_before_any_run_folder_or_model(
    recipe, override, needle, tmp_path, capsys, monkeypatch
):
    def no_model(*args, **kwargs):
        raise AssertionError("a model was loaded before the recipe was checked")

    monkeypatch.setattr("gpa_adapt.adapt.run.load_network", no_model)
    monkeypatch.setattr("gpa_adapt.adapt.run.GPAModule.from_backbone", no_model)
    out = tmp_path / "run"
    code, err = run(capsys, "fit", "--recipe", recipe, "--out", str(out), override)
    assert code == 2
    one_line_error(err, needle)
    assert not out.exists()


def test_recipe_values_are_checked_with_their_key():
    from gpa_adapt.recipe import load_recipe

    for override, key in (
        ("data.window=1", "data.window"),
        ("threads=0", "threads"),
        ("trainer.checkpoint_every_n_steps=-3", "checkpoint_every_n_steps"),
        ("data.batch_size=many", "data.batch_size"),
    ):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_recipe("tiny", [override])
    assert os.environ.get("GPA_ADAPT_RUN_DIR") is None  # the CLI never leaks its run folder


def test_an_override_that_is_not_yaml_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    bad = "optim.groups=[{params:[aggregator.*],lr_scale:0.1}]"
    code, err = run(capsys, "fit", "--recipe", "tiny", "--out", str(out), bad)
    assert code == 2
    one_line_error(err, "optim.groups")
    assert not out.exists()
