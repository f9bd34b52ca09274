"""The clock probe: the offset of other hosts' clocks to this one, measured from their services' status replies.

Observations are stamped at capture on their host and fused with the robot
pose at that stamp, so a clock offset between the hosts is a pose error. The
probe is NTP-like: the remote status stamp minus the middle of the round
trip, the best (shortest round trip) of the recent exchanges.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import zenoh

from laif.common import keys
from laif.common.bus import Bus, bounded_payload
from laif.common.errors import InvalidMessage
from laif.common.messages import ServiceStatus
from laif.services.fusion.settings import FusionSettings


class ClockProbe:
    """Probes the services ``settings.clock_probe`` names from a thread; :attr:`offsets` holds the figures.

    ``offsets[service]`` has ``offset_ms`` (positive: its clock is ahead), ``uncertainty_ms`` (half the best
    round trip), ``rtt_ms`` and ``probes`` (how many exchanges the figure is the best of).
    """

    def __init__(self, settings: FusionSettings, bus: Bus, logger: logging.Logger) -> None:
        self.settings = settings
        self.bus = bus
        self.logger = logger
        self.offsets: dict[str, dict[str, float]] = {}
        self._samples: dict[str, deque[tuple[float, float, float]]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fusion-clock-probe", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        probes = 0
        # Quickly at first (a figure within seconds of the start), then every clock_probe_interval_s.
        while not self._stop.wait(
            min(0.5, self.settings.clock_probe_interval_s) if probes < 8 else self.settings.clock_probe_interval_s
        ):
            probes += 1
            for service in self.settings.clock_probe:
                self.probe(service)

    def probe(self, service: str) -> None:
        """One NTP-like exchange with ``service``'s status queryable; keeps the best of the last 8."""
        key = keys.STATUS.key(self.settings.cell, service=service)
        sent = time.time_ns()
        try:
            # Dropped rather than queued behind a congested link (a cut cable to the other host): the probe
            # must never hold up this service's other traffic.
            replies = list(self.bus.session.get(key, timeout=1.0, congestion_control=zenoh.CongestionControl.DROP))
            received = time.time_ns()
            [status] = [
                ServiceStatus.decode(bounded_payload(r.ok.payload, ServiceStatus)) for r in replies if r.ok is not None
            ]
        except (zenoh.ZError, InvalidMessage, ValueError):
            self.bus.counters.add("clock_probe_failures")
            return
        rtt_ms = (received - sent) / 1e6
        offset_ms = (status.stamp_ns - (sent + received) / 2) / 1e6
        samples = self._samples.setdefault(service, deque(maxlen=8))
        samples.append((rtt_ms, offset_ms, time.monotonic()))
        best_rtt, best_offset, _ = min(samples)
        self.offsets[service] = {
            "offset_ms": best_offset,
            "uncertainty_ms": best_rtt / 2,
            "rtt_ms": best_rtt,
            "probes": len(samples),
        }
        if abs(best_offset) - best_rtt / 2 > self.settings.max_clock_offset_ms:
            self._warn(service, best_offset, best_rtt / 2)

    def _warn(self, service: str, offset_ms: float, uncertainty_ms: float) -> None:
        self.bus.counters.add("clock_offset_exceeded")
        self.logger.error(
            "the clock of %s's host is %+.1f ms (+-%.1f) off this host's (more than %.1f ms): "
            "observations are fused with the wrong robot pose; synchronise the clocks "
            "(chrony/PTP, deploy/README.md)",
            service,
            offset_ms,
            uncertainty_ms,
            self.settings.max_clock_offset_ms,
        )
