"""Argument types (finite and positive numbers, number lists) and the options several commands
share (the timing options, the units help)."""

import argparse
import math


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


def _timing_options(cmd, fill: bool = False) -> None:
    cmd.add_argument("--topic", help="the stream of a ROS bag (an Imu topic; default: the "
                     "bag's only one) or of a PX4 ULog (default sensor_combined; "
                     "sensor_gyro, sensor_accel, name:k for instance k); fit takes several, "
                     "comma-separated: a gyro and an accelerometer topic, one config file")
    cmd.add_argument("--time", help="the timestamp column (name or 0-based index): the rate "
                     "is read from it and the log checked for gaps; never taken as a channel "
                     "(default for bags, ULogs and EuRoC CSVs: their timestamps)")
    cmd.add_argument("--sort-stamps", action="store_true",
                     help="sort messages whose timestamps go backwards (counted in the output) "
                     "instead of stopping with an error naming the first")
    cmd.add_argument("--time-unit", choices=("s", "ms", "us", "ns"),
                     help="unit of --time (default: the unit its header gives in brackets, "
                     "e.g. '#timestamp [ns]', else s)")
    cmd.add_argument("--gaps", choices=("error", "longest", "fill") if fill else (
        "error", "longest"),
                     help="what a gap in the timestamps does: stop with an error (default), "
                     "analyse the longest stretch without one" + (
                         ", or fill it with masked samples the filter steps through"
                         if fill else ""))


_UNITS_HELP = ("rate unit of the log: rad/s, mrad/s, urad/s, deg/s, mdeg/s, deg/min, deg/h, "
               "rad/h, rpm, rps (default: the unit the column headers give in brackets, e.g. "
               "'gx [rad/s]', or a common log's naming convention, else deg/s)")
