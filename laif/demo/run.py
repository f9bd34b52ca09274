"""The distributed simulated demo: the paper's two experiments through the real services and Zenoh.

For each experiment the demo launches ``deploy/sim.toml`` (router, robot
bridge with the simulated UR5e, perception with the simulated camera and
human, fusion, viewpoint) on a free loopback port, then runs the repetitions
as an operator would: move the robot to the repetition's start
configuration, start the repetition (the simulated human starts on the
``started`` event), let the human draw the path, stop, wait for the trained
model. Everything the pipeline publishes is kept for the table and figures,
and recorded to ``<out>/<experiment>/session.mcap`` (:mod:`laif.recording`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from laif.calibration.noise import identify_on_cell
from laif.client.operator import OperatorClient
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session
from laif.common.errors import LaifError
from laif.common.messages import (
    CameraNoise,
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    Message,
    RepetitionProgress,
    RobotState,
)
from laif.common.noise import NoiseIdentificationError
from laif.common.reference import REFERENCE_STARTS
from laif.common.scene import TablePath
from laif.demo.analysis import RepetitionLog, occluded_window, repetition_row, theorem1_fraction
from laif.deploy import DEPLOY
from laif.deployment.supervisor import Launcher
from laif.recording.recorder import McapRecorder
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.viz.launch import viz_service

LOGGER = logging.getLogger("laif.demo")
CELL = "sim"
SKILL = "table_curve"
EXPERIMENTS = ("no_occlusion", "occlusion")
# How long the operator waits for the data to end a repetition, in path durations (fusion's own limit is
# end.max_duration_factor = 2.5; a slow person with a late start takes up to about 1.3 x 1.3).
END_WAIT_FACTOR = 2.0


class DemoError(LaifError):
    """The demo could not complete a step (names the step)."""


#: How long the session is recorded before the first repetition may start: beyond fusion's oldest usable
#: observation (max_observation_age_s, 0.2 s by default), so that `laif fuse` finds every one it used.
RECORDING_LEAD_S = 1.0


@dataclass(frozen=True)
class DemoOptions:
    out: Path
    reps: int = 3
    passive: bool = False
    experiments: tuple[str, ...] = EXPERIMENTS
    host_map: Path = DEPLOY / "sim.toml"
    path_duration_s: float = 8.0
    seed: int = 0
    record: bool = True  # the session's Zenoh traffic to <out>/<experiment>/session.mcap (laif.recording)
    record_scene: bool = True  # ... with the Foxglove scene channels (laif.viz.export): it opens as a 3-D scene
    viz_port: int | None = None  # the live view (laif viz, one more launched service) on this port
    # How long the camera watches the simulated fingertip held still before the experiments, to identify its
    # noise as a lab does (laif calibrate noise); 0: fusion keeps its assumed (the paper's) noise.
    identify_noise_s: float = 4.0
    noise: CameraNoise | None = None  # the identified noise perception attaches to its observations
    # More environment per launched service (its name -> variable -> value), e.g. a benchmark's scheduling.
    service_env: dict[str, dict[str, str]] = field(default_factory=dict)


class Recorder:
    """Keeps every message of the run that the table and the figures need (of every camera without ``camera``)."""

    def __init__(self, bus: Bus, camera: str | None = None) -> None:
        self.lock = threading.Lock()
        self.messages: dict[type[Message], list[Any]] = {
            m: [] for m in (FusionEstimate, GroundTruthPoint, FingertipObservation, RobotState)
        }
        cell = bus.cell

        def camera_key(topic: keys.Topic) -> str:
            return topic.pattern(cell) if camera is None else topic.key(cell, camera=camera)

        for topic, model in (
            (keys.ESTIMATE.key(cell), FusionEstimate),
            (camera_key(keys.GROUND_TRUTH), GroundTruthPoint),
            (camera_key(keys.FINGERTIP), FingertipObservation),
            (keys.ROBOT_STATE.key(cell), RobotState),
        ):
            bus.subscribe(topic, model, self._keep)

    def _keep(self, message: Message) -> None:
        with self.lock:
            self.messages[type(message)].append(message)

    def hand_seen_within(self, age_s: float) -> bool:
        """Whether the newest observation saw the hand and is at most ``age_s`` old."""
        with self.lock:
            observations = self.messages[FingertipObservation]
            newest = observations[-1] if observations else None
        return (
            newest is not None
            and newest.hand_detected
            and newest.depth_m is not None
            and time.time_ns() - newest.stamp_ns <= age_s * 1e9
        )

    def log(self, repetition: int, start_ns: int, stop_ns: int) -> RepetitionLog:
        with self.lock:
            return RepetitionLog(
                repetition,
                start_ns,
                stop_ns,
                estimates=[e for e in self.messages[FusionEstimate] if e.repetition == repetition],
                # After the stop the simulated human goes back to the start of the path: not part of the repetition.
                truth=[
                    g for g in self.messages[GroundTruthPoint] if g.repetition == repetition and g.stamp_ns <= stop_ns
                ],
                observations=[o for o in self.messages[FingertipObservation] if start_ns <= o.stamp_ns <= stop_ns],
                states=[s for s in self.messages[RobotState] if start_ns - 1e8 <= s.stamp_ns <= stop_ns + 1e8],
            )


def write_host_map(folder: Path, experiment: str, options: DemoOptions, endpoint: str) -> Path:
    """A copy of the sim host map for one experiment: its own port, store folder and switches."""
    base = tomllib.loads(options.host_map.read_text())
    connect = json.dumps([endpoint])
    overrides = {
        "robot_bridge": {},
        "perception": {
            "LAIF_PERCEPTION__SOURCE__SEED": str(options.seed),
            "LAIF_PERCEPTION__SOURCE__PATH__DURATION_S": str(options.path_duration_s),
            **({} if options.noise is None else {"LAIF_PERCEPTION__NOISE": options.noise.model_dump_json()}),
        },
        "fusion": {"LAIF_FUSION__STORE_DIR": str(folder / "models"), "LAIF_FUSION__SKILL": SKILL},
        "viewpoint": {"LAIF_VIEWPOINT__PASSIVE": json.dumps(options.passive), "LAIF_VIEWPOINT__SKILL": SKILL},
    }
    if experiment == "occlusion":
        overrides["perception"]["LAIF_PERCEPTION__SOURCE__OCCLUDER"] = json.dumps(
            {"centre_m": occluder_centre(REFERENCE_STARTS[0]).tolist()}
        )
    if options.viz_port is not None:
        viz = viz_service(options.viz_port, options.host_map.parent / "sim" / "viz.toml")
        base["service"] = [*base["service"], viz]
    services = []
    for service in base["service"]:
        name = service["name"]
        prefix = "LAIF_" + name.upper().replace("-", "_") + "__"
        services.append(
            {
                "name": name,
                "command": service["command"],
                "config": str((options.host_map.parent / service["config"]).resolve()),
                "env": {
                    **service.get("env", {}),
                    prefix + "ZENOH__CONNECT": connect,
                    **overrides.get(name, {}),
                    **options.service_env.get(name, {}),
                },
                **{key: service[key] for key in ("restart", "alive", "startup_grace_s") if key in service},
            }
        )
    document = {
        "cell": CELL,
        "router": {"listen": [endpoint]},
        "defaults": base.get("defaults", {}),
        "env": base.get("env", {}),
        "service": services,
    }
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "launch.toml"
    path.write_text(tomli_w.dumps(document))
    return path


def occluder_centre(joints: tuple[float, ...], offset_m: float = 0.12) -> np.ndarray:
    """A fruit between the camera of the first start configuration and the middle of the path.

    Seen from there it hides the middle of the stroke (the paper's Fig. 3e);
    other viewpoints see past it.
    """
    camera, _ = UR5eKinematics().camera_pose(np.array(joints))
    path = TablePath()
    middle = path.position(np.array([path.duration_s / 2]))[0]
    return middle + offset_m * (camera - middle) / np.linalg.norm(camera - middle)


@contextlib.contextmanager
def pipeline(
    experiment: str, options: DemoOptions, progress: Callable[[str], None]
) -> Iterator[tuple[Launcher, OperatorClient, Recorder]]:
    """The launched services of one experiment, an operator client on their router and a recorder."""
    folder = options.out / experiment
    if folder.exists() and any(folder.iterdir()):
        raise DemoError(f"run folder {folder} is not empty: a demo starts from an empty model store (choose --out)")
    endpoint = free_loopback_endpoint()
    map_path = write_host_map(folder, experiment, options, endpoint)
    with open(folder / "services.log", "w") as service_log, Launcher(map_path, output=service_log) as launcher:
        progress(f"{experiment}: starting the services ({', '.join(launcher.processes)})")
        launcher.wait_until_alive(timeout_s=60.0)
        if options.viz_port is not None:
            progress(
                f"{experiment}: live view on ws://localhost:{options.viz_port} (Foxglove: Open connection -> "
                f"Foxglove WebSocket; layout deploy/foxglove/laif.json)"
            )
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session, Bus(session, CELL) as bus:
            camera = tomllib.loads((options.host_map.parent / "sim" / "perception.toml").read_text()).get(
                "camera", "cam0"
            )
            # Everything on the cell's keys, the services' settings and the trained models, for
            # `laif record info`, `laif replay` and `laif fuse` (which re-fuses it bit for bit).
            recording = (
                McapRecorder(session, folder / "session.mcap", cell=CELL, foxglove=options.record_scene)
                if options.record
                else None
            )
            with recording if recording is not None else contextlib.nullcontext():
                if recording is not None:
                    # Fusion fuses observations up to max_observation_age_s older than a repetition's start, some
                    # received while the recorder was still subscribing: the recording must hold them too.
                    time.sleep(RECORDING_LEAD_S)
                yield launcher, OperatorClient(bus, SKILL), Recorder(bus, camera)


def wait_for_hand(recorder: Recorder, timeout_s: float = 30.0) -> None:
    """The operator's check before signalling the human: the fingertip is in view, with depth."""
    deadline = time.monotonic() + timeout_s
    while not recorder.hand_seen_within(0.05):
        if time.monotonic() > deadline:
            raise DemoError(f"the camera has not seen the hand (with depth) within {timeout_s:.0f} s")
        time.sleep(0.01)


@dataclass(frozen=True)
class RepetitionPlan:
    """How the operator runs one repetition.

    Attributes
    ----------
    joints : the start configuration (6, rad).
    stop_after_s : stop it this long after its start unless its data ended it first; None: wait for the data
        (or the operator's request).
    what : what the progress line says happens meanwhile.
    """

    joints: tuple[float, ...]
    stop_after_s: float | None
    what: str


def run_repetition(
    label: str,
    rep: int,
    operator: OperatorClient,
    recorder: Recorder,
    plan: RepetitionPlan,
    progress: Callable[[str], None],
    stop_requested: threading.Event | None = None,
) -> RepetitionLog:
    """Move to the start configuration, wait for the hand, start, let the data (or the operator, or the plan's
    time) end it, fetch the trained model."""
    progress(f"{label}: repetition {rep}: moving to the start configuration")
    operator.move_to(plan.joints)
    wait_for_hand(recorder)
    repetition = operator.start_repetition().repetition
    started = operator.wait_for_event(repetition, "started", 10.0)
    if repetition != rep:  # the model store already held repetitions of this skill: fusion's number counts
        progress(
            f"{label}: repetition {rep} is the skill's repetition {repetition} (the store held "
            f"{repetition - 1} already)"
        )
    progress(f"{label}: repetition {rep}: {plan.what}")
    wait_s = None if plan.stop_after_s is None else max(0.0, started.stamp_ns / 1e9 + plan.stop_after_s - time.time())
    if stop_requested is not None:
        stop_requested.clear()
    stopped = operator.stop_after(repetition, wait_s, stop_requested=stop_requested)
    progress(
        f"{label}: repetition {rep}: ended after {(stopped.stamp_ns - started.stamp_ns) / 1e9:.1f} s ({stopped.reason})"
    )
    trained = operator.wait_for_event(repetition, "trained", 60.0)
    log = recorder.log(repetition, started.stamp_ns, stopped.stamp_ns)
    log.record = operator.model(repetition)
    log.progress = trained.progress
    progress(
        f"{label}: repetition {rep}: trained"
        + (f", mean det P {trained.stats.mean_det_P:.3g}" if trained.stats else "")
        + progress_note(trained.progress)
    )
    return log


def demo_plan(rep: int, options: DemoOptions) -> RepetitionPlan:
    """The demo's repetition: the simulated person draws the path; repetition 1 (no model to tell its end) is
    stopped when the path is drawn, later ones end on their data (the operator's stop as the fallback)."""
    # A fixed camera stays where repetition 1 starts; the active one starts each repetition anew.
    joints = REFERENCE_STARTS[0 if options.passive else (rep - 1) % len(REFERENCE_STARTS)]
    return RepetitionPlan(
        joints, options.path_duration_s * (1.0 if rep == 1 else END_WAIT_FACTOR), person_note(rep, options)
    )


def person_note(rep: int, options: DemoOptions) -> str:
    """What the simulated person does in repetition ``rep``, for the progress line (the perception settings'
    ``[source.human]``, or the environment's override)."""
    human = (
        tomllib.loads((options.host_map.parent / "sim" / "perception.toml").read_text())
        .get("source", {})
        .get("human", {})
    )
    kind = os.environ.get("LAIF_PERCEPTION__SOURCE__HUMAN__KIND", human.get("kind", "same"))
    if kind == "playback":
        return f"the person plays back recording {rep} of the playback file"
    if kind == "same" or (rep == 1 and human.get("first_repetition_same", True)):
        return f"the person draws the path ({options.path_duration_s:.0f} s at the reference pace)"
    return "the person draws the path at their own pace (start, speed and hesitations vary)"


def progress_note(cue: RepetitionProgress | None) -> str:
    """The enough-repetitions cue for the progress line ("" before there is one to compare)."""
    if cue is None or cue.size_improvement is None:
        return ""
    if cue.person_spread_m is not None and cue.skill_uncertainty_m is not None:
        note = (
            f"; the skill known to {cue.skill_uncertainty_m * 1e3:.1f} mm, the person varies by "
            f"{cue.person_spread_m * 1e3:.1f} mm, camera turned {cue.camera_rotation_rad:.2f} rad"
        )
        if cue.enough:
            note += ": another repetition would add little (the skill is known better than the person repeats it)"
        return note
    note = (
        f"; uncertainty {100 * cue.size_improvement:.0f} % smaller (det P {100 * cue.det_P_improvement:.0f} % "
        f"smaller), camera turned {cue.camera_rotation_rad:.2f} rad"
    )
    if cue.enough:
        note += f": another repetition would add little (below {100 * cue.threshold:.0f} %)"
    return note


def run_experiment(experiment: str, options: DemoOptions, progress: Callable[[str], None]) -> list[RepetitionLog]:
    """Launch the pipeline for one experiment and run its repetitions."""
    with pipeline(experiment, options, progress) as (_launcher, operator, recorder):
        return [
            run_repetition(experiment, rep, operator, recorder, demo_plan(rep, options), progress)
            for rep in range(1, options.reps + 1)
        ]


@dataclass
class DemoResult:
    rows: list[dict[str, Any]] = field(default_factory=list)
    theorem1: dict[str, list[float]] = field(default_factory=dict)
    figures: list[Path] = field(default_factory=list)


def identify_noise(options: DemoOptions, progress: Callable[[str], None]) -> CameraNoise:
    """The simulated camera's noise identified as a lab identifies a real one's (``laif calibrate noise``): the
    robot bridge and perception alone, the camera at the first start configuration, the simulated fingertip
    still at the start of its path for ``identify_noise_s``."""
    folder = options.out / "camera_noise"
    if folder.exists() and any(folder.iterdir()):
        raise DemoError(f"run folder {folder} is not empty (choose --out)")
    endpoint = free_loopback_endpoint()
    map_path = write_host_map(folder, "no_occlusion", options, endpoint)
    with (
        open(folder / "services.log", "w") as service_log,
        Launcher(map_path, services=["robot_bridge", "perception"], output=service_log) as launcher,
    ):
        launcher.wait_until_alive(timeout_s=60.0)
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session, Bus(session, CELL) as bus:
            camera = tomllib.loads((options.host_map.parent / "sim" / "perception.toml").read_text()).get(
                "camera", "cam0"
            )
            OperatorClient(bus, SKILL).move_to(REFERENCE_STARTS[0])
            progress(
                f"camera noise: watching the still fingertip for {options.identify_noise_s:g} s "
                "(as laif calibrate noise does)"
            )
            try:
                found = identify_on_cell(bus, camera, options.identify_noise_s)
            except NoiseIdentificationError as exc:
                raise DemoError(f"identifying the camera's noise: {exc}") from None
    noise = found.noise
    progress(
        f"camera noise: {noise.sigma_u_px:.1f} px, {noise.sigma_v_px:.1f} px, depth "
        f"{noise.sigma_depth_m * 1e3:.1f} mm (from {found.frames} frames): fusion and the viewpoint use it"
    )
    return noise


def run_demo(options: DemoOptions, progress: Callable[[str], None]) -> DemoResult:
    """Both experiments (or the chosen ones); writes the run folder and returns the table.

    First, unless ``identify_noise_s`` is 0, the camera's noise is identified (:func:`identify_noise`).
    ``summary.json`` holds the results of every experiment done so far, written before that experiment's
    figures: a failed figure (matplotlib missing: one progress line, then no figures) loses no result."""
    from laif.demo.figures import PlotsUnavailable, save_figures

    if options.identify_noise_s > 0 and options.noise is None:
        options = replace(options, noise=identify_noise(options, progress))
    result = DemoResult()
    plots = True
    for experiment in options.experiments:
        logs = run_experiment(experiment, options, progress)
        window = occluded_window(logs[0]) if experiment == "occlusion" else None
        result.rows += [repetition_row(experiment, log, window, logs[:i]) for i, log in enumerate(logs)]
        result.theorem1[experiment] = [
            theorem1_fraction(a.record, b.record)  # type: ignore[arg-type]
            for a, b in zip(logs, logs[1:], strict=False)
        ]
        (options.out / "summary.json").write_text(
            json.dumps(
                {
                    "rows": result.rows,
                    "theorem1_fraction_of_ticks": result.theorem1,
                    "passive": options.passive,
                    "seed": options.seed,
                    "camera_noise": None if options.noise is None else options.noise.model_dump(),
                },
                indent=2,
            )
        )
        if not plots:
            continue
        occluder = tuple(occluder_centre(REFERENCE_STARTS[0])) if experiment == "occlusion" else None
        try:
            result.figures += save_figures(options.out / experiment, experiment, logs, occluder_m=occluder)
        except PlotsUnavailable as exc:
            plots = False
            progress(str(exc))
    return result
