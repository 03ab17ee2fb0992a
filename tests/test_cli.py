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


def _animate_piped(*args, cwd):
    """``avalips animate ARGS`` in a child process with stderr to a pipe (as in a log)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "avalips", "animate", *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_animate_video_with_progress_to_a_pipe(grid_dir, tmp_path):
    """A video (soundfile cannot read its duration) animates with the progress on and
    stderr not a terminal: plain lines, no bar redrawn with carriage returns, the last
    one naming the seconds of audio the JSON records."""
    import json

    pytest.importorskip("av", reason="video needs the [video] extra")
    out = tmp_path / "x.json"
    done = _animate_piped(grid_dir / "s1" / "bbaf2n.mkv", "-o", out, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = done.stderr.splitlines()
    assert lines and all(line.startswith("animate: ") for line in lines), done.stderr
    assert "\r" not in done.stderr and "\x1b" not in done.stderr
    anim = json.loads(out.read_text())
    assert len(anim["weights"]) == 75  # GRID: 3 s at 25 fps
    duration = anim["source"]["duration_s"]
    assert 2.9 < duration < 3.0  # 131 328 samples at 44.1 kHz (NOTES.md)
    assert lines[-1].startswith(f"animate: {duration:.2f} s of audio animated in ")


def test_unreadable_video_with_progress_is_one_error_line(tmp_path):
    bad = tmp_path / "broken.mkv"
    bad.write_bytes(b"not a video at all\n" * 10)
    done = _animate_piped(bad, "-o", tmp_path / "x.json", cwd=tmp_path)
    assert done.returncode == 1
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("avalips animate: error: ")
    assert str(bad) in lines[0]
    assert not (tmp_path / "x.json").exists()


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_progress_in_a_log_with_an_unknown_total():
    """No total (a header without a duration): seconds are counted; a line at the first
    update, then one per interval of wall time, one at the end."""
    import io

    from avalips.runtime.inference import _Progress

    clock, log = _Clock(), io.StringIO()
    bar = _Progress(None, log, interval=10.0, clock=clock)
    for t, seconds in [(0.5, 4.0), (5.0, 4.0), (10.5, 4.0), (12.0, 1.5)]:
        clock.now = 100.0 + t
        bar.update(seconds)
    clock.now = 113.0
    bar.close(finished=True)
    assert log.getvalue().splitlines() == [
        "animate: 4.0 s decoded, 0.5 s elapsed",
        "animate: 12.0 s decoded, 10.5 s elapsed",
        "animate: 13.50 s of audio animated in 13.0 s",
    ]
    # with a total: the share; after a failure no closing line (the error's line is alone)
    log = io.StringIO()
    bar = _Progress(20.0, log, clock=clock)
    bar.update(5.0)
    bar.close(finished=False)
    assert log.getvalue() == "animate: 5.0 s of 20.0 s (25 %) decoded, 0.0 s elapsed\n"


class _Terminal:
    """A text stream that says it is a terminal."""

    def __init__(self):
        import io

        self.buf = io.StringIO()
        self.write, self.flush = self.buf.write, self.buf.flush

    def isatty(self):
        return True


@pytest.mark.parametrize("total", [None, 8.0])
def test_progress_bar_on_a_terminal_with_and_without_total(total):
    """The tqdm bar on a terminal, total unknown or known (the unknown total raised
    ``TypeError`` in ``{total:.1f}``)."""
    from avalips.runtime.inference import _Progress

    term = _Terminal()
    bar = _Progress(total, term)
    bar.update(2.0)
    bar._bar.refresh()
    bar.close(finished=True)
    text = term.buf.getvalue()
    assert "animate" in text and "2.0" in text
    assert ("2.0/8.0 s" in text) == (total is not None)


def _arguments(parser, path=()):
    """Every (command path, argparse action) of the parser, subcommands included."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _arguments(sub, (*path, name))
        elif not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            yield path, action


def test_every_argument_has_help_and_model_options_name_every_model():
    from avalips.cli import build_parser
    from avalips.network.checkpoint import MODEL_NAMES

    args = list(_arguments(build_parser()))
    assert len(args) > 40
    missing = [f"{' '.join(p)} {a.option_strings or a.dest}" for p, a in args if not a.help]
    assert not missing
    models = [a for p, a in args if a.dest == "model" and p[0] != "eval"]  # eval: a run folder
    assert {p for p, a in args if a in models} >= {("animate",), ("render",), ("serve",)}
    for action in models:
        assert all(name in action.help for name in MODEL_NAMES), action.help
    (onnx,) = [a for p, a in args if p == ("export-onnx",) and a.dest == "model"]
    assert onnx.metavar == "MODEL" and onnx in models


def test_viseme_set_options_name_the_default_map_and_leave_it_to_the_command():
    """--viseme-set's help names phonemes.DEFAULT_MAP (spelt out so --help imports no numpy);
    its default is None, which the command reads as DEFAULT_MAP (defined once)."""
    from avalips.cli import build_parser
    from avalips.core.phonemes import DEFAULT_MAP

    sets = [(p, a) for p, a in _arguments(build_parser()) if a.dest == "viseme_set"]
    assert {p for p, _ in sets} >= {("avatar", "inspect"), ("train",)}
    for path, action in sets:
        assert f"default: {DEFAULT_MAP}" in action.help or path == ("animate",), action.help
        assert action.default is None


@pytest.mark.parametrize(
    "command, option, says",
    [
        ("animate", "--smoothing-ms", ["milliseconds", "default: 0"]),
        ("animate", "--output", ["default:", ".json"]),
        ("animate", "--no-progress", ["stderr"]),
        ("render", "--size", ["pixels", "default: 512"]),
        ("serve", "--host", ["default: 127.0.0.1"]),
        ("serve", "--port", ["default: 8765"]),
    ],
)
def test_help_states_units_and_defaults(command, option, says):
    from avalips.cli import build_parser

    (action,) = [a for p, a in _arguments(build_parser()) if p == (command,)
                 and option in a.option_strings]  # fmt: skip
    assert all(s in action.help for s in says), action.help


def test_the_parser_imports_no_numpy():
    """`avalips --help` stays light: the --format help comes from runtime.export_formats (the
    registry, standard library only), not from the writers."""
    import subprocess
    import sys

    code = (
        "import sys; from avalips.cli import build_parser; build_parser()\n"
        "assert 'numpy' not in sys.modules, sorted(m for m in sys.modules if 'avalips' in m)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
