"""The simulated camera: :func:`laif.common.scene.view_fingertip` at a frame rate, with Zenoh around it.

The camera pose comes from the newest robot state (``ROBOT_STATE``), the
human's repetitions from the fusion's repetition events (or a loop), each
repetition the person of :mod:`laif.common.human` (:class:`HumanTiming`), and the
ground truth of every frame goes to ``GROUND_TRUTH`` with the frame's capture
stamp. The frames carry the simulated fingertip pixel, depth and detector
boxes (:class:`~..base.SimulatedDetection`); the image models are skipped and
the rest of the pipeline (depth check, back-projection, occlusion rule,
message) is the one real cameras go through.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import numpy as np

from laif.common import keys
from laif.common.geometry import look_at_rotation, quat_wxyz_to_matrix
from laif.common.human import Demonstrator, demonstrations
from laif.common.messages import GroundTruthPoint, RepetitionEvent, RobotState
from laif.common.reference import DEFAULT_STARTS, ZED2_HD720
from laif.common.scene import Sphere, TablePath, place_occluder, view_fingertip
from laif.services.perception.sources.base import (
    Frame,
    FrameSource,
    SimulatedDetection,
    SourceContext,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.sim.config import SimSourceConfig

# The human's stream of the source's seed, as in ``laif simulate paper3d`` (np.random.default_rng([seed, 1])):
# the camera noise keeps np.random.default_rng(seed) to itself.
HUMAN_STREAM = 1
# Demonstrations drawn at the start; more are drawn (the same ones first) when a later repetition comes.
INITIAL_REPETITIONS = 16


def human_rng(seed: int) -> np.random.Generator:
    """The generator of the simulated human of ``seed`` (separate from the camera noise's)."""
    return np.random.default_rng([seed, HUMAN_STREAM])


def motion_start_s(demo: Demonstrator) -> float:
    """When ``demo``'s motion starts, seconds after its start signal (negative: before it)."""
    return float(getattr(demo, "start_delay_s", 0.0))


def rest_position(demo: Demonstrator) -> np.ndarray:
    """Where the fingertip waits for ``demo``: its position before its motion starts."""
    return demo.position(np.array([min(motion_start_s(demo), 0.0) - 1.0]))[0]


class HumanSample(NamedTuple):
    """The simulated human at one instant."""

    repetition: int
    t_s: float  # since the motion started
    position: np.ndarray  # (3,) the true fingertip, world frame
    reference_s: float  # the true phase: where in the reference stroke the fingertip is


class HumanTiming:
    """When the simulated human's repetitions start, and where the fingertip is at a given time.

    Repetition ``r`` (from 1) is demonstration ``r`` of
    :func:`laif.common.human.demonstrations` for the config's ``human`` and
    :func:`human_rng` of its ``seed``: it depends on the repetition number
    only, not on when the events come. Between repetitions the fingertip rests
    where the next one begins. With ``trigger = "loop"`` a repetition that
    starts before its start signal starts moving during the rest before it
    (never before the previous motion has ended) and its ground truth already
    counts as that repetition; on a repetition event it is already moving when
    the event arrives.

    Raises
    ------
    SettingsError
        From the constructor, when ``human.playback_file`` cannot be read.
    """

    def __init__(
        self, config: SimSourceConfig, path: TablePath, started_ns: int, clock: Callable[[], int] = time.time_ns
    ) -> None:
        self.config = config
        self.path = path
        self._clock = clock
        self._lock = threading.Lock()
        self.repetition = 0
        self._rep_start_ns: int | None = None
        self._people: list[Demonstrator] = []
        self._draw(INITIAL_REPETITIONS)  # a playback file is read (and checked) here
        if config.trigger == "loop":
            self._start(started_ns)

    def _draw(self, count: int) -> None:
        # demonstrations() draws repetition after repetition from one generator, so a longer list starts with the
        # same demonstrations: repetition r is the same whichever count drew it.
        self._people = demonstrations(self.path, self.config.human, count, human_rng(self.config.seed))

    def demonstrator(self, repetition: int) -> Demonstrator:
        """The person-repetition of repetition ``repetition`` (from 1; 0 counts as 1)."""
        index = max(repetition, 1) - 1
        if index >= len(self._people):
            self._draw(max(2 * len(self._people), index + 1))
        return self._people[index]

    @property
    def start_ns(self) -> int | None:
        """The current repetition's start signal (wall clock, ns); None while the human rests."""
        with self._lock:
            return self._rep_start_ns

    def _start(self, stamp_ns: int, repetition: int | None = None) -> None:
        self.repetition = self.repetition + 1 if repetition is None else repetition
        self._rep_start_ns = stamp_ns

    def on_event(self, event: RepetitionEvent) -> None:
        with self._lock:
            if event.event == "started":
                self._start(self._clock(), event.repetition)  # the fusion's numbering
            elif event.event in ("stopped", "aborted"):
                self._rep_start_ns = None  # back to rest at the start of the path

    def at(self, stamp_ns: int) -> HumanSample:
        """The simulated human at ``stamp_ns``."""
        with self._lock:
            if self._rep_start_ns is None:
                return HumanSample(self.repetition, 0.0, rest_position(self.demonstrator(self.repetition + 1)), 0.0)
            loop = self.config.trigger == "loop"
            while True:
                t = (stamp_ns - self._rep_start_ns) * 1e-9
                demo = self.demonstrator(self.repetition)
                motion_end_s = max(demo.duration_s, 0.0)
                length_s = motion_end_s + self.config.rest_s
                if not loop or t <= length_s:
                    break
                self._start(self._rep_start_ns + int(length_s * 1e9))
            repetition = self.repetition
            if loop:
                following = self.demonstrator(repetition + 1)
                early_s = max(length_s + min(motion_start_s(following), 0.0), motion_end_s)
                if early_s < length_s and t >= early_s:  # the next repetition is already moving
                    demo, repetition, t = following, repetition + 1, t - length_s
        position = demo.position(np.array([t]))[0]
        return HumanSample(
            repetition, max(0.0, t - motion_start_s(demo)), position, float(demo.reference_time(np.array([t]))[0])
        )


class SimSource(FrameSource):
    """Frames of the simulated camera at ``rate_hz`` (see the module doc)."""

    simulated = True

    def __init__(self, config: SimSourceConfig) -> None:
        super().__init__()
        self.config = config
        self.path = config.path
        self.noise = config.noise
        self.depth_hole_probability = config.depth_hole_probability
        self.rng = np.random.default_rng(config.seed)
        self._pose_lock = threading.Lock()
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        if config.static_camera is not None:
            position = np.asarray(config.static_camera.position_m, dtype=float)
            self._pose = (position, look_at_rotation(position, config.static_camera.look_at_m))
        self.occluder = self._place_occluder()
        self.timing: HumanTiming | None = None
        self._ground_truth: Any = None
        self.robot_states = 0
        self.hidden_frames = 0

    def _place_occluder(self) -> Sphere | None:
        settings = self.config.occluder
        if settings is None:
            return None
        if settings.centre_m is not None:
            return Sphere(settings.centre_m, settings.radius_m)
        return place_occluder(self.path, DEFAULT_STARTS[0], settings.radius_m, settings.offset_m)

    def connect(self, context: SourceContext) -> None:
        self.context = context
        # The simulated image is an ideal pinhole: no distortion.
        self.intrinsics = (context.intrinsics or ZED2_HD720).model_copy(
            update={"distortion_k1_k2_p1_p2_k3": (0.0, 0.0, 0.0, 0.0, 0.0)}
        )
        self.timing = HumanTiming(self.config, self.path, time.time_ns())
        if context.bus is not None:
            context.bus.subscribe(keys.ROBOT_STATE.key(context.cell), RobotState, self._on_robot_state)
            context.bus.subscribe(keys.REPETITION_EVENT.key(context.cell), RepetitionEvent, self.timing.on_event)
            self._ground_truth = context.bus.publisher(keys.GROUND_TRUTH.key(context.cell, camera=context.camera))

    def disconnect(self) -> None:
        """Nothing to release: the subscriptions belong to the service's bus."""

    def _on_robot_state(self, state: RobotState) -> None:
        pose = (np.asarray(state.camera_position_m, dtype=float), quat_wxyz_to_matrix(state.camera_quat_wxyz))
        with self._pose_lock:
            self._pose = pose
            self.robot_states += 1

    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        assert self.timing is not None, "connect() first"
        period_s = 1.0 / self.config.rate_hz
        stamps = StrictlyIncreasingStamps()
        waiting_logged = False
        next_time = time.monotonic()
        while not stop.is_set():
            delay = next_time - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return
            next_time = max(next_time + period_s, time.monotonic() - period_s)
            with self._pose_lock:
                pose = self._pose
            if pose is None:
                if not waiting_logged:
                    self.context.logger.info("sim camera: waiting for a robot state (no static_camera set)")
                    waiting_logged = True
                continue
            stamp = stamps()
            repetition, t_s, truth, reference_s = self.timing.at(stamp)
            view = view_fingertip(
                truth,
                pose[0],
                pose[1],
                self.intrinsics,
                self.noise,
                self.rng,
                self.occluder,
                self.depth_hole_probability,
            )
            self.hidden_frames += int(view.hidden)
            if self._ground_truth is not None:
                self._ground_truth.put(
                    GroundTruthPoint(
                        stamp_ns=stamp,
                        frame_id="base",
                        position_m=(float(truth[0]), float(truth[1]), float(truth[2])),
                        repetition=repetition,
                        t_s=t_s,
                        reference_time_s=reference_s,
                    )
                )
            pixel = None if view.pixel is None else (float(view.pixel[0]), float(view.pixel[1]))
            self.frames_read += 1
            yield Frame(
                stamp,
                None,
                None,
                self.intrinsics,
                self.frames_read - 1,
                SimulatedDetection(pixel, float(view.depth_m), view.boxes, view.hidden),
                "sim",
            )

    def details(self) -> dict[str, Any]:
        timing = self.timing
        return {
            **super().details(),
            "robot_states": self.robot_states,
            "hidden_frames": self.hidden_frames,
            "repetition": timing.repetition if timing is not None else 0,
            "human": self.config.human.kind,
            "occluder_centre_m": None if self.occluder is None else [float(c) for c in self.occluder.centre_m],
        }
