"""True-rate profiles of a rate table, with the exactly integrated angle on the sample grid."""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._args import check_fs, real

PROFILES = ("constant", "paper", "sinusoid", "steps", "array")


class RateTable(eqx.Module):
    """A rate-table motion sampled at `fs`: time [s], true rate [u] and angle [u s]."""

    t: Float[Array, " time"]
    rate: Float[Array, " time"]
    angle: Float[Array, " time"]
    fs: float = eqx.field(static=True)


def _piecewise_linear(knot_t, knot_rate, t):
    """Rate linear between knots and its exact integral (angle 0 at the first knot).

    Equal consecutive knot times make a jump (a step in rate).
    """
    knot_t = np.asarray(knot_t, dtype=np.float64)
    knot_rate = np.asarray(knot_rate, dtype=np.float64)
    dt = np.diff(knot_t)
    knot_angle = np.concatenate([[0.0], np.cumsum(0.5 * (knot_rate[:-1] + knot_rate[1:]) * dt)])
    seg = np.clip(np.searchsorted(knot_t, t, side="right") - 1, 0, knot_t.size - 2)
    width = dt[seg]
    rise = knot_rate[seg + 1] - knot_rate[seg]
    slope = np.where(width > 0, rise / np.where(width > 0, width, 1.0), 0.0)
    s = t - knot_t[seg]
    rate = knot_rate[seg] + slope * s
    angle = knot_angle[seg] + knot_rate[seg] * s + 0.5 * slope * s**2
    return rate, angle


def _paper_knots(rate, amplitude, acceleration, duration):
    """The paper's swing: +-`amplitude` at `rate`, reversing at constant `acceleration`.

    One period: ramp 0 -> +W, cruise, ramp +W -> -W (through the +A turning point), cruise,
    ramp -W -> 0; the angle starts at -A. Cruise time t_c = 2A/W - W/a.
    """
    w, a, amp = rate, acceleration, amplitude
    t_ramp = 2.0 * w / a
    t_cruise = 2.0 * amp / w - w / a
    if t_cruise < 0:
        raise ValueError(
            f"`acceleration` {a:g} is too low to reach `rate` {w:g} within `amplitude` "
            f"{amp:g}: it must be at least rate^2 / (2 amplitude) = {w * w / (2 * amp):g}"
        )
    period = 2.0 * (t_ramp + t_cruise)
    one = np.array([0.0, t_ramp / 2, t_ramp / 2 + t_cruise, 1.5 * t_ramp + t_cruise,
                    1.5 * t_ramp + 2 * t_cruise])
    rates = np.array([0.0, w, w, -w, -w])
    n_periods = int(math.ceil(duration / period)) + 1
    knot_t = np.concatenate([one + k * period for k in range(n_periods)] + [[n_periods * period]])
    knot_rate = np.concatenate([rates] * n_periods + [[0.0]])
    return knot_t, knot_rate


def rate_table(
    profile: str,
    fs: float,
    duration: float | None = None,
    *,
    rate: float = 30.0,
    amplitude: float = 30.0,
    acceleration: float = 300.0,
    frequency: float = 0.5,
    levels=None,
    dwell: float = 1.0,
    values=None,
    rest: float = 0.0,
) -> RateTable:
    """True-rate profile of a rate table, on the grid t_k = k / fs.

    **Arguments:**

    - `profile`: `"constant"` (`rate`), `"paper"` (Cho & Kwag's test: `rate` = 30 deg/s with a
      +-`amplitude` = 30 deg position swing, reversing at `acceleration` [u/s^2]), `"sinusoid"`
      (peak `rate`, `frequency` [Hz]), `"steps"` (rate `levels`, each held `dwell` s, repeated),
      or `"array"` (the rate samples `values`).
    - `fs`: sample rate [Hz]; `duration`: length [s] (not for `"array"`).
    - `rest`: seconds at rest (rate 0) that start the `duration`, the profile running after
      them: a rate-table log starts at rest, where the gyros' offsets are read.

    **Returns:**

    A `RateTable` with `t` [s], `rate` [u] and `angle` [u s], the angle integrated exactly for the
    piecewise-linear profiles, analytically for the sinusoid, and by the trapezoidal rule for a
    user array (angle 0 at t = 0).
    """
    fs = check_fs(fs)
    if profile not in PROFILES:
        raise ValueError(f"`profile` must be one of {PROFILES}, got {profile!r}")
    if profile == "array":
        if values is None:
            raise ValueError("profile 'array' needs `values`")
        if rest:
            raise ValueError("`rest` is for the generated profiles; start `values` with zeros")
        r = np.asarray(values, dtype=np.float64)
        if r.ndim != 1 or r.size == 0 or not np.all(np.isfinite(r)):
            raise ValueError("`values` must be a non-empty 1-D array of finite rates")
        t = np.arange(r.size) / fs
        angle = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) / fs)])
        return RateTable(jnp.asarray(t), jnp.asarray(r), jnp.asarray(angle), fs)
    duration = real(duration, "duration", "a positive, finite number of seconds",
                    lambda v: v > 0)
    rest = real(rest, "rest", "a number of seconds >= 0", lambda v: v >= 0)
    n_all = int(round(duration * fs))
    if n_all < 1:
        raise ValueError(f"`duration` = {duration:g} s is shorter than one sample at {fs:g} Hz")
    n_rest = int(round(rest * fs))
    if n_rest >= n_all:
        raise ValueError(f"`rest` = {rest:g} s leaves no time for the profile in `duration` = "
                         f"{duration:g} s")
    n, duration = n_all - n_rest, duration - n_rest / fs
    t = np.arange(n) / fs
    if profile == "constant":
        r, angle = np.full(n, float(rate)), float(rate) * t
    elif profile == "sinusoid":
        omega = 2.0 * math.pi * frequency
        r, angle = rate * np.sin(omega * t), rate / omega * (1.0 - np.cos(omega * t))
    elif profile == "paper":
        if rate <= 0 or amplitude <= 0 or acceleration <= 0:
            raise ValueError("`rate`, `amplitude` and `acceleration` must be positive")
        knot_t, knot_rate = _paper_knots(rate, amplitude, acceleration, duration)
        r, angle = _piecewise_linear(knot_t, knot_rate, t)
        angle = angle - amplitude
    else:  # steps
        lv = np.atleast_1d(np.asarray(levels if levels is not None else [0.0, rate], float))
        if lv.ndim != 1 or lv.size == 0 or not np.all(np.isfinite(lv)):
            raise ValueError(f"`levels` must be a non-empty list of finite rates, got {levels!r}")
        if dwell <= 0:
            raise ValueError(f"`dwell` must be positive, got {dwell}")
        n_steps = int(math.ceil(duration / dwell)) + 1
        starts = np.arange(n_steps) * dwell
        seq = np.resize(lv, n_steps)
        knot_t = np.repeat(starts, 2)[1:]
        knot_t = np.append(knot_t, n_steps * dwell)
        knot_rate = np.repeat(seq, 2)
        r, angle = _piecewise_linear(knot_t, knot_rate, t)
    if n_rest:  # at rest, at the profile's starting angle
        r = np.concatenate([np.zeros(n_rest), r])
        angle = np.concatenate([np.full(n_rest, angle[0]), angle])
    return RateTable(jnp.asarray(np.arange(n_all) / fs), jnp.asarray(r), jnp.asarray(angle), fs)
