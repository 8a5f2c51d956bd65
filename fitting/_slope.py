"""The classic slope read-off of noise coefficients from an Allan deviation curve."""

import math

import numpy as np

from gyrojax import AllanVariance, NoiseParams
from gyrojax._allan import check_allan

# term: (ADEV slope on a log-log plot, tau where the line is read, ADEV there per coefficient)
_READ_OFF = {
    "Q": (-1.0, math.sqrt(3.0), 1.0),  # ADEV = sqrt(3) Q / tau -> Q at tau = sqrt(3)
    "N": (-0.5, 1.0, 1.0),  # ADEV = N / sqrt(tau)
    "K": (0.5, 3.0, 1.0),  # ADEV = K sqrt(tau / 3)
    "R": (1.0, math.sqrt(2.0), 1.0),  # ADEV = R tau / sqrt(2)
}


def slope_method(allan: AllanVariance, channel: int | None = None) -> NoiseParams:
    """Noise coefficients read off the ADEV curve the way most tools and the paper do.

    For each of Q, N, K, R: the tau where the local log-log slope is closest to the term's slope
    (-1, -1/2, +1/2, +1), the line of that slope through the measured point, and its value at the
    term's read-off tau (sqrt 3, 1, 3, sqrt 2 s). B is the minimum ADEV / 0.664 (plateau). Every
    term gets a value whether the data support it or not, the method's known weakness; it is the
    baseline and an initial guess, not an estimate with an uncertainty.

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


def _read_off(ch: AllanVariance) -> NoiseParams:
    """`slope_method` on one channel."""
    tau = np.asarray(ch.tau)
    adev = np.asarray(ch.adev)
    lt, la = np.log(tau), np.log(adev)
    slope = np.gradient(la, lt) if len(tau) > 1 else np.zeros(1)
    out = {}
    for term, (target, tau_read, _) in _READ_OFF.items():
        i = int(np.argmin(np.abs(slope - target)))
        # the line through (tau_i, adev_i) with the term's slope, evaluated at tau_read
        adev_read = adev[i] * (tau_read / tau[i]) ** target
        out[term] = {"Q": adev_read * tau_read / math.sqrt(3.0),
                     "N": adev_read * math.sqrt(tau_read),
                     "K": adev_read * math.sqrt(3.0 / tau_read),
                     "R": adev_read * math.sqrt(2.0) / tau_read}[term]
    out["B"] = float(adev.min()) / math.sqrt(2.0 * math.log(2.0) / math.pi)
    return NoiseParams(**out)
