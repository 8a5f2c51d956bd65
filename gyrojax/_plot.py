"""Report-ready figures (matplotlib's Agg canvas: no windows, no global pyplot state)."""

from typing import TYPE_CHECKING

import numpy as np

from . import units
from ._noise import NoiseParams, avar_model, avar_terms

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_TERM_STYLE = {
    "Q": ("quantization", "tab:purple"),
    "N": ("angle random walk", "tab:blue"),
    "B": ("bias instability", "tab:green"),
    "K": ("rate random walk", "tab:red"),
    "R": ("rate ramp", "tab:brown"),
    "G": ("Gauss-Markov", "tab:olive"),
}


def _term_label(term: str, params_ds, unit: str) -> str:
    value = float(getattr(params_ds, term))
    name = _TERM_STYLE[term][0]
    if units.unit_kind(unit) == "acceleration":  # the same slopes, named for a velocity
        name = {"angle random walk": "velocity random walk",
                "rate random walk": "acceleration random walk"}.get(name, name)
    label = f"{name}: {term} = {value:.3g} {units.datasheet_units(unit)[term]}"
    if term == "G":
        label += f", Tc = {float(params_ds.Tc):.3g} s"
    return label


def _model_params(params):
    """A `NoiseParams` from `plot_allan`'s `params`: one, a fit (anything with a `.params`, as
    `fitting.AllanFit`), or a list of either, one per channel (stacked)."""
    if params is None or isinstance(params, NoiseParams):
        return params
    if isinstance(getattr(params, "params", None), NoiseParams):
        return params.params
    if isinstance(params, (list, tuple)) and params:
        each = [_model_params(p) for p in params]
        if all(isinstance(p, NoiseParams) and p.shape == () for p in each):
            return NoiseParams.stack(each)
    raise TypeError(f"`params` must be a NoiseParams (one entry per channel), a fit (e.g. "
                    f"fitting.AllanFit) or a list of them, one per channel; got "
                    f"{type(params).__name__}")


def plot_allan(allan, params=None, *, unit: str = "deg/s", display_unit: str = "deg/h",
               names=None, title: str | None = None, model_fs: float | None = None,
               notes=None, model_label: str = "model", residuals: bool | None = None
               ) -> "Figure":
    """Log-log Allan deviation per channel with confidence bars, and optionally a noise model.

    **Arguments:**

    - `allan`: an `AllanVariance` in `unit` (or one unit per channel: a log's gyros and
      accelerometers together, `display_unit` then one per channel too).
    - `params`: a `NoiseParams` in `unit` (one entry per channel), a fit
      (`fitting.AllanFit`) or a list of fits (one per channel), drawn as the model and its
      term lines, labelled in datasheet units.
    - `display_unit`: the unit of the y axis (a rate unit, or an acceleration unit for an
      accelerometer's `allan`).
    - `names`: channel names; `title`: figure title; `model_fs`: draw the discrete-time model.
    - `notes`: one text block per channel printed on its panel (e.g. fitted values).
    - `residuals`: a panel under each curve with ln(measured / model AVAR) per tau and the
      measurement's interval around it (default: where a model is drawn), so that a model
      running above or below the data shows at a glance.

    **Returns:** a matplotlib `Figure` (save it with `fig.savefig(path, dpi=...)`).
    """
    n_ch = allan.n_channels
    params = _model_params(params)
    if params is not None and params.shape not in ((), (n_ch,)):
        raise ValueError(f"`params` has shape {params.shape}: one entry per channel of the "
                         f"{n_ch}-channel `allan` (or scalars)")
    names = names or [f"channel {i}" for i in range(n_ch)]
    per_channel = lambda u: [u] * n_ch if isinstance(u, str) else list(u)  # noqa: E731
    unit_of, shown_in = per_channel(unit), per_channel(display_unit)
    if len(unit_of) != n_ch or len(shown_in) != n_ch:
        raise ValueError(f"`unit` and `display_unit`: one unit, or one per channel ({n_ch})")
    # imported here, as the other figures do: matplotlib adds 0.35 s to `import gyrojax`,
    # which every CLI call and every run that never plots would pay
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    residuals = params is not None if residuals is None else bool(residuals and params is not None)
    fig = Figure(figsize=(6.4 * n_ch, 6.4 if residuals else 5.0), layout="constrained")
    FigureCanvasAgg(fig)
    if residuals:
        grid = fig.subplots(2, n_ch, squeeze=False, sharex="col",
                            gridspec_kw={"height_ratios": [3.2, 1.0]})
        axes, res_axes = grid[0], grid[1]
    else:
        axes, res_axes = fig.subplots(1, n_ch, squeeze=False)[0], [None] * n_ch
    tau = np.asarray(allan.tau)
    dense = np.geomspace(tau[0], tau[-1], 200)
    for i, ax in enumerate(axes):
        scale = units.convert_rate(1.0, unit_of[i], shown_in[i])
        ch = allan.channel(i)
        adev = np.asarray(ch.adev) * scale
        low, high = np.asarray(ch.adev_low) * scale, np.asarray(ch.adev_high) * scale
        ax.errorbar(tau, adev, yerr=[adev - low, high - adev], fmt="o", ms=3, color="black",
                    ecolor="0.55", elinewidth=1, capsize=1.5,
                    label=f"measured ({100 * allan.confidence:.1f}% interval)")
        if params is not None:
            p_i = params.select(i)
            ds_i = units.to_datasheet(p_i, unit_of[i])
            ax.loglog(dense, np.sqrt(np.asarray(avar_model(p_i, dense, model_fs))) * scale,
                      color="tab:orange", lw=2, label=model_label)
            for term, curve in avar_terms(p_i, dense, model_fs).items():
                if float(getattr(p_i, term)) > 0:
                    name, color = _TERM_STYLE[term]
                    ax.loglog(dense, np.sqrt(np.asarray(curve)) * scale, "--", color=color,
                              lw=1.2, label=_term_label(term, ds_i, unit_of[i]))
            if residuals:
                model_at = np.sqrt(np.asarray(avar_model(p_i, tau, model_fs))) * scale
                r_ax = res_axes[i]
                lr = 2.0 * np.log(adev / model_at)
                r_ax.errorbar(tau, lr, yerr=[2.0 * np.log(adev / low), 2.0 * np.log(high / adev)],
                              fmt="o", ms=3, color="black", ecolor="0.55", elinewidth=1,
                              capsize=1.5)
                r_ax.axhline(0.0, color="tab:orange", lw=1.5)
                r_ax.set_xscale("log")
                r_ax.set_xlabel("averaging time tau [s]")
                r_ax.set_ylabel("ln(measured / model)\nAVAR [1]", fontsize=8)
                r_ax.grid(True, which="both", alpha=0.3)
                span = max(0.25, float(np.nanmax(np.abs(lr))) * 1.15)
                r_ax.set_ylim(-span, span)
        ax.set_xscale("log")
        ax.set_yscale("log")
        top, bottom = 2.0 * np.nanmax(high), 0.5 * np.nanmin(low)
        note = notes[i] if notes is not None else ""
        if note:
            # room under the data for the note (lower left), so that it never covers the
            # curve: its height as a fraction of the panel's (about 4 in tall)
            h = min(0.6, ((note.count("\n") + 1) * 7.5 * 1.3 / 72.0 + 0.12) / 4.0)
            bottom *= (top / bottom) ** (-h / (1.0 - h))
        ax.set_ylim(bottom, top)
        if res_axes[i] is None:
            ax.set_xlabel("averaging time tau [s]")
        ax.set_ylabel(f"Allan deviation [{shown_in[i]}]")
        ax.set_title(names[i])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        if note:
            ax.text(0.02, 0.02, note, transform=ax.transAxes, fontsize=7.5, family="monospace",
                    va="bottom", ha="left", bbox=dict(boxstyle="round", fc="white", ec="0.7",
                                                      alpha=0.9))
    if title:
        fig.suptitle(title)
    return fig
