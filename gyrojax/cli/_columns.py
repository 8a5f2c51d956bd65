"""Which column of a log is what: the channels, the timestamps and a rate-table truth
(`--columns`, `--time`, `--truth`, or names a common log uses), and the units their headers
give in brackets (`gx [rad/s]`, `#timestamp [ns]`), adopted where no option gives them. A
timestamp column is never taken as a channel, and a sample rate no gyro log has is refused."""

import shlex

import numpy as np

from ._progress import _note


def _one_instance(path, instances) -> None:
    """An ArduPilot IMU log with several IMUs logs their rows interleaved, told apart only by
    the instance column I: analysed together they would be one channel switching between
    gyros (and their biases) every row."""
    found = np.unique(instances)
    if found.size > 1:
        listed = ", ".join(f"{v:g}" for v in found[:8]) + (", ..." if found.size > 8 else "")
        raise ValueError(f"{path}: the rows interleave ArduPilot IMU instances {listed} "
                         "(column 'I'): keep one instance's rows, e.g. mavlogdump.py --types "
                         "IMU --condition 'IMU.I==0' --format csv")


def _column_roles(path, names, columns, args, truth=None) -> dict:
    """The file's column index of each role: "time" (--time), "truth" (`truth`) and
    "channels" (`columns`, or every other column); errors name the file and the column."""
    from .._io import _parse_columns

    timed = getattr(args, "time", None) is not None
    roles = {}
    skip = {}
    if timed:
        time_col = _parse_columns(args.time, names, path)
        if len(time_col) != 1:
            raise ValueError(f"{path}: --time names one column, got {args.time!r}")
        skip[time_col[0]] = "the --time column"
        roles["time"] = time_col[0]
    if truth is not None:
        try:
            truth_col = _parse_columns(truth, names, path)
        except ValueError:
            raise ValueError(f"{path}: no column {truth!r} for --truth (columns: {names}; "
                             "a name or a 0-based index)") from None
        if len(truth_col) != 1:
            raise ValueError(f"{path}: --truth names one column, got {truth!r}")
        if truth_col[0] in skip:
            raise ValueError(f"{path}: --truth and --time name the same column {truth!r}")
        skip[truth_col[0]] = "the truth column"
        roles["truth"] = truth_col[0]
    cols = list(range(len(names))) if columns is None else _parse_columns(columns, names,
                                                                            path)
    if timed and columns is not None and roles["time"] in cols:
        raise ValueError(f"{path}: --columns includes the --time column "
                         f"{names[roles['time']]!r}")
    if truth is not None and columns is not None and roles["truth"] in cols:
        raise ValueError(f"{path}: --columns includes the --truth column "
                         f"{names[roles['truth']]!r}: the truth is scored against, not fused")
    cols = [c for c in cols if c not in skip]
    if not cols:
        raise ValueError(f"{path}: no {'gyro ' if truth else ''}column besides "
                         + " and ".join(f"{what} {names[i]!r}" for i, what in skip.items()))
    roles["channels"] = cols
    return roles


def _header_units(path, names, roles, args) -> None:
    """The units the columns used give, against --units and --time-unit: in brackets in the
    header ('w_x [rad s^-1]', '#timestamp [ns]'), or by a common log's naming convention
    (ROS's `angular_velocity`, PX4's `gyro_rad[0]`, ArduPilot's `TimeUS`; `units.name_unit`).
    A unit fills in an option not given (with a note). A bracketed unit that contradicts the
    option is an error: analysed in --units the data would be off by the units' factor,
    without a word; a name's convention is weaker evidence, so a contradiction is a note. A
    channel picked by default whose header or name says it is not a rate (an acceleration, a
    temperature, raw counts, a time) is refused, unless every other column picked by default
    is a rate by its header or name: then those are the gyro columns (an IMU export with its
    accelerometer, EuRoC's or ArduPilot's), with a note. One that --columns or --truth picks
    gets a note. A `fit` batch settles the units of all its files first (`_batch_units`)."""
    from .._io import column_units
    from ..units import ardupilot_field, canonical_accel_unit, header_unit, name_unit

    defined = column_units(path, getattr(args, "topic", None))  # a bag's, ULog's, EuRoC's

    def stated_unit(name):  # by the header's brackets, else by the format
        return header_unit(name) or defined.get(name)

    used = roles["channels"] + ([roles["truth"]] if "truth" in roles else [])
    picked = getattr(args, "columns", None) is not None
    rates, named, refused, analysed, accels = {}, {}, [], [], {}
    rate_columns, refused_columns = [], []
    for i in used:
        kind, unit = stated_unit(names[i]) or (None, None)
        strong = kind is not None
        if not strong:
            kind, unit = name_unit(names[i]) or (None, None)
        ardupilot = not strong and kind is None and ardupilot_field(names[i], names)
        if ardupilot:
            kind, unit = ardupilot, names[i]
        if kind == "rate":
            (rates if strong else named).setdefault(unit, names[i])
            rate_columns.append(i)
            continue
        if (kind == "acceleration" and strong and getattr(args, "accelerometers", False)
                and canonical_accel_unit(unit) is not None):
            accels[names[i]] = canonical_accel_unit(unit)
            rate_columns.append(i)  # a channel, analysed in its own unit
            continue
        if kind is None:
            continue
        if kind == "unknown":
            _note(args, f"{path}: column {names[i]!r} gives a unit gyrojax does not know "
                        f"({unit}); it is read in --units ({args.units})")
            continue
        what = "times" if kind == "time" else kind
        by = (f"in {unit} by its header" if strong else "in ArduPilot's IMU message"
              if ardupilot else "by its name")
        if picked or i == roles.get("truth"):
            analysed.append(f"{path}: column {names[i]!r} holds {what} {by}, not an angular "
                            "rate; it is analysed as one, in {units}, as the options ask")
        elif kind == "time" and strong:
            raise ValueError(
                f"{path}: column {names[i]!r} holds times ({unit}) by its header, not an "
                f"angular rate: give --time {shlex.quote(names[i])} to read the rate from it, "
                "or --columns to pick the gyro columns")
        else:
            refused.append(f"{names[i]!r} ({what} {by})")
            refused_columns.append(i)
    gyros = [i for i in roles["channels"] if i in rate_columns]
    # mavlogdump's float 'timestamp' beside TimeUS: left out too (`_refuse_time_column` would)
    timelike = {i for i in roles["channels"] if _time_named(names[i])} - set(rate_columns)
    if refused and gyros and not picked and set(roles["channels"]) <= (
            set(rate_columns) | set(refused_columns) | timelike):
        roles["channels"] = gyros  # an IMU export: its rate columns are the gyros
        left = refused + [f"{names[i]!r} (times by its name)" for i in sorted(timelike)]
        what = ("angular-rate and acceleration columns" if accels else "angular-rate columns")
        _note(args, f"{path}: reading the {what} "
                    f"{[names[i] for i in gyros]} as the {'channels' if accels else 'gyros'}, "
                    "leaving out "
                    f"{', '.join(left[:4])}{' and more' if len(left) > 4 else ''}; "
                    "--columns picks others")
        refused = []
    if refused:
        raise ValueError(f"{path}: not angular rates: " + ", ".join(refused[:6])
                         + (f" and {len(refused) - 6} more" if len(refused) > 6 else "")
                         + "; pick the gyro columns with --columns")
    if len(set(accels.values())) > 1:
        raise ValueError(f"{path}: the accelerometer columns give different units ({accels});"
                         " convert them to one unit first")
    if args is not None:
        args.accel_units = accels  # channel name -> its acceleration unit (`channel_units`)
    if len(rates) > 1:
        raise ValueError(f"{path}: the headers of the columns used give different rate units ("
                         + ", ".join(f"{n!r}: {u}" for u, n in rates.items())
                         + "); convert them to one unit first")
    if not rates and len(named) > 1 and args.units_source is None:
        raise ValueError(f"{path}: the names of the columns used suggest different rate units ("
                         + ", ".join(f"{n!r}: {u}" for u, n in named.items())
                         + "); give --units, or pick the columns of one unit with --columns")
    if "time" in roles:
        name = names[roles["time"]]
        kind, unit = stated_unit(name) or (None, None)
        if kind == "unknown":
            _note(args, f"{path}: the --time column {name!r} gives a unit gyrojax does not "
                        f"know ({unit}); it is read in --time-unit ({args.time_unit})")
            kind = None
        if kind not in (None, "time"):
            raise ValueError(f"{path}: the --time column {name!r} holds {kind} "
                             f"({unit}) by its header, not timestamps")
        if kind == "time":
            _adopt(args, "time_unit", unit, name, path)
        elif (by_name := name_unit(name, time_column=True)) is not None:
            _adopt(args, "time_unit", by_name[1], name, path, by_name=True)
    if rates:
        (unit, name), = rates.items()
        _adopt(args, "units", unit, name, path)
    elif len(named) == 1:
        (unit, name), = named.items()
        _adopt(args, "units", unit, name, path, by_name=True)
    for message in analysed:  # after the unit is settled
        _note(args, message.format(units=args.units))


def _note_default_units(args) -> None:
    """Once per command: the rates are read in deg/s because nothing said otherwise (a rad/s
    log read so gives a Kalibr file 57x too small)."""
    if getattr(args, "units_source", "") is None and not getattr(args, "_default_noted", False):
        args._default_noted = True
        _note(args, "reading the rates as deg/s, the default: neither --units nor the columns "
                    "say their unit")


def _adopt(args, option, unit, column, path, by_name: bool = False) -> None:
    """Take a column's `unit` for `option` (--units or --time-unit) where neither the command
    line nor an earlier file has set it. Where it disagrees: an error for a header's unit, a
    note for a name's (`by_name`)."""
    flag = "--" + option.replace("_", "-")
    source = getattr(args, option + "_source", flag)
    given = (f"the name of {path}'s column {column!r}" if by_name
             else f"the header of {path} ({column!r})")
    if source is None:
        setattr(args, option, unit)
        setattr(args, option + "_source", given)
        _note(args, f"{flag} {unit}, from {given}")
    elif getattr(args, option) == unit:
        return
    elif by_name:
        _note(args, f"{path}: column {column!r} is named like {unit}, but {source} says "
                    f"{getattr(args, option)}; the latter is used")
    else:
        raise ValueError(f"{path}: the header gives column {column!r} in {unit}, but "
                         f"{source} says {getattr(args, option)}; give {flag} {unit} (or "
                         "convert the column)")


_TIME_NAMES = ("t", "time", "times", "timestamp", "timestamps", "stamp", "sec", "secs",
               "seconds", "millis", "micros", "epoch")


_PLAUSIBLE_HZ = (1.0, 1e5)  # gyro logs: 1 Hz (averaged) to 100 kHz


def _check_plausible_rate(path, column, rate, unit, source, integer, args) -> None:
    """Timestamps that give a rate no gyro log has are in another unit than they were read
    in: microseconds since boot (PX4, ArduPilot) read as seconds give 250 Hz as 0.00025 Hz,
    and every tau with them. A rate that is right all the same is accepted when --rate says
    so too (and the timestamps agree with it)."""
    from .._clock import TIME_UNITS

    lo, hi = _PLAUSIBLE_HZ
    options = {u: rate * TIME_UNITS[unit] / f for u, f in TIME_UNITS.items()}
    likely = [u for u, r in options.items() if lo <= r < hi and u != unit]
    if lo <= rate < hi:
        if source is None and integer and likely:  # integer stamps, the unit defaulted
            _note(args, f"{path}: the --time column {column!r} read in s gives {rate:.4g} Hz; "
                        f"in {likely[0]} it would give {options[likely[0]]:.4g} Hz: give "
                        "--time-unit if seconds are wrong")
        return
    read = f"read in {unit}" + (f" ({source})" if source else "")
    fix = ("; the header's unit looks wrong: correct it, or give --rate and leave --time out"
           if source and source.startswith("the header") else
           ". Give --time-unit " + (likely[0] if likely else "UNIT")
           + f" (or, if {rate:.4g} Hz is right, --rate {rate:.4g} as well)")
    raise ValueError(
        f"{path}: the --time column {column!r} {read} gives {rate:.4g} Hz, a rate no gyro log "
        "has; in " + ", ".join(f"{u}: {r:.4g} Hz" for u, r in options.items() if u != unit)
        + fix)


def _time_named(name: str) -> bool:
    """Named like a time column: t, time..., timestamp, t_... (a bracketed unit aside)."""
    from ..units import split_header_unit

    base = split_header_unit(name)[0].lower()
    return base in _TIME_NAMES or base.startswith(("time", "t_"))


def _refuse_time_column(path, data, names) -> None:
    """A column whose values only increase (named like time, or over 50 samples or more) is a
    timestamp or counter column: taken for a gyro it would be analysed as a rate ramp,
    without a word."""
    for i, name in enumerate(names):
        named = _time_named(name)
        # a gyro's noise makes a run of 50 samples that only increase all but impossible
        if (named and data.shape[0] > 1 or data.shape[0] >= 50) and np.all(
                np.diff(data[:, i]) > 0):
            why = "named so, and it only increases" if named else "it only increases"
            raise ValueError(
                f"{path}: column {name!r} looks like timestamps or a counter ({why}): give "
                f"--time {shlex.quote(name)} to read the rate from it, or --columns to pick "
                "the channels")


def _batch_units(args) -> None:
    """`_header_units` for every file of a `fit` batch, before any work: each file's columns
    are checked, and a unit the columns give (where --units or --time-unit is not given) is
    taken only where every file gives the same one. Files that give different units, or
    some a unit and others none, are an error: one file's header must not decide another's
    unit."""
    import copy

    from .._io import column_names

    found = {"units": {}, "time_unit": {}}  # option -> file -> (unit, where)
    topics = getattr(args, "topics", None) or [getattr(args, "topic", None)]
    for f in args.files:
        for topic in topics:  # a bag's gyro and accelerometer topics
            names = column_names(f, topic)
            probe = copy.copy(args)
            probe._probe, probe.topic = True, topic  # the notes come once, below
            _header_units(f, names, _column_roles(f, names, args.columns, args), probe)
            for option in found:
                if getattr(args, option + "_source") is None and getattr(probe,
                                                                         option + "_source"):
                    found[option][f] = getattr(probe, option), getattr(probe, option + "_source")
    for option, per_file in found.items():
        if not per_file:
            continue
        flag = "--" + option.replace("_", "-")
        given = {u for u, _ in per_file.values()}
        if len(given) > 1:
            raise ValueError(f"the files' columns give different {flag}: "
                             + ", ".join(f"{f}: {u}" for f, (u, _) in per_file.items())
                             + "; fit them in separate runs")
        (unit,) = given
        silent = [f for f in args.files if f not in per_file]
        if silent:
            raise ValueError(f"{next(iter(per_file))}'s columns give {flag} {unit}, but "
                             f"{', '.join(silent)} say(s) nothing of it: give {flag} {unit} if "
                             "it holds for every file, or fit them in separate runs")
        setattr(args, option, unit)
        setattr(args, option + "_source", "the columns of every file")
        _, where = next(iter(per_file.values()))
        _note(args, f"{flag} {unit}, from {where}" + (
            f" (and the other {len(per_file) - 1} file(s))" if len(per_file) > 1 else ""))



def channel_units(args, names) -> list[str]:
    """Each channel's unit: an accelerometer's own (`_header_units`), else --units."""
    accels = getattr(args, "accel_units", {}) or {}
    return [accels.get(n, args.units) for n in names]
