"""The virtual gyro's own datasheet: an array fused by the Kalman filter, characterised as one
gyro is, on a static log.

A static log (the array at rest: the true rate constant) is how a gyro is characterised, and
the fused output is characterised the same way: its Allan deviation beside every input gyro's,
tau for tau over the same samples, each curve's angle random walk N, bias instability B and
rate random walk K fitted with intervals (`fit_allan`), and the floors the array model predicts
(`gyrojax.fused_noise`): the white floor N_f = (1^T R^-1 1)^(-1/2), (sum_i N_i^-2)^(-1/2) for
independent gyros, and the drift floor K_f = (1^T Q_b^-1 1)^(-1/2) of the common drift that no
array can see.

The filter must pass the rate unfiltered for this (a filter tuned for motion low-passes it, and
bends the short taus down): `virtual_gyro` takes the model as given, and `gyrojax fuse` on a
static log sets q_omega by `gyrojax.static_q_omega` (the rate's bandwidth at ten times Nyquist)
unless told otherwise, and the prior by `gyrojax.static_prior` (the output keeps the gyros'
mean bias, as a gyro's output keeps its own). The first `skip` samples, where the filter's
bias estimates settle (`gyrojax.settling_steps`), are left out of every curve.

The bias instability is not a filter state (the array model carries N and K only), so the
fused B is measured, not predicted: what the array does to each gyro's flicker is read off the
fused curve.
"""

import equinox as eqx
import numpy as np

from gyrojax import (
    AllanVariance,
    FusedNoise,
    GyroArrayModel,
    NoiseParams,
    allan_variance,
    fused_noise,
    kalman_filter,
    rate_bandwidth,
    settling_steps,
    units,
)
from gyrojax._io import json_number

from ._allan_fit import AllanFit, fit_allan

FUSED = "fused"
_MIN_SAMPLES = 100  # as `gyrojax fit`: fewer leave too few taus for a noise model


class VirtualGyro(eqx.Module):
    """The datasheet of an array's fused output beside its gyros' (`virtual_gyro`).

    - `allan`: the Allan variance [u^2] of every gyro, then of the fused output (the last
      channel), over the same samples.
    - `names`: the gyros' names, then "fused".
    - `fits`: one `AllanFit` per channel of `allan` (a str saying why, where a fit failed).
    - `predicted`: the model's `FusedNoise` (white floor `N`, drift floor `K`).
    - `q_omega` [u^2/s^3] and `bandwidth` [Hz]: the filter's rate knob and its corner
      frequency (`gyrojax.rate_bandwidth`).
    - `skip`: samples left out at the start (the filter's settling).
    """

    allan: AllanVariance
    fits: list
    predicted: FusedNoise
    q_omega: float
    bandwidth: float
    skip: int
    names: tuple = eqx.field(static=True)

    @property
    def fused_fit(self) -> AllanFit | str:
        return self.fits[-1]

    def white_gain(self) -> float:
        """How many times lower the fused output's fitted N is than the best gyro's (NaN
        where a fit failed or left N out)."""
        n = [float(f.params.N) if isinstance(f, AllanFit) and "N" in f.terms else np.nan
             for f in self.fits]
        return float(np.nanmin(n[:-1]) / n[-1]) if np.isfinite(n[-1]) else float("nan")

    def to_json(self, unit: str) -> dict:
        """Each curve's fitted parameters (in `unit` and in datasheet units, with intervals),
        the predicted floors, the filter's bandwidth and the Allan deviations, JSON-ready."""
        ds = units.datasheet_units(unit)
        p = self.predicted
        n_sheet, k_sheet = self._predicted_datasheet(unit)

        def fitted(fit):
            if isinstance(fit, str):
                return {"status": f"failed: {fit}"}
            return {"status": fit.status, "terms": list(fit.terms), "params": fit.to_json(unit),
                    "datasheet": {k: {"value": json_number(v[0]), "low": json_number(v[1]),
                                      "high": json_number(v[2]), "unit": v[3]}
                                  for k, v in fit.to_datasheet(unit).items()},
                    "quality": fit.quality()}

        tau = np.asarray(self.allan.tau)
        adev = np.asarray(self.allan.adev).reshape(tau.size, -1)
        return {
            "curves": {nm: fitted(f) for nm, f in zip(self.names, self.fits)},
            "predicted": {
                "N": {"value": float(p.N), "unit": f"{unit}/sqrt(Hz)"},
                "N_datasheet": {"value": n_sheet, "unit": ds["N"]},
                "K": {"value": float(p.K), "unit": f"{unit}/s/sqrt(Hz)"},
                "K_datasheet": {"value": k_sheet, "unit": ds["K"]}},
            "white_gain_over_best_gyro": json_number(self.white_gain()),
            "q_omega": {"value": self.q_omega, "unit": f"({unit})^2/s^3"},
            "rate_bandwidth": {"value": self.bandwidth, "unit": "Hz",
                               "unfiltered": bool(self.bandwidth >= self.allan.fs / 2)},
            "skipped_samples": self.skip,
            "n_samples": int(self.allan.n_samples),
            "allan_deviation": {"tau_s": tau.tolist(),
                                **{nm: adev[:, i].tolist() for i, nm in enumerate(self.names)},
                                "unit": unit}}

    def _predicted_datasheet(self, unit: str) -> tuple[float, float]:
        """The predicted white and drift floors N_f, K_f in datasheet units."""
        sheet = units.to_datasheet(NoiseParams(N=self.predicted.N, K=self.predicted.K), unit)
        return float(sheet.N), float(sheet.K)

    def table(self, unit: str) -> str:
        """A markdown table of N, B, K per curve in datasheet units, the fused row last, with
        the predicted floors."""
        ds = units.datasheet_units(unit)
        rows = [f"| curve | N [{ds['N']}] | B [{ds['B']}] | K [{ds['K']}] |",
                "|---|---|---|---|"]
        for nm, fit in zip(self.names, self.fits):
            if isinstance(fit, str):
                rows.append(f"| {nm} | fit failed | | |")
                continue
            sheet = fit.to_datasheet(unit)
            cells = [_cell(sheet[k], k in fit.terms) for k in ("N", "B", "K")]
            rows.append(f"| {nm} | " + " | ".join(cells) + " |")
        n_pred, k_pred = self._predicted_datasheet(unit)
        rows.append(f"| predicted floor | {n_pred:.4g} | (not modelled) | {k_pred:.4g} |")
        return "\n".join(rows)


def _cell(entry, kept: bool) -> str:
    value, low, high, _ = entry
    if not kept:
        return "-"
    return f"{value:.4g} [{low:.3g}, {high:.3g}]"


def virtual_gyro(model: GyroArrayModel, z, mask=None, *, names=None, fused=None,
                 skip: int | None = None, taus="log", confidence: float = 0.683,
                 terms=("Q", "N", "B", "K", "R", "G"), fit_confidence: float = 0.95) -> VirtualGyro:
    """The fused output of a static array log characterised beside its gyros.

    **Arguments:**

    - `model`: the array model (`GyroArrayModel.from_noise`); for a datasheet its q_omega
      should pass the rate unfiltered (`gyrojax.static_q_omega`), with the prior
      `P0=gyrojax.static_prior(n, markov_sd=...)` (the G of each Gauss-Markov state, if any).
    - `z`: the static log, (T, N) [u]; `mask`: (T, N) bool, False at missing samples (the
      curves then use only the samples where every gyro has a value).
    - `names`: one per gyro (default "gyro 0", ...).
    - `fused`: the filter's fused rate (T,) [u] where already computed (e.g. with fault
      detection); default `kalman_filter(model, z, mask).omega`.
    - `skip`: samples left out at the start (default `gyrojax.settling_steps(model)`, at most
      a tenth of the log).
    - `taus`, `confidence`: as `gyrojax.allan_variance`; `terms`, `fit_confidence`: the fit's
      candidate terms and interval level (`fit_allan`).

    **Returns:** a `VirtualGyro`.
    """
    n = model.n_gyros if isinstance(model, GyroArrayModel) else 0
    names = tuple(names) if names is not None else tuple(f"gyro {i}" for i in range(n))
    if n and len(names) != n:
        raise ValueError(f"`names` must name the {n} gyros, got {len(names)}")
    fused = kalman_filter(model, z, mask).omega if fused is None else fused
    fused = np.asarray(fused, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    t_len = z.shape[0]
    if fused.shape != (t_len,):
        raise ValueError(f"`fused` must have shape ({t_len},) (one rate per sample of `z`), "
                         f"got {fused.shape}")
    skip = min(settling_steps(model), t_len // 10) if skip is None else int(skip)
    if not 0 <= skip < t_len // 2:
        raise ValueError(f"`skip` must leave at least half of the {t_len} samples, got {skip}")
    columns = np.column_stack([z, fused])[skip:]
    # the samples where every curve has a value: all gyros present, the fused rate valid
    ok = np.isfinite(columns).all(axis=1)
    if mask is not None:
        ok &= np.asarray(mask).all(axis=1)[skip:]
    present = None if ok.all() else ok
    if ok.sum() < _MIN_SAMPLES:
        raise ValueError(f"the log has {int(ok.sum())} samples with every gyro present after "
                         f"the first {skip}: too few for a datasheet (at least {_MIN_SAMPLES}; "
                         "a useful one takes an hour or more at rest)")
    for i, nm in enumerate((*names, FUSED)):
        kept = columns[ok, i]
        if np.all(kept == kept[0]):
            raise ValueError(f"{'gyro ' if i < n else ''}{nm!r} is constant: it has no noise to "
                             "characterise")
    allan = allan_variance(columns, model.fs, taus, confidence=confidence, present=present)
    fits = fit_allan(allan, terms=terms, confidence=fit_confidence, throw=False)
    return VirtualGyro(allan=allan, fits=list(fits), predicted=fused_noise(model),
                       q_omega=float(model.q_omega), bandwidth=rate_bandwidth(model),
                       skip=skip, names=(*names, FUSED))


def plot_virtual_gyro(vg: VirtualGyro, unit: str, display_unit: str = "deg/h", title=None):
    """One log-log figure: every gyro's Allan deviation (thin), the fused output's with its
    interval (black), its fitted model, and the predicted white and drift floors (dashed);
    the fitted N, B, K of the fused output in datasheet units in a box. Returns a `Figure`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from gyrojax import avar_model

    scale = units.convert_rate(1.0, unit, display_unit)
    tau = np.asarray(vg.allan.tau)
    fig = Figure(figsize=(7.5, 5.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, nm in enumerate(vg.names[:-1]):
        ax.loglog(tau, np.asarray(vg.allan.channel(i).adev) * scale, "o-", ms=2.5, lw=0.9,
                  alpha=0.7, color=f"C{i % 10}", label=nm)
    fused = vg.allan.channel(len(vg.names) - 1)
    adev = np.asarray(fused.adev) * scale
    ax.fill_between(tau, np.asarray(fused.adev_low) * scale,
                    np.asarray(fused.adev_high) * scale, color="k", alpha=0.18, lw=0)
    ax.loglog(tau, adev, "o-", ms=3.5, lw=1.8, color="k",
              label=f"fused ({100 * vg.allan.confidence:.1f}% interval)")
    fit = vg.fused_fit
    dense = np.geomspace(tau[0], tau[-1], 200)
    if isinstance(fit, AllanFit):
        ax.loglog(dense, np.sqrt(np.asarray(avar_model(fit.params, dense, vg.allan.fs)))
                  * scale, color="tab:red", lw=1.2, label="fused: fitted model")
    n_f, k_f = float(vg.predicted.N), float(vg.predicted.K)
    ax.loglog(dense, n_f / np.sqrt(dense) * scale, "--", color="tab:blue", lw=1.2,
              label="predicted white floor $N_f/\\sqrt{\\tau}$")
    ax.loglog(dense, k_f * np.sqrt(dense / 3.0) * scale, ":", color="tab:purple", lw=1.5,
              label="predicted drift floor $K_f\\sqrt{\\tau/3}$")
    ax.set_ylim(0.3 * np.nanmin(adev), 3.0 * np.nanmax(np.asarray(vg.allan.adev) * scale))
    if isinstance(fit, AllanFit):
        ds = units.datasheet_units(unit)
        sheet = fit.to_datasheet(unit)
        lines = [f"fused {k} = {_cell(sheet[k], True)} {ds[k]}" for k in ("N", "B", "K")
                 if k in fit.terms]
        gain = vg.white_gain()
        if np.isfinite(gain):
            lines.append(f"N {gain:.2f}x below the best gyro's")
        ax.text(0.02, 0.02, "\n".join(lines), transform=ax.transAxes, fontsize=8, va="bottom",
                bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"})
    ax.set_xlabel("averaging time tau [s]")
    ax.set_ylabel(f"Allan deviation [{display_unit}]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    ax.set_title(title or "virtual gyro: the fused output beside its gyros")
    return fig
