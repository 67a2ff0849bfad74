"""The installed commands ([project.scripts]) and the root scripts: each target exists and answers --version."""

import importlib
import pathlib
import subprocess
import sys

import pytest

import ctxpose_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python 3.11's tomllib")


def _scripts() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_the_commands_users_expect_are_declared():
    expected = {
        "ctxpose-train",
        "ctxpose-evaluate",
        "ctxpose-predict",
        "ctxpose-release",
        "ctxpose-synth",
        "ctxpose-convert",
    }
    assert expected <= set(_scripts())


@pytest.mark.parametrize("command", sorted(_scripts()))
def test_each_command_answers_version(command, capsys):
    module_name, function = _scripts()[command].split(":")
    main = getattr(importlib.import_module(module_name), function)
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"ctxpose-jax {ctxpose_jax.__version__}"


@pytest.mark.parametrize("script", ["train.py", "evaluate.py"])
def test_root_scripts_answer_version(script):
    run = subprocess.run([sys.executable, str(ROOT / script), "--version"], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)  # fmt: skip
    assert run.returncode == 0 and run.stdout.strip() == f"ctxpose-jax {ctxpose_jax.__version__}", run.stderr


def test_train_refuses_an_unknown_config_in_one_line(capsys):
    from ctxpose_jax.cli.train import main

    with pytest.raises(SystemExit) as stop:
        main(["--config", "no_such_config"])
    assert stop.value.code == 2 and "no config 'no_such_config'" in capsys.readouterr().err


def test_evaluate_names_a_dataset_it_cannot_read_in_one_line(tmp_path, capsys):
    from ctxpose_jax.cli import evaluate

    (tmp_path / "est.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    cases = [(["--results", str(tmp_path / "none.csv")], "none.csv: results file not found"),
             (["--results", str(tmp_path / "est.csv")], "nowhere"),
             (["--segmentation", "--checkpoint", str(tmp_path / "no_model")], "no_model")]  # fmt: skip
    for arguments, message in cases:
        with pytest.raises(SystemExit) as stop:
            evaluate.main([*arguments, "--dataset", str(tmp_path / "nowhere")])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err


def test_help_shows_defaults_of_options_with_values_only(capsys):
    from ctxpose_jax.cli import predict

    with pytest.raises(SystemExit):
        predict.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "refinement iterations (default: 2)" in text and "sampled from --models (default: 2000)" in text
    assert "(default: 0.2)" in text  # --min-score
    assert "(default: None)" not in text and "(default: False)" not in text


@pytest.mark.parametrize("command", sorted(_scripts()))
def test_each_command_help_is_plain_text_under_its_own_name(command, capsys):
    """A terminal shows help as written: no reST roles or double backquotes, no line glued to the next
    by a backslash continuation in the docstring, and the usage line names the installed command."""
    module_name, function = _scripts()[command].split(":")
    main = getattr(importlib.import_module(module_name), function)
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {command} "), text[:80]
    for markup in ("``", ":class:", ":func:", ":meth:", ":mod:", ":attr:", ":data:"):
        assert markup not in text, (command, markup)
    assert "README.md" not in text  # the docs live in docs/, and a pointer names the page


def test_plain_drops_the_markup_and_keeps_the_names():
    from ctxpose_jax.cli.common import plain

    assert plain("the :class:`~ctxpose_jax.inference.predictor.Predictor` of ``DIR``") == "the Predictor of DIR"
    assert plain(":func:`ctxpose_jax.io.frames.read_frame`") == "ctxpose_jax.io.frames.read_frame"
    assert plain("no markup: a`b` c") == "no markup: a`b` c"


def test_the_evaluate_command_needs_nothing_of_the_training_package():
    code = (
        "import sys, ctxpose_jax.cli.evaluate, ctxpose_jax.cli.predict; "
        "print(sorted(m for m in sys.modules if m.startswith('ctxpose_jax.training')))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
