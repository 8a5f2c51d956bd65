"""The result of a fit: `AllanFit` (estimates, intervals, quality, the data fitted) and
`FitError`.
"""

import math

import equinox as eqx
from jaxtyping import Array, Float

from gyrojax import NoiseParams, units
from gyrojax._io import json_number
from gyrojax._noise import (
    PARAM_UNITS,
    TERMS,
)

from .model import PARAMS


class FitError(RuntimeError):
    """A fit that cannot be done or did not converge (with `throw=True`)."""


class AllanFit(eqx.Module):
    """A fitted noise model with its uncertainty.

    **Fields:**

    - `params`, `ci_low`, `ci_high`: estimate and two-sided interval at level `confidence`, as
      `NoiseParams` in the data's rate unit and seconds: likelihood-ratio (profile) intervals
      for the terms (sandwich Wald where the model is not the curve's), Wald for f0, each
      term's and Tc's widened by the selection's uncertainty where other candidate term sets
      carry weight and place it differently (`select._selection_widened`), and for a
      Gauss-Markov term kept without a requested rate random walk, G's and Tc's spanning the
      Wald intervals of the candidate that adds K back where it converged with Tc inside
      the taus, in a fit that is not misspecified (`select._rate_walk_widened`: where K is
      weak, Tc can lengthen to take its rise, so the estimate can come out high). `cov_log`
      stays the selected model's. Terms that were not kept are 0 in all three.
      When the bias-instability cutoff is not resolved, `params.f0` is inf and `ci_low.f0` is
      its lower bound.
    - `upper`: an upper bound on every term: `ci_high` where the term was kept; where it was
      dropped, the upper end of its interval in the fit that adds it back ("K < upper.K": what
      the log still allows).
    - `averaged`, `averaged_low`, `averaged_high`: the model-averaged estimate over every
      candidate term set (weights exp(-BIC / 2); a term a candidate leaves out is 0 there)
      and its interval with the selection uncertainty included (Buckland et al. 1997); f0 as
      in `params`; Tc averaged over the candidates with G. Use it where a term is near the
      edge of detection, or where the selection hesitates between terms.
    - `terms`: the kept terms; `f0_resolved`: whether f0 was fitted; `tc_resolved`: whether
      the Gauss-Markov correlation time lies inside the taus (else G and Tc trade off along
      a random walk's or a white noise's line, and only their product is told).
    - `cov_log`: covariance of ln(Q, N, B, K, R, f0, G, Tc) (zero rows for what was not
      fitted).
    - `status`: `"success"`, `"success (the model is not the curve's ...)"` for a
      misspecified fit, `"misfit: ..."` where even that misses the curve by a median of more
      than 0.25 in ln AVAR, or what went wrong; `chi2`, `dof`: chi-square of the GLS fit under
      the estimates' own covariance (far above `dof`: the model is not the curve's); `bic`:
      chi^2 + penalty under the fit's own weights (the discrepancy fit's where misspecified);
      `residuals`: whitened residuals per tau (about N(0, 1) each when the model fits).
    - `misspecified`: whether the GLS residuals rejected the model (chi^2 or too few sign
      runs, each at 0.1%), so that the fit is the discrepancy fit; `discrepancy`: its model
      discrepancy, the standard deviation in ln AVAR the model leaves unexplained (0 else).
    - `median_abs_log`, `max_abs_log`: the median and largest |ln(model / measured AVAR)| over
      the fitted taus: how closely the curve drawn follows the data.
    - `tau`, `avar`: the data fitted; `fs`, `discrete`: the model form used.
    """

    params: NoiseParams
    ci_low: NoiseParams
    ci_high: NoiseParams
    upper: NoiseParams
    averaged: NoiseParams
    averaged_low: NoiseParams
    averaged_high: NoiseParams
    cov_log: Float[Array, "8 8"]
    residuals: Float[Array, " tau"]
    tau: Float[Array, " tau"]
    avar: Float[Array, " tau"]
    chi2: float = eqx.field(static=True)
    dof: int = eqx.field(static=True)
    bic: float = eqx.field(static=True)
    terms: tuple = eqx.field(static=True)
    f0_resolved: bool = eqx.field(static=True)
    status: str = eqx.field(static=True)
    confidence: float = eqx.field(static=True)
    fs: float = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)
    tc_resolved: bool = eqx.field(static=True, default=False)
    misspecified: bool = eqx.field(static=True, default=False)
    discrepancy: float = eqx.field(static=True, default=0.0)
    median_abs_log: float = eqx.field(static=True, default=math.nan)
    max_abs_log: float = eqx.field(static=True, default=math.nan)

    def quality(self) -> dict:
        """How closely the fitted curve follows the data, JSON-ready: median and largest
        |ln(model / measured AVAR)| [1] over the fitted taus, whether the model was rejected
        as the curve's (misspecified) and its model discrepancy [1, ln AVAR]."""
        return {"median_abs_log_avar": json_number(self.median_abs_log),
                "max_abs_log_avar": json_number(self.max_abs_log),
                "misspecified": self.misspecified,
                "discrepancy_log_avar": json_number(self.discrepancy),
                "describes_curve": not self.status.startswith("misfit")}

    def to_datasheet(self, unit: str) -> dict:
        """Estimate and interval in datasheet units: {name: (value, low, high, unit)}."""
        est, lo, hi = (units.to_datasheet(p, unit) for p in (self.params, self.ci_low,
                                                             self.ci_high))
        return {f: (float(getattr(est, f)), float(getattr(lo, f)), float(getattr(hi, f)),
                    units.datasheet_units(unit)[f]) for f in PARAMS}

    def to_kalibr(self, unit: str) -> dict:
        """Kalibr's `gyroscope_noise_density` (N) and `gyroscope_random_walk` (K), SI; for an
        accelerometer (`unit` an acceleration) `accelerometer_...`."""
        return {k: float(v) for k, v in units.to_kalibr(self.params, unit).items()}

    def to_json(self, unit: str) -> dict:
        """Value, interval, upper bound and unit of every parameter, in `unit` and seconds.

        Standard JSON: an infinite or undefined number is `null` (an unresolved f0 has value
        and high `null`, its lower bound in `low`, and `"resolved": false`).
        """
        units.si_factor(unit)  # an unknown unit is an error here too, not a label
        out = {}
        for f in PARAMS:
            out[f] = {"value": json_number(getattr(self.params, f)),
                      "low": json_number(getattr(self.ci_low, f)),
                      "high": json_number(getattr(self.ci_high, f)),
                      "unit": PARAM_UNITS[f].format(u=unit)}
            if f in TERMS:
                out[f]["kept"] = f in self.terms
                out[f]["upper"] = json_number(getattr(self.upper, f))
        out["f0"]["resolved"] = self.f0_resolved
        out["Tc"]["resolved"] = self.tc_resolved
        return out
