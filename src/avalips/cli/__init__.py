"""The `avalips` command line: a thin layer over the package's functions.

Each subcommand's arguments are declared here; its work is `cli_<name>(args)` in the module
that owns it, imported by name only when that command runs (so `--help` and the cold start of
`avalips animate` stay light): the one import in the package made by name, not by statement.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from avalips import __version__
from avalips.core.errors import AvalipsError
from avalips.runtime import export_formats

# checkpoint.MODEL_NAMES, spelt out so that --help imports nothing heavy (tests/test_cli.py
# checks the two agree)
MODEL_HELP = (
    "checkpoint folder or name: default, fast, lowlat50, multivoice, grid-s1, tiny-random "
    "(default: default)"
)
# phonemes.DEFAULT_MAP, named here for the same reason (the commands fill it in when None)
VISEME_SET_HELP = "viseme map (default: oculus15)"
AVATAR_HELP = "avatar .glb/.gltf/OBJ folder, or a packaged name (default: default, ICT-FaceKit)"


def _add_animate(p: argparse.ArgumentParser) -> None:
    p.epilog = export_formats.formats_table()
    p.formatter_class = argparse.RawDescriptionHelpFormatter  # the table as it is laid out
    p.add_argument("audio", nargs="?", help="audio or video file (default: the packaged sample)")
    p.add_argument(
        "-o",
        "--output",
        help="output file; format from the suffix or --format (default: AUDIO's name with"
        " .json, in the current folder)",
    )
    p.add_argument("--format", help=export_formats.format_help())
    p.add_argument(
        "--audio-out", metavar="WAV", help="the audio of a .glb export (default: OUT.wav)"
    )
    p.add_argument("--model", default="default", help=MODEL_HELP)
    p.add_argument("--avatar", default="default", help=AVATAR_HELP)
    p.add_argument("--viseme-set", help="viseme map name or JSON (default: the model's)")
    p.add_argument(
        "--smoothing-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="smoothing time constant in milliseconds (default: 0, off)",
    )
    p.add_argument(
        "--no-silence-gate", action="store_true", help="keep weights in silence (default: gated)"
    )
    p.add_argument(
        "--gain",
        action="append",
        default=[],
        metavar="SHAPE=G",
        help="multiply one shape's or class's weight by G (repeatable; default: 1)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress on stderr (default: a bar on a terminal, a line every 10 s in a log)",
    )
    p.add_argument(
        "--engine",
        default="numpy",
        choices=["numpy", "torch"],
        help="inference engine: numpy (light runtime) or the torch reference (default: numpy)",
    )


def _add_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("audio", nargs="?", help="audio file to animate and mux in")
    p.add_argument("-o", "--output", required=True, help="output .mp4")
    p.add_argument("--weights", help="animation JSON to render instead of running the model")
    p.add_argument("--model", default="default", help=MODEL_HELP + "; not with --weights")
    p.add_argument("--avatar", default="default", help=AVATAR_HELP)
    p.add_argument(
        "--size", type=int, default=512, help="frame width and height in pixels (default: 512)"
    )
    p.add_argument("--sheet", help="also write a PNG contact sheet of chosen frames")
    p.add_argument("--sheet-frames", default="", help="comma-separated frame numbers for --sheet")


def _add_avatar(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="avatar_command", required=True)
    i = sub.add_parser("inspect", help="list meshes and morph targets, render each viseme")
    i.add_argument("avatar", nargs="?", default="default", help=AVATAR_HELP)
    i.add_argument("-o", "--output", help="viseme grid PNG (default: <avatar>_visemes.png)")
    i.add_argument("--viseme-set", help=VISEME_SET_HELP)
    a = sub.add_parser("annotate", help="find the 68 landmark vertices with dlib on a render")
    a.add_argument("avatar", help="avatar .glb/.gltf/OBJ folder (or a packaged name)")
    a.add_argument(
        "-o",
        "--output",
        help="landmark JSON (default: beside the avatar; ./<name>.landmarks.json for a packaged"
        " one such as default)",
    )
    a.add_argument("--png", help="picture of the points on the render")


def _add_prepare(p: argparse.ArgumentParser) -> None:
    p.add_argument("corpus", help="corpus folder (GRID, speechocean762 layout or generic)")
    p.add_argument("-o", "--output", required=True, help="prepared store folder")
    p.add_argument(
        "--format",
        "--corpus-format",
        dest="corpus_format",
        default="auto",
        choices=["auto", "grid", "folder", "speechocean762"],
        help="corpus layout (auto: detected)",
    )
    p.add_argument("--workers", type=int, default=0, help="processes (default: CPU count)")
    p.add_argument("--ray", metavar="ADDRESS", help="run on a Ray cluster ('local' starts one)")
    p.add_argument("--aligner", default="pocketsphinx", help="phone aligner")
    p.add_argument("--limit", type=int, help="only the first N utterances")
    p.add_argument("--report", metavar="DIR", help="also draw quality PNGs into DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _add_train(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "prepared",
        nargs="+",
        help="prepared store folder(s): several corpora train together (--source-weights)",
    )
    p.add_argument("-o", "--output", required=True, help="run folder")
    p.add_argument("--avatar", default="default", help=AVATAR_HELP)
    p.add_argument("--viseme-set", help=VISEME_SET_HELP)
    p.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    # every training option (--lr, --no-phoneme-reg, ...) is added by LATE_OPTIONS


def _add_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="checkpoint or run folder")
    p.add_argument("prepared", help="prepared store folder")
    p.add_argument("--avatar", default="default", help=AVATAR_HELP)
    p.add_argument("--split", default="test", help="test, val or train (default: test)")
    p.add_argument("--report", metavar="DIR", help="write the markdown report, plots and video")
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="MODEL",
        help="also evaluate this model (e.g. the one without phoneme regularisation)",
    )
    p.add_argument("--no-perturb", action="store_true", help="skip the perturbed playback")
    p.add_argument("--no-video", action="store_true", help="no side-by-side video in the report")
    v = p.add_argument_group("--voices: the other-voices report (issue 19) into --report DIR")
    v.add_argument("--voices", action="store_true", help="write DIR/voices.md instead")
    v.add_argument("--wild", metavar="DIR", help="data/wild clips (default ../shared/data/wild)")
    v.add_argument("--voices-data", metavar="DIR", help="default ../shared/data/voices")
    v.add_argument("--so762-store", metavar="DIR", help="speechocean762 store (prepared/so762)")
    v.add_argument("--sheet-avatar", metavar="GLB", help="contact sheet (default TalkingHead's)")
    v.add_argument("--per-speaker", type=int, default=8, help="speechocean762 utterances each")
    v.add_argument("--cache", default=".cache/voices", help="wild clips' landmark cache")


def _add_visemes(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="visemes_command", required=True)
    sub.add_parser("list", help="registered viseme maps")
    s = sub.add_parser("show", help="print one map")
    s.add_argument("name", help="map name (see: avalips visemes list) or JSON file")
    d = sub.add_parser("derive", help="data-driven map from prepared records (Bear & Harvey)")
    d.add_argument("prepared", help="prepared store folder")
    d.add_argument("-o", "--output", required=True, help="viseme map JSON to write")
    d.add_argument("--classes", type=int, default=12, help="classes including silence")
    d.add_argument("--avatar", default="default", help=AVATAR_HELP)


def _add_export_onnx(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", nargs="?", default="default", metavar="MODEL", help=MODEL_HELP)
    p.add_argument("-o", "--output", required=True, help="the .onnx file to write")


def _add_serve(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, loopback)"
    )
    p.add_argument("--port", type=int, default=8765, help="TCP port (default: 8765)")
    p.add_argument("--token", help="required from clients (needed to bind beyond loopback)")
    p.add_argument("--model", default="default", help=MODEL_HELP)
    p.add_argument("--avatar", default="default", help=AVATAR_HELP)
    p.add_argument(
        "--max-sessions", type=int, default=200, help="concurrent sessions (default: 200)"
    )
    p.add_argument("--idle-timeout", type=float, help="seconds without a message (default 30)")
    p.add_argument("--workers", type=int, help="compute threads (default 0: on the event loop)")
    p.add_argument("--allow-origin", action="append", metavar="URL", help="extra browser origin")
    p.add_argument("--allow-host", action="append", metavar="NAME", help="extra Host name")
    p.add_argument("--max-connections", type=int, help="open connections (default 1024)")


# name: (module owning cli_<name>, help, argument builder)
COMMANDS = {
    "animate": (
        "avalips.runtime.inference",
        "audio → viseme weights (json, csv, glb, ...)",
        _add_animate,
    ),
    "render": ("avalips.runtime.render", "render the avatar speaking to an .mp4", _add_render),
    "avatar": ("avalips.training.annotate", "inspect or annotate an avatar", _add_avatar),
    "prepare": ("avalips.training.prepare", "corpus → training records", _add_prepare),
    "train": ("avalips.training.train", "train a model on prepared records", _add_train),
    "eval": ("avalips.training.evaluate", "evaluate a model and the baselines", _add_eval),
    "visemes": ("avalips.cli.visemes", "viseme maps: list, show, derive", _add_visemes),
    "export-onnx": (
        "avalips.network.onnx_export",
        "export the streaming step to ONNX",
        _add_export_onnx,
    ),
    "serve": ("avalips.runtime.server", "WebSocket server and browser viewer", _add_serve),
}


# commands whose module adds options of its own, built from its code (train: one option per
# TrainConfig field), only when that command runs: importing the module costs numpy, which
# the other commands' start and --help do without. The function returns a list of tokens
# in the spellings the options read.
LATE_OPTIONS = {"train": ("add_options", "normalise_options")}


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (no usage block), exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command; ``command``'s LATE_OPTIONS too (its module imported)."""
    parser = _Parser(prog="avalips", description="Animate any blendshape avatar from speech.")
    parser.add_argument("--version", action="version", version=f"avalips {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text, add) in COMMANDS.items():
        late = name == command and name in LATE_OPTIONS
        p = sub.add_parser(name, help=help_text, description=help_text, allow_abbrev=not late)
        add(p)
        if late:
            getattr(importlib.import_module(module), LATE_OPTIONS[name][0])(p)
    return parser


def _normalised(command: str | None, argv: list[str]) -> list[str]:
    if command not in LATE_OPTIONS:
        return argv
    return getattr(importlib.import_module(COMMANDS[command][0]), LATE_OPTIONS[command][1])(argv)


def _handler(args: argparse.Namespace) -> tuple[str, str]:
    """The module and the function that run a parsed command (imported when it runs)."""
    if args.command == "eval" and args.voices:
        return "avalips.training.voices", "cli_voices"  # voices builds on evaluate
    return COMMANDS[args.command][0], "cli_" + args.command.replace("-", "_")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # the top level's options take no value: the first other word names the command
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(command if command in COMMANDS else None)
        args, extra = parser.parse_known_args(_normalised(command, argv))
    except AvalipsError as exc:  # a late option's value, refused by its own parser
        print(f"avalips {command}: error: {exc}", file=sys.stderr)
        return 1
    if args.command is None:
        parser.print_help()
        return 2
    if extra and args.command != "train":
        parser.error(f"unrecognised arguments: {' '.join(extra)}")
    if args.command == "train":
        args.overrides = extra  # cli_train refuses them with the option names it knows
    module_name, function = _handler(args)
    previous = _exit_on_terminate()
    try:
        handler = getattr(importlib.import_module(module_name), function)
        return int(handler(args) or 0)
    except AvalipsError as exc:
        print(f"avalips {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"avalips {args.command}: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT  # the shell's code for a process ended by Ctrl-C
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _terminate(signum, frame):
    raise SystemExit(128 + signum)


def _exit_on_terminate() -> dict:
    """SIGTERM and SIGHUP exit through Python (SystemExit), so every ``finally`` runs and no
    temporary file is left behind, as for Ctrl-C; the handlers they replace, to restore."""
    previous = {}
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is None:
            continue
        try:
            previous[sig] = signal.signal(sig, _terminate)
        except ValueError:  # not the main thread: leave signals to the caller
            break
    return previous


if __name__ == "__main__":
    raise SystemExit(main())
