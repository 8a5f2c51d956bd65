"""Noise configurations for the estimators an IMU's noise is characterised for: Kalibr's
`imu.yaml`, OpenVINS' `kalibr_imu_chain.yaml`, VINS-Fusion's and ORB-SLAM3's settings files,
each in that project's own names, units and convention, written in a comment beside the values.

Every value is the largest over the sensor's axes (one value per sensor is what these
estimators take; the largest is the conservative one), each axis listed in comments. The
inputs are `kalibr_values` per axis: continuous-time densities [SI], an unresolved random walk
at its upper bound and labelled, never the bias instability.

Conventions:
- Kalibr, OpenVINS, ORB-SLAM3: continuous-time noise densities, N [rad/s/sqrt(Hz)],
  [m/s^2/sqrt(Hz)] and random walks K [rad/s^2/sqrt(Hz)], [m/s^3/sqrt(Hz)]; each discretises
  with the sample interval dt itself (Kalibr: N / sqrt(dt) and K * sqrt(dt); ORB-SLAM3:
  N * sqrt(rate) and K / sqrt(rate) in Tracking).
- VINS-Fusion: `acc_n`, `gyr_n`, `acc_w`, `gyr_w` are standard deviations per sample (its
  comments say so): its pre-integration adds `n^2` times the squared Jacobian of one sample
  (`dt`-scaled), so the white noise enters as N * sqrt(rate), the std of one sample, and the
  bias' random walk as K * sqrt(rate), the std of the bias' rate that one step integrates by
  dt. The continuous values are in the comments.

`inflate` multiplies every value, and is written into the file with its reason: a static
log misses the vibration, temperature and motion an estimator meets (Kalibr's maintainers
advise a factor of 10-20). Nothing is inflated unless asked for.
"""

import math

from gyrojax import units

FORMATS = ("kalibr", "openvins", "vins", "orbslam3")
FILE_SUFFIX = {"kalibr": ".imu.yaml", "openvins": ".kalibr_imu_chain.yaml",
               "vins": ".vins_imu.yaml", "orbslam3": ".orbslam3_imu.yaml"}
_SENSORS = (("gyroscope", *units.kalibr_units("rad/s"), "angle random walk N",
             "rate random walk K"),
            ("accelerometer", *units.kalibr_units("m/s^2"), "velocity random walk N",
             "acceleration random walk K"))


def _largest(axes: dict) -> dict:
    """{sensor: (density, walk)} over the axes of each sensor present."""
    out = {}
    for sensor, *_ in _SENSORS:
        d, w = f"{sensor}_noise_density", f"{sensor}_random_walk"
        mine = [v for v in axes.values() if d in v]
        if mine:
            out[sensor] = (max(v[d] for v in mine), max(v[w] for v in mine))
    return out


def _per_axis(axes: dict, rates: dict | None) -> list[str]:
    lines = ["# per axis (continuous time, SI, before any inflation):"]
    several = rates is not None and len(set(rates.values())) > 1
    for name, v in axes.items():
        sensor = "gyroscope" if "gyroscope_noise_density" in v else "accelerometer"
        extra = f"  ({v['note']})" if v.get("note") else ""
        if several:  # a bag's gyro and accelerometer on topics of their own rates
            extra = f"  [sampled at {rates[name]:g} Hz]" + extra
        lines.append(f"#   {name}: {sensor}_noise_density {v[f'{sensor}_noise_density']:.6e}, "
                     f"{sensor}_random_walk {v[f'{sensor}_random_walk']:.6e}{extra}")
    return lines


def estimator_config(fmt: str, source: str, axes: dict, fs: float, *, topic=None,
                     inflate: float | None = None,
                     rates: dict | None = None) -> tuple[str, str]:
    """The configuration file `fmt` (one of `FORMATS`) for the fitted axes `axes` ({channel:
    `kalibr_values`}, gyro and accelerometer axes alike) of a log sampled at `fs` [Hz]:
    returns (file-name suffix, text). `topic`: the bag's Imu topic, for the formats that name
    one (a list: the topics the sensors were read from). `inflate`: a factor > 0 on every
    noise value, written into the file. `rates`: {channel: its rate [Hz]} where the axes come
    from streams of different rates (written beside each axis; `fs` is then the gyro's)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown estimator format {fmt!r}; one of {', '.join(FORMATS)}")
    if inflate is not None and not (math.isfinite(inflate) and inflate > 0):
        raise ValueError(f"--inflate is a factor > 0, got {inflate}")
    factor = 1.0 if inflate is None else float(inflate)
    values = {s: (d * factor, w * factor) for s, (d, w) in _largest(axes).items()}
    head = [f"# gyrojax fit of {source}: IMU noise for {_TITLE[fmt]}.",
            "# One value per sensor: the largest over its axes (the conservative choice); a "
            "random walk the log",
            "# does not resolve enters at its upper bound (labelled below), never the bias "
            "instability."]
    if inflate is not None:
        head.append(f"# INFLATED x{factor:g} (--inflate): a static log misses the vibration, "
                    "temperature and motion the")
        head.append("# estimator meets; the measured values are in the per-axis comments.")
    else:
        head.append("# Not inflated: these are the static log's values (--inflate FACTOR "
                    "writes a margin, with its reason).")
    missing = [s for s, *_ in _SENSORS if s not in values]
    if missing:
        head.append(f"# The log has no {' or '.join(missing)} channels: "
                    f"{', '.join(missing)} values left out.")
    body = _WRITERS[fmt](values, fs, topic)
    first = [] if fmt == "kalibr" else ["%YAML:1.0"]  # OpenCV's FileStorage wants it first
    return FILE_SUFFIX[fmt], "\n".join(first + head + body + _per_axis(axes, rates)) + "\n"


def _kalibr_lines(values, indent=""):
    lines = []
    for sensor, d_unit, w_unit, d_name, w_name in reversed(_SENSORS):  # Kalibr's order
        if sensor in values:
            d, w = values[sensor]
            lines.append(f"{indent}{sensor}_noise_density: {d:.6e}  # [{d_unit}] {d_name}")
            lines.append(f"{indent}{sensor}_random_walk: {w:.6e}  # [{w_unit}] {w_name}")
    return lines


def _rostopic(topic, indent=""):
    """The `rostopic` line: the bag's topic, or /imu0 with a comment saying why."""
    if isinstance(topic, str):
        return f"{indent}rostopic: {topic}"
    if topic:  # several: RealSense's gyro and accelerometer topics
        return (f"{indent}rostopic: /imu0  # read from {' and '.join(topic)}: the topic that "
                "unites them goes here")
    return f"{indent}rostopic: /imu0  # the log is not a bag: the topic your IMU is published on"


def _kalibr(values, fs, topic):
    lines = ["# Kalibr convention: continuous-time densities; Kalibr discretises with the "
             "sample interval."]
    lines += _kalibr_lines(values)
    lines.append(_rostopic(topic))
    lines.append(f"update_rate: {fs:g}  # [Hz]")
    return lines


def _openvins(values, fs, topic):
    return (["# OpenVINS convention (kalibr_imu_chain.yaml): Kalibr's continuous-time "
             "densities.", "imu0:", "  T_i_b:",
             "    - [1.0, 0.0, 0.0, 0.0]", "    - [0.0, 1.0, 0.0, 0.0]",
             "    - [0.0, 0.0, 1.0, 0.0]", "    - [0.0, 0.0, 0.0, 1.0]"]
            + _kalibr_lines(values, "  ")
            + ["  model: calibrated", _rostopic(topic, "  "), "  time_offset: 0.0",
               f"  update_rate: {fs:g}"])


def _vins(values, fs, topic):
    root = math.sqrt(fs)
    lines = [f"# VINS-Fusion convention: standard deviations per sample at {fs:g} Hz: "
             "n = N * sqrt(rate),",
             "# w = K * sqrt(rate) (its pre-integration scales them by dt); continuous N, K "
             "beside each."]
    for sensor, short in (("accelerometer", "acc"), ("gyroscope", "gyr")):
        if sensor in values:
            d, w = values[sensor]
            unit = "m/s^2" if short == "acc" else "rad/s"
            lines.append(f"{short}_n: {d * root:.6e}  # [{unit}] from N = {d:.6e}")
            lines.append(f"{short}_w: {w * root:.6e}  # [{unit}/s] from K = {w:.6e}")
    if isinstance(topic, str):
        lines.append(f'imu_topic: "{topic}"')
    return lines


def _orbslam3(values, fs, topic):
    lines = ["# ORB-SLAM3 convention: continuous-time densities (it discretises with "
             "IMU.Frequency)."]
    names = {"gyroscope": ("IMU.NoiseGyro", "rad/s^0.5", "IMU.GyroWalk", "rad/s^1.5"),
             "accelerometer": ("IMU.NoiseAcc", "m/s^1.5", "IMU.AccWalk", "m/s^2.5")}
    for sensor, (nd, ud, nw, uw) in names.items():
        if sensor in values:
            d, w = values[sensor]
            lines.append(f"{nd}: {d:.6e}  # [{ud}]")
            lines.append(f"{nw}: {w:.6e}  # [{uw}]")
    lines.append(f"IMU.Frequency: {fs:.1f}  # [Hz]")
    return lines


_WRITERS = {"kalibr": _kalibr, "openvins": _openvins, "vins": _vins, "orbslam3": _orbslam3}
_TITLE = {"kalibr": "Kalibr (imu.yaml)", "openvins": "OpenVINS (kalibr_imu_chain.yaml)",
          "vins": "VINS-Fusion", "orbslam3": "ORB-SLAM3"}
