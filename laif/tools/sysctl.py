"""The lab machines' kernel settings (``deploy/lab/sysctl/``): read, checked, and what they mean for a cut link."""

from __future__ import annotations

from pathlib import Path

from laif.common.errors import SettingsError
from laif.deploy import DEPLOY

#: Both lab machines' settings for the lab link (a sysctl.d file; docs/lab.md).
LAB_LINK_SYSCTL = DEPLOY / "lab" / "sysctl" / "90-laif-lab-link.conf"
#: The settings a LAIF sysctl file may hold and the values accepted (the kernel's own range).
KNOWN_SETTINGS = {"net.ipv4.tcp_retries2": range(1, 256)}
#: Linux's smallest and largest retransmission timeouts (TCP_RTO_MIN, TCP_RTO_MAX), ms (the kernel counts in ms).
TCP_RTO_MIN_MS, TCP_RTO_MAX_MS = 200, 120_000


def read_sysctl_conf(path: Path) -> dict[str, int]:
    """The settings of a sysctl.d file, by name; a bad line raises :class:`SettingsError` naming file, line and value.

    Only :data:`KNOWN_SETTINGS` are accepted, so that a typo cannot leave the
    kernel's default in place unnoticed.
    """
    try:
        text = path.read_text()
    except OSError as exc:
        raise SettingsError(f"sysctl file {path}: {exc.strerror or exc}") from None
    settings: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        where = f"{path}:{number}"
        name, equals, value = (part.strip() for part in line.partition("="))
        if not equals:
            raise SettingsError(f"{where}: expected 'setting = value', got {line!r}")
        name = name.replace("/", ".")
        if name not in KNOWN_SETTINGS:
            raise SettingsError(f"{where}: unknown setting {name!r} (known: {', '.join(sorted(KNOWN_SETTINGS))})")
        accepted = KNOWN_SETTINGS[name]
        try:
            settings[name] = int(value)
        except ValueError:
            raise SettingsError(f"{where}: setting {name} = {value!r} is not an integer") from None
        if settings[name] not in accepted:
            raise SettingsError(
                f"{where}: setting {name} = {settings[name]} is outside {accepted.start}..{accepted.stop - 1}"
            )
    return settings


def tcp_retries2_timeout_s(retries2: int) -> float:
    """The time ``net.ipv4.tcp_retries2`` allows a segment's retransmissions, s (the kernel's ``tcp_model_timeout``).

    The retransmission timeout doubling from TCP_RTO_MIN, then constant at
    TCP_RTO_MAX (Documentation/networking/ip-sysctl.rst: 924.6 s for the
    default, 15).
    """
    return _allowance_ms(retries2) / 1000


def tcp_give_up_s(retries2: int, rto_ms: int = TCP_RTO_MIN_MS) -> float:
    """From a segment's first transmission to the reset of its connection when every copy of it is lost, s.

    The kernel checks the allowance (:func:`tcp_retries2_timeout_s`) only when
    its retransmission timer fires, and counts it from the first
    retransmission, one timeout ``rto_ms`` after the segment was sent (on a
    LAN the timeout is at its 200 ms minimum); the timer then backs off,
    doubling up to TCP_RTO_MAX.
    """
    allowance = _allowance_ms(retries2)
    first_retransmission = now = interval = rto_ms
    while now - first_retransmission < allowance:
        interval = min(2 * interval, TCP_RTO_MAX_MS)
        now += interval
    return now / 1000


def _allowance_ms(retries2: int) -> int:
    doublings = (TCP_RTO_MAX_MS // TCP_RTO_MIN_MS).bit_length() - 1  # ilog2, as the kernel's
    if retries2 <= doublings:
        return ((2 << retries2) - 1) * TCP_RTO_MIN_MS
    return ((2 << doublings) - 1) * TCP_RTO_MIN_MS + (retries2 - doublings) * TCP_RTO_MAX_MS
