"""What `fuse`, `tune` and `montecarlo` take beside the log: a `gyrojax fit` JSON read as the
array filter's per-gyro noise (N and K, matched to the log's gyros by name or position), with
notes where it looks like another sensor's or another rate's; and the rest period at the log's
start (inside the part read, at rest in the truth column, or still in the data)."""

import math
from pathlib import Path

import numpy as np

from ._output import _unit_free
from ._progress import _note


def _params_from_fit_json(path, n_gyros, unit, gyro_names=None, sampled=None):
    """Per-gyro N, K and a kept Gauss-Markov term (G, Tc) from a `gyrojax fit` JSON (a dropped
    K at its upper bound); `n_gyros`
    None takes every fitted channel. With the log's `gyro_names`, fitted channels of the same
    names are matched to them by name (any order); other names are matched by position, with
    a note on stderr, unless a name is at another position in the log (a slip, such as the
    fit's first gyro given as --truth). `sampled`, a dict, receives per gyro (in the log's
    order) the rate each was fitted at, 'fs' [Hz], and its quantization 'Q' [unit s]."""
    import json

    from .. import units
    from .._noise import NoiseParams

    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file (--params: a `gyrojax fit` JSON)")
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not readable as JSON ({e})") from None
    if not (isinstance(doc, dict) and isinstance(doc.get("channels"), list)
            and all(isinstance(c, dict) for c in doc["channels"])):
        other = next((f" (it is `gyrojax {cmd}`'s output)" for cmd, key in (
            ("allan", "adev"), ("tune", "tuning"), ("fuse", "fused_noise_prediction"),
            ("montecarlo", "sizes")) if isinstance(doc, dict) and key in doc), "")
        raise ValueError(f"{path}: not a `gyrojax fit` JSON{other}: --params takes the file "
                         "`gyrojax fit --json` writes, with a 'channels' list of fits")
    if "unit" not in doc:
        raise ValueError(f"{path}: not a `gyrojax fit` JSON: it has no 'unit'")
    try:
        units.rate_factor(doc["unit"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: its 'unit': {e}") from None
    try:
        channels = [c for c in doc["channels"] if c.get("params")]
        names = [str(c.get("name", i)) for i, c in enumerate(channels)]
        factor = units.rate_factor(doc["unit"]) / units.rate_factor(unit)
        n = [c["params"]["N"]["value"] for c in channels]
        k = [c["params"]["K"]["value"] if c["params"]["K"]["kept"] else c["params"]["K"]["upper"]
             for c in channels]
        fs = [c.get("fs") for c in channels]
        q = [(c["params"].get("Q") or {}).get("value") or 0.0 for c in channels]
        g, tc = zip(*(_markov_of(c["params"]) for c in channels)) if channels else ((), ())
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        what = f"no {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: not a `gyrojax fit` JSON: a fitted channel's record is "
                         f"incomplete ({what}; expected 'unit' and, per channel, 'params' with "
                         "N and K)") from None
    if n_gyros is not None and len(channels) > n_gyros and gyro_names is not None:
        # a 3-axis fit for a log of its x axes: the log's gyros picked out of it by name
        bare, log_bare = [_unit_free(g) for g in names], [_unit_free(g) for g in gyro_names]
        if all(bare.count(g) == 1 for g in log_bare):
            pick = [bare.index(g) for g in log_bare]
            _note(None, f"{path}: using its channels {[names[i] for i in pick]} (of {names}) "
                        "for the log's gyros, by name")
            names, n, k, fs, q, g, tc = ([v[i] for i in pick]
                                         for v in (names, n, k, fs, q, g, tc))
            channels = [channels[i] for i in pick]
    if n_gyros is not None and len(channels) != n_gyros:
        raise ValueError(f"{path}: has {len(channels)} fitted channel(s), the log has {n_gyros} "
                         "gyro column(s)" + (
                             f" ({list(gyro_names)}, not all of them among its {names})"
                             if gyro_names is not None and len(channels) > n_gyros else ""))
    for name, vals in (("N", n), ("K", k)):
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0
               for v in vals):
            raise ValueError(f"{path}: a channel has no usable {name} ({vals}); refit or pass "
                             "the filter a model by hand")
    if gyro_names is not None and names != list(gyro_names):
        bare, log_bare = names, list(gyro_names)
        if sorted(bare) != sorted(log_bare):  # 'g1' fitted is 'g1 [deg/s]' in the log
            bare, log_bare = [_unit_free(g) for g in names], [_unit_free(g) for g in gyro_names]
        if sorted(bare) == sorted(log_bare) and len(set(bare)) == len(bare):
            order = [bare.index(g) for g in log_bare]
            n, k, fs, q, g, tc = ([v[i] for i in order] for v in (n, k, fs, q, g, tc))
        else:
            moved = [g for i, g in enumerate(log_bare) if g in bare and bare.index(g) != i]
            if moved:
                raise ValueError(
                    f"{path}'s channels are {names}, the log's gyro columns {list(gyro_names)}: "
                    f"{moved[0]!r} is fitted channel {bare.index(moved[0]) + 1} but log gyro "
                    f"{log_bare.index(moved[0]) + 1}, so matching them by position would give "
                    "gyros each other's noise; check --columns and --truth")
            _note(None, f"{path}'s channels {names} are matched to the log's gyro columns "
                        f"{list(gyro_names)} by position")
    if sampled is not None:
        sampled.update(fs=fs, Q=[v * factor if isinstance(v, (int, float)) else 0.0
                                 for v in q])
    return NoiseParams(N=np.asarray(n) * factor, K=np.asarray(k) * factor,
                       G=np.asarray(g, dtype=np.float64) * factor,
                       Tc=np.asarray(tc, dtype=np.float64))


def _markov_of(params: dict) -> tuple[float, float]:
    """A fitted channel's Gauss-Markov term (G [its unit], Tc [s]), kept, with a resolved
    finite Tc; (0, inf) where it has none, or where Tc lies beyond the fit's taus (G and Tc
    then split a slope the curve does not resolve): no Gauss-Markov state for it."""
    g, tc = params.get("G") or {}, params.get("Tc") or {}
    value, time = g.get("value"), tc.get("value")
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if (g.get("kept") is True and number(value) and value > 0 and number(time)
            and 0 < time < np.inf and tc.get("resolved", True) is not False):
        return float(value), float(time)
    return 0.0, np.inf


_NOISE_MISMATCH = 2.0  # the log's sample-to-sample noise against the fit's, as an ADEV ratio


def _check_params_match_log(args, data, mask, rate, names, params, sampled) -> None:
    """Notes where --params looks like another sensor's or another rate's: the fit's sample
    rate differs from the log's, or a gyro's Allan deviation at 1/rate, read from its
    sample-to-sample differences (a median, which motion hardly moves), is off the fitted
    model's sqrt(N^2 fs + 3 Q^2 fs^2) by more than 2x. The filter weighs the gyros by N: with
    another sensor's N it can follow the rate far worse than a raw gyro, without an error."""
    fitted = {f for f in sampled["fs"] if isinstance(f, (int, float))}
    if fitted and any(abs(f / rate - 1.0) > 0.01 for f in fitted):
        _note(args, f"{args.params} was fitted at {', '.join(f'{f:g}' for f in sorted(fitted))} "
                    f"Hz, this log is read at {rate:g} Hz: if they are one sensor, --rate (or "
                    "the --time column's unit) is wrong for one of them")
    for i, name in enumerate(names):
        z = data[:, i] if mask is None else np.where(mask[:, i], data[:, i], np.nan)
        d = np.diff(z)
        d = d[np.isfinite(d)]
        if d.size < 100:
            continue
        spread = 1.4826 * np.median(np.abs(d - np.median(d)))  # sd of a Gaussian's
        if not spread > 0:  # quantized counts: half the differences are 0
            continue
        seen = spread / math.sqrt(2.0)
        n_i, q_i = float(params.N[i]), sampled["Q"][i]
        model = math.sqrt(n_i**2 * rate + 3.0 * q_i**2 * rate**2)
        if not 1 / _NOISE_MISMATCH <= seen / model <= _NOISE_MISMATCH:
            _note(args, f"gyro {name!r}: its Allan deviation at 1/rate, from the log's "
                        f"sample-to-sample differences, is {seen:.3g} {args.units}, "
                        f"{seen / model:.2g}x what {args.params} predicts ({model:.3g}, N = "
                        f"{n_i:.3g} {args.units}/sqrt(Hz)): is the fit from this sensor, in "
                        "these units, at this rate? The filter weighs the gyros by N")
_NO_REST = ("--rest 0: the log has no rest period, so the raw gyros and the baselines keep "
            "their offsets (nothing to calibrate them on), the filters have no zero-rate "
            "update and take the first sample's rate as unknown, and the scores start at the "
            "first sample")


def _rest_in_part_read(args, rest_s, rate, clock, first_row) -> int:
    """The samples of --rest (the file's first `rest_s` seconds) in the part read: with
    --gaps longest that part may start later, and counted from its own start the rest would
    pin a stretch that may be moving. A rest that ends before it is an error."""
    if rest_s == 0:  # no rest: nothing to count, nothing to pin
        return 0
    start_s = 0.0 if clock is None else clock["start_s"]
    n_rest = round((rest_s - start_s) * rate)
    if start_s > 0 and n_rest <= 0:
        raise ValueError(f"--rest {rest_s:g} s ends before the part of the log that is read: "
                         f"the longest stretch without a gap starts {start_s:g} s after the "
                         f"first sample (data row {first_row + 1}), and the rest is counted "
                         "from the first sample")
    if start_s > 0:
        _note(args, f"the part read starts {start_s:g} s into the log (--gaps longest): its "
                    f"first {n_rest / rate:g} s are what is left of --rest {rest_s:g} s")
    return n_rest


def _check_still(args, z_rest, params, rate, rest_s):
    """Without a truth, --rest is taken on trust; a note where the gyros' average varies over
    it 3x more (rms) than their white noise explains, as it would if the log moved there."""
    from .._array_model import GyroArrayModel

    rows = np.isfinite(z_rest).any(axis=1)  # with --gaps, the samples some gyro has
    if rows.sum() < 50:
        return
    white = np.asarray(GyroArrayModel.from_noise(params, rate, q_omega=1.0).N) ** 2 * rate
    avg = np.nanmean(z_rest[rows], axis=1)
    expected = float(np.sqrt(np.mean(white) / z_rest.shape[1]))
    seen = float(np.nanstd(avg))
    if seen > 3.0 * expected:
        _note(args, f"over --rest {rest_s:g} s the gyros' average varies by {seen:.3g} "
                    f"{args.units} rms, {seen / expected:.1f}x what their white noise explains "
                    f"({expected:.3g} {args.units}): if the log moves there, the zero-rate "
                    "update reads the motion as bias")


def _check_at_rest(truth, skip, rest_s, unit, first_row=0):
    """The --rest period is where the raw gyros' offsets are read and the filters take their
    zero-rate update (the baselines' and the filters' scores depend on it): the truth must be
    at rest there, within 1% of its largest rate. `first_row`: the file's data row of
    truth[0] (with --gaps longest)."""
    truth = np.asarray(truth)
    top = float(np.max(np.abs(truth)))
    moving = np.abs(truth[:skip]) > 0.01 * top
    if moving.any():
        raise ValueError(
            f"the truth column moves during the first --rest {rest_s:g} s (from data row "
            f"{first_row + int(np.argmax(moving)) + 1}, up to "
            f"{float(np.max(np.abs(truth[:skip]))):.3g} "
            f"{unit}): that is where the raw gyros' offsets are read and the filter's biases "
            "pinned. Start the log at rest, or give a --rest that ends before the motion")
