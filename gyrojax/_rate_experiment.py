"""The paper's rate-table experiment (its section 3), and the scoring and plots that go with it.

Two gyros in series on the rate table measure the same rate. Outputs compared: each raw gyro,
the plain average, the minimum-drift combination, a causal Butterworth low-pass of the average
(order and cutoff picked by a parameter study on the same data against the truth, as the paper
did), and the array Kalman filter built from the Allan-derived N and K, in its three fusion
variants (stacked measurements; weighted measurements, which coincides; track-to-track).
The filter is not tuned on the truth; `q_omega`, the one knob without an Allan counterpart,
comes from the data (`q_omega_from_data`). Where the baselines subtract each gyro's mean over
the rest period that starts the log, the filters get a zero-rate update over it instead.

`run_holdout` scores filters that were tuned on the first part of a log (`fitting.tune_filter`)
on the held-out rest, against the same baselines, with everything the baselines pick from the
truth picked on the first part too.
"""

import dataclasses

import numpy as np

from ._array_model import GyroArrayModel
from ._fusion import fuse, fused_noise, lowpass, optimal_combination
from ._kalman import kalman_filter
from ._noise import NoiseParams

LPF_ORDERS = (1, 2, 3, 4)
# [u]: a log without a rest starts at an unknown rate; next to the biases' default prior
# (bias_sd = 10 u) this hands the first samples' common value to the rate, not to the biases,
# where the unobservable common mode would keep it as a constant error
NO_REST_OMEGA_SD = 1e3
Q_OMEGA_FLOOR = 1e-12  # [u^2/s^3]: where the data show no motion beyond the white noise


def rate_prior(has_rest: bool) -> dict:
    """`GyroArrayModel.from_noise`'s prior for a log with or without a rest at its start."""
    return {} if has_rest else {"omega_sd": NO_REST_OMEGA_SD}


def q_omega_from_data(z, fs: float, model_white_var: float) -> float:
    """The rate's random-walk PSD [u^2/s^3] from the averaged log: Var(diff of the average)
    is q_omega dt plus twice the average's white variance, which the model knows."""
    zbar = np.mean(np.asarray(z), axis=1)
    inc = np.var(np.diff(zbar)) - 2.0 * model_white_var
    return float(max(inc * fs, Q_OMEGA_FLOOR))


MOTION_LAG = 8  # [samples]: longer than a sensor's internal filtering correlates its noise
MOTION_Z = 3.0  # standard errors of the motion statistic that make a log one that moves


def _change_products(x, lag: int):
    x = x - x.mean()
    t = x.size - 2 * lag - 1
    return (x[lag + 1:lag + 1 + t] - x[lag:lag + t]) * (x[2 * lag + 1:] - x[:t])


def _block_se(prod, n_blocks: int = 64) -> float:
    blocks = prod[:prod.size // n_blocks * n_blocks].reshape(n_blocks, -1).mean(axis=1)
    return float(blocks.std(ddof=1) / np.sqrt(n_blocks))


def motion_statistic(z, lag: int = MOTION_LAG) -> tuple[float, float]:
    """Whether the array's average moves, from the data alone: (S [u^2], its standard error
    without motion).

    S = mean over k of (x_k - x_{k-1}) (x_{k+L} - x_{k-L-1}), x the average of the gyros,
    is the sum of the autocovariances of its one-sample changes over lags |h| <= L (the sum
    telescopes). For stationary noise (white, or correlated over fewer than L samples by a
    sensor's filter; drifts add far less) it is 0, whatever its level: no noise model is
    needed. A random-walk rate gives q_omega dt, and smooth motion far more.

    The standard error is that of 64 block means of the same products on a contrast of the
    gyros (signs alternating), in which the common rate cancels, scaled to the average's
    noise variance (read from the gyros' differences from their mean, independent gyros
    assumed): the noise's own scatter, whatever the motion. With one gyro there is no
    contrast, and the blocks of the average itself serve (motion then widens it)."""
    z = np.asarray(z, dtype=np.float64)
    n = z.shape[1]
    if z.shape[0] - 2 * lag - 1 < 64 * 4 * (2 * lag + 2):  # blocks 4x the products' span
        return float("nan"), float("nan")
    s = _change_products(z.mean(axis=1), lag)
    if n == 1:
        return float(s.mean()), _block_se(s)
    used = n - n % 2  # an odd gyro left out: the signs must cancel
    y = z @ (np.where(np.arange(n) % 2 == 0, 1.0, -1.0) * (np.arange(n) < used))
    # scaled to the average's noise variance sum_i var_i / n^2, which for independent gyros
    # is sum_i Var(z_i - mean z) / (n (n - 1)): no motion in either
    target = np.var(z - z.mean(axis=1, keepdims=True), axis=0).sum() / (n * (n - 1))
    y = y * np.sqrt(target / np.var(y))
    return float(s.mean()), _block_se(_change_products(y, lag))


def shows_motion(z) -> bool:
    """`motion_statistic` more than MOTION_Z standard errors above 0 (a log too short to
    tell counts as moving: the filter is then tuned for motion, as without this test)."""
    s, se = motion_statistic(z)
    return not s <= MOTION_Z * se


def default_q_omega(z, fs: float, params: NoiseParams) -> float:
    """`q_omega_from_data` [u^2/s^3] with the average's white variance from `params`' N
    (mean N_i^2 fs / n for n independent gyros): the default wherever none is given."""
    z = np.asarray(z)
    probe = GyroArrayModel.from_noise(params, fs, q_omega=1.0)
    return q_omega_from_data(z, fs, float(np.mean(np.asarray(probe.N) ** 2) * fs / z.shape[1]))


def at_rest(t_len: int, n_rest: int) -> np.ndarray | None:
    """The filters' zero-rate flags for a log of `t_len` samples that starts with `n_rest` at
    rest (`kalman_filter`'s `at_rest`); None without a rest (no zero-rate update)."""
    return np.arange(t_len) < n_rest if n_rest > 0 else None


def _offsets_removed(z, skip: int):
    """The baselines' offset calibration: each gyro's mean over the rest subtracted (nothing
    to calibrate on without one)."""
    return z - z[:skip].mean(axis=0) if skip else z


def score(estimate, truth, fs: float, skip: int = 0) -> dict:
    """RMSE and max |error| [u], and the angle drift [u s, e.g. deg] of the integrated error."""
    e = np.asarray(estimate, dtype=np.float64)[skip:] - np.asarray(truth)[skip:]
    return {"rmse": float(np.sqrt(np.mean(e * e))), "max_error": float(np.max(np.abs(e))),
            "angle_drift": float(np.sum(e) / fs)}


def _lowpass_name(order, cutoff, cutoffs) -> str:
    """The low-pass baseline's label; a cutoff at the top of the searched ones says that any
    filtering cost more (its lag at the table's reversals) than the noise it removed."""
    edge = ", the highest searched: its lag costs more than it removes" if (
        cutoff >= cutoffs[-1]) else ""
    return f"low-pass (order {order}, {cutoff:.3g} Hz{edge})"


def lowpass_study(x, truth, fs: float, skip: int, orders=LPF_ORDERS, n_cutoffs: int = 28):
    """RMSE of a Butterworth low-pass of `x` over orders and cutoffs from 0.2 Hz to 0.45 fs
    (near Nyquist, where it barely filters); the best (order, cutoff) and the table of RMSEs
    (orders x cutoffs)."""
    cutoffs = np.geomspace(0.2, 0.45 * fs, n_cutoffs)
    table = np.array([[score(lowpass(x, fc, fs, o), truth, fs, skip)["rmse"] for fc in cutoffs]
                      for o in orders])
    i, j = np.unravel_index(np.argmin(table), table.shape)
    return int(orders[i]), float(cutoffs[j]), cutoffs, table


@dataclasses.dataclass
class RateTableResult:
    """What `run_rate_table` measured: the series, the table of scores, and the settings."""

    t: np.ndarray
    truth: np.ndarray
    raw: np.ndarray  # (T, N)
    outputs: dict  # name -> (T,) estimate
    scores: dict  # name -> score()
    lpf: tuple  # (order, cutoff Hz, cutoffs, rmse table)
    q_omega: float
    skip: int  # samples at rest, left out of the scores
    unit: str
    fused: dict


def run_rate_table(z, truth, fs: float, params: NoiseParams, *, q_omega: float | None = None,
                   rest_s: float = 2.0, unit: str = "deg/s") -> RateTableResult:
    """Score every output on a rate-table log `z` (T, N) against the true rate `truth` (T,).

    `params` carries each gyro's N and K (the Allan-derived values). The log starts with
    `rest_s` seconds at rest: the baselines have each gyro's mean over it subtracted (the usual
    offset calibration), the filters get the raw log and estimate the biases themselves, with
    a zero-rate update over the rest (`kalman_filter`'s `at_rest`), and the scores start
    after it. `rest_s` = 0 is a log without a rest: no offset calibration, no zero-rate
    update, the filters' prior rate unknown (`NO_REST_OMEGA_SD`), every output scored from
    the first sample (each carries the gyros' offsets).
    """
    z = np.asarray(z, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    skip = int(round(rest_s * fs))
    if not (0 < skip or rest_s == 0) or not skip < z.shape[0]:
        raise ValueError(f"`rest_s` = {rest_s} s must be shorter than the log and at least "
                         "one sample (or 0: no rest)")
    if q_omega is None:
        q_omega = default_q_omega(z, fs, params)
    model = GyroArrayModel.from_noise(params, fs, q_omega=q_omega, **rate_prior(skip > 0))
    zc = _offsets_removed(z, skip)
    avg = zc.mean(axis=1)
    order, cutoff, cutoffs, table = lowpass_study(avg, truth, fs, skip)
    outputs = {f"raw gyro {i + 1}": zc[:, i] for i in range(z.shape[1])}
    outputs["average"] = avg
    outputs["min-drift combination"] = np.asarray(optimal_combination(model, zc))
    outputs[_lowpass_name(order, cutoff, cutoffs)] = np.asarray(lowpass(avg, cutoff, fs, order))
    rest = at_rest(z.shape[0], skip)
    outputs["Kalman filter"] = np.asarray(kalman_filter(model, z, at_rest=rest).omega)
    for method, name in (("weighted", "weighted-measurement"), ("track", "track-to-track")):
        outputs[f"Kalman, {name} fusion"] = np.asarray(fuse(model, z, method,
                                                            at_rest=rest).omega)
    scores = {k: score(v, truth, fs, skip) for k, v in outputs.items()}
    fn = fused_noise(model)
    fused = {"N": float(fn.N), "K": float(fn.K), "drift_growth": float(fn.drift_growth)}
    return RateTableResult(t=np.arange(z.shape[0]) / fs, truth=truth, raw=z, outputs=outputs,
                           scores=scores, lpf=(order, cutoff, cutoffs, table), q_omega=q_omega,
                           skip=skip, unit=unit, fused=fused)


@dataclasses.dataclass
class HoldoutResult:
    """What `run_holdout` measured: the series, scores on both parts, and the settings."""

    t: np.ndarray
    truth: np.ndarray
    outputs: dict  # name -> (T,) estimate over the whole log
    scores: dict  # name -> score() on the held-out part [n_train, T)
    train_scores: dict  # name -> score() on the training part [skip, n_train)
    lpf: tuple  # (order, cutoff Hz), picked on the training part
    n_train: int
    skip: int
    unit: str


def run_holdout(z, truth, fs: float, models: dict, n_train: int, *, rest_s: float = 2.0,
                unit: str = "deg/s") -> HoldoutResult:
    """Score the raw gyros, their average, a low-pass and each filter in `models` on the
    held-out part `[n_train, T)` of a rate-table log.

    **Arguments:**

    - `z`: (T, N) log [u]; `truth`: (T,) the table's rate [u]; `fs` [Hz].
    - `models`: name -> `GyroArrayModel` (e.g. the Allan-derived one and the tuned one).
    - `n_train`: samples of the training part, where the filters were tuned.
    - `rest_s`: seconds at rest at the start: the baselines' offsets are each gyro's mean
      over it and the filters take a zero-rate update over it (as `run_rate_table`), and the
      training part is scored after it; 0: no rest (as `run_rate_table`).

    Whatever is picked against the truth is picked on the training part only: the low-pass
    order and cutoff (`lowpass_study`), like the tuning of the filters. Every output runs over
    the whole log (a filter's state carries into the held-out part, as it would in use);
    only the scores are split.

    **Returns:** a `HoldoutResult`.
    """
    z = np.asarray(z, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    t_len = z.shape[0]
    skip = int(round(rest_s * fs))
    if not (0 < skip or rest_s == 0) or not skip < n_train < t_len:
        raise ValueError(f"need 0 < rest ({skip} samples; or exactly 0) < training part "
                         f"({n_train} samples) < log ({t_len} samples)")
    zc = _offsets_removed(z, skip)
    avg = zc.mean(axis=1)
    order, cutoff, cutoffs, _ = lowpass_study(avg[:n_train], truth[:n_train], fs, skip)
    outputs = {f"raw gyro {i + 1}": zc[:, i] for i in range(z.shape[1])}
    outputs["average"] = avg
    outputs[_lowpass_name(order, cutoff, cutoffs)] = np.asarray(lowpass(avg, cutoff, fs, order))
    rest = at_rest(t_len, skip)
    for name, model in models.items():
        outputs[name] = np.asarray(kalman_filter(model, z, at_rest=rest).omega)
    held = {k: score(v[n_train:], truth[n_train:], fs) for k, v in outputs.items()}
    train = {k: score(v[:n_train], truth[:n_train], fs, skip) for k, v in outputs.items()}
    return HoldoutResult(t=np.arange(t_len) / fs, truth=truth, outputs=outputs, scores=held,
                         train_scores=train, lpf=(order, cutoff), n_train=n_train, skip=skip,
                         unit=unit)


def holdout_markdown(res: HoldoutResult) -> str:
    u = res.unit
    fs = 1.0 / (res.t[1] - res.t[0])
    lines = [f"| output | held-out RMSE [{u}] | held-out max error [{u}] | held-out angle drift "
             f"[{angle_unit(u)}] | training-part RMSE [{u}] |", "|---|---|---|---|---|"]
    for name, s in res.scores.items():
        lines.append(f"| {name} | {s['rmse']:.4g} | {s['max_error']:.4g} | "
                     f"{s['angle_drift']:+.4g} | {res.train_scores[name]['rmse']:.4g} |")
    lines.append("")
    lines.append(f"Training part: {res.skip / fs:g} s to {res.n_train / fs:g} s (scored after "
                 f"the rest period); held out: {res.n_train / fs:g} s to {len(res.t) / fs:g} s.")
    return "\n".join(lines)


def holdout_json(res: HoldoutResult) -> dict:
    from ._io import json_number

    fs = 1.0 / (res.t[1] - res.t[0])
    units = {"rmse": res.unit, "max_error": res.unit, "angle_drift": angle_unit(res.unit)}

    def table(scores):
        return {k: {**{m: json_number(v[m]) for m in units}, "units": units}
                for k, v in scores.items()}

    return {"unit": res.unit,
            "training_part_s": [res.skip / fs, res.n_train / fs],
            "held_out_part_s": [res.n_train / fs, len(res.t) / fs],
            "lowpass": {"order": res.lpf[0], "cutoff_hz": res.lpf[1],
                        "picked_on": "training part"},
            "held_out": table(res.scores), "training_part": table(res.train_scores)}


def plot_holdout_error(res: HoldoutResult, before: str, after: str, window_s: float = 4.0):
    """The rate error of two outputs (`before`, `after`) over the held-out part, and a zoom on
    its first `window_s` seconds with the true rate for reference."""
    from matplotlib.figure import Figure

    u = res.unit
    fs = 1.0 / (res.t[1] - res.t[0])
    fig = Figure(figsize=(11, 7), layout="constrained")
    ax_all, ax_zoom = fig.subplots(2, 1)
    held = slice(res.n_train, None)
    zoom = slice(res.n_train, res.n_train + int(window_s * fs))
    for name in (before, after):
        e = res.outputs[name] - res.truth
        label = (f"{name}: RMSE {res.scores[name]['rmse']:.3g} {u}, "
                 f"max {res.scores[name]['max_error']:.3g} {u}")
        ax_all.plot(res.t[held], e[held], lw=0.5, label=label)
        ax_zoom.plot(res.t[zoom], e[zoom], lw=0.8, label=name)
    ax_all.set_title("Rate error on the held-out part")
    twin = ax_zoom.twinx()
    twin.plot(res.t[zoom], res.truth[zoom], "k--", lw=0.8, alpha=0.5)
    twin.set_ylabel(f"true rate [{u}] (dashed)")
    ax_zoom.set_title(f"First {window_s:g} s of the held-out part")
    for ax in (ax_all, ax_zoom):
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"rate error [{u}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    return fig


def simulate_paper_rate_table(key, duration: float = 60.0, fs: float = 1000.0,
                              offsets=(0.35, -0.21)):
    """Two AM-GYRO V02 (Table 3's X- and Y-axis values as gyro 1 and 2) in series on the
    paper's profile (30 deg/s, +-30 deg swing), starting with 2 s at rest, with constant
    offsets [deg/s] like the paper's raw data. Returns (z (T, 2), truth (T,), params)."""
    from . import _paper
    from ._rate_table import rate_table
    from ._simulate import simulate

    params = _paper.am_gyro_v02("deg/s")
    rest = int(round(2.0 * fs))
    table = rate_table("paper", fs, duration - 2.0)
    truth = np.concatenate([np.zeros(rest), np.asarray(table.rate)])
    noise = np.asarray(simulate(key, params, fs, truth.size))
    z = truth[:, None] + noise + np.asarray(offsets)[None, :]
    return z, truth, params


def angle_unit(unit: str) -> str:
    """The unit of an integrated rate: deg/s -> deg, rad/s -> rad, else 'unit*s'."""
    return unit[:-2] if unit.endswith("/s") else f"{unit}*s"


def table_markdown(res: RateTableResult) -> str:
    u = res.unit
    lines = [f"| output | RMSE [{u}] | max error [{u}] | angle drift [{angle_unit(u)}] |",
             "|---|---|---|---|"]
    for name, s in res.scores.items():
        lines.append(f"| {name} | {s['rmse']:.4g} | {s['max_error']:.4g} | "
                     f"{s['angle_drift']:+.4g} |")
    return "\n".join(lines)


def plot_rate_table(res: RateTableResult, window_s: float = 6.0):
    """Figures like the paper's 13-14: raw rates, KF vs raw, KF vs low-pass, and the errors."""
    from matplotlib.figure import Figure

    u = res.unit
    fig = Figure(figsize=(11, 9), layout="constrained")
    axs = fig.subplots(2, 2)
    fs = 1.0 / (res.t[1] - res.t[0])
    start = res.skip
    sl = slice(start, start + int(window_s * fs))
    t = res.t[sl]
    lpf_name = next(k for k in res.outputs if k.startswith("low-pass"))
    # the legend keeps the order and cutoff; the table says why a cutoff is at the edge
    lpf_label = lpf_name.split(", the highest")[0] + (")" if ", the highest" in lpf_name else "")
    kf = res.outputs["Kalman filter"]
    ax = axs[0, 0]
    for i in range(res.raw.shape[1]):
        ax.plot(t, res.raw[sl, i], lw=0.5, label=f"raw gyro {i + 1}")
    ax.plot(t, res.truth[sl], "k--", lw=1, label="true rate")
    ax.set_title("Raw gyro outputs")
    ax = axs[0, 1]
    ax.plot(t, res.raw[sl, 0], lw=0.5, alpha=0.6, label="raw gyro 1")
    ax.plot(t, kf[sl], lw=1, label="Kalman filter")
    ax.plot(t, res.truth[sl], "k--", lw=1, label="true rate")
    ax.set_title("Kalman filter vs raw")
    ax = axs[1, 0]
    ax.plot(t, res.outputs[lpf_name][sl], lw=1, label=lpf_label)
    ax.plot(t, kf[sl], lw=1, label="Kalman filter")
    ax.plot(t, res.truth[sl], "k--", lw=1, label="true rate")
    ax.set_title("Kalman filter vs low-pass filter")
    ax = axs[1, 1]
    for name in ("raw gyro 1", "average", lpf_name, "Kalman filter"):
        ax.plot(t, res.outputs[name][sl] - res.truth[sl], lw=0.7,
                label=f"{lpf_label if name == lpf_name else name}: RMSE "
                      f"{res.scores[name]['rmse']:.3g} {u}")
    ax.set_title("Error against the true rate")
    for ax in axs.ravel():
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"rate [{u}]")
        ax.grid(alpha=0.3)
    for ax in axs[0]:
        ax.legend(fontsize=7, loc="upper right")
    for ax in axs[1]:  # below the axes: the errors' spikes and the swing fill the plot area
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=2)
    n = res.raw.shape[1]
    fig.suptitle(f"Rate-table test: {n} gyro{'s' if n > 1 else ''} in series, q_omega = "
                 f"{res.q_omega:.3g} ({u})^2/s^3")
    return fig


def rate_table_json(res: RateTableResult) -> dict:
    from ._io import json_number

    order, cutoff, cutoffs, table = res.lpf
    return {"unit": res.unit, "q_omega": {"value": res.q_omega, "unit": f"({res.unit})^2/s^3"},
            "scored_from_s": res.skip / (1.0 / (res.t[1] - res.t[0])),
            "scores": {k: {"rmse": json_number(v["rmse"]), "max_error": json_number(
                v["max_error"]), "angle_drift": json_number(v["angle_drift"]),
                "units": {"rmse": res.unit, "max_error": res.unit,
                          "angle_drift": angle_unit(res.unit)}} for k, v in res.scores.items()},
            "lowpass_study": {"order": order, "cutoff_hz": cutoff,
                              "at_highest_cutoff": bool(cutoff >= cutoffs[-1]),
                              "cutoffs_hz": [float(c) for c in cutoffs],
                              "rmse": {str(o): [float(x) for x in row]
                                       for o, row in zip(LPF_ORDERS, table)}},
            "fused_noise_prediction": {
                "N": {"value": res.fused["N"], "unit": f"{res.unit}/sqrt(Hz)"},
                "K": {"value": res.fused["K"], "unit": f"{res.unit}/s/sqrt(Hz)"},
                "drift_growth": {"value": res.fused["drift_growth"],
                                 "unit": f"({res.unit})^2/s"}}}



