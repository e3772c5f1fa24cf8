"""This project's VN-300 binary output configuration (registers 75/76/77), shared by the ins service and the
simulator's wire (`services.sim.wire_vn300`, whose docstring states the whole convention).

IMU rate 800 Hz; output rate = 800 Hz / rate divisor. The IMU output carries the *uncompensated* IMU values
(factory calibration only, no bias estimate of the VN-300's own Kalman filter), so the project's EKF stays
independent of the INS it is compared against.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.ins.vn300_ascii import binary_output_command

IMU_RATE_HZ = 800
ASYNC_MODE = 1  # serial port 1


@dataclass(frozen=True, slots=True)
class OutputConfig:
    register: int
    rate_divisor: int
    selection: tuple[tuple[str, tuple[str, ...]], ...]

    @property
    def rate_hz(self) -> float:
        return IMU_RATE_HZ / self.rate_divisor

    @property
    def keys(self) -> tuple[tuple[str, str], ...]:
        return tuple((g, f) for g, names in self.selection for f in names)

    def command(self, checksum: str = "xor8") -> bytes:
        return binary_output_command(self.register, ASYNC_MODE, self.rate_divisor, self.selection, checksum)


_GNSS = ("tow", "week", "num_sats", "fix", "pos_lla", "vel_ned", "pos_u")

OUTPUT_IMU = OutputConfig(
    75, 1, (("common", ("time_gps", "imu")), ("imu", ("uncomp_mag", "temp", "pres")))
)
OUTPUT_INS = OutputConfig(
    76,
    2,
    (
        ("common", ("time_gps", "yaw_pitch_roll", "position", "velocity", "ins_status")),
        ("ins", ("pos_u", "vel_u")),
    ),
)
OUTPUT_GNSS = OutputConfig(
    77,
    80,
    (
        ("time", ("time_gps",)),
        ("gnss1", _GNSS),
        ("attitude", ("yaw_pitch_roll", "ypr_u")),
        ("gnss2", _GNSS),
    ),
)
OUTPUTS = (OUTPUT_IMU, OUTPUT_INS, OUTPUT_GNSS)


def register_commands(checksum: str = "xor8") -> list[bytes]:
    """The three `$VNWRG,75/76/77,...` commands that configure the outputs above."""
    return [o.command(checksum) for o in OUTPUTS]
