"""What every IMU log reader names its columns: `timestamp`, `gyro_x`, `gyro_y`, `gyro_z`
[rad/s] and `accel_x`, `accel_y`, `accel_z` [m/s^2], whatever the format calls them (ROS's
`angular_velocity.x`, PX4's `gyro_rad[0]`, EuRoC's `w_RS_S_x [rad s^-1]`), so that every JSON,
table and plot speaks of the same channels."""

import importlib

GYRO = ("gyro_x", "gyro_y", "gyro_z")
ACCEL = ("accel_x", "accel_y", "accel_z")
TIME = "timestamp"

GYRO_UNIT = ("rate", "rad/s")
ACCEL_UNIT = ("acceleration", "m/s^2")


def imu_units(names, time_unit: str) -> dict:
    """The (kind, unit) of each IMU column among `names` (see `gyrojax.units.header_unit`)."""
    units = {TIME: ("time", time_unit), **dict.fromkeys(GYRO, GYRO_UNIT),
             **dict.fromkeys(ACCEL, ACCEL_UNIT)}
    return {n: units[n] for n in names if n in units}


def optional(module: str, what: str):
    """Import `module`, which reading `what` needs; without it, an error naming the extra that
    installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"reading {what} needs the {module!r} package: pip install "
                         "'gyrojax[logs]'") from None
