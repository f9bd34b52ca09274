"""The simulated demonstrator of laif.common.human: pace, start delay, a monotone warp, spatial variation,
tremor, and playback of recorded demonstrations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from laif.common.errors import SettingsError
from laif.common.human import (
    HumanSettings,
    RecordedDemonstration,
    VariedDemonstration,
    demonstrations,
    load_demonstrations,
    varied_repetition,
)
from laif.common.scene import TablePath

PATH = TablePath()
T = np.linspace(-1.0, 14.0, 3001)


def test_the_same_person_is_the_reference_path_exactly() -> None:
    for demo in demonstrations(PATH, HumanSettings(), 3, np.random.default_rng(4)):
        np.testing.assert_array_equal(demo.position(T), PATH.position(T))
        assert demo.duration_s == PATH.duration_s


@settings(max_examples=50, deadline=None)
@given(
    coefficients=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=5).filter(lambda b: sum(map(abs, b)) > 1e-3),
    warp=st.floats(0.0, 0.99),
    pace=st.floats(0.5, 2.0),
    delay=st.floats(-0.5, 1.0),
)
def test_the_warp_never_goes_back_and_keeps_the_ends(
    coefficients: list[float], warp: float, pace: float, delay: float
) -> None:
    b = np.array(coefficients) / np.abs(coefficients).sum()
    demo = VariedDemonstration(PATH, pace=pace, start_delay_s=delay, warp_fraction=warp, warp_coefficients=b)
    progress = demo.progress(T)
    assert np.all(np.diff(progress) >= -1e-15)
    assert demo.progress(np.array([delay]))[0] == pytest.approx(0.0, abs=1e-12)
    assert demo.progress(np.array([demo.duration_s]))[0] == pytest.approx(1.0, abs=1e-12)
    # The pace inside the repetition stays within (1 +- w) c / T of progress per second.
    u = np.linspace(0.0, 1.0, 2001)
    slope = np.diff(demo.progress(delay + u * PATH.duration_s / pace)) / np.diff(u)
    assert slope.min() >= 1.0 - warp - 1e-6 and slope.max() <= 1.0 + warp + 1e-6


def test_a_variable_person_draws_within_the_ranges_and_is_seeded() -> None:
    human = HumanSettings(kind="variable")
    first = demonstrations(PATH, human, 20, np.random.default_rng(7))
    second = demonstrations(PATH, human, 20, np.random.default_rng(7))
    np.testing.assert_array_equal(first[0].position(T), PATH.position(T))  # repetition 1 sets the pace
    for a, b in zip(first[1:], second[1:], strict=True):
        assert isinstance(a, VariedDemonstration) and isinstance(b, VariedDemonstration)
        assert human.pace_min <= a.pace <= human.pace_max
        assert human.start_delay_min_s <= a.start_delay_s <= human.start_delay_max_s
        np.testing.assert_array_equal(a.position(T), b.position(T))
    paces = [d.pace for d in first[1:] if isinstance(d, VariedDemonstration)]
    assert max(paces) - min(paces) > 0.3
    other = demonstrations(PATH, human, 3, np.random.default_rng(8))
    assert not np.array_equal(first[1].position(T), other[1].position(T))


def test_the_spatial_variation_and_the_tremor_have_their_size() -> None:
    """Monte Carlo over 400 draws: the offset of the start point has the configured std on the table
    plane and none vertically; the tremor adds exactly its amplitude at its frequency."""
    human = HumanSettings(kind="variable", tremor_m=0.0, spatial_m=0.003)
    rng = np.random.default_rng(0)
    starts = np.array([varied_repetition(PATH, human, rng).position(np.array([-5.0]))[0] for _ in range(400)])
    offsets = starts - PATH.position(np.array([0.0]))[0]
    assert offsets[:, :2].std(axis=0) == pytest.approx([0.003, 0.003], rel=0.15)
    assert np.abs(offsets[:, 2]).max() == 0.0
    still = varied_repetition(PATH, HumanSettings(kind="variable", tremor_m=0.0), np.random.default_rng(1))
    shaky = varied_repetition(PATH, HumanSettings(kind="variable", tremor_m=0.0005), np.random.default_rng(1))
    tremor = shaky.position(T) - still.position(T)
    assert np.abs(tremor).max() == pytest.approx(0.0005, rel=1e-3)
    spectrum = np.abs(np.fft.rfft(tremor[:, 0]))
    frequency = np.fft.rfftfreq(T.size, T[1] - T[0])[int(np.argmax(spectrum))]
    assert frequency == pytest.approx(human.tremor_frequency_hz, abs=0.1)


def test_the_settings_refuse_inverted_ranges_and_playback_without_a_file() -> None:
    with pytest.raises(ValidationError, match="pace_max"):
        HumanSettings(pace_min=1.2, pace_max=0.8)
    with pytest.raises(ValidationError, match="start_delay_max_s"):
        HumanSettings(start_delay_min_s=0.5, start_delay_max_s=0.0)
    with pytest.raises(ValidationError, match="playback_file"):
        HumanSettings(kind="playback")
    with pytest.raises(ValidationError, match="warp_fraction"):
        HumanSettings(warp_fraction=1.0)


def test_recorded_demonstrations_play_back_from_csv_and_npy(tmp_path: Path) -> None:
    t = np.linspace(0.0, 2.0, 41)
    first = np.column_stack([t, 0.1 + 0.05 * t, 0.2 - 0.01 * t, np.full_like(t, 0.01)])
    second = np.column_stack([t * 1.5, 0.3 - 0.05 * t, 0.1 + 0.02 * t, np.full_like(t, 0.02)])
    csv = tmp_path / "mocap.csv"
    rows = [f"{a},{b},{c},{d},{r}" for r, block in ((1, first), (2, second)) for a, b, c, d in block]
    csv.write_text("t_s,x_m,y_m,z_m,repetition\n" + "\n".join(rows) + "\n", encoding="utf-8")
    npy = tmp_path / "truth.npy"
    np.save(npy, np.vstack([first, second]))  # no repetition column: t going back splits it
    for file in (csv, npy):
        played = load_demonstrations(file)
        assert len(played) == 2
        assert played[1].duration_s == pytest.approx(3.0)
        np.testing.assert_allclose(played[0].position(np.array([1.0]))[0], [0.15, 0.19, 0.01])
        np.testing.assert_allclose(played[1].position(np.array([-1.0, 9.0])), second[[0, -1], 1:])
    runs = demonstrations(PATH, HumanSettings(kind="playback", playback_file=csv), 3, np.random.default_rng(0))
    assert [d.duration_s for d in runs] == pytest.approx([2.0, 3.0, 2.0])
    assert isinstance(runs[2], RecordedDemonstration)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ("t_s,x_m,y_m\n0,1,2\n1,2,3\n", "shape"),
        ("0,0,0,0\n0,1,1,1\n", "times must increase"),
        ("0,0,0,0\n1,nan,0,0\n", "not finite"),
        ("0,0,0,0\n1,a,0,0\n", "could not convert"),
    ],
)
def test_a_bad_recording_is_refused_naming_the_setting(tmp_path: Path, content: str, reason: str) -> None:
    file = tmp_path / "bad.csv"
    file.write_text(content, encoding="utf-8")
    with pytest.raises(SettingsError, match=rf"human\.playback_file = .*bad\.csv.*{reason}"):
        load_demonstrations(file)
    with pytest.raises(SettingsError, match="human.playback_file"):
        load_demonstrations(tmp_path / "missing.npy")
