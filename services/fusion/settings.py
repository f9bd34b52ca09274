"""The settings of ``laif fusion``: :class:`FusionSettings`."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from laif.common.repetition import RepetitionSettings
from laif.common.service import ServiceSettings
from laif.common.stamps import DEFAULT_MAX_STAMP_OFFSET_S


class FusionSettings(ServiceSettings, RepetitionSettings):
    """Settings of ``laif fusion`` (TOML file plus ``LAIF_FUSION__...`` environment overrides).

    The repetition's own (the tick grid, the noise model, the alignment, the end, the DMP) are those of
    :class:`~laif.common.repetition.RepetitionSettings`, inherited as top-level fields and sections.
    """

    skill: str = Field(default="default", pattern=r"^[A-Za-z0-9_.\-]+$")
    store_dir: Path = Field(default=Path("models"), description="The model store; must be writable (checked at start).")
    store_retry_s: float = Field(
        default=5.0,
        gt=0,
        description="How often a trained model the store could not write is written again (it is kept in memory "
        "and served meanwhile, and also written again at every repetition end).",
    )
    lag_s: float = Field(default=0.03, ge=0, description="How far behind real time the tick grid runs.")
    max_lag_s: float = Field(default=0.05, gt=0, description="A tick fused later than this missed real time.")
    enough_size_improvement: float = Field(
        default=0.25,
        ge=0,
        le=1,
        description="Without the person's spread: after a repetition, say that another would add little when the "
        "uncertainty ellipsoid's size ((det P)^(1/6)) shrank by less than this fraction from the previous "
        "one (the paper stopped at three repetitions on this cue; see laif.common.progress).",
    )
    enough_skill_to_spread: float = Field(
        default=1.0,
        gt=0,
        description="With the person's spread estimated, say that another repetition would add little once the "
        "skill's uncertainty has fallen below this fraction of the person's spread (laif.common.progress).",
    )
    publish_every_ticks: int = Field(default=10, ge=1)
    auto_start: bool = Field(default=False, description="Start when the hand is seen after a move to the start pose.")
    pose_wait_s: float = Field(
        default=0.25,
        ge=0,
        description="Ticks are fused only once a robot state past them has arrived (poses interpolated, never "
        "extrapolated: deterministic replay), waiting at most this long for a silent robot; 0: no wait.",
    )
    follow_events: bool = Field(
        default=False,
        description="Replay mode: start and stop repetitions at the stamps of the repetition events on the bus "
        "(e.g. `laif replay`), apply the live run's late arrivals (the recorded fusion status `laif "
        "replay` puts before each start) and run the tick grid on the robot-state clock; commands are "
        "refused.",
    )
    follow_delay_s: float = Field(
        default=1.0,
        ge=0,
        description="Replay mode: how far the tick grid stays behind the robot-state clock "
        "until the repetition's stop event has arrived.",
    )
    clock_probe: list[str] = Field(
        default_factory=list,
        description="Services on other hosts (e.g. ['perception']) whose clock offset to this host is measured "
        "from their status replies (NTP-like: remote stamp minus the middle of the round trip, best "
        "of the recent probes) and reported in the status: observations are stamped at capture on "
        "their host and fused with the robot pose at that stamp, so an offset is a pose error.",
    )
    clock_probe_interval_s: float = Field(default=2.0, gt=0)
    max_clock_offset_ms: float = Field(default=2.0, gt=0, description="A larger measured offset is logged as an error.")
    max_future_stamp_s: float = Field(
        default=DEFAULT_MAX_STAMP_OFFSET_S,
        gt=0,
        le=60.0,
        description="An observation stamped further than this ahead of this host's clock is refused and counted "
        "(future_observations), as the robot bridge refuses commands (laif.common.stamps).",
    )
