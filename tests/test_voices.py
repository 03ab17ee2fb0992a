"""eval --voices (avalips.training.voices): the measures on synthetic inputs with known answers and
on small real inputs (a data/wild clip, a few voices files)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from avalips.core.errors import AvalipsError
from avalips.core.phonemes import load_viseme_map
from avalips.core.timebase import HOP, SAMPLE_RATE
from avalips.training import voices as V


@pytest.fixture(scope="module")
def vmap():
    return load_viseme_map("oculus15")


# ---------------------------------------------------------------- pure measures


def test_hop_rms_is_the_rms_of_each_frames_own_40_ms():
    """A constant a: every frame's 40 ms holds a alone (RMS a), except frame 0, whose first
    half lies before the clip (zeros: RMS a/√2), and the frame past the end, half zeros."""
    x = np.full(10 * HOP, 0.5, np.float32)
    r = V.hop_rms(x, 11)
    assert r[0] == pytest.approx(0.5 / np.sqrt(2))
    np.testing.assert_allclose(r[1:10], 0.5)
    assert r[10] == pytest.approx(0.5 / np.sqrt(2))


def test_quiet_frames_pick_the_lowest_fifth_of_the_valid_frames():
    level = np.arange(20, dtype=float)[::-1]  # frame 19 quietest
    valid = np.ones(20, bool)
    valid[19] = False  # the quietest frame has no face: not a candidate
    q = V.quiet_frames(level, valid)
    # 19 valid frames: round(0.2 * 19) = 4 quietest, but never fewer than 5
    assert q.sum() == V.MIN_QUIET_FRAMES
    assert set(np.flatnonzero(q)) == {14, 15, 16, 17, 18}
    level = np.tile([1.0, 0.0], 30)  # 60 frames, the odd ones silent
    q = V.quiet_frames(level, np.ones(60, bool))
    assert q.sum() == 12 and not q[::2].any()
    with pytest.raises(AvalipsError, match="too few"):
        V.quiet_frames(level[:4], np.ones(4, bool))


def test_reference_makes_the_quiet_frames_mean_the_neutral_face():
    rng = np.random.default_rng(0)
    shapes = rng.normal(size=(30, 68, 2))
    neutral = rng.normal(size=(68, 2))
    quiet = np.zeros(30, bool)
    quiet[[2, 5, 9, 11, 20]] = True
    out = V.reference(shapes, quiet, neutral)
    np.testing.assert_allclose(out[quiet].mean(axis=0), neutral, atol=1e-12)
    # the motion is kept: differences between frames do not change
    np.testing.assert_allclose(out[7] - out[3], shapes[7] - shapes[3], atol=1e-12)


def test_quiet_reference_on_a_synthetic_track():
    """A track that holds its mouth open by 0.3 throughout and opens 1.0 more in loud frames:
    with the quiet (silent-audio) frames as reference, the quiet frames open by exactly 0 and
    the loud ones by exactly 1."""
    T = 50
    loud = (np.arange(T) // 5) % 2 == 1
    audio = np.concatenate([np.full(HOP, 0.3 if v else 1e-4, np.float32) for v in loud])
    shapes = np.zeros((T, 68, 2))
    for upper, lower in V.INNER_LIP_PAIRS:
        shapes[:, upper, 1] = 0.15 + 0.5 * loud
        shapes[:, lower, 1] = -0.15 - 0.5 * loud
    quiet = V.quiet_frames(V.hop_rms(audio, T), np.ones(T, bool))
    assert not (quiet & loud).any()  # the fifth quietest frames are all silent ones
    opening = V.mouth_opening(V.reference(shapes, quiet, np.zeros((68, 2))))
    np.testing.assert_allclose(opening[~loud], 0.0, atol=1e-12)
    np.testing.assert_allclose(opening[loud], 1.0, atol=1e-12)


def test_mouth_opening_by_hand():
    s = np.zeros((68, 2))
    s[61, 1], s[67, 1] = 1.0, -1.0  # 2
    s[62, 1], s[66, 1] = 0.5, 0.0  # 0.5
    s[63, 1], s[65, 1] = 0.0, 0.5  # -0.5 (lips crossed)
    assert V.mouth_opening(s) == pytest.approx(2.0 / 3.0)
    assert V.mouth_opening(np.stack([s, s + 3.0])) == pytest.approx([2 / 3, 2 / 3])


def test_correlation_known_answers():
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    assert V.correlation(a, a) == pytest.approx(1.0)
    assert V.correlation(a, -2 * a + 7) == pytest.approx(-1.0)
    assert V.correlation(a, a * 0 + 3) != V.correlation(a, a * 0 + 3)  # NaN: constant
    b = a.copy()
    b[:100] = rng.normal(size=100)
    valid = np.arange(200) >= 100
    assert V.correlation(a, b, valid) == pytest.approx(1.0)  # only the identical half
    assert V.correlation(a, b) == pytest.approx(np.corrcoef(a, b)[0, 1])


def test_energy_vad_on_silence_tone_silence():
    """0.6 s of faint noise, 1 s of tone, 0.6 s of faint noise: speech is the tone's frames,
    silence the noise frames at least 80 ms (2 frames) from any non-silent one."""
    rng = np.random.default_rng(2)
    n_sil, n_tone = int(0.6 * SAMPLE_RATE), SAMPLE_RATE
    t = np.arange(n_tone) / SAMPLE_RATE
    x = np.concatenate(
        [
            rng.normal(0, 1e-4, n_sil),
            0.3 * np.sin(2 * np.pi * 220 * t),
            rng.normal(0, 1e-4, n_sil),
        ]
    ).astype(np.float32)
    T = len(x) // HOP
    speech, silence = V.energy_vad(x, T)
    # frame t covers t*40 ms ± 20 ms; the tone is 15..40 exactly (samples 15000..40000)
    assert speech[16:40].all() and not speech[:15].any() and not speech[41:].any()
    assert not (speech & silence).any()
    assert silence[1:12].all() and silence[44 : T - 1].all()
    assert not silence[13:43].any()


def test_phone_speech_silence_keeps_80_ms_from_speech():
    phones = np.array([0, 0, 0, 0, 0, 5, 5, 0, 0, 0, 0, 0, 0])
    speech, silence = V.phone_speech_silence(phones)
    assert list(np.flatnonzero(speech)) == [5, 6]
    assert list(np.flatnonzero(silence)) == [0, 1, 2, 9, 10, 11, 12]


def test_agreement_of_a_perfect_prediction_is_100_percent(vmap):
    rng = np.random.default_rng(3)
    C = vmap.n_classes
    cls = rng.integers(0, C, 400)
    alpha = np.eye(C)[cls] * 0.7 + 0.3 / C  # the aligned class largest, every row on the simplex
    a = V.agreement("perfect", [(alpha, alpha, cls)], vmap)
    assert a.agreement == 1.0
    assert a.frames == int((cls != 0).sum())
    np.testing.assert_allclose(a.recall, 1.0)
    # each class is the largest weight on exactly its share of the speech frames
    speech = cls[cls != 0]
    np.testing.assert_allclose(a.largest, np.bincount(speech, minlength=C) / len(speech))
    np.testing.assert_allclose(a.spoken, a.largest[1:])  # and is spoken on that share


def _all_pp(vmap) -> V.Agreement:
    """Six speech frames (two PP, one FF, three TH) between two silent ones, all called PP."""
    cls = np.array([0, 1, 1, 2, 3, 3, 3, 0])
    alpha = np.tile(np.eye(vmap.n_classes)[1], (len(cls), 1))
    return V.agreement("pp", [(alpha, alpha, cls)], vmap)


def test_agreement_when_everything_is_called_pp(vmap):
    a = _all_pp(vmap)
    assert a.agreement == pytest.approx(2 / 6)  # the two PP frames of six speech frames
    assert a.recall[0] == 1.0 and a.recall[1] == 0.0 and a.recall[2] == 0.0
    assert np.isnan(a.recall[3])  # no TH frame
    assert a.confusion[:, 0].sum() == 6 and a.confusion[:, 1:].sum() == 0
    np.testing.assert_allclose(a.spoken[:4], [2 / 6, 1 / 6, 3 / 6, 0.0])


def test_report_agreement_table_has_spoken_recall_largest(vmap):
    """One row per class: spoken share, recall and largest share for each split, in %; the
    floor's recall and largest share last."""
    a = _all_pp(vmap)
    res = V.VoicesResult(
        model="m", s1_table="", s1_test={"model": 1.0, "still": 2.0, "floor": 0.5,
        "loudness": 1.5, "gap_closed": 2 / 3, "utterances": 1}, wild=[], activity=[],
        agreement=[a], clean=1.0, sheet=[], perturbed={},
    )  # fmt: skip
    lines = V.report_markdown(res).splitlines()
    assert "| class | spoken, pp | recall | largest |" in lines
    row = {ln.split(" | ")[0]: ln for ln in lines if ln.startswith("| ")}
    assert row[f"| {vmap.classes[1]}"] == f"| {vmap.classes[1]} | 33.3 % | 100 % | 100.0 % |"
    assert row[f"| {vmap.classes[3]}"] == f"| {vmap.classes[3]} | 50.0 % | 0 % | 0.0 % |"
    assert row[f"| {vmap.classes[0]}"] == f"| {vmap.classes[0]} |  |  | 0.0 % |"
    res.floor_agreement = dataclasses.replace(a, name="floor")
    lines = V.report_markdown(res).splitlines()
    assert "| class | spoken, pp | recall | largest | recall, floor | largest, floor |" in lines
    row = {ln.split(" | ")[0]: ln for ln in lines if ln.startswith("| ")}
    assert row[f"| {vmap.classes[1]}"].endswith("| 100.0 % | 100 % | 100.0 % |")
    assert row[f"| {vmap.classes[0]}"] == f"| {vmap.classes[0]} |  |  | 0.0 % |  | 0.0 % |"
    assert set(V.summary(res)["agreement"]) == {"pp", "floor"}  # the json keeps both


def test_floor_agreement_finds_the_shape_the_truth_takes(vmap):
    """Truth frames that are exactly one viseme's shape: the floor makes it the largest there;
    a frame without landmarks is left out."""
    from avalips.core.face68 import MOUTH

    rng = np.random.default_rng(5)
    C = vmap.n_classes
    P = np.tile(rng.normal(0, 1, (1, 68, 2)), (C, 1, 1))
    P[:, MOUTH] += rng.normal(0, 0.3, P[:, MOUTH].shape)  # each viseme moves the mouth its way
    cls = np.array([0, 1, 1, 4, 10, 10, 10, 0])
    shown = np.array([0, 1, 1, 4, 10, 10, 2, 0])  # the 7th frame takes FF's shape for aa
    valid = np.ones(len(cls), bool)
    valid[5] = False  # no landmarks: left out
    item = SimpleNamespace(truth=P[shown], classes=cls, valid=valid)
    a = V.floor_agreement("floor", [item], P, vmap)
    assert a.frames == 5  # 5 valid speech frames
    assert a.recall[0] == 1.0 and a.recall[3] == 1.0 and a.recall[9] == pytest.approx(1 / 2)
    assert a.largest[1] == pytest.approx(2 / 5) and a.largest[2] == pytest.approx(1 / 5)
    assert a.largest[0] == 0.0


def test_activity_moves_by_the_ratio():
    def act(speech, silence, n_sil=10):
        return V.SpeakerActivity("c", "s", "F", 10, 1, "x", 10, n_sil, speech, silence, 0, 0)

    assert act(0.75, 0.25).moves() is True  # exactly 3x (both exact in binary)
    assert act(0.74, 0.25).moves() is False
    assert act(0.5, 0.0).moves() is True
    assert act(0.5, 0.0, n_sil=0).moves() is None  # no silence: cannot be judged
    assert act(0.5, 0.1).group == "child"


def test_activity_groups_share(vmap):
    rows = [
        V.SpeakerActivity("a", "1", "F", 30, 1, "x", 9, 9, 0.9, 0.1, 0.9, 0.5),
        V.SpeakerActivity("a", "2", "F", 8, 1, "x", 9, 9, 0.9, 0.5, 0.9, 0.5),
        V.SpeakerActivity("b", "3", "M", None, 1, "x", 9, 0, 0.9, np.nan, 0.9, np.nan),
    ]
    g = V.activity_groups(rows)
    assert g[("a", "F")] == (2, 2, 0.5)
    assert g[("all", "child")] == (1, 1, 0.0)
    assert g[("all", "adult")] == (2, 1, 1.0)  # speaker 3 cannot be judged
    assert V.activity_groups(rows, raw=True)[("all", "F")][2] == 0.0


def test_word_and_phone_timings_in_either_order():
    from types import SimpleNamespace

    assert V._intervals(
        [[0.1, 0.4, "see"], ["Two", 0.5, 0.7], {"word": "oh", "start": 1, "end": 2}]
    ) == [
        ("see", 0.1, 0.4),
        ("Two", 0.5, 0.7),
        ("oh", 1.0, 2.0),
    ]
    meta = {
        "words": [[0.2, 0.6, "MAP"]],
        "corpus_words": [{"word": "x", "start": 0, "end": 1}],
        "alignment": {
            "phones": [
                ["sil", 0, 0.2],
                ["M", 0.2, 0.3],
                ["AE", 0.3, 0.5],
                ["P", 0.5, 0.6],
                ["sil", 0.6, 1],
            ]
        },
    }
    assert V._words_of(meta) == [("map", 0.2, 0.6)]
    rec = SimpleNamespace(meta=meta, phones=np.zeros(25, int))
    assert V._phone_segments(rec, 0.2, 0.6) == [("M", 0.25), ("AE", 0.4), ("P", 0.55)]
    rec = SimpleNamespace(meta={}, phones=np.array([0, 0, 3, 3, 3, 7, 0]))  # runs of frames
    segs = V._phone_segments(rec, 0.0, 0.3)  # ids 3 = AH, 7 = B; frames at t * 40 ms
    assert [p for p, _ in segs] == ["AH", "B"]
    np.testing.assert_allclose([m for _, m in segs], [0.12, 0.20])


def test_targets_met_and_not_met():
    clip = dict(name="c", frames=10, valid_frames=10, quiet_frames=5, floor=1.0, loudness=2.0)
    wild = [V.WildClip(model=1.5, still=2.0, corr_model=0.4, corr_loudness=0.2, **clip)] * 4
    wild.append(V.WildClip(model=2.5, still=2.0, corr_model=0.2, corr_loudness=0.2, **clip))
    res = V.VoicesResult(
        model="m", s1_table="", s1_test={"model": 1.84}, wild=wild, activity=[],
        agreement=[], clean=2.0, sheet=[],
        perturbed={"pitch +4 semitones": 2.1, V.PERTURB_EXEMPT: 9.0},
    )  # fmt: skip
    t = {x.name.split(",")[0]: x for x in res.targets()}
    corr = t["data/wild: mouth-opening correlation ≥ 0.35"]
    assert corr.met is True and corr.figure.startswith("0.36")  # (4 * 0.4 + 0.2) / 5
    assert t["data/wild: lip error below the still face on ≥ 4 of the 5 clips"].met is True
    assert t["viseme agreement ≥ 55 % of speech frames"].met is None  # not measured
    # +5 %, and noise at 0 dB (+350 %) is excepted
    assert t["each perturbation costs ≤ 10 % of lip error over clean"].met is True
    assert t["s1 test split lip error ≤ 1.80 + 0.05 % IOD"].met is True
    res.perturbed["noise 10 dB SNR"] = 2.4
    res.s1_test["model"] = 1.86
    t = {x.name.split(",")[0]: x for x in res.targets()}
    cost = t["each perturbation costs ≤ 10 % of lip error over clean"]
    assert cost.met is False and "noise 10 dB SNR: +20 %" in cost.figure
    assert t["s1 test split lip error ≤ 1.80 + 0.05 % IOD"].met is False


def test_perturbation_table_runs_through_augment():
    """Every row of the table is a perturbation augment knows, keeping the clip's length."""
    from avalips.training import augment

    x = (0.1 * np.sin(np.arange(SAMPLE_RATE // 2) * 0.05)).astype(np.float32)
    for label, (kind, amount) in V.PERTURBATIONS.items():
        y = augment.perturb(x, kind, amount, np.random.default_rng(0))
        assert len(y) == len(x) and np.isfinite(y).all(), label
    assert V.PERTURB_EXEMPT in V.PERTURBATIONS


# ---------------------------------------------------------------- real inputs


def test_animator_equals_animate_on_a_real_clip(speech_dir):
    """The weights the report scores are animate's with its defaults (numpy engine, gate)."""
    from avalips.core.audio import features, frame_rms, load_audio
    from avalips.network.checkpoint import load_checkpoint
    from avalips.runtime.inference import animate

    x = load_audio(speech_dir / "jfk.wav")[: 3 * SAMPLE_RATE]
    raw, post = V._Animator(load_checkpoint("default"))(features(x), frame_rms(x))
    anim = animate(x, sample_rate=SAMPLE_RATE, avatar=None)
    assert anim.shapes[0] == "viseme_sil"
    np.testing.assert_allclose(post, anim.weights, atol=2e-6)
    # the gate only moves weight to sil: 1 - alpha_0 never exceeds the network's
    assert (1 - post[:, 0] <= 1 - raw[:, 0] + 1e-6).all()


def test_wild_clip_landmarks_cached_and_scored(shared, tmp_path):
    """data/wild's shortest clip (2.1 s): dlib finds the face in every frame (its README), the
    cache returns the same arrays, the quiet frames are a fifth of the frames, and a loudness
    map that always predicts the neutral face scores exactly as the still face."""
    pytest.importorskip("dlib", reason="landmarks need the [prepare] extra")
    from avalips.avatar import load_avatar
    from avalips.core.audio import load_audio
    from avalips.network.checkpoint import load_checkpoint
    from avalips.training.evaluate import LoudnessBaseline

    clip = shared / "data" / "wild" / "hdtf_radio10.mp4"
    pts, valid = V.wild_landmarks(clip, tmp_path)
    assert valid.all() and pts.shape == (len(valid), 68, 2)
    assert len(list((tmp_path / "wild").glob("*.npz"))) == 1
    pts2, valid2 = V.wild_landmarks(clip, tmp_path)
    np.testing.assert_array_equal(pts, pts2)

    ckpt = load_checkpoint("default")
    P = load_avatar("default").projection(load_viseme_map("oculus15"))
    still = LoudnessBaseline()
    still.coef = np.stack([np.zeros(136), P[0].reshape(-1)])  # rms -> always Pr(B_0)
    res, traces = V.evaluate_wild_clip(clip, V._Animator(ckpt), P, still, tmp_path)
    n_audio = -(-len(load_audio(clip)) // HOP)  # audio frames: ceil(N / 1000)
    assert res.frames == min(len(valid), n_audio) == res.valid_frames
    assert res.quiet_frames == round(0.2 * res.valid_frames)
    assert res.loudness == pytest.approx(res.still)
    assert np.isnan(res.corr_loudness)  # a constant prediction has no correlation
    assert -1 <= res.corr_model <= 1 and res.floor < res.still
    assert traces["quiet"].sum() == res.quiet_frames


def test_voices_readers_match_the_files(shared):
    so = V.so762_speakers(shared / "data" / "voices" / "speechocean762")
    assert len(so) == 250
    assert so["0001"][0] == "M" and so["0006"][0] == "F"  # spk2gender's first lines
    assert so["1027"][1] == 37  # spk2age's first line
    libri = V.librispeech_speakers(shared / "data" / "voices" / "librispeech")
    assert libri["14"] == "F" and libri["17"] == "M"  # SPEAKERS.TXT's first rows


def test_librispeech_activity_on_a_few_files(shared, tmp_path):
    """Two speakers' files: one row each with its sex from SPEAKERS.TXT and every utterance
    counted; activities are weights' means in [0, 1], the gated ones no larger."""
    from avalips.network.checkpoint import load_checkpoint

    src = shared / "data" / "voices" / "librispeech"
    speakers = sorted(p.name for p in (src / "audio").iterdir())[:2]
    for s in speakers:
        (tmp_path / "audio").mkdir(exist_ok=True)
        (tmp_path / "audio" / s).symlink_to(src / "audio" / s)
    (tmp_path / "SPEAKERS.TXT").symlink_to(src / "SPEAKERS.TXT")
    rows = V.librispeech_activity(tmp_path, V._Animator(load_checkpoint("default")))
    table = V.librispeech_speakers(src)
    assert [r.speaker for r in rows] == speakers
    for r in rows:
        assert r.sex == table[r.speaker] and r.group == "adult" and r.labels == "energy VAD"
        assert r.utterances == len(list((src / "audio" / r.speaker).glob("*.ogg")))
        assert 0 <= r.speech <= r.speech_raw + 1e-6 <= 1 + 1e-6
        assert r.speech_frames > 0


def test_cli_voices_needs_a_report_folder(tmp_path, capsys):
    from avalips.cli import main

    assert main(["eval", "default", str(tmp_path), "--voices"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--report" in err[0]
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["eval", "default", str(tmp_path), "--voices", "--report", str(f)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file" in err[0]
    assert not list(tmp_path.glob("voices*"))


def test_contact_sheet_cuts_the_word_and_shows_each_phone(speech_dir, assets_dir, vmap):
    """A record saying "two" from 0.0 to 1.0 s (T 0.3-0.5, UW 0.5-0.8): the cut is animated
    alone and each tile carries the weights of the frame nearest its phone's centre (T at
    0.4 s: frame 10 of the cut; UW at 0.65 s: frame 16), with the viseme the phone needs."""
    pytest.importorskip("moderngl", reason="the sheet needs the [render] extra")
    from types import SimpleNamespace

    from avalips.core.audio import load_audio
    from avalips.network.checkpoint import load_checkpoint
    from avalips.runtime.inference import animate

    wav = speech_dir / "jfk.wav"
    rec = SimpleNamespace(
        id="u1",
        speaker="s",
        phones=np.zeros(50, int),
        meta={
            "words": [[0.0, 1.0, "two"]],
            "alignment": {"phones": [["sil", 0, 0.3], ["T", 0.3, 0.5], ["UW", 0.5, 0.8]]},
            "source": {"audio": str(wav)},
        },
    )
    ckpt = load_checkpoint("default")
    glb = assets_dir / "talkinghead" / "brunette-t.glb"
    tiles, sheet, notes = V.contact_sheet_tiles(
        {"two": (), "church": ()}, ckpt, vmap, glb, None, None, [rec], tile=64
    )
    assert notes == ['"church": in no record\'s word timings']
    assert [(t.phone, t.expected) for t in tiles] == [("T", "DD"), ("UW", "U")]
    cut = load_audio(wav)[: int(1.2 * SAMPLE_RATE)]  # the word plus its 200 ms margin
    w = animate(cut, sample_rate=SAMPLE_RATE, avatar=None).weights
    assert tiles[0].expected_weight == pytest.approx(w[10, vmap.classes.index("DD")], abs=1e-6)
    assert tiles[1].expected_weight == pytest.approx(w[16, vmap.classes.index("U")], abs=1e-6)
    assert tiles[1].top == vmap.classes[int(np.argmax(w[16]))]
    assert sheet.ndim == 3 and sheet.shape[1] == V.SHEET_COLUMNS * 64


def test_missing_inputs_fail_in_one_line_before_any_work(tmp_path, shared):
    with pytest.raises(AvalipsError, match=r"nowhere: no such folder \(--wild"):
        V.evaluate_voices("default", tmp_path, wild=tmp_path / "nowhere")
    with pytest.raises(AvalipsError, match="not a prepared store"):
        V.evaluate_voices("default", tmp_path, so762_store=tmp_path)
    with pytest.raises(AvalipsError, match="no such avatar file"):
        V.evaluate_voices("default", tmp_path, sheet_avatar=tmp_path / "x.glb")
