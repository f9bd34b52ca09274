"""The simulated camera's human (services/perception/sources/sim): the person of laif.common.human, repetition by
repetition, on the fusion's repetition events or in a loop, without Zenoh."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from laif.common.errors import SettingsError
from laif.common.geometry import look_at_rotation
from laif.common.human import HumanSettings, demonstrations
from laif.common.messages import CameraNoise, RepetitionEvent
from laif.common.reference import DEFAULT_STARTS, PIVOT_M
from laif.common.scene import SIMULATED_NOISE, TablePath, view_fingertip
from laif.services.perception.sources import SimSourceConfig, SourceContext
from laif.services.perception.sources.sim.source import HumanTiming, SimSource, human_rng, rest_position

S = 1_000_000_000
PATH = TablePath(duration_s=2.0)
VARIABLE = HumanSettings(kind="variable")


class Clock:
    """A settable wall clock for the repetition events (ns)."""

    def __init__(self, now_ns: int = 0) -> None:
        self.now_ns = now_ns

    def __call__(self) -> int:
        return self.now_ns


def started(repetition: int) -> RepetitionEvent:
    return RepetitionEvent(stamp_ns=1, skill="s", repetition=repetition, event="started")


def stopped(repetition: int) -> RepetitionEvent:
    return RepetitionEvent(stamp_ns=1, skill="s", repetition=repetition, event="stopped")


def track(timing: HumanTiming, start_ns: int, t_s: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(repetitions, times since the motion started, positions) at ``t_s`` after ``start_ns``."""
    rows = [timing.at(start_ns + int(round(t * S))) for t in t_s]
    return [r.repetition for r in rows], np.array([r.t_s for r in rows]), np.array([r.position for r in rows])


def after_event(config: SimSourceConfig, repetition: int, t_s: np.ndarray, *, before: int = 0) -> np.ndarray:
    """Fingertip positions at ``t_s`` after the start event of ``repetition`` (``before`` other repetitions first)."""
    clock = Clock(5 * S)
    timing = HumanTiming(config, config.path, started_ns=0, clock=clock)
    for earlier in range(1, before + 1):
        timing.on_event(started(earlier))
        timing.at(clock.now_ns + S)
        timing.on_event(stopped(earlier))
        clock.now_ns += 17 * S + 123_456
    timing.on_event(started(repetition))
    reps, _, positions = track(timing, clock.now_ns, t_s)
    assert set(reps) == {repetition}
    return positions


def test_the_variable_human_is_the_common_demonstrator_of_that_repetition() -> None:
    config = SimSourceConfig(path=PATH, seed=11, human=VARIABLE)
    person = demonstrations(PATH, VARIABLE, 3, np.random.default_rng([11, 1]))[1]
    t = np.round(np.linspace(0.0, person.duration_s + 1.0, 121) * S) * 1e-9  # whole nanoseconds, as the clock
    expected = person.position(t)
    np.testing.assert_allclose(after_event(config, 2, t), expected, rtol=0, atol=1e-12)
    # The same person-repetition whatever came before it and whenever the events arrived.
    np.testing.assert_allclose(after_event(config, 2, t, before=5), expected, rtol=0, atol=1e-12)
    # It is a varied person: not the reference path.
    assert np.abs(expected - PATH.position(t)).max() > 0.003
    # Another seed, another person.
    other = after_event(config.model_copy(update={"seed": 12}), 2, t)
    assert np.abs(other - expected).max() > 0.003


def test_later_repetitions_are_drawn_lazily_and_keep_the_earlier_ones() -> None:
    timing = HumanTiming(SimSourceConfig(path=PATH, seed=3, human=VARIABLE), PATH, started_ns=0)
    t = np.linspace(-1.0, 5.0, 61)
    second = timing.demonstrator(2).position(t)
    late = timing.demonstrator(100)  # beyond the demonstrations drawn at the start
    np.testing.assert_array_equal(timing.demonstrator(2).position(t), second)
    drawn = demonstrations(PATH, VARIABLE, 100, human_rng(3))
    np.testing.assert_array_equal(late.position(t), drawn[99].position(t))
    np.testing.assert_array_equal(drawn[1].position(t), second)


def test_the_same_human_is_the_path_exactly() -> None:
    """kind = "same" (the default): the reference path every repetition, as before the variable human."""
    config = SimSourceConfig(path=PATH, trigger="loop", rest_s=1.0)
    assert config.human.kind == "same"
    timing = HumanTiming(config, PATH, started_ns=0)
    length_s = PATH.duration_s + config.rest_s
    t = np.linspace(0.001, length_s - 0.001, 61)  # a stamp on the boundary still belongs to the earlier one
    for repetition in (1, 2, 3):
        reps, since, positions = track(timing, int(round((repetition - 1) * length_s * S)), t)
        assert set(reps) == {repetition}
        np.testing.assert_allclose(since, t, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(positions, PATH.position(since))  # bit for bit, at the clock's own times
    rest = HumanTiming(SimSourceConfig(path=PATH), PATH, started_ns=0)
    np.testing.assert_array_equal(rest.at(7 * S)[2], PATH.position(np.array([0.0]))[0])


def test_loop_timing_follows_each_repetitions_pace_and_start_delay() -> None:
    # Repetition 1 at the reference pace, then twice as fast after 0.5 s (no warp, offset or tremor).
    human = HumanSettings(
        kind="variable",
        pace_min=2.0,
        pace_max=2.0,
        start_delay_min_s=0.5,
        start_delay_max_s=0.5,
        warp_fraction=0.0,
        spatial_m=0.0,
        tremor_m=0.0,
    )
    timing = HumanTiming(SimSourceConfig(path=PATH, trigger="loop", human=human, rest_s=1.0), PATH, started_ns=0)
    rep, t, p, _ = timing.at(1 * S)  # repetition 1: halfway
    assert rep == 1 and t == pytest.approx(1.0) and p == pytest.approx(PATH.position(np.array([1.0]))[0])
    # Repetition 1 lasts 2 s + 1 s of rest; repetition 2 waits 0.5 s, then runs twice as fast.
    rep, t, p, _ = timing.at(int(3.25 * S))
    assert rep == 2 and t == 0.0 and p == pytest.approx(PATH.position(np.array([0.0]))[0])
    rep, t, p, _ = timing.at(int(4.0 * S))
    assert rep == 2 and t == pytest.approx(0.5) and p == pytest.approx(PATH.position(np.array([1.0]))[0])
    # Repetition 2 lasts 0.5 + 1 + 1 s: repetition 3 starts at 5.5 s.
    assert timing.at(int(5.6 * S))[0] == 3


def test_an_early_start_is_already_moving_at_the_start_signal() -> None:
    human = HumanSettings(
        kind="variable",
        pace_min=1.0,
        pace_max=1.0,
        start_delay_min_s=-0.5,
        start_delay_max_s=-0.5,
        warp_fraction=0.0,
        spatial_m=0.0,
        tremor_m=0.0,
    )
    config = SimSourceConfig(path=PATH, human=human, rest_s=1.0)
    person = HumanTiming(config, PATH, started_ns=0).demonstrator(2)
    # On a repetition event: moving from the event on, 0.5 s into the motion.
    clock = Clock(10 * S)
    timing = HumanTiming(config, PATH, started_ns=0, clock=clock)
    assert timing.at(clock.now_ns)[:2] == (0, 0.0)  # waiting for the fusion's start
    resting = timing.at(clock.now_ns)[2]
    assert resting == pytest.approx(rest_position(person)) and resting == pytest.approx(PATH.position(np.zeros(1))[0])
    timing.on_event(started(2))
    rep, t, p, _ = timing.at(clock.now_ns)
    assert rep == 2 and t == pytest.approx(0.5) and p == pytest.approx(PATH.position(np.array([0.5]))[0])
    assert np.linalg.norm(p - resting) > 0.01
    # In a loop: repetition 2 starts moving 0.5 s before its signal, during repetition 1's rest.
    loop = HumanTiming(config.model_copy(update={"trigger": "loop"}), PATH, started_ns=0)
    signal_s = PATH.duration_s + config.rest_s
    assert loop.at(int((signal_s - 0.6) * S))[0] == 1
    rep, t, p, _ = loop.at(int((signal_s - 0.25) * S))
    assert rep == 2 and t == pytest.approx(0.25) and p == pytest.approx(PATH.position(np.array([0.25]))[0])
    rep, t, p, _ = loop.at(int(signal_s * S))
    assert rep == 2 and t == pytest.approx(0.5) and p == pytest.approx(PATH.position(np.array([0.5]))[0])
    # Never before the previous motion has ended: with no rest, the next one goes on from its signal on.
    tight = HumanTiming(config.model_copy(update={"trigger": "loop", "rest_s": 0.0}), PATH, started_ns=0)
    assert tight.at(int((PATH.duration_s - 0.1) * S))[:2] == (1, pytest.approx(PATH.duration_s - 0.1))
    assert tight.at(int((PATH.duration_s + 0.01) * S))[:2] == (2, pytest.approx(0.51))


def test_playback_repeats_the_recorded_repetitions(tmp_path: Path) -> None:
    file = tmp_path / "demo.csv"
    rows = ["t_s,x_m,y_m,z_m,repetition"]
    rows += [f"{t},{0.4 + 0.1 * t},{0.1 * r},0.01,{r}" for r in (1, 2) for t in (0.0, 0.5, 1.0)]
    file.write_text("\n".join(rows) + "\n", encoding="utf-8")
    config = SimSourceConfig(path=PATH, human=HumanSettings(kind="playback", playback_file=file))
    for repetition, y in ((1, 0.1), (2, 0.2), (3, 0.1)):
        positions = after_event(config, repetition, np.array([0.0, 0.25, 2.0]))
        np.testing.assert_allclose(positions, [[0.4, y, 0.01], [0.425, y, 0.01], [0.5, y, 0.01]], atol=1e-12)
    missing = config.model_copy(update={"human": HumanSettings(kind="playback", playback_file=tmp_path / "no.csv")})
    with pytest.raises(SettingsError, match="playback_file"):
        SimSource(missing).connect(SourceContext())


def test_the_settings_take_a_human_section_and_drop_the_old_timing_lists() -> None:
    config = SimSourceConfig.model_validate({"type": "sim", "seed": 4, "human": {"kind": "variable", "pace_min": 0.8}})
    assert config.human == HumanSettings(kind="variable", pace_min=0.8)
    for old in ({"start_delays_s": [0.0]}, {"speeds": [1.0]}, {"seed": -1}, {"human": {"kind": "playback"}}):
        with pytest.raises(ValidationError):
            SimSourceConfig.model_validate(old)


def test_frames_show_the_human_and_the_camera_noise_stream_is_unchanged() -> None:
    """The frames see the common demonstrator (zero noise: exactly), the ground truth is that fingertip, and the
    camera noise draws from default_rng(seed) as before the human had its own stream."""
    position = DEFAULT_STARTS[0].pose(np.array(PIVOT_M))[0]
    human = VARIABLE.model_copy(update={"first_repetition_same": False})
    exact = SimSourceConfig(
        path=PATH,
        seed=2,
        human=human,
        trigger="loop",
        rate_hz=500.0,
        noise=CameraNoise(sigma_u_px=0.0, sigma_v_px=0.0, sigma_depth_m=0.0),
        depth_hole_probability=0.0,
        static_camera={"position_m": tuple(position), "look_at_m": PIVOT_M},
    )
    source = SimSource(exact)
    source.connect(SourceContext())
    published: list = []
    source._ground_truth = type("Sink", (), {"put": staticmethod(published.append)})()  # no bus: catch the truth
    person = demonstrations(PATH, human, 1, np.random.default_rng([2, 1]))[0]
    assert source.timing is not None and source.timing.start_ns is not None
    start_ns = source.timing.start_ns
    stop = threading.Event()
    frames = []
    for frame in source.frames(stop):
        frames.append(frame)
        if len(frames) == 20:
            stop.set()
    for frame, truth in zip(frames, published, strict=True):
        assert truth.stamp_ns == frame.stamp_ns and truth.repetition == 1
        expected = person.position(np.array([(frame.stamp_ns - start_ns) * 1e-9]))[0]
        np.testing.assert_allclose(truth.position_m, expected, rtol=0, atol=1e-12)
        assert truth.reference_time_s == pytest.approx(
            person.reference_time(np.array([(frame.stamp_ns - start_ns) * 1e-9]))[0], abs=1e-12
        )
        view = view_fingertip(
            expected,
            position,
            look_at_rotation(position, PIVOT_M),
            source.intrinsics,
            exact.noise,
            np.random.default_rng(0),
            depth_hole_probability=0.0,
        )
        assert view.pixel is not None and frame.simulated is not None
        assert frame.simulated.pixel_uv_px == pytest.approx(tuple(view.pixel), abs=1e-9)
        assert frame.simulated.depth_m == pytest.approx(view.depth_m, abs=1e-12)
    # With noise: the camera's draws are those of default_rng(seed), whatever the human.
    noisy = SimSource(exact.model_copy(update={"noise": SIMULATED_NOISE}))
    noisy.connect(SourceContext())
    noisy.timing.at(noisy.timing.start_ns + 3 * S)
    reference = np.random.default_rng(2)
    np.testing.assert_array_equal(noisy.rng.normal(size=5), reference.normal(size=5))
