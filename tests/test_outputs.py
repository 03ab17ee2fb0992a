"""Outputs never lose data (issue 16): no export writes over an input or anything the user did
not name, only regular files are written (symlinks through), a folder that cannot be written
is refused before any compute, and no temporary file outlives a run, a killed one's included.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from avalips.cli import main
from avalips.core import errors
from avalips.core.errors import AvalipsError
from avalips.runtime import chain, inference

FAST = ["--model", "tiny-random", "--no-progress"]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def talk(tmp_path, speech_dir) -> Path:
    """The issue's user: ``cp jfk.wav talk.wav``."""
    path = tmp_path / "talk.wav"
    shutil.copy(speech_dir / "jfk.wav", path)
    return path


def test_glb_export_leaves_the_input_byte_identical(talk, capsys):
    before = _sha(talk)
    assert main(["animate", str(talk), "-o", str(talk.with_suffix(".glb")), *FAST]) == 0
    assert _sha(talk) == before  # the old export replaced it with a 25 kHz mono resample
    wav, rate = sf.read(talk.parent / "talk.glb.wav")
    assert rate == 25000 and wav.ndim == 1 and len(wav) / rate == pytest.approx(11.0, abs=0.01)
    assert sorted(p.name for p in talk.parent.iterdir()) == ["talk.glb", "talk.glb.wav", "talk.wav"]


def test_no_output_may_be_an_input(talk, tmp_path, monkeypatch, capsys):
    def no_compute(*a, **k):
        raise AssertionError("computed before the outputs were checked")

    monkeypatch.setattr(inference, "animate", no_compute)
    before = _sha(talk)
    link = tmp_path / "other-name.wav"
    link.symlink_to(talk)
    os.link(talk, tmp_path / "hard.wav")
    cases = [
        ["-o", str(tmp_path / "x.glb"), "--audio-out", str(talk)],  # the audio named as input
        ["-o", str(tmp_path / "x.glb"), "--audio-out", str(link)],  # ... through a link
        ["-o", str(tmp_path / "x.glb"), "--audio-out", str(tmp_path / "hard.wav")],  # hard link
        ["-o", str(talk), "--format", "json"],  # the output is the input
    ]
    for extra in cases:
        assert main(["animate", str(talk), *extra, *FAST]) == 1
        assert "never replaces an input" in capsys.readouterr().err
    avatar = tmp_path / "my.glb"
    shutil.copy(chain._load_avatar("default").source, avatar)
    assert main(["animate", str(talk), "--avatar", str(avatar), "-o", str(avatar), *FAST]) == 1
    assert "never replaces an input" in capsys.readouterr().err
    assert _sha(talk) == before
    # a .glb whose beside-audio would be the input: talk.wav -o talk.glb was the old name
    (tmp_path / "t.glb.wav").write_bytes(talk.read_bytes())
    assert main(["animate", str(tmp_path / "t.glb.wav"), "-o", str(tmp_path / "t.glb"), *FAST]) == 1
    assert "never replaces an input" in capsys.readouterr().err


def test_audio_out_with_a_format_that_writes_no_audio_is_refused_first(
    talk, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(inference, "animate", lambda *a, **k: pytest.fail("computed first"))
    out, wav = tmp_path / "x.json", tmp_path / "y.wav"
    assert main(["animate", str(talk), "-o", str(out), "--audio-out", str(wav), *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"avalips animate: error: --audio-out {wav}: only a glb export writes audio"]
    assert not out.exists() and not wav.exists()


def test_the_api_refuses_an_input_as_output_too(talk, tmp_path):
    anim = inference.animate(talk, model="tiny-random")
    with pytest.raises(AvalipsError, match="never replaces an input"):
        anim.save(tmp_path / "x.glb", audio_out=talk)
    with pytest.raises(AvalipsError, match="never replaces an input"):
        anim.save(talk, format="json")
    anim.save(tmp_path / "y.glb", audio_out=tmp_path / "voice.wav")
    assert sf.info(tmp_path / "voice.wav").samplerate == 25000


def test_devices_and_fifos_are_refused_and_left_as_they_are(tmp_path, capsys):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    targets = [fifo]
    try:  # a character device like /dev/null, made here so no real device is at stake
        os.mknod(tmp_path / "null", stat.S_IFCHR | 0o666, os.makedev(1, 3))
        targets.append(tmp_path / "null")
    except (PermissionError, OSError):
        pass  # no CAP_MKNOD here: the FIFO stands for every special file
    for target in targets:
        kind = stat.S_IFMT(os.lstat(target).st_mode)
        code = main(["animate", "-o", str(target), "--format", "json", *FAST])
        assert code == 1
        assert "not a regular file" in capsys.readouterr().err
        assert stat.S_IFMT(os.lstat(target).st_mode) == kind  # not replaced by a file
        with pytest.raises(AvalipsError, match="not a regular file"):
            errors.write_atomic(target, b"{}")
        assert stat.S_IFMT(os.lstat(target).st_mode) == kind


def test_a_symlinked_output_is_written_through(tmp_path, capsys):
    (tmp_path / "real").mkdir()
    real = tmp_path / "real" / "anim.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    assert main(["animate", "-o", str(link), *FAST]) == 0
    assert link.is_symlink() and os.readlink(link) == str(real)  # the link stays
    assert real.read_text().startswith('{"format":"avalips.animation"')
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "nowhere" / "x.json")
    assert main(["animate", "-o", str(dangling), *FAST]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_an_unwritable_folder_is_reported_before_any_compute(tmp_path, monkeypatch, capsys):
    def no_compute(*a, **k):
        raise AssertionError("computed before the output folder was checked")

    monkeypatch.setattr(inference, "animate", no_compute)
    # /proc takes no new file even from root, so this holds whoever runs the suite
    for out in ("/proc/avalips-test.json", "/proc/avalips-test.glb"):
        assert main(["animate", "-o", out, *FAST]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "cannot write" in err and out in err
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert main(["animate", "-o", str(ro / "a.json"), *FAST]) == 1
        assert "cannot write" in capsys.readouterr().err


def test_a_killed_runs_temporary_files_are_removed_by_the_next(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no longer runs
    out = tmp_path / "a.json"
    stale = tmp_path / f".a.json.avalips-{dead.pid}-x1.tmp"
    stale.write_bytes(b"\0" * 1000)
    live = tmp_path / f".a.json.avalips-{os.getpid()}-x2.tmp"  # a running process's own
    live.write_bytes(b"")
    other = tmp_path / f".b.json.avalips-{dead.pid}-x3.tmp"  # another output's: not ours now
    other.write_bytes(b"")
    assert main(["animate", "-o", str(out), *FAST]) == 0
    assert not stale.exists() and live.exists() and other.exists()


_SLOW_EXPORT = """
import sys, time
from pathlib import Path
from avalips.core import audio
from avalips.runtime import inference
from avalips.cli import main

real, real_animate = audio.iter_audio, inference.animate
def slow(*a, **k):  # the beside-audio is being written when the signal comes
    for chunk in real(*a, **k):
        yield chunk
        Path(sys.argv[1]).touch()
        time.sleep(60)
def animate(*a, **k):  # computed as ever; then the export's decoding crawls
    anim = real_animate(*a, **k)
    audio.iter_audio = slow
    return anim
inference.animate = animate
main(sys.argv[2:])
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_signal_during_a_glb_export_leaves_nothing_or_what_the_next_run_removes(
    tmp_path, talk, sig
):
    out = tmp_path / "out"
    out.mkdir()
    started = tmp_path / "started"
    before = _sha(talk)
    run = subprocess.Popen(
        [sys.executable, "-c", _SLOW_EXPORT, str(started), "animate", str(talk), "-o",
         str(out / "talk.glb"), *FAST],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    for _ in range(600):
        if started.exists() or run.poll() is not None:
            break
        time.sleep(0.1)
    assert started.exists(), run.stderr.read() if run.poll() is not None else "not started"
    run.send_signal(sig)
    code = run.wait(30)
    err = run.stderr.read()
    assert _sha(talk) == before
    left = sorted(p.name for p in out.iterdir())
    if sig == signal.SIGTERM:
        assert code == 128 + signal.SIGTERM and "Traceback" not in err
        assert left == []  # the temporary audio went with the process
    else:
        assert len(left) == 1 and left[0].startswith(".talk.glb.wav.avalips-")
        assert main(["animate", str(talk), "-o", str(out / "talk.glb"), *FAST]) == 0
        assert sorted(p.name for p in out.iterdir()) == ["talk.glb", "talk.glb.wav"]


@pytest.mark.parametrize(
    "name, value",
    [("chunk_seconds", float("nan")), ("chunk_seconds", float("inf")), ("chunk_seconds", 0),
     ("chunk_seconds", -4.0), ("chunk_seconds", "4"), ("chunk_seconds", 1e400),
     ("smoothing_ms", float("nan")), ("smoothing_ms", "abc"), ("smoothing_ms", [1]),
     ("silence_gate_db", float("nan"))],
)  # fmt: skip
def test_bad_numeric_parameters_name_the_parameter(name, value):
    x = np.zeros(25000, np.float32)
    with pytest.raises(AvalipsError, match=rf"^{name} .*must be a finite number"):
        inference.animate(x, model="tiny-random", avatar=None, **{name: value})
    if name != "chunk_seconds":
        with pytest.raises(AvalipsError, match=rf"^{name} "):
            inference.Streamer(model="tiny-random", avatar=None, **{name: value})
