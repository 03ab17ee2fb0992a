"""The viewer in a real browser: Debian's chromium, headless, driven by Playwright.

``avalips serve`` runs on a free loopback port; tests/browser/viewer_check.mjs loads the
page, plays a speech file through it (the same path as dropping the file), streams the
fake microphone, then loads another .glb. What reached the avatar's morph targets is
checked here against the streamer's own output for that file.

Needs: ``apt-get install chromium`` and ``npm ci`` in tests/browser (tools/setup.sh does
both). Outside CI a missing browser skips with that reason; in CI it fails.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
BROWSER_DIR = ROOT / "tests" / "browser"
CHROMIUM = os.environ.get("AVALIPS_CHROMIUM", "/usr/bin/chromium")
MODEL = "default"
SILENCE_S = 3.0  # a quiet window of 2.5 s: >= 2 rendered frames even at 1 fps (under load)


def _need_browser() -> None:
    missing = []
    if not Path(CHROMIUM).exists():
        missing.append("apt-get install -y chromium")
    if shutil.which("node") is None:
        missing.append("apt-get install -y nodejs npm")
    if not (BROWSER_DIR / "node_modules" / "playwright-core").is_dir():
        missing.append("(cd tests/browser && npm ci)")
    if missing:
        msg = "browser test needs: " + "; ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture()
def serve(request):
    """``avalips serve`` on a free port; yields its URL; SIGTERM must end it cleanly.
    Parametrised indirectly with extra arguments (e.g. ``["--token", "T"]``)."""
    extra = list(getattr(request, "param", []))
    proc = subprocess.Popen(
        [sys.executable, "-m", "avalips", "serve", "--port", "0", "--model", MODEL, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    line = proc.stdout.readline()
    if "viewer http://" not in line:
        proc.kill()
        pytest.fail(f"avalips serve did not start: {line}{proc.stderr.read()}")
    url = line.split("viewer ")[1].split()[0]
    yield url
    proc.send_signal(signal.SIGTERM)
    try:
        assert proc.wait(timeout=15) == 0, proc.stderr.read()
    finally:
        proc.kill()


@pytest.mark.slow
def test_viewer_animates_the_avatar_in_sync(serve, speech_dir, assets_dir, tmp_path):
    _need_browser()
    speech, sr = sf.read(speech_dir / "jfk.wav", dtype="float32")
    audio = np.concatenate([speech, np.zeros(int(SILENCE_S * sr), np.float32)])
    wav = tmp_path / "jfk_then_silence.wav"
    sf.write(wav, audio, sr)
    glb = assets_dir / "talkinghead" / "brunette-t.glb"
    run = subprocess.run(
        ["node", "viewer_check.mjs", serve, str(wav), str(glb), str(tmp_path)],
        cwd=BROWSER_DIR,
        capture_output=True,
        text=True,
        timeout=300,
    )
    result = json.loads((tmp_path / "result.json").read_text())
    assert run.returncode == 0, run.stderr
    assert result["errors"] == [], result["errors"]

    from avalips.runtime.inference import Streamer

    ref = Streamer(sample_rate=sr, model=MODEL, avatar="default")
    want = np.stack([f.weights for f in ref.push(audio) + ref.flush()])
    shapes = ref.shapes
    assert result["initial"]["shapes"] == shapes
    assert result["initial"]["bound"] == shapes  # the default avatar has every viseme target

    f = result["file"]
    assert f["frames"] == len(want) == math.ceil(len(audio) / sr * 25)
    assert f["bars"] == len(shapes)
    heard = np.array([h["heard"] for h in f["history"]])
    mesh = np.array([h["weights"] for h in f["history"]], dtype=float)
    speech_s = len(speech) / sr
    talk = (heard > 0.3) & (heard < speech_s - 0.3)
    quiet = (heard > speech_s + 0.4) & (heard < speech_s + SILENCE_S - 0.1)
    assert talk.sum() >= 10 and quiet.sum() >= 2, f"too few rendered frames: {heard}"
    visemes = mesh[:, 1:]  # all but viseme_sil
    # the mouth moves while he speaks ...
    assert (visemes[talk].max(0) - visemes[talk].min(0)).max() > 0.05
    assert visemes[talk].sum(1).mean() > 0.1
    # ... and is back to neutral in the silence after
    assert visemes[quiet].max() < 0.02, visemes[quiet].max()
    # in sync: the mesh shows the streamer's weights for the moment being heard
    times = np.arange(len(want)) / 25

    def error(lag_frames: int) -> float:
        at = np.clip(heard[talk] + lag_frames / 25, 0, times[-1])
        ref_at = np.stack([np.interp(at, times, want[:, k]) for k in range(len(shapes))], 1)
        return float(np.abs(mesh[talk] - ref_at).mean())

    errors = {lag: error(lag) for lag in range(-6, 7)}
    best = min(errors, key=errors.get)
    assert abs(best) <= 1, errors
    assert errors[0] < 0.05, errors

    assert result["mic"]["mode"] == "mic" and len(result["mic"]["latency"]) > 0
    assert all(math.isfinite(x) and x >= 0 for x in result["mic"]["latency"])
    assert result["glb"]["bound"] == shapes  # a user's own avatar with the Oculus names

    from PIL import Image

    shot = np.asarray(Image.open(tmp_path / "viewer.png").convert("RGB"), dtype=float)
    face = shot[150:450, 200:450]  # the centre of the 3-D view
    background = shot[10, 10]
    assert np.abs(face - background).sum(2).mean() > 60, "no face in the screenshot"


TOKEN = "7f3a9c1e0b5d4e2a8c6b"


@pytest.mark.slow
@pytest.mark.parametrize("serve", [["--token", TOKEN]], indirect=True)
def test_viewer_asks_for_the_token_and_keeps_it_out_of_urls(serve, tmp_path):
    """With --token the page asks for it once, keeps it in a SameSite cookie that the
    handshake and the avatar request carry, and no request has it in its URL (an old
    ?token= link is moved out of the address bar)."""
    _need_browser()
    run = subprocess.run(
        ["node", "token_check.mjs", serve, TOKEN, str(tmp_path)],
        cwd=BROWSER_DIR,
        capture_output=True,
        text=True,
        timeout=300,
    )
    result = json.loads((tmp_path / "token.json").read_text())
    assert run.returncode == 0, run.stderr
    assert result["errors"] == [], result["errors"]
    assert "needs its token" in result["asked"]
    assert "token" not in result["addressAfterOldLink"]
    assert result["ready"]["formHidden"] and result["ready"]["status"].startswith("ready")
    from avalips.runtime.inference import Streamer

    shapes = Streamer(sample_rate=16000, model=MODEL, avatar="default").shapes
    assert result["ready"]["shapes"] == shapes and result["ready"]["bound"] == shapes
    assert result["statuses"]["/avatar.glb"] == 200 and result["statuses"]["/auth"] == 200
    assert not [u for u in result["urls"] if TOKEN in u]
    assert {"name": "avalips_token", "sameSite": "Strict"} in result["cookies"]
