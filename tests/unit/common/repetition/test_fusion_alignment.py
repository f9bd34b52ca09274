"""Fusion's alignment (common/repetition with ``align``): a person at another pace, offline."""

from __future__ import annotations

import numpy as np
import pytest

from laif.common.human import VariedDemonstration
from laif.common.messages import CameraNoise, ModelRecord
from laif.common.model import first_prior, prior_from_record
from laif.common.repetition import RepetitionFusion
from laif.common.scene import TablePath, circling_camera_pose
from laif.services.fusion.settings import FusionSettings
from support.camera import observation_of

START_NS = 1_700_000_000_000_000_000
PATH = TablePath(duration_s=3.0)
SETTINGS = FusionSettings(skill="curve", end={"max_duration_s": 20.0})
# The observations are exact; the camera's identified noise they carry is a few pixels and centimetres, as a
# detector's would be: what fusion and the phase filter weigh them with.
NOISE = CameraNoise(sigma_u_px=5.0, sigma_v_px=5.0, sigma_depth_m=0.03)


def poses(camera: str, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
    return circling_camera_pose((stamp_ns - START_NS) / 1e9)


def person(pace: float, delay_s: float) -> VariedDemonstration:
    return VariedDemonstration(PATH, pace=pace, start_delay_s=delay_s)


def repetition(
    model: ModelRecord | None,
    demonstrator: VariedDemonstration | TablePath,
    start_s: float,
    duration_s: float,
    chunks: int = 1,
) -> tuple[RepetitionFusion, ModelRecord]:
    """One repetition: exact observations every 50 ms of ``demonstrator`` (its time from ``start_s``), fused in
    ``chunks`` advances up to ``duration_s`` (or until the data ends it), then trained."""
    prior = first_prior(SETTINGS.model) if model is None else prior_from_record(model, SETTINGS.model)
    start_ns = START_NS + int(start_s * 1e9)
    fusion = RepetitionFusion(start_ns, prior, SETTINGS, poses)
    times = np.arange(0.0, duration_s, 0.05)
    for t, point in zip(times, demonstrator.position(times), strict=True):
        stamp = start_ns + int(round(t * 1e9))
        fusion.add(observation_of(point, *poses("camera", stamp), stamp, noise=NOISE))
    for until_s in np.linspace(0.0, duration_s, chunks + 1)[1:]:
        fusion.advance(start_ns + int(until_s * 1e9))
    end = fusion.tick_stamp_ns(fusion.ticks - 1)
    # As the service trains it: with the skill's previous model (the person's spread's evidence).
    return fusion, fusion.training_record(
        "curve", 1 if model is None else model.repetition + 1, end, SETTINGS.dmp, [] if model is None else [model]
    )


@pytest.fixture(scope="module")
def first_model() -> ModelRecord:
    return repetition(None, PATH, 0.0, PATH.duration_s)[1]


@pytest.mark.parametrize(("pace", "delay_s"), [(0.7, 0.5), (1.3, -0.2), (1.0, 0.0)])
def test_a_repetition_at_another_pace_is_observed_to_its_end_and_aligned(
    first_model: ModelRecord, pace: float, delay_s: float
) -> None:
    slow = person(pace, delay_s)
    fusion, record = repetition(first_model, slow, 10.0, 2.5 * PATH.duration_s)
    # Ended by the data (not at the model's 3 s): the hand within end_radius_m (3 mm) of the goal for 0.3 s.
    assert fusion.end_reason == "phase_end"
    goal = PATH.position(np.array([PATH.duration_s]))[0]
    stop_s = record.stats.duration_s
    assert np.linalg.norm(slow.position(np.array([stop_s - SETTINGS.end.rest_s]))[0] - goal) < 0.012
    assert stop_s < slow.duration_s + SETTINGS.end.rest_s + 0.4
    # The phase map is the person's: the reference time of each tick, to a fraction of the path.
    t = np.arange(record.stats.ticks) * SETTINGS.model.tick_s
    moving = (t > max(delay_s, 0.0) + 0.3) & (t < slow.duration_s - 0.3)
    error = np.abs(np.array(record.phase_map_s) - slow.reference_time(t))[moving]
    assert np.percentile(error, 90) < 0.12 and error.max() < 0.25
    # Trained on the reference ticks with the repetition's own duration as the DMP's time scale.
    assert len(record.covariances_m2) == len(first_model.covariances_m2)
    assert record.dmp["duration"] == pytest.approx(PATH.duration_s / pace, rel=0.08)
    # So the model learned where the stroke goes on the reference time, about as well as from a person at
    # the reference pace (the 1.5 x), and its goal.
    assert model_error_m(record) <= 1.5 * model_error_m(repetition(first_model, PATH, 10.0, 2.5 * PATH.duration_s)[1])
    prior = prior_from_record(record, SETTINGS.model)
    assert prior.x1 is not None and np.linalg.norm(prior.x1[-1] - goal) < 0.005


def model_error_m(record: ModelRecord) -> float:
    """RMS distance of the model's prediction from the stroke, on the reference ticks."""
    prior = prior_from_record(record, SETTINGS.model)
    assert prior.x1 is not None
    reference_t = np.arange(prior.x1.shape[0]) * SETTINGS.model.tick_s
    return float(np.sqrt(np.mean(np.sum((prior.x1 - PATH.position(reference_t)) ** 2, axis=1))))


def test_alignment_costs_little_for_a_person_at_the_reference_pace(first_model: ModelRecord) -> None:
    """A person at the model's pace loses little to the alignment: at most twice the clock's model error.

    Here (exact observations of a well-seen first repetition) the likelihood's normalisation, weighed down
    to 0.1 so that a stretch the previous repetition saw badly does not hold the phase back (see
    laif.common.phase.PhaseModel), costs some accuracy: 7.3 mm against 5.3 mm with the full Gaussian and
    3.8 mm on the clock."""
    clock = SETTINGS.model_copy(update={"align": False})
    prior = prior_from_record(first_model, clock.model)
    fusion = RepetitionFusion(START_NS + int(10e9), prior, clock, poses)
    for t, point in zip(times := np.arange(0.0, PATH.duration_s, 0.05), PATH.position(times), strict=True):
        stamp = START_NS + int(10e9) + int(round(t * 1e9))
        fusion.add(observation_of(point, *poses("camera", stamp), stamp, noise=NOISE))
    fusion.advance(START_NS + int(10e9) + int(PATH.duration_s * 1e9))
    on_clock = model_error_m(fusion.training_record("curve", 2, START_NS, clock.dmp, [first_model]))
    aligned = model_error_m(repetition(first_model, PATH, 10.0, 2.5 * PATH.duration_s)[1])
    assert aligned <= 2.0 * on_clock


def test_advancing_in_chunks_fuses_the_same_repetition_bit_for_bit(first_model: ModelRecord) -> None:
    # What the live service does (small advances as time passes) and what laif fuse does (one advance).
    slow = person(0.8, 0.3)
    once, record = repetition(first_model, slow, 10.0, 2.5 * PATH.duration_s)
    for chunks in (7, 113):
        live, again = repetition(first_model, slow, 10.0, 2.5 * PATH.duration_s, chunks=chunks)
        assert (live.end_reason, live.end_tick) == (once.end_reason, once.end_tick)
        assert again.encode() == record.encode()


def test_without_alignment_a_repetition_is_fused_on_the_clock(first_model: ModelRecord) -> None:
    settings = SETTINGS.model_copy(update={"align": False})
    prior = prior_from_record(first_model, settings.model)
    fusion = RepetitionFusion(START_NS, prior, settings, poses)
    assert fusion.phase_model is None
    fusion.advance(START_NS + int(2 * prior.duration_s * 1e9))
    # On the data clock, at the model's duration (end.at_model_duration).
    assert fusion.end_reason == "model_duration" and fusion.ticks == prior.Q.shape[0]
    assert fusion.training_record("curve", 2, START_NS, settings.dmp).phase_map_s == []


def test_an_operator_driven_cell_can_keep_the_data_from_ending_a_repetition(first_model: ModelRecord) -> None:
    # end.on_data = false, hand_lost_s = 0: aligned as ever, but only the operator (or a time limit) ends it.
    settings = SETTINGS.model_copy(
        update={"end": SETTINGS.end.model_copy(update={"on_data": False, "hand_lost_s": 0.0})}
    )
    fusion = RepetitionFusion(START_NS, prior_from_record(first_model, settings.model), settings, poses)
    assert fusion.phase_model is not None
    for t, point in zip(times := np.arange(0.0, PATH.duration_s, 0.05), PATH.position(times), strict=True):
        stamp = START_NS + int(round(t * 1e9))
        fusion.add(observation_of(point, *poses("camera", stamp), stamp, noise=NOISE))
    fusion.advance(START_NS + int(3 * PATH.duration_s * 1e9))
    # The data never ended it: the time limit did, at end.max_duration_factor times the model's duration.
    assert fusion.end_reason == "max_duration"
    assert fusion.ticks == int(round(SETTINGS.end.max_duration_factor * PATH.duration_s / 0.002)) + 1
