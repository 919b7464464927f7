"""The ``jaxsam`` command line: every registered command builds its parser and answers
``--help``; unknown commands fail clearly; the progress bar counts."""

import io
import re

import pytest

from jaxsam import cli


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name, (_, help_text) in cli.COMMANDS.items():
        assert re.search(rf"^\s+{re.escape(name)}\b", out, re.M), name
        assert help_text.split()[0] in out


def test_no_arguments_prints_help(capsys):
    assert cli.main([]) == 0
    assert "COMMAND" in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_command_help(name, capsys):
    parser = cli.command_parser(name)  # imports the module, adds its arguments
    assert parser.prog == f"jaxsam {name}"
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: jaxsam {name}")
    assert cli.COMMANDS[name][1][:30] in " ".join(out.split())
    assert "--out" in out  # every experiment writes into an output folder


def test_unknown_command_is_a_clear_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["mrcalm", "--out", "x"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown command 'mrcalm'" in err and "did you mean 'mrclam'" in err
    for name in cli.COMMANDS:
        assert name in err


def test_bad_option_of_a_command_is_an_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["mrclam", "--no-such-option"])
    assert e.value.code == 2
    assert "unrecognized arguments: --no-such-option" in capsys.readouterr().err


def test_progress_yields_everything_and_reports_each_tenth():
    buf = io.StringIO()
    items = list(cli.progress(range(20), desc="work", file=buf))
    assert items == list(range(20))
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("work 2/20 (10%)") and lines[-1].startswith("work 20/20 (100%)")
    assert len(lines) == 10


def test_version_is_single_sourced(capsys):
    import jaxsam
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxsam {jaxsam.__version__}"
    from importlib.metadata import PackageNotFoundError, version
    try:  # an installed jaxsam reports the same version in its metadata
        installed = version("jaxsam")
    except PackageNotFoundError:  # pragma: no cover - run from a source tree
        installed = jaxsam.__version__
    assert installed == jaxsam.__version__


def test_python_dash_m_jaxsam():
    import subprocess
    import sys
    from pathlib import Path

    import jaxsam
    root = Path(jaxsam.__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "jaxsam", "--version"], capture_output=True, text=True,
                         cwd=root, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == f"jaxsam {jaxsam.__version__}"


def test_logger_levels_and_quiet_progress():
    import logging

    from jaxsam import log
    buf = io.StringIO()
    try:
        log.configure(0, stream=buf)
        log.get_logger("experiments").info("hello")
        log.get_logger("experiments").debug("hidden")
        assert buf.getvalue() == "[jaxsam] hello\n"
        log.configure(1, stream=buf)  # -v: debug too, and one handler only
        log.get_logger().debug("dbg")
        assert buf.getvalue().endswith("[jaxsam] hello\n[jaxsam] dbg\n")
        log.configure(-1, stream=buf)  # -q: warnings only, no progress
        log.get_logger().info("quiet")
        bar = io.StringIO()
        assert list(log.progress(range(5), desc="x", file=bar)) == list(range(5))
        assert bar.getvalue() == "" and "quiet" not in buf.getvalue()
        assert sum(1 for h in logging.getLogger("jaxsam").handlers if getattr(h, "_jaxsam", False)) == 1
    finally:
        log.configure(0)


def test_metrics_envelope(tmp_path):
    import argparse
    import json

    import jaxsam
    from jaxsam.io.report import command_context, write_metrics
    args = argparse.Namespace(out=tmp_path, seed=3, quiet=0, verbose=0, _module="x")
    with command_context("demo", args):
        path = write_metrics(tmp_path, {"rmse": 0.25, "bad": float("nan")}, {"compile_s": 1.5, "run_s": 0.5})
        with pytest.raises(ValueError, match="solve_s"):
            write_metrics(tmp_path, {}, {"solve_s": 1.0})
    env = json.loads(path.read_text())
    assert path == tmp_path / "metrics.json"
    assert env["jaxsam_version"] == jaxsam.__version__ and env["command"] == "demo"
    assert env["args"] == {"out": str(tmp_path), "seed": 3}  # private entries and -q/-v left out
    assert env["metrics"] == {"rmse": 0.25, "bad": None}
    assert env["timings"]["compile_s"] == 1.5 and env["timings"]["run_s"] == 0.5
    assert 0 <= env["timings"]["wall_s"] < 60
    # a .json path is written as is
    assert write_metrics(tmp_path / "r.json", {"a": 1}).name == "r.json"
