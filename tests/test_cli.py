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
