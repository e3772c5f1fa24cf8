"""Small enumerations shared by several message types (integer codes on the wire)."""

from enum import IntEnum, IntFlag


class ConeColour(IntEnum):
    """Cone class as in the FS rules: blue left, yellow right, orange for lanes, big orange at timing lines."""

    UNKNOWN = 0
    BLUE = 1
    YELLOW = 2
    ORANGE = 3
    BIG_ORANGE = 4


class GnssFixType(IntEnum):
    """VN-300 GNSS fix field (protocols.md section 1), extended by RTK profiles of the simulator."""

    NONE = 0
    TIME_ONLY = 1
    FIX_2D = 2
    FIX_3D = 3
    SBAS = 4
    RTK_FLOAT = 7
    RTK_FIXED = 8


class StateFlags(IntFlag):
    """Health bits of VehicleState.flags: which inputs the estimate currently lacks or distrusts."""

    NOT_INITIALISED = 1 << 0
    IMU_TIMEOUT = 1 << 1
    GNSS1_TIMEOUT = 1 << 2
    GNSS2_TIMEOUT = 1 << 3
    HEADING_TIMEOUT = 1 << 4
    CORREVIT_TIMEOUT = 1 << 5
    WHEELS_TIMEOUT = 1 << 6
    DEAD_RECKONING = 1 << 7  # no GNSS position fused within the timeout
    WHEEL_SLIP = 1 << 8  # at least one wheel disagrees with the Correvit
    GNSS_OUTLIER = 1 << 9  # the last GNSS fix was rejected by the gate
    LIDAR_ODOM_TIMEOUT = 1 << 10
