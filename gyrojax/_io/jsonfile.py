"""Results as JSON: numbers that JSON can hold (NaN and inf as null), written atomically."""

import json
import math

import numpy as np

from .outputs import atomic_write


def json_number(x):
    """A JSON number, or null for inf/NaN (standard JSON has neither)."""
    x = float(x)
    return x if math.isfinite(x) else None


def write_json(path, obj) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, allow_nan=False)
            f.write("\n")

    atomic_write(path, write)


def allan_to_json(allan, names: list[str], unit) -> dict:
    """The JSON form of an `AllanVariance`: one list per channel for every per-tau field.
    `unit`: the channels' unit, or one per channel (gyros and accelerometers of one log); each
    channel's is in `channel_units`, and `unit.adev` where all share one (null where not)."""
    per_channel = lambda a: np.asarray(a).reshape(len(allan.tau), -1).T.tolist()  # noqa: E731
    each = [unit] * len(names) if isinstance(unit, str) else list(unit)
    common = each[0] if len(set(each)) == 1 else None
    return {
        "unit": {"tau": "s", "adev": common, "avar": None if common is None else f"({common})^2"},
        "channel_units": each,
        "fs": allan.fs,
        "n_samples": allan.n_samples,
        "confidence": allan.confidence,
        "channels": names,
        "tau": np.asarray(allan.tau).tolist(),
        "m": np.asarray(allan.m).tolist(),
        "adev": per_channel(allan.adev),
        "adev_low": per_channel(allan.adev_low),
        "adev_high": per_channel(allan.adev_high),
        "avar": per_channel(allan.avar),
        "edf": per_channel(allan.edf),
        "noise_alpha": per_channel(allan.alpha),
        # a log with dropouts: the grid samples missing, and per tau whether they were
        # interpolated (else the windows holding one were skipped) and the windows summed
        **({} if allan.filled is None else {
            "missing_samples": allan.n_missing,
            "interpolated": np.asarray(allan.filled).tolist(),
            "windows": np.asarray(allan.windows).tolist()}),
    }
