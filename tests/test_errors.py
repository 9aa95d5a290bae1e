"""One error family: a DwmpError is one ``error:`` line and exit 2; anything else is a bug and keeps
its traceback (a numpy broadcast ValueError must not pass for a user mistake)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from cli import scene_cmd
from dwmp_data import errors

ROOT = Path(__file__).resolve().parents[1]
BUG = "operands could not be broadcast together with shapes (3,) (4,)"


def _app() -> typer.Typer:
    app = typer.Typer(pretty_exceptions_enable=False)  # as cli.main
    app.command("scene")(scene_cmd.scene_command)
    app.command("version")(lambda: None)  # a second command, so that "scene" is a subcommand as in dwmp
    return app


def invoke(*args):
    return CliRunner().invoke(_app(), [str(a) for a in args])


def _raise(exc):
    def fail(*_, **__):
        raise exc

    return fail


def test_a_user_error_is_one_line_and_exit_2():
    r = invoke("scene", "stairs")
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit), r.output
    text = " ".join(r.output.split())  # rich wraps at the console width
    assert text.startswith("error: unknown scene family") and text.count("error:") == 1, r.output
    assert "Traceback" not in text


def _user_errors():
    from dwmp_models.checkpoint import CheckpointError

    family = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.DwmpError)]
    assert len(family) >= 7, family  # DwmpError and its six subclasses
    return [*family, CheckpointError]


@pytest.mark.parametrize("cls", _user_errors(), ids=lambda c: c.__name__)
def test_every_dwmp_error_is_a_user_error(cls, monkeypatch):
    monkeypatch.setattr(scene_cmd, "make_scene", _raise(cls("the [bold]message[/] says what to do")))
    r = invoke("scene", "ceil")
    assert r.exit_code == 2, r.output
    assert r.output.strip() == "error: the [bold]message[/] says what to do"  # printed once, verbatim (no markup)


@pytest.mark.parametrize(
    "exc",
    [ValueError(BUG), FileNotFoundError("/tmp/x"), FileExistsError("/tmp/y"), RuntimeError("internal"), KeyError("slot")],
    ids=lambda e: type(e).__name__,
)
def test_a_bug_is_not_a_user_error(exc, monkeypatch):
    monkeypatch.setattr(scene_cmd, "make_scene", _raise(exc))
    r = invoke("scene", "ceil")
    assert r.exit_code == 1 and r.exception is exc, r.output
    assert "error:" not in r.output


def test_a_bug_prints_its_traceback_from_the_real_command():
    code = (
        "import cli.scene_cmd as s\n"
        f"def bug(*a, **k): raise ValueError({BUG!r})\n"
        "s.make_scene = bug\n"
        "from cli.main import app\n"
        "app(['scene', 'ceil'])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert "Traceback (most recent call last)" in r.stderr and f"ValueError: {BUG}" in r.stderr, r.stderr[-2000:]
    assert "error:" not in r.stderr


def test_old_import_paths_name_the_same_classes():
    from dwmp_data import assets, lerobot_io
    from dwmp_data.sim import scenes
    from dwmp_models.checkpoint import CheckpointError

    assert assets.AssetError is errors.AssetError and scenes.SceneError is errors.SceneError
    assert lerobot_io.DatasetError is errors.DatasetError
    assert issubclass(CheckpointError, errors.DwmpError) and issubclass(CheckpointError, ValueError)
    # callers that catch the builtins keep working
    assert issubclass(errors.MissingError, FileNotFoundError) and issubclass(errors.ExistsError, FileExistsError)
    assert issubclass(errors.DatasetError, ValueError) and issubclass(errors.SceneError, errors.UsageError)


def test_command_modules_raise_only_user_errors():
    """Whatever a command module raises itself is meant for the user: it must be a DwmpError, or the
    CLI would now print it as a traceback."""
    builtin = re.compile(r"raise (ValueError|FileNotFoundError|FileExistsError|RuntimeError|OSError)\(")
    found = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
        for p in sorted((ROOT / "cli").glob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if builtin.search(line)
    ]
    assert not found, "raise a dwmp_data.errors class instead:\n" + "\n".join(found)
