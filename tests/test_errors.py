"""errors.require: a missing extra is one line naming it."""

from __future__ import annotations

import sys

import pytest

from avalips.errors import MissingExtraError, require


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
