"""``laif experiment --viz``: the live view beside the run, launched like any service of a host map.

The run folder gets a one-service host map (``viz.toml``): the launcher
(:class:`laif.deployment.supervisor.Launcher`) starts ``laif viz`` with the run's
cell and Zenoh connection, waits for its liveliness token, reports a start
failure (a busy port names ``viz.port``) and stops it with the run. The demo
adds the same entry (:func:`viz_service`) to its own host map.
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from laif.common.bus import ZenohSettings

DEFAULT_PORT = 8765


def viz_service(port: int, config: Path | None = None, env: dict[str, str] | None = None) -> dict[str, object]:
    """The host-map entry of ``laif viz`` serving on ``port`` (its settings file ``config``, extra ``env``)."""
    service: dict[str, object] = {
        "name": "viz",
        "command": ["laif", "viz"],
        # It imports foxglove-sdk and pinocchio before it serves: an exit before it is alive is a start failure,
        # reported with its last output (a busy port names viz.port).
        "startup_grace_s": 20.0,
        "env": {"LAIF_VIZ__PORT": str(port), **(env or {})},
    }
    if config is not None:
        service["config"] = str(config.resolve())
    return service


def viz_host_map(
    folder: Path,
    cell: str,
    zenoh_settings: ZenohSettings,
    port: int,
    config: Path | None = None,
    host: str = "127.0.0.1",
) -> Path:
    """Write ``folder/viz.toml``: ``laif viz`` on ``cell`` at ``ws://host:port``, its settings file ``config``
    (its defaults without one) with the cell, the Zenoh connection, the host and the port overriding it."""
    service = {
        **viz_service(
            port,
            config,
            {"LAIF_VIZ__CELL": cell, "LAIF_VIZ__HOST": host, "LAIF_VIZ__ZENOH": zenoh_settings.model_dump_json()},
        ),
        "restart": "no",
    }
    document = {"cell": cell, "zenoh": zenoh_settings.model_dump(mode="json", exclude_none=True), "service": [service]}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "viz.toml"
    path.write_text(tomli_w.dumps(document))
    return path
