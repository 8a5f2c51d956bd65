"""Unit conversions between rate units, datasheet units and Kalibr's SI noise parameters.

The library computes in the data's rate unit `u` and seconds (see `NoiseParams`). Datasheets
quote N in deg/sqrt(h), B in deg/h, K in deg/h/sqrt(h); Kalibr's `imu.yaml` wants continuous-time
SI: `gyroscope_noise_density` = N [rad/s/sqrt(Hz)], `gyroscope_random_walk` = K
[rad/s^2/sqrt(Hz)] (a rate random walk, never the bias instability B).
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
}

# Units of each field after `to_datasheet`.
DATASHEET_UNITS = {
    "Q": "deg",
    "N": "deg/sqrt(h)",
    "B": "deg/h",
    "K": "deg/h/sqrt(h)",
    "R": "deg/h^2",
    "f0": "Hz",
}

# Datasheet value per deg/s-based value of each field: N [deg/sqrt(s)] * 60 = N [deg/sqrt(h)], ...
_DATASHEET_FROM_DEG_S = {
    "Q": 1.0,
    "N": 60.0,
    "B": 3600.0,
    "K": 3600.0 * 60.0,
    "R": 3600.0**2,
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


def convert_rate(value, from_unit: str, to_unit: str):
    """Convert a rate (or any quantity linear in the rate unit) between rate units."""
    return value * (rate_factor(from_unit) / rate_factor(to_unit))


def convert_params(params: NoiseParams, from_unit: str, to_unit: str) -> NoiseParams:
    """Re-express noise parameters given in `from_unit` in `to_unit` (f0 is unchanged)."""
    s = rate_factor(from_unit) / rate_factor(to_unit)
    return NoiseParams(
        Q=params.Q * s, N=params.N * s, B=params.B * s, K=params.K * s, R=params.R * s,
        f0=params.f0,
    )


def to_datasheet(params: NoiseParams, unit: str) -> NoiseParams:
    """Noise parameters in `unit` and seconds -> datasheet units (see `DATASHEET_UNITS`)."""
    p = convert_params(params, unit, "deg/s")
    return NoiseParams(
        **{t: getattr(p, t) * k for t, k in _DATASHEET_FROM_DEG_S.items()}, f0=p.f0
    )


def from_datasheet(params: NoiseParams, unit: str) -> NoiseParams:
    """Datasheet-unit noise parameters -> `unit` and seconds (inverse of `to_datasheet`)."""
    p = NoiseParams(
        **{t: getattr(params, t) / k for t, k in _DATASHEET_FROM_DEG_S.items()}, f0=params.f0
    )
    return convert_params(p, "deg/s", unit)


def to_kalibr(params: NoiseParams, unit: str) -> dict:
    """Kalibr's continuous-time gyro noise: N [rad/s/sqrt(Hz)] and K [rad/s^2/sqrt(Hz)].

    The discrete-time standard deviations Kalibr derives are density / sqrt(dt) for the white
    noise and density * sqrt(dt) for the random walk.
    """
    p = convert_params(params, unit, "rad/s")
    return {"gyroscope_noise_density": p.N, "gyroscope_random_walk": p.K}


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
    "rad/s": "rad/s", "mrad/s": "mrad/s", "deg/s": "deg/s", "dps": "deg/s",
    "deg/h": "deg/h", "dph": "deg/h", "rad/h": "rad/h", "rpm": "rpm",
}
_HEADER_TIMES = {"s": "s", "ms": "ms", "us": "us", "µs": "us", "ns": "ns"}
_HEADER_OTHER = {
    "acceleration": ("m/s^2", "m/s2", "m/s²", "g", "mg", "ug", "µg", "ft/s^2", "gal"),
    "angle": ("deg", "rad", "mrad", "arcsec", "arcmin"),
    "temperature": ("degc", "c", "k", "degf"),
    "magnetic field": ("t", "ut", "µt", "nt", "gauss", "mgauss"),
    "raw sensor counts": ("lsb", "count", "counts", "raw", "adc", "digits"),
}


def _normalise_unit(text: str) -> str:
    """'rad s^-1', 'rad*s^-1', '°/sec', 'deg/hr', 'm s^-2' -> 'rad/s', 'deg/s', 'deg/h',
    'm/s^2': lower case, no spaces, negative powers as divisions."""
    import re

    t = text.strip().lower().replace("°", "deg").replace("⁻¹", "^-1").replace("⁻²", "^-2")
    t = re.sub(r"\bdeg(rees?|s)?\b", "deg", t)
    t = re.sub(r"\bsec(onds?|s)?\b", "s", t)
    t = re.sub(r"\b(hr|hour|hours)\b", "h", t)
    t = re.sub(r"[\s*.·]*\b([sh])\^?-1\b", r"/\1", t)
    t = re.sub(r"[\s*.·]*\bs\^?-2\b", "/s^2", t)
    return re.sub(r"\s+", "", t)


def split_header_unit(name: str) -> tuple[str, str | None]:
    """A column header's bare name and the unit it gives in trailing brackets:
    '#timestamp [ns]' -> ('timestamp', 'ns'), 'w_RS_S_x [rad s^-1]' -> ('w_RS_S_x',
    'rad s^-1'), 'gx (deg/s)' -> ('gx', 'deg/s'), 'gx' -> ('gx', None). A leading '#' (the
    comment mark of EuRoC-style headers) is not part of the name."""
    s = name.strip().lstrip("#").strip()
    for opening, closing in ("[]", "()", "{}"):
        if s.endswith(closing) and opening in s:
            cut = s.rindex(opening)
            if cut > 0:
                return s[:cut].strip(" _-"), s[cut + 1:-1].strip()
    return s, None


def header_unit(name: str) -> tuple[str, str] | None:
    """What a column's header says its unit is: ("rate", a `RATE_UNITS` name), ("time", one of
    s, ms, us, ns), or (what else it measures, the unit as written) for accelerations, angles,
    temperatures, magnetic fields and raw counts; None where the header gives no unit this
    knows (an index in brackets, say)."""
    written = split_header_unit(name)[1]
    if not written:
        return None
    unit = _normalise_unit(written)
    if unit in _HEADER_RATES:
        return "rate", _HEADER_RATES[unit]
    if unit in _HEADER_TIMES:
        return "time", _HEADER_TIMES[unit]
    for kind, known in _HEADER_OTHER.items():
        if unit in known:
            return kind, written
    return None
