"""errors.require: a missing extra is one line naming it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from avalips.core.errors import MissingExtraError, require


def test_require_names_the_extra_of_a_missing_package():
    with pytest.raises(MissingExtraError, match=r"pip install 'avalips-lipsync\[video\]'"):
        require("avalips_no_such_package", "video")


def test_a_folder_of_the_same_name_is_not_the_package(tmp_path, monkeypatch):
    (tmp_path / "avalips_fake_pkg").mkdir()  # a namespace package, as a stray folder makes
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(MissingExtraError, match="found only as the folder"):
        require("avalips_fake_pkg", "video")
    assert "avalips_fake_pkg" not in sys.modules


def test_an_installed_package_is_returned():
    assert require("numpy", "train").__name__ == "numpy"


def test_write_atomic_leaves_only_the_output_and_says_which(tmp_path):
    import os

    from avalips.core.errors import AvalipsError, output_mode, temp_beside, write_atomic

    out = tmp_path / "a.json"
    write_atomic(out, b"{}")
    assert out.read_bytes() == b"{}" and [p.name for p in tmp_path.iterdir()] == ["a.json"]
    assert out.stat().st_mode & 0o777 == output_mode()  # an ordinary file, not mkstemp's 0600
    tmp = temp_beside(out)  # ours by name, whose by pid
    assert Path(tmp).name.startswith(f".a.json.avalips-{os.getpid()}-") and tmp.endswith(".tmp")
    Path(tmp).unlink()
    with pytest.raises(AvalipsError, match=r"missing/a\.json: cannot write"):
        write_atomic(tmp_path / "missing" / "a.json", b"{}")


def test_atomic_output_keeps_the_old_file_until_the_writer_succeeds(tmp_path):
    from avalips.core.errors import AvalipsError, atomic_output

    out = tmp_path / "v.mp4"
    out.write_bytes(b"old")
    with atomic_output(out) as tmp:  # a writer that takes a file name (PyAV, PIL)
        Path(tmp).write_bytes(b"new")
        assert out.read_bytes() == b"old"  # nothing seen before the rename
    assert out.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["v.mp4"]
    for fault, error, says in [
        (OSError(28, "No space left on device"), AvalipsError, r"v\.mp4: cannot write \(No space"),
        (AvalipsError("no frames"), AvalipsError, "no frames"),  # the caller's own error
        (KeyboardInterrupt(), KeyboardInterrupt, None),  # no message to match
    ]:
        with pytest.raises(error, match=says), atomic_output(out) as tmp:
            Path(tmp).write_bytes(b"part")
            raise fault
        assert out.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["v.mp4"]


def test_only_temporaries_of_gone_processes_are_removed(tmp_path):
    import os
    import subprocess

    from avalips.core.errors import remove_stale_temps

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    out = tmp_path / "x.glb"
    names = {
        f".x.glb.avalips-{gone.pid}-a.tmp": False,  # a killed run's: removed
        f".x.glb.avalips-{os.getpid()}-b.tmp": True,  # this process's: kept
        ".x.glb.avalips-1-c.tmp": True,  # init's, alive
        f".x.glb.{gone.pid}.tmp": True,  # not our naming
        f".y.glb.avalips-{gone.pid}-d.tmp": True,  # another output's
        "x.glb": True,
    }
    for name in names:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / f".x.glb.avalips-{gone.pid}-dir.tmp").mkdir()  # not a file: left alone
    removed = remove_stale_temps(out)
    assert [p.name for p in removed] == [f".x.glb.avalips-{gone.pid}-a.tmp"]
    for name, kept in names.items():
        assert (tmp_path / name).exists() == kept, name
