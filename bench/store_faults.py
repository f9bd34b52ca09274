"""The model store under faults: a fusion service whose store stops taking writes for some repetitions.

:func:`store_failure_figures` runs a real fusion service (a thread of this
process, a real in-process Zenoh router, a real store folder) through a few
repetitions. Before some of them the store's skill folder is made unwritable
for real (:func:`unwritable`), and writable again later. Every trained model
must end up on disk and verified; the figures say how many did not
(``store_failures_lost_models``, the target is 0) and how many writes failed
on the way (``store_failures``). ``laif bench faults`` reports them.

An unwritable folder has to refuse root too (benchmarks and tests often run as
root, and root ignores permission bits): as root the folder is made immutable
(``chattr +i``, which needs a file system with inode flags -- ext4, xfs,
btrfs -- and CAP_LINUX_IMMUTABLE); as anyone else its write permission is
removed. Without either, :class:`StoreFaultUnavailable` says why.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from laif.client.operator import OperatorClient, OperatorError
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.covariance import project
from laif.common.errors import LaifError
from laif.common.geometry import look_at_rotation, matrix_to_quat_wxyz
from laif.common.messages import FingertipObservation, ModelRecord, RepetitionEvent
from laif.common.reference import PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.repetition import CameraMount
from laif.common.service import run_service
from laif.services.fusion.service import FusionService
from laif.services.fusion.settings import FusionSettings
from laif.services.fusion.store import ModelStore, StoreError

LOGGER = logging.getLogger("laif.bench.store_faults")

CELL = "storefaults"
SKILL = "faults"
#: A fixed camera above the scene: no robot states are needed to fuse its observations.
CAMERA_POSITION_M = np.array([0.27, -0.15, 0.55])
SCENE_CENTRE_M = np.array(PIVOT_M)
CAMERA_ROTATION = look_at_rotation(CAMERA_POSITION_M, SCENE_CENTRE_M)


class StoreFaultUnavailable(LaifError):
    """A folder cannot be made unwritable on this machine (the reason says why)."""


@contextmanager
def unwritable(directory: Path) -> Iterator[str]:
    """Make ``directory`` refuse new files, for real and even to root, until the block ends.

    Parameters
    ----------
    directory : an existing folder.

    Yields
    ------
    str
        How: ``"chattr +i"`` (root) or ``"chmod a-w"`` (anyone else).

    Raises
    ------
    StoreFaultUnavailable
        When neither works here (root without ``chattr``, a file system without inode flags...).
    """
    directory = Path(directory)
    if os.geteuid() != 0:
        mode = directory.stat().st_mode
        directory.chmod(mode & ~0o222)
        try:
            yield "chmod a-w"
        finally:
            directory.chmod(mode)
        return
    chattr = shutil.which("chattr")
    if chattr is None:
        raise StoreFaultUnavailable(
            "running as root, which ignores permission bits, and there is no chattr "
            "(e2fsprogs) to make a folder immutable"
        )
    result = subprocess.run([chattr, "+i", str(directory)], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise StoreFaultUnavailable(
            f"chattr +i {directory} failed ({result.stderr.strip() or result.returncode}): "
            "the file system needs inode flags (ext4, xfs, btrfs) and the process "
            "CAP_LINUX_IMMUTABLE"
        )
    try:
        yield "chattr +i"
    finally:
        subprocess.run([chattr, "-i", str(directory)], capture_output=True, check=False)


def unwritable_unavailable_reason(folder: Path) -> str | None:
    """Why :func:`unwritable` cannot work in ``folder`` (tried on a scratch folder), or None if it does."""
    scratch = Path(tempfile.mkdtemp(prefix=".unwritable-probe-", dir=folder))
    try:
        with unwritable(scratch):
            try:
                (scratch / "probe").write_bytes(b"x")
            except OSError:
                return None
            return f"a folder made unwritable in {folder} still takes new files"
    except StoreFaultUnavailable as exc:
        return str(exc)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def observation(stamp_ns: int, point_m: np.ndarray, seq: int) -> FingertipObservation:
    """An exact observation of ``point_m`` (world) by the fixed camera."""
    point_c = CAMERA_ROTATION.T @ (point_m - CAMERA_POSITION_M)
    u, v = project(point_c, ZED2_HD720_PINHOLE)
    return FingertipObservation(
        stamp_ns=stamp_ns,
        frame_id="camera",
        camera="camera",
        seq=seq,
        hand_detected=True,
        hand_score=0.9,
        pixel_uv_px=(float(u), float(v)),
        depth_m=float(point_c[2]),
        intrinsics=ZED2_HD720_PINHOLE,
    )


class _Operator:
    """The bench's side of the bus: the operator client and the fixed camera's observations."""

    def __init__(self, bus: Bus) -> None:
        self.client = OperatorClient(bus, SKILL)
        self.observations = bus.publisher(keys.FINGERTIP.key(CELL, camera="camera"))
        self.seq = 0

    def repetition(self, duration_s: float) -> tuple[int, RepetitionEvent]:
        """One repetition of ``duration_s`` with observations every 20 ms; returns its number and outcome."""
        repetition = self.client.start_repetition().repetition
        started = self.client.wait_for_event(repetition, "started", 5.0)
        end = time.monotonic() + duration_s
        while (now := time.monotonic()) < end:
            elapsed = (time.time_ns() - started.stamp_ns) / 1e9
            point = SCENE_CENTRE_M + 0.05 * np.array([np.cos(3 * elapsed), np.sin(3 * elapsed), 0.0])
            self.seq += 1
            self.observations.put(observation(time.time_ns(), point, self.seq))
            time.sleep(max(0.0, min(0.02, end - now)))
        self.client.stop_repetition()
        return repetition, self.client.wait_for_event(repetition, ("trained", "aborted"), 10.0)


def store_failure_figures(
    folder: Path | None = None,
    repetitions: int = 6,
    failing: tuple[tuple[int, int], ...] = ((2, 3), (5, 5)),
    duration_s: float = 0.3,
) -> dict[str, Any]:
    """Run a fusion service through repetitions while its store fails for some of them; count lost models.

    Parameters
    ----------
    folder : where the store goes (a temporary folder under it); default the system's temporary folder.
    repetitions : how many repetitions are run.
    failing : inclusive ranges of repetitions during which the store's skill folder is unwritable; it is
        writable again before the repetition after each range.
    duration_s : length of each repetition.

    Returns
    -------
    dict
        ``store_failures_lost_models``: trained models that are not on disk and verified at the end (target
        0); ``store_failures``: failed writes seen by the service; ``store_failures_failed_repetitions``:
        repetitions reported ``store_failed``; ``store_failures_trained``: repetitions trained;
        ``store_failures_service_exit``: the service's exit code (0: it never crashed);
        ``store_failures_method``: how the folder was made unwritable.

    Raises
    ------
    StoreFaultUnavailable
        When no folder can be made unwritable here.
    """
    parent = Path(folder) if folder is not None else Path(tempfile.gettempdir())
    with tempfile.TemporaryDirectory(prefix="laif-store-faults-", dir=parent) as scratch:
        reason = unwritable_unavailable_reason(Path(scratch))
        if reason is not None:
            raise StoreFaultUnavailable(reason)
        endpoint = free_loopback_endpoint()
        with router([endpoint]):
            return _run(
                Path(scratch) / "models",
                ZenohSettings(mode="client", connect=[endpoint]),
                repetitions,
                failing,
                duration_s,
            )


def _run(
    store_dir: Path,
    zenoh_settings: ZenohSettings,
    repetitions: int,
    failing: tuple[tuple[int, int], ...],
    duration_s: float,
) -> dict[str, Any]:
    settings = FusionSettings(
        cell=CELL,
        skill=SKILL,
        store_dir=store_dir,
        zenoh=zenoh_settings,
        cameras=[
            CameraMount(
                name="camera",
                mount="fixed",
                position_m=tuple(CAMERA_POSITION_M),  # type: ignore[arg-type]
                quat_wxyz=tuple(matrix_to_quat_wxyz(CAMERA_ROTATION)),
            )
        ],  # type: ignore[arg-type]
        scene_centre_m=tuple(SCENE_CENTRE_M),  # type: ignore[arg-type]
        end={"at_model_duration": False, "on_data": False, "hand_lost_s": 0.0, "max_duration_s": 10.0},
        store_retry_s=0.2,
        log_level="WARNING",
    )
    stop = threading.Event()
    codes: list[int] = []
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            codes.append(run_service(FusionService, settings, stop))
        except BaseException as exc:  # noqa: BLE001 - reported as the figures' failure below
            errors.append(exc)

    service = threading.Thread(target=serve, name="store-faults-fusion", daemon=True)
    service.start()
    trained: dict[int, ModelRecord] = {}
    failed_repetitions: set[int] = set()
    method = ""
    failures = 0
    with open_session(zenoh_settings) as session, Bus(session, CELL, LOGGER) as bus:
        operator = _Operator(bus)
        try:
            _wait(lambda: _answers(operator), 20.0, "the fusion service to answer", errors)
            skill_dir = store_dir / SKILL  # created by the service's writability check at start
            with ExitStack() as fault:
                for index in range(1, repetitions + 1):
                    if any(first == index for first, _ in failing):
                        method = fault.enter_context(unwritable(skill_dir))  # until the range's last repetition
                    failing_now = any(first <= index <= last for first, last in failing)
                    repetition, outcome = operator.repetition(duration_s)
                    if outcome.event == "trained":
                        # Served from memory while not stored: the next repetition and the viewpoint use it.
                        trained[repetition] = operator.client.model(repetition, timeout_s=5.0)
                        if failing_now:
                            operator.client.wait_for_event(repetition, "store_failed", 5.0)
                            failed_repetitions.add(repetition)
                    if any(last == index for _, last in failing):
                        fault.close()  # writable again: the pending models must now reach the disk
            _wait(
                lambda: not operator.client.status(keys.Service.FUSION).details["pending_writes"],
                10.0,
                "the pending writes",
                errors,
            )
            failures = int(operator.client.status(keys.Service.FUSION).details["store_failures"])
        finally:
            stop.set()
            service.join(timeout=10.0)
    if errors:
        raise LaifError(f"store faults bench: the fusion service failed: {errors[0]!r}") from errors[0]
    store = ModelStore(store_dir)
    lost = sum(1 for repetition, record in trained.items() if not _on_disk(store, record))
    return {
        "store_failures_lost_models": lost,
        "store_failures": failures,
        "store_failures_failed_repetitions": len(failed_repetitions),
        "store_failures_trained": len(trained),
        "store_failures_service_exit": codes[0] if codes else None,
        "store_failures_method": method,
    }


def _on_disk(store: ModelStore, record: ModelRecord) -> bool:
    """Whether the store holds ``record`` exactly, verified (checksum, decode, DMP) on loading."""
    try:
        return store.load(record.skill, record.repetition).encode() == record.encode()
    except StoreError:
        return False


def _answers(operator: _Operator) -> bool:
    try:
        operator.client.status(keys.Service.FUSION)
    except OperatorError:
        return False
    return True


def _wait(condition: Any, timeout_s: float, what: str, errors: list[BaseException]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if errors:
            raise LaifError(f"store faults bench: the fusion service failed: {errors[0]!r}") from errors[0]
        if condition():
            return
        time.sleep(0.05)
    raise LaifError(f"store faults bench: timed out after {timeout_s:g} s waiting for {what}")
