"""Argument types (finite and positive numbers, number lists) and the options several commands
share (the timing options, the units help)."""

import argparse
import math

from .._dropouts import MAX_INTERPOLATED


def _number_list(text, name, kind):
    try:
        values = [kind(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name} must be comma-separated {kind.__name__}s, got {text!r}") \
            from None
    if not values:
        raise ValueError(f"{name} is empty")
    return values


def _number(text: str) -> float:
    """An option's number: NaN and inf are refused by argparse, naming the option."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    """An option's number that must be > 0 (a duration, a PSD), refused by argparse otherwise."""
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _probability(text: str) -> float:
    """A false-alarm probability per gyro and sample: in (0, 0.1)."""
    value = _number(text)
    if not 0 < value < 0.1:
        raise argparse.ArgumentTypeError(f"must be a probability in (0, 0.1), got {text!r}")
    return value


# --gaps: what each choice does with a log whose timestamps show dropouts
_GAP_HELP = {
    "auto": "skip where that keeps at least half of a tau's windows, else interpolate",
    "skip": "the Allan variance from the windows without a missing sample (exact, unbiased)",
    "interpolate": f"fill each dropout (of at most {MAX_INTERPOLATED} samples) with the "
                   "straight line between its neighbours (biased by at most about 1.5 x the "
                   "fraction filled)",
    "fill": "fill the dropouts with masked samples the filter steps through",
    "longest": "analyse the longest stretch without a dropout",
    "error": "stop with an error",
}


def _timing_options(cmd, gaps=("auto", "skip", "interpolate", "longest", "error")) -> None:
    """--topic, --time, --sort-stamps, --time-unit and --gaps (`gaps`: its choices, the
    first the default)."""
    cmd.add_argument("--topic", help="the stream of a ROS bag (an Imu topic; default: the "
                     "bag's only one) or of a PX4 ULog (default sensor_combined; "
                     "sensor_gyro, sensor_accel, name:k for instance k); fit takes several, "
                     "comma-separated: a gyro and an accelerometer topic, one config file")
    cmd.add_argument("--time", help="the timestamp column (name or 0-based index): the rate "
                     "is read from it and each message placed on the sensor's sample grid "
                     "(jitter told from dropouts); never taken as a channel "
                     "(default for bags, ULogs and EuRoC CSVs: their timestamps)")
    cmd.add_argument("--sort-stamps", action="store_true",
                     help="read the messages in timestamp order (the ones that went back "
                     "counted in the output) instead of stopping at a stamp that goes back by "
                     "more than half a sample interval (smaller steps back are jitter)")
    cmd.add_argument("--time-unit", choices=("s", "ms", "us", "ns"),
                     help="unit of --time (default: the unit its header gives in brackets, "
                     "e.g. '#timestamp [ns]', else s)")
    cmd.add_argument("--gaps", choices=gaps,
                     help="what samples missing from the timestamps' grid (dropouts) do: " +
                     "; ".join(f"{g}: {_GAP_HELP[g]}" + (" (default)" if i == 0 else "")
                               for i, g in enumerate(gaps)))
    cmd.set_defaults(gaps_choices=gaps)


_UNITS_HELP = ("rate unit of the log: rad/s, mrad/s, urad/s, deg/s, mdeg/s, deg/min, deg/h, "
               "rad/h, rpm, rps (default: the unit the column headers give in brackets, e.g. "
               "'gx [rad/s]', or a common log's naming convention, else deg/s)")
