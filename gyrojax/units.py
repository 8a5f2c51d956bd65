"""Unit conversions between rate and acceleration units, datasheet units and Kalibr's SI
noise parameters.

The library computes in the data's unit `u` and seconds (see `NoiseParams`): an angular rate
(a gyro) or an acceleration (an accelerometer; the same Allan variance, fit and intervals).
A unit's kind (`unit_kind`) says which. Gyro datasheets quote N in deg/sqrt(h), B in deg/h, K
in deg/h/sqrt(h); accelerometer datasheets the velocity random walk N in m/s/sqrt(h), the bias
instability B in ug (micro-g, g = 9.80665 m/s^2) and the acceleration random walk K in
m/s/h/sqrt(h). Kalibr's `imu.yaml` wants continuous-time SI: `gyroscope_noise_density` = N
[rad/s/sqrt(Hz)], `gyroscope_random_walk` = K [rad/s^2/sqrt(Hz)], `accelerometer_noise_density`
= N [m/s^2/sqrt(Hz)], `accelerometer_random_walk` = K [m/s^3/sqrt(Hz)] (random walks, never
the bias instability B).
"""

import math

import jax.numpy as jnp

from ._noise import NoiseParams, check_params

# Radians per second in one unit of each supported rate unit.
RATE_UNITS = {
    "rad/s": 1.0,
    "mrad/s": 1e-3,
    "deg/s": math.pi / 180.0,
    "deg/h": math.pi / 180.0 / 3600.0,
    "rad/h": 1.0 / 3600.0,
    "rpm": 2.0 * math.pi / 60.0,
    "urad/s": 1e-6,
    "mdeg/s": 1e-3 * math.pi / 180.0,  # ST's mdps
    "deg/min": math.pi / 180.0 / 60.0,
    "rps": 2.0 * math.pi,  # revolutions per second
}

STANDARD_GRAVITY = 9.80665  # [m/s^2]
# Metres per second squared in one unit of each supported acceleration unit.
ACCEL_UNITS = {
    "m/s^2": 1.0,
    "mm/s^2": 1e-3,
    "g": STANDARD_GRAVITY,
    "mg": 1e-3 * STANDARD_GRAVITY,
    "ug": 1e-6 * STANDARD_GRAVITY,
    "ft/s^2": 0.3048,
    "gal": 0.01,  # cm/s^2
}

# Units of each field after `to_datasheet`, for a gyro (`ACCEL_DATASHEET_UNITS`: an
# accelerometer).
DATASHEET_UNITS = {
    "Q": "deg",
    "N": "deg/sqrt(h)",
    "B": "deg/h",
    "K": "deg/h/sqrt(h)",
    "R": "deg/h^2",
    "G": "deg/h",
    "f0": "Hz",
    "Tc": "s",
}

ACCEL_DATASHEET_UNITS = {
    "Q": "m/s",
    "N": "m/s/sqrt(h)",
    "B": "ug",
    "K": "m/s/h/sqrt(h)",
    "R": "m/s/h^2",
    "G": "ug",
    "f0": "Hz",
    "Tc": "s",
}

# Datasheet value per m/s^2-based value of each field: N [m/s/sqrt(s)] * 60 = N [m/s/sqrt(h)],
# B [m/s^2] / 9.80665e-6 = B [ug], K [m/s^2/sqrt(s)] * 3600 * 60 = K [m/s/h/sqrt(h)], ...
_ACCEL_DATASHEET_FROM_SI = {
    "Q": 1.0,
    "N": 60.0,
    "B": 1.0 / ACCEL_UNITS["ug"],
    "K": 3600.0 * 60.0,
    "R": 3600.0**2,
    "G": 1.0 / ACCEL_UNITS["ug"],
}

# Datasheet value per deg/s-based value of each field: N [deg/sqrt(s)] * 60 = N [deg/sqrt(h)], ...
_DATASHEET_FROM_DEG_S = {
    "Q": 1.0,
    "N": 60.0,
    "B": 3600.0,
    "K": 3600.0 * 60.0,
    "R": 3600.0**2,
    "G": 3600.0,
}


def rate_factor(unit: str) -> float:
    """Radians per second in one `unit`; a clear error names the unknown unit."""
    if not isinstance(unit, str):
        raise TypeError(f"a rate unit is a name such as 'deg/s', got {unit!r}")
    try:
        return RATE_UNITS[unit]
    except KeyError:
        raise ValueError(
            f"unknown rate unit {unit!r}; known units: {', '.join(RATE_UNITS)}"
        ) from None


def unit_kind(unit: str) -> str:
    """"rate" for an angular-rate unit (`RATE_UNITS`), "acceleration" for an acceleration
    unit (`ACCEL_UNITS`); an unknown unit is an error listing both."""
    if isinstance(unit, str) and unit in ACCEL_UNITS:
        return "acceleration"
    if isinstance(unit, str) and unit not in RATE_UNITS:
        raise ValueError(f"unknown rate unit {unit!r}; known units: {', '.join(RATE_UNITS)} "
                         f"(and for accelerometers {', '.join(ACCEL_UNITS)})")
    rate_factor(unit)
    return "rate"


def si_factor(unit: str) -> float:
    """SI units (rad/s, or m/s^2 for an acceleration unit) in one `unit`."""
    return ACCEL_UNITS[unit] if unit_kind(unit) == "acceleration" else RATE_UNITS[unit]


def si_unit(unit: str) -> str:
    """The SI unit of `unit`'s kind: rad/s or m/s^2."""
    return "m/s^2" if unit_kind(unit) == "acceleration" else "rad/s"


def _ratio(from_unit: str, to_unit: str) -> float:
    if unit_kind(from_unit) != unit_kind(to_unit):
        raise ValueError(f"cannot convert {from_unit} ({unit_kind(from_unit)}) to {to_unit} "
                         f"({unit_kind(to_unit)})")
    return si_factor(from_unit) / si_factor(to_unit)


def convert_rate(value, from_unit: str, to_unit: str):
    """Convert a rate (or any quantity linear in the rate unit) between rate units; or an
    acceleration between acceleration units."""
    return value * _ratio(from_unit, to_unit)


def datasheet_units(unit: str) -> dict:
    """The datasheet unit of each field for data in `unit`: `DATASHEET_UNITS` for a rate,
    `ACCEL_DATASHEET_UNITS` for an acceleration."""
    return ACCEL_DATASHEET_UNITS if unit_kind(unit) == "acceleration" else DATASHEET_UNITS


def convert_params(params: NoiseParams, from_unit: str, to_unit: str) -> NoiseParams:
    """Re-express noise parameters given in `from_unit` in `to_unit` (f0 and Tc are
    unchanged); both rate units, or both acceleration units."""
    s = _ratio(from_unit, to_unit)
    return NoiseParams(
        Q=params.Q * s, N=params.N * s, B=params.B * s, K=params.K * s, R=params.R * s,
        G=params.G * s, f0=params.f0, Tc=params.Tc,
    )


def _datasheet_basis(unit: str) -> tuple[str, dict]:
    """The unit the datasheet factors apply to, and the factors."""
    if unit_kind(unit) == "acceleration":
        return "m/s^2", _ACCEL_DATASHEET_FROM_SI
    return "deg/s", _DATASHEET_FROM_DEG_S


def to_datasheet(params: NoiseParams, unit: str) -> NoiseParams:
    """Noise parameters in `unit` and seconds -> datasheet units (`datasheet_units(unit)`:
    deg/sqrt(h), deg/h, ... for a gyro; m/s/sqrt(h), ug, ... for an accelerometer)."""
    basis, factors = _datasheet_basis(unit)
    p = convert_params(params, unit, basis)
    return NoiseParams(**{t: getattr(p, t) * k for t, k in factors.items()}, f0=p.f0, Tc=p.Tc)


def from_datasheet(params: NoiseParams, unit: str) -> NoiseParams:
    """Datasheet-unit noise parameters -> `unit` and seconds (inverse of `to_datasheet`)."""
    basis, factors = _datasheet_basis(unit)
    p = NoiseParams(**{t: getattr(params, t) / k for t, k in factors.items()}, f0=params.f0,
                    Tc=params.Tc)
    return convert_params(p, basis, unit)


def kalibr_names(unit: str) -> tuple[str, str]:
    """Kalibr's names of N and K for data in `unit`: gyroscope_... or accelerometer_..."""
    sensor = "accelerometer" if unit_kind(unit) == "acceleration" else "gyroscope"
    return f"{sensor}_noise_density", f"{sensor}_random_walk"


def kalibr_units(unit: str) -> tuple[str, str]:
    """The SI units of Kalibr's noise density and random walk for data in `unit`."""
    if unit_kind(unit) == "acceleration":
        return "m/s^2/sqrt(Hz)", "m/s^3/sqrt(Hz)"
    return "rad/s/sqrt(Hz)", "rad/s^2/sqrt(Hz)"


def to_kalibr(params: NoiseParams, unit: str) -> dict:
    """Kalibr's continuous-time noise: for a gyro N [rad/s/sqrt(Hz)] and K [rad/s^2/sqrt(Hz)]
    as `gyroscope_noise_density` and `gyroscope_random_walk`; for an accelerometer (`unit` an
    acceleration) N [m/s^2/sqrt(Hz)] and K [m/s^3/sqrt(Hz)] as `accelerometer_...`.

    The discrete-time standard deviations Kalibr derives are density / sqrt(dt) for the white
    noise and density * sqrt(dt) for the random walk.
    """
    p = convert_params(params, unit, si_unit(unit))
    density, walk = kalibr_names(unit)
    return {density: p.N, walk: p.K}


def from_kalibr(gyroscope_noise_density, gyroscope_random_walk, unit: str) -> NoiseParams:
    """Kalibr's SI gyro noise -> `NoiseParams` in `unit` (only N and K are set)."""
    values = {"gyroscope_noise_density": gyroscope_noise_density,
              "gyroscope_random_walk": gyroscope_random_walk}
    for name, v in values.items():
        try:
            values[name] = jnp.asarray(v, dtype=jnp.float64)
        except (TypeError, ValueError):
            raise TypeError(f"`{name}` must be a number [SI], got {v!r}") from None
    p = NoiseParams(N=values["gyroscope_noise_density"], K=values["gyroscope_random_walk"])
    check_params(p, "Kalibr values")
    return convert_params(p, "rad/s", unit)


# Units a log's column header may give in brackets, after `_normalise_unit`. Rate units map to
# their `RATE_UNITS` name, times to `_clock.TIME_UNITS`'; the rest only say what a column is
# not: an angular rate.
_HEADER_RATES = {
    **{u: u for u in RATE_UNITS}, "dps": "deg/s", "dph": "deg/h", "mdps": "mdeg/s",
    "rev/s": "rps", "rev/min": "rpm", "r/min": "rpm",
}
_HEADER_TIMES = {"s": "s", "ms": "ms", "us": "us", "ns": "ns"}
_HEADER_OTHER = {
    "acceleration": ("m/s^2", "m/s2", "m/s²", "mm/s^2", "mm/s2", "g", "mg", "ug", "ft/s^2",
                     "ft/s2", "gal"),
    "angular acceleration": ("rad/s^2", "deg/s^2", "rad/s2", "deg/s2", "rad/s²", "deg/s²"),
    "angle": ("deg", "rad", "mrad", "arcsec", "arcmin"),
    "temperature": ("degc", "c", "k", "degf"),
    "magnetic field": ("t", "ut", "nt", "gauss", "mgauss"),
    "raw sensor counts": ("lsb", "count", "counts", "raw", "adc", "digits"),
}


def _normalise_unit(text: str) -> str:
    """'rad s^-1', 'rad*s^-1', '°/sec', 'deg/hr', 'm s^-2' -> 'rad/s', 'deg/s', 'deg/h',
    'm/s^2': lower case, no spaces, negative powers as divisions."""
    import re

    t = text.strip().lower().replace("°", "deg").replace("⁻¹", "^-1").replace("⁻²", "^-2")
    t = t.replace("\u00b5", "u").replace("\u03bc", "u")  # micro sign and Greek mu
    t = re.sub(r"\bdeg(rees?|s)?\b", "deg", t)
    t = re.sub(r"\bsec(onds?|s)?\b", "s", t)
    t = re.sub(r"\b(hr|hour|hours)\b", "h", t)
    t = re.sub(r"[\s*.·]*\b([sh])\^?-1\b", r"/\1", t)
    t = re.sub(r"[\s*.·]*\bs\^?-2\b", "/s^2", t)
    return re.sub(r"\s+", "", t)


def split_header_unit(name: str) -> tuple[str, str | None]:
    """A column header's bare name and the unit it gives in trailing brackets:
    '#timestamp [ns]' -> ('timestamp', 'ns'), 'w_RS_S_x [rad s^-1]' -> ('w_RS_S_x',
    'rad s^-1'), 'gx (deg/s)' -> ('gx', 'deg/s'), 'gx' -> ('gx', None). A leading '#' or '%'
    (the comment mark of EuRoC and ROS headers) is not part of the name."""
    bare, unit, _ = _split_brackets(name)
    return bare, unit


def _split_brackets(name: str) -> tuple[str, str | None, str | None]:
    """`split_header_unit` and the kind of bracket, '[', '(' or '{' (None without one)."""
    s = name.strip().lstrip("#%").strip()
    for opening, closing in ("[]", "()", "{}"):
        if s.endswith(closing) and opening in s:
            cut = s.rindex(opening)
            if cut > 0:
                return s[:cut].strip(" _-"), s[cut + 1:-1].strip(), opening
    return s, None, None


def header_unit(name: str) -> tuple[str, str] | None:
    """What a column's header says its unit is: ("rate", a `RATE_UNITS` name), ("time", one of
    s, ms, us, ns), or (what else it measures, the unit as written) for accelerations, angles,
    temperatures, magnetic fields and raw counts; None where the header gives no unit this
    knows (an index in brackets, say), and ("unknown", the unit as written) where the brackets
    hold what looks like a unit this does not know ('[mm/s]', '[rad s^-3]'). One letter in
    round or curly brackets is an argument, not a unit (`w(t)`, `x(k)`), except '(s)'."""
    _, written, bracket = _split_brackets(name)
    if not written:
        return None
    unit = _normalise_unit(written)
    if bracket != "[" and len(unit) == 1 and unit != "s":
        return None
    if unit in _HEADER_RATES:
        return "rate", _HEADER_RATES[unit]
    if unit in _HEADER_TIMES:
        return "time", _HEADER_TIMES[unit]
    for kind, known in _HEADER_OTHER.items():
        if unit in known:
            return kind, written
    if "/" in unit or "^" in unit:
        return "unknown", written
    return None


def _name_tokens(name: str) -> list[str]:
    """'gyro_rad[0]' -> ['gyro', 'rad', '0'], 'TimeUS' -> ['time', 'us'], 'AccX' -> ['acc',
    'x'], 'field.angular_velocity.x' -> ['field', 'angular', 'velocity', 'x']."""
    import re

    camel = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", name)
    return [t for t in re.split(r"[^A-Za-z0-9]+", camel.lower()) if t]


_NAME_TIME_UNITS = {
    "us": "us", "usec": "us", "micros": "us", "microseconds": "us",
    "ms": "ms", "msec": "ms", "millis": "ms", "milliseconds": "ms",
    "ns": "ns", "nsec": "ns", "nanos": "ns", "nanoseconds": "ns",
}
_NAME_SENSORS = {
    "acc": "acceleration", "accel": "acceleration", "accelerometer": "acceleration",
    "acceleration": "acceleration", "mag": "magnetic field", "magnetometer": "magnetic field",
    "temp": "temperature", "temperature": "temperature", "baro": "pressure",
    "pressure": "pressure", "orientation": "orientation", "quat": "orientation",
    "quaternion": "orientation", "angle": "angle", "tmp": "temperature", "accl": "acceleration",
}


_GYRO_TOKENS = {"gyro", "gyr", "gyroscope", "gyros", "rate", "rates", "omega", "angvel", "gx",
                "gy", "gz", "wx", "wy", "wz"}
_PER = {"s": "s", "sec": "s", "ps": "s", "h": "h", "hr": "h", "hour": "h", "ph": "h",
        "min": "min", "pm": "min"}
_SHORT_SENSORS = {  # whole names: ax, ay, az (accelerometer), mx (magnetometer), ...
    **dict.fromkeys(("ax", "ay", "az", "accx", "accy", "accz"), "acceleration"),
    **dict.fromkeys(("mx", "my", "mz", "magx", "magy", "magz"), "magnetic field"),
}


ARDUPILOT_GYRO = ("GyrX", "GyrY", "GyrZ")
ARDUPILOT_IMU_FIELDS = {  # ArduPilot's IMU message besides TimeUS, GyrX..Z and AccX..Z
    "I": "IMU instance numbers", "EG": "gyro error counts", "EA": "accelerometer error counts",
    "T": "temperatures", "GH": "gyro health flags", "AH": "accelerometer health flags",
    "GHz": "gyro sample rates", "AHz": "accelerometer sample rates"}


def ardupilot_field(name: str, names) -> str | None:
    """What column `name` holds where the columns `names` are an ArduPilot IMU message
    (`GyrX`, `GyrY`, `GyrZ` among them, as `mavlogdump.py --format csv` writes them): one of
    `ARDUPILOT_IMU_FIELDS` ('T' is the IMU's temperature there), else None."""
    if not set(ARDUPILOT_GYRO) <= set(names):
        return None
    return ARDUPILOT_IMU_FIELDS.get(name)


def name_unit(name: str, time_column: bool = False) -> tuple[str, str] | None:
    """What a column's *name* says, by the conventions of common logs, where its header gives
    no bracketed unit:

    - ("rate", unit) for ROS's `angular_velocity` (sensor_msgs/Imu: rad/s by definition), a
      `rad` or `deg` part followed by a time base (`gx_rad_s`, `gyro_x_deg_h`,
      `rad_per_hour`: rad/s, deg/h, rad/h), `dps`/`dph`, PX4's `gyro_rad[0]` (a gyro's
      `rad`: rad/s) and ArduPilot's `GyrX`, `GyrY`, `GyrZ` (IMU and GYR messages: rad/s);
    - ("angle", name) for a `deg` or `rad` part without one (`roll_deg`);
    - (what else it measures, the name) for accelerometer, magnetometer, temperature,
      pressure, orientation, angle and raw-count columns (`AccX`, `ax`, `Tmp`,
      `accelerometer_m_s2[0]`, `field.linear_acceleration.x`, `gyro_raw_x`), unless a part
      says gyro or rate (`angle_rate_x`, `gx_temp_comp`, `gyro_mag`);
    - with `time_column`, ("time", unit) for a last part us/ms/ns (ArduPilot's `TimeUS`,
      `t_ms`, `millis`);
    - else None."""
    tokens = _name_tokens(split_header_unit(name)[0])
    if not tokens:
        return None
    if time_column:
        return ("time", _NAME_TIME_UNITS[tokens[-1]]) if tokens[-1] in _NAME_TIME_UNITS else None
    gyro = any(t in _GYRO_TOKENS or t.startswith("gyr") for t in tokens)
    if name in ARDUPILOT_GYRO:
        return "rate", "rad/s"
    if "angular" in tokens and "velocity" in tokens:
        return "rate", "rad/s"
    if "dps" in tokens:
        return "rate", "deg/s"
    if "dph" in tokens:
        return "rate", "deg/h"
    for angle in ("rad", "deg", "rads", "degs"):
        if angle in tokens:
            after = [t for t in tokens[tokens.index(angle) + 1:] if t != "per"]
            base = _PER.get(after[0]) if after else ("s" if angle.endswith("s") else None)
            unit = f"{angle.rstrip('s')}/{base}" if base else None
            if unit in RATE_UNITS:
                return "rate", unit
            if base is None and gyro:  # PX4's gyro_rad: rad/s
                return "rate", f"{angle.rstrip('s')}/s"
            if base is None:
                return "angle", name
            return None  # a time base gyrojax has no unit for (rad/min)
    if not gyro:
        whole = "".join(tokens)
        if whole in _SHORT_SENSORS:
            return _SHORT_SENSORS[whole], name
        if tokens[0] == "ac" and len(tokens) == 2 and tokens[1] in ("x", "y", "z"):  # MPU-6050
            return "acceleration", name
        sensor = next((_NAME_SENSORS[t] for t in tokens if t in _NAME_SENSORS), None)
        if sensor is not None:
            return sensor, name
    if any(t in ("raw", "lsb", "counts", "adc") for t in tokens):
        return "raw sensor counts", name
    return None


def canonical_accel_unit(unit: str) -> str | None:
    """An acceleration unit as `ACCEL_UNITS` names it, from the ways people write it ('m s^-2',
    'm/s2', 'm/s²'); None where `unit` is not one."""
    if not isinstance(unit, str):
        return None
    t = _normalise_unit(unit).replace("m/s2", "m/s^2").replace("²", "^2")
    t = {"mm/s2": "mm/s^2", "ft/s2": "ft/s^2", "µg": "ug"}.get(t, t)
    return t if t in ACCEL_UNITS else None


def canonical_rate_unit(unit: str) -> str:
    """A rate unit as `RATE_UNITS` names it, from the ways people write it ('rad/sec',
    'deg/hr', 'dps', '°/s'); an unknown unit is an error listing the known ones."""
    if isinstance(unit, str) and unit not in RATE_UNITS:
        unit = _HEADER_RATES.get(_normalise_unit(unit), unit)
    rate_factor(unit)
    return unit
