"""The command line's own behaviour: help lists every command, usage errors are one line."""

from __future__ import annotations

import pytest

from avalips.cli import COMMANDS, main


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize(
    "argv, named",
    [
        (["animate", "x.wav", "--smoothing-ms", "abc"], "--smoothing-ms"),
        (["serve", "--port", "abc"], "--port"),
        (["render", "x.wav"], "--output"),
        (["nosuchcommand"], "nosuchcommand"),
        (["animate", "a.wav", "b.wav"], "b.wav"),
    ],
)
def test_usage_error_is_one_line_naming_the_argument(argv, named, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and "error" in err[0]
