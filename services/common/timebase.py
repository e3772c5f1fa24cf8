"""The global time base: GPS time as integer nanoseconds since the GPS epoch (1980-01-06 00:00:00 UTC).

Every `header.stamp` in the system is on this base (thesis 3.2). Devices with their own clocks are mapped onto it
by an estimated offset and drift (see the gateway's clock sync and the lidar's packet times).
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000
WEEK_NS = 604_800 * NS_PER_S
GPS_UTC_LEAP_S = 18  # GPS - UTC since 2017-01-01
# Unix time of the GPS epoch, for printing stamps as calendar dates.
GPS_EPOCH_UNIX_S = 315_964_800


def gps_ns(week: int, tow_ns: int) -> int:
    """GPS week number and time of week (ns) -> stamp on the global time base."""
    if week < 0 or not 0 <= tow_ns < WEEK_NS:
        raise ValueError(f"invalid GPS time: week={week} tow_ns={tow_ns}")
    return week * WEEK_NS + tow_ns


def week_tow(stamp_ns: int) -> tuple[int, int]:
    """Stamp on the global time base -> (GPS week, time of week in ns)."""
    if stamp_ns < 0:
        raise ValueError(f"negative GPS stamp {stamp_ns}")
    return stamp_ns // WEEK_NS, stamp_ns % WEEK_NS


def unix_to_gps_ns(unix_ns: int) -> int:
    """Unix (UTC) time in ns -> GPS ns, with the current leap second count."""
    return unix_ns - GPS_EPOCH_UNIX_S * NS_PER_S + GPS_UTC_LEAP_S * NS_PER_S


def gps_to_unix_ns(stamp_ns: int) -> int:
    """GPS ns -> Unix (UTC) ns."""
    return stamp_ns + GPS_EPOCH_UNIX_S * NS_PER_S - GPS_UTC_LEAP_S * NS_PER_S


# Default start of a simulated run: 2026-06-01 12:00:00 UTC on the GPS base (a fixed, reproducible instant).
SIM_EPOCH_NS = unix_to_gps_ns(1_780_315_200 * NS_PER_S)
