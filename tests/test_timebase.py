"""timebase: the numbers of DESIGN step 1 and the conversions between them."""

from __future__ import annotations

import pytest

from avalips.core import timebase as tb


def test_the_design_numbers():
    assert tb.SAMPLE_RATE == 25_000 and tb.FPS == 25
    assert (tb.HOP, tb.HOP_MS) == (1000, 40)
    assert (tb.WINDOW, tb.WINDOW_MS) == (6250, 250)
    assert (tb.LOOKAHEAD, tb.LOOKAHEAD_MS) == (3250, 130)
    assert tb.HISTORY == 3000 and tb.HISTORY + tb.LOOKAHEAD == tb.WINDOW
    assert tb.GRID_UNITS_PER_SECOND == 25_000


def test_exact_div():
    assert tb.exact_div(25_000, 25) == 1000
    with pytest.raises(ValueError, match="not divisible"):
        tb.exact_div(25_000, 24)
    with pytest.raises(ValueError):
        tb.exact_div(44_100, 25 * 1000)


@pytest.mark.parametrize(
    "n, frames",
    [(0, 0), (1, 1), (999, 1), (1000, 1), (1001, 2), (74_449, 75), (75_000, 75), (275_000, 275)],
)
def test_n_frames_is_ceil_of_samples_over_hop(n, frames):
    assert tb.n_frames(n) == frames


def test_n_frames_refuses_negative():
    with pytest.raises(ValueError):
        tb.n_frames(-1)


def test_frame_window():
    assert tb.frame_window(0) == (-3000, 3250)
    assert tb.frame_window(1) == (-2000, 4250)
    assert tb.frame_window(75) == (72_000, 78_250)
    start, end = tb.frame_window(10)
    assert end - start == tb.WINDOW
    assert tb.frames_needed_samples(10) == end == 13_250


def test_time_conversions():
    assert tb.frame_time(0) == 0.0
    assert tb.frame_time(25) == 1.0
    assert tb.frame_time(3) == pytest.approx(0.12)
    assert tb.seconds_to_samples(1.0) == 25_000
    assert tb.seconds_to_samples(0.04) == tb.HOP
    assert tb.samples_to_seconds(3250) == pytest.approx(0.13)
    assert tb.frames_to_samples(3) == 3000
    # the frame at or before a time, robust to 0.12 * 25 = 2.9999999999999996
    assert tb.seconds_to_frame(0.12) == 3
    assert tb.seconds_to_frame(0.119) == 2
    assert tb.seconds_to_frame(2.98) == 74
    for t in range(2000):
        assert tb.seconds_to_frame(tb.frame_time(t)) == t


def test_grid_units():
    # GRID .align: "0 23750 sil" is 0.95 s of silence, i.e. frames 0..23 at 25 fps
    assert tb.grid_units_to_seconds(23_750) == pytest.approx(0.95)
    assert tb.seconds_to_frame(tb.grid_units_to_seconds(23_750)) == 23
    assert tb.grid_units_to_seconds(25_000) == 1.0
