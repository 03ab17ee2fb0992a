"""phonemes: the ARPAbet inventory, normalisation and the shipped viseme maps."""

from __future__ import annotations

import json
import re
import types

import numpy as np
import pytest

from avalips.cli.visemes import cli_visemes
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import (
    PHONES,
    VisemeMap,
    load_viseme_map,
    normalize_phone,
    phone_id,
    viseme_map_names,
)

CMU_39 = (
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V "
    "W Y Z ZH"
).split()


def test_inventory_is_sil_then_the_39_cmudict_phones():
    assert PHONES[0] == "sil" and phone_id("sil") == 0
    assert list(PHONES[1:]) == CMU_39 and len(PHONES) == 40


@pytest.mark.parametrize(
    "label, phone",
    [
        ("AH0", "AH"), ("ah1", "AH"), ("IY2", "IY"), ("ZH", "ZH"), (" t ", "T"), ("ER0", "ER"),
        ("sp", "sil"), ("spn", "sil"), ("SIL", "sil"), ("<sil>", "sil"), ("pau", "sil"),
        ("h#", "sil"), ("", "sil"), ("+NSN+", "sil"), ("[noise]", "sil"),
        ("ax", "AH"), ("axr", "ER"), ("dx", "T"), ("hv", "HH"), ("AH0_B", "AH"), ("q", "sil"),
    ],
)  # fmt: skip
def test_normalize_phone_known_answers(label, phone):
    assert normalize_phone(label) == phone


@pytest.mark.parametrize("label", ["XX", "QQ", "AHH", "<unk>", "2", "sil0x"])
def test_unknown_phones_are_refused(label):
    with pytest.raises(AvalipsError, match="unknown phone"):
        normalize_phone(label)


def test_phone_id():
    assert phone_id("AA1") == 1
    assert phone_id("zh") == 39
    assert [PHONES[phone_id(p)] for p in CMU_39] == CMU_39


def test_shipped_maps():
    names = viseme_map_names()
    assert names[0] == "oculus15"
    assert {"oculus15", "neti13", "jeffers_barley"} <= set(names)


@pytest.mark.parametrize("name", viseme_map_names())
def test_every_map_assigns_every_phone_and_silence_is_class_0(name):
    m = load_viseme_map(name)
    assert m.name == name
    assert set(m.phone_to_class) == set(PHONES)
    assert m.phone_to_class["sil"] == 0 and m.classes[0] == "sil"
    assert all(0 <= k < m.n_classes for k in m.phone_to_class.values())
    # only silence is class 0, every class is some phone's, and the map cites its source
    assert [p for p, k in m.phone_to_class.items() if k == 0] == ["sil"]
    assert set(m.phone_to_class.values()) == set(range(m.n_classes))
    assert re.search(r"\b(19|20)\d\d\b|https://", m.source)  # a dated work or the reference
    assert set(m.reasons) == set(PHONES)  # a reason beside every assignment


def test_oculus15_is_the_oculus_set():
    m = load_viseme_map()
    assert m.name == "oculus15"
    assert m.classes == tuple("sil PP FF TH DD kk CH SS nn RR aa E I O U".split())
    # assignments the OVRLipSync reference states
    expect = {
        "P": "PP", "B": "PP", "M": "PP", "F": "FF", "V": "FF", "TH": "TH", "DH": "TH",
        "T": "DD", "D": "DD", "K": "kk", "G": "kk", "CH": "CH", "JH": "CH", "SH": "CH",
        "S": "SS", "Z": "SS", "N": "nn", "L": "nn", "R": "RR", "AA": "aa", "EH": "E",
        "IH": "I", "AO": "O", "UW": "U", "UH": "U",
    }  # fmt: skip
    for p, v in expect.items():
        assert m.classes[m.class_of(p)] == v, p


def test_published_maps_follow_their_tables():
    neti = load_viseme_map("neti13")
    assert neti.n_classes == 13
    group = lambda m, *ps: {m.class_of(p) for p in ps}  # noqa: E731
    assert len(group(neti, "P", "B", "M")) == 1 and len(group(neti, "NG", "G", "K", "W")) == 1
    assert group(neti, "S") != group(neti, "SH")
    jb = load_viseme_map("jeffers_barley")
    assert jb.n_classes == 12  # 11 visemes + silence
    assert len(group(jb, "ER", "OW", "R", "W", "UH", "UW")) == 1
    assert group(jb, "AW") == {jb.classes.index("D")} and jb.classes[jb.class_of("oy")] == "G"


def test_phone_ids_to_classes():
    m = load_viseme_map("oculus15")
    ids = np.array([phone_id(p) for p in ["sil", "B", "AA1", "sp", "W"]], np.int16)
    assert m.phone_ids_to_classes(ids).tolist() == [0, 1, 10, 0, 14]
    with pytest.raises(AvalipsError):
        m.phone_ids_to_classes(np.array([40]))


def test_dict_round_trip_and_loading_by_path(tmp_path):
    m = load_viseme_map("jeffers_barley")
    d = m.to_dict()
    assert VisemeMap.from_dict(json.loads(json.dumps(d))) == m
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(d))
    assert load_viseme_map(path) == m
    assert load_viseme_map(str(path)) == m
    assert load_viseme_map(m) is m


def _edit(d: dict, **changes) -> dict:
    d = json.loads(json.dumps(d))
    d.update(changes)
    return d


def test_bad_maps_are_refused_with_the_file_and_fault(tmp_path):
    good = load_viseme_map("oculus15").to_dict()
    without_b = [e for e in good["phones"] if e["phone"] != "B"]
    sil_last = [dict(e, viseme="U") if e["phone"] == "sil" else e for e in good["phones"]]
    unknown_class = [dict(e, viseme="XX") if e["phone"] == "B" else e for e in good["phones"]]
    cases = {
        "missing_phone.json": (_edit(good, phones=without_b), "phones without a class: B"),
        "sil_not_0.json": (_edit(good, phones=sil_last), "silence must be class 0"),
        "bad_class.json": (_edit(good, phones=unknown_class), "not in 'classes'"),
        "twice.json": (_edit(good, phones=good["phones"] + good["phones"][1:2]), "twice"),
        "bad_phone.json": (_edit(good, phones=good["phones"] + [{"phone": "QQ", "viseme": "PP"}]),
                           "unknown phone"),
        "dup.json": (_edit(good, classes=good["classes"] + ["PP"]), "duplicate"),
        "format.json": (_edit(good, format="avalips.model"), "format"),
    }  # fmt: skip
    for fname, (d, problem) in cases.items():
        path = tmp_path / fname
        path.write_text(json.dumps(d))
        with pytest.raises(AvalipsError) as err:
            load_viseme_map(path)
        assert str(path) in str(err.value) and problem in str(err.value), fname
    broken = tmp_path / "broken.json"
    broken.write_text('{"name": "x", ')
    with pytest.raises(AvalipsError, match="not valid JSON"):
        load_viseme_map(broken)
    with pytest.raises(AvalipsError, match="no such map.*oculus15"):
        load_viseme_map("oculus16")
    with pytest.raises(AvalipsError, match="no such viseme map file"):
        load_viseme_map(tmp_path / "absent.json")


def test_cli_list_and_show(capsys):
    assert cli_visemes(types.SimpleNamespace(visemes_command="list")) == 0
    out = capsys.readouterr().out
    assert "oculus15" in out and "neti13" in out and "(default)" in out
    assert cli_visemes(types.SimpleNamespace(visemes_command="show", name="oculus15")) == 0
    out = capsys.readouterr().out
    assert "15 classes" in out and "bilabial stop" in out
