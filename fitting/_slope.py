"""The classic slope read-off of noise coefficients from an Allan deviation curve."""

import math

import numpy as np

from gyrojax import AllanVariance, NoiseParams
from gyrojax._allan import check_allan

# term: (ADEV slope on a log-log plot, tau where the line is read)
_READ_OFF = {
    "Q": (-1.0, math.sqrt(3.0)),  # ADEV = sqrt(3) Q / tau -> Q at tau = sqrt(3)
    "N": (-0.5, 1.0),  # ADEV = N / sqrt(tau)
    "K": (0.5, 3.0),  # ADEV = K sqrt(tau / 3)
    "R": (1.0, math.sqrt(2.0)),  # ADEV = R tau / sqrt(2)
}
# A term is read only where the curve's local slope is within this of the term's own: on a real
# curve without a +1/2 region, the closest slope can be the plateau's 0, and a line of slope
# +1/2 through it is no random walk the data show
_SLOPE_WINDOW = 0.125
# The local slope from a least-squares line over this half-width in log10 tau: point-to-point
# slopes of a measured curve swing by +-1 at the long taus (few clusters each)
_SMOOTH_DECADES = 0.15


def slope_method(allan: AllanVariance, channel: int | None = None) -> NoiseParams:
    """Noise coefficients read off the ADEV curve the way most tools and the paper do.

    For each of Q, N, K, R: among the taus where the local log-log slope (a least-squares
    line over +-0.15 decade) is within 1/8 of the term's slope (-1, -1/2, +1/2, +1), the one
    closest to it; the line of that slope through the measured point, and its value at the
    term's read-off tau (sqrt 3, 1, 3, sqrt 2 s). A term whose slope the curve never shows is
    0 (not read), and no term is read larger than its tangent to the curve (the largest value
    it could have alone without exceeding the data anywhere). The leading taus bent by a
    sensor's internal filter (`filtered_prefix`) are skipped. B is the minimum ADEV / 0.664
    (plateau). It is the baseline and an initial guess, not an estimate with an uncertainty.

    **Arguments:** `allan`, an `AllanVariance`; `channel`, one of its channels (default: every
    channel).

    **Returns:** a `NoiseParams` (f0 = inf) in the data's rate unit and seconds: scalars for
    one channel, one entry per channel otherwise.
    """
    check_allan(allan)
    if channel is None:
        if allan.n_channels == 1:
            return _read_off(allan.channel(0))
        return NoiseParams.stack([_read_off(allan.channel(i))
                                  for i in range(allan.n_channels)])
    return _read_off(allan.channel(channel))


def _local_slope(lt, la):
    """d ln ADEV / d ln tau by a least-squares line over +-_SMOOTH_DECADES around each tau."""
    half = _SMOOTH_DECADES * math.log(10.0)
    out = np.zeros_like(lt)
    for i, t in enumerate(lt):
        near = np.abs(lt - t) <= half
        if near.sum() < 2:  # sparse grid: the nearest neighbours
            near = np.zeros_like(near)
            near[max(i - 1, 0):i + 2] = True
        x, y = lt[near], la[near]
        out[i] = np.polyfit(x, y, 1)[0] if np.ptp(x) > 0 else 0.0
    return out


def _read_off(ch: AllanVariance) -> NoiseParams:
    """`slope_method` on one channel."""
    from ._allan_fit import filtered_prefix

    skip = filtered_prefix(ch)
    tau = np.asarray(ch.tau)[skip:]
    adev = np.asarray(ch.adev)[skip:]
    lt, la = np.log(tau), np.log(adev)
    slope = _local_slope(lt, la) if len(tau) > 1 else np.zeros(1)
    out = {}
    for term, (target, tau_read) in _READ_OFF.items():
        off = np.abs(slope - target)
        i = int(np.argmin(off))
        if off[i] > _SLOPE_WINDOW:
            out[term] = 0.0
            continue
        # the line through (tau_i, adev_i) with the term's slope at tau_read, and the line of
        # that slope tangent to the curve from below
        adev_read = min(adev[i] * (tau_read / tau[i]) ** target,
                        float(np.min(adev * (tau_read / tau) ** target)))
        out[term] = {"Q": adev_read * tau_read / math.sqrt(3.0),
                     "N": adev_read * math.sqrt(tau_read),
                     "K": adev_read * math.sqrt(3.0 / tau_read),
                     "R": adev_read * math.sqrt(2.0) / tau_read}[term]
    out["B"] = float(adev.min()) / math.sqrt(2.0 * math.log(2.0) / math.pi)
    return NoiseParams(**out)
