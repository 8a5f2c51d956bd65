import math

import numpy as np
import pytest

import gyrojax as gj
from gyrojax import units


def test_datasheet_units_reference_values():
    # 1 deg/sqrt(h) = 1/60 deg/s/sqrt(Hz); 1 deg/h = 1/3600 deg/s; 1 deg/h/sqrt(h) = 1/216000
    p = gj.NoiseParams(N=1 / 60, B=1 / 3600, K=1 / 216000, Q=2.0, R=1 / 3600**2)
    ds = units.to_datasheet(p, "deg/s")
    for name in ("N", "B", "K", "R"):
        assert float(getattr(ds, name)) == pytest.approx(1.0, rel=1e-14)
    # the Gauss-Markov rate in deg/h like the bias instability; its correlation time in s
    gm = units.to_datasheet(gj.NoiseParams(G=1 / 3600, Tc=7.0), "deg/s")
    assert float(gm.G) == pytest.approx(1.0, rel=1e-14) and float(gm.Tc) == 7.0
    assert float(ds.Q) == pytest.approx(2.0, rel=1e-14)


@pytest.mark.parametrize("unit", sorted(units.RATE_UNITS))
def test_datasheet_round_trip(unit):
    p = gj.NoiseParams(Q=1e-5, N=[3e-3, 4e-3], B=2e-4, K=1e-5, R=1e-7, f0=0.3, G=5e-4, Tc=20.0)
    back = units.from_datasheet(units.to_datasheet(p, unit), unit)
    for name in ("Q", "N", "B", "K", "R", "f0", "G", "Tc"):
        np.testing.assert_allclose(getattr(back, name), getattr(p, name), rtol=1e-14)


def test_kalibr_matches_euroc_style_numbers():
    # EuRoC's ADIS16448 calibration: 1.6968e-4 rad/s/sqrt(Hz), 1.9393e-5 rad/s^2/sqrt(Hz)
    p = units.from_kalibr(1.6968e-4, 1.9393e-5, "deg/s")
    assert float(p.N) == pytest.approx(1.6968e-4 * 180 / math.pi, rel=1e-14)
    # in datasheet units: 0.583 deg/sqrt(h), near the datasheet's 0.66 deg/sqrt(h)
    assert float(units.to_datasheet(p, "deg/s").N) == pytest.approx(0.5833, rel=1e-3)
    k = units.to_kalibr(p, "deg/s")
    assert float(k["gyroscope_noise_density"]) == pytest.approx(1.6968e-4, rel=1e-14)
    assert float(k["gyroscope_random_walk"]) == pytest.approx(1.9393e-5, rel=1e-14)
    assert set(k) == {"gyroscope_noise_density", "gyroscope_random_walk"}


def test_rate_conversion():
    assert units.convert_rate(1.0, "deg/s", "deg/h") == pytest.approx(3600.0)
    assert units.convert_rate(180.0, "deg/s", "rad/s") == pytest.approx(math.pi)


def test_unknown_unit_is_named():
    with pytest.raises(ValueError, match="unknown rate unit 'furlong/s'"):
        units.to_datasheet(gj.NoiseParams(N=1.0), "furlong/s")
    with pytest.raises(TypeError, match="`gyroscope_noise_density` must be a number"):
        units.from_kalibr("a", 1e-5, "rad/s")
    with pytest.raises(ValueError, match="`Kalibr values.K` must be finite"):
        units.from_kalibr(1e-4, -1e-5, "rad/s")
    with pytest.raises(TypeError, match="a rate unit is a name"):
        units.convert_params(gj.NoiseParams(N=1.0), ["deg/s"], "rad/s")


@pytest.mark.parametrize(("name", "bare", "read"), [
    ("#timestamp [ns]", "timestamp", ("time", "ns")),
    ("w_RS_S_x [rad s^-1]", "w_RS_S_x", ("rate", "rad/s")),
    ("gx (deg/s)", "gx", ("rate", "deg/s")),
    ("gz [°/sec]", "gz", ("rate", "deg/s")),
    ("gx [deg/hr]", "gx", ("rate", "deg/h")),
    ("gx [rad*s^-1]", "gx", ("rate", "rad/s")),
    ("gx [dps]", "gx", ("rate", "deg/s")),
    ("time (us)", "time", ("time", "us")),
    ("a_RS_S_x [m s^-2]", "a_RS_S_x", ("acceleration", "m s^-2")),
    ("ax [m/s²]", "ax", ("acceleration", "m/s²")),
    ("temp [°C]", "temp", ("temperature", "°C")),
    ("gx [LSB]", "gx", ("raw sensor counts", "LSB")),
    ("angle [deg]", "angle", ("angle", "deg")),
    ("gyro (1)", "gyro", None),  # an index, not a unit
    ("gx", "gx", None),
])
def test_header_units(name, bare, read):
    from gyrojax.units import header_unit, split_header_unit

    assert split_header_unit(name)[0] == bare
    assert header_unit(name) == read


def test_the_cli_help_lists_every_rate_unit():
    from gyrojax.cli._options import _UNITS_HELP

    assert all(u in _UNITS_HELP for u in units.RATE_UNITS)


@pytest.mark.parametrize(("name", "read"), [
    ("gyro_rad[0]", ("rate", "rad/s")),  # PX4 sensor_combined
    ("field.angular_velocity.x", ("rate", "rad/s")),  # ROS sensor_msgs/Imu
    ("gx_dps", ("rate", "deg/s")),
    ("gyro_x_deg_h", ("rate", "deg/h")), ("gx_deg_per_hr", ("rate", "deg/h")),
    ("rad_per_hour", ("rate", "rad/h")), ("gyro_x_deg_min", ("rate", "deg/min")),
    ("roll_deg", ("angle", "roll_deg")),  # an angle: no time base, no gyro part
    ("AccX", ("acceleration", "AccX")), ("ax", ("acceleration", "ax")),
    ("AcX", ("acceleration", "AcX")), ("Tmp", ("temperature", "Tmp")),  # MPU-6050 sketches
    ("gyro_raw_x", ("raw sensor counts", "gyro_raw_x")),
    ("angle_rate_x", None), ("gx_temp_comp", None), ("gyro_mag", None),  # gyros all the same
    ("NS", None), ("TimeUS", None),  # time units are read from the --time column's name only
    ("field.linear_acceleration.x", ("acceleration", "field.linear_acceleration.x")),
    ("temp", ("temperature", "temp")),
    ("angle_deg", ("angle", "angle_deg")),
    ("gx", None), ("radius", None), ("status", None),
    ("GyrX", ("rate", "rad/s")), ("GyrZ", ("rate", "rad/s")),  # ArduPilot IMU / GYR
])
def test_name_units(name, read):
    assert units.name_unit(name) == read


def test_ardupilot_imu_fields_are_read_only_in_its_layout():
    """'T' is a temperature in ArduPilot's IMU message (GyrX, GyrY, GyrZ alongside), and
    nothing in a file without them (a time column may be called t)."""
    imu = ["timestamp", "TimeUS", "I", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ", "EG",
           "EA", "T", "GH", "AH", "GHz", "AHz"]
    assert units.ardupilot_field("T", imu) == "temperatures"
    assert units.ardupilot_field("I", imu) == "IMU instance numbers"
    assert units.ardupilot_field("GyrX", imu) is None
    assert units.ardupilot_field("T", ["T", "gx", "gy"]) is None


def test_time_column_name_units():
    for name, unit in [("TimeUS", "us"), ("t_ms", "ms"), ("millis", "ms"), ("time_ns", "ns")]:
        assert units.name_unit(name, time_column=True) == ("time", unit)
    assert units.name_unit("timestamp", time_column=True) is None


def test_rate_unit_spellings():
    for written, unit in [("rad/sec", "rad/s"), ("dps", "deg/s"), ("deg/hr", "deg/h"),
                          ("°/s", "deg/s"), ("mdps", "mdeg/s"), ("µrad/s", "urad/s")]:
        assert units.canonical_rate_unit(written) == unit
    with pytest.raises(ValueError, match="unknown rate unit 'furlong/s'"):
        units.canonical_rate_unit("furlong/s")
    # the new units convert like the others: 1000 mdps = 1 deg/s, 1 rps = 360 deg/s
    assert units.convert_rate(1000.0, "mdeg/s", "deg/s") == pytest.approx(1.0)
    assert units.convert_rate(1.0, "rps", "deg/s") == pytest.approx(360.0)
