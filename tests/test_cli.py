"""The command line, as a user runs it: exit codes, files and messages (through `main` in
this process, and as a subprocess for the start-up and a real process's exit)."""

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "MPLBACKEND": "Agg"}


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "gyrojax.cli", *args], capture_output=True,
                          text=True, env=ENV, cwd=cwd)


def run_here(capsys, *args):
    """`run` in this process: the same exit code, messages and files without a Python
    start-up per case (3-4 s each, and the compiled programs' tracing again): most cases.
    The start-up, a real process's error exit and a small Allan run are tested by `run`.
    argparse's usage errors exit through SystemExit."""
    from gyrojax.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out.out, out.err)


def test_python_m_gyrojax_is_the_command_line():
    res = subprocess.run([sys.executable, "-m", "gyrojax", "montecarlo", "--help"],
                         capture_output=True, text=True, env=ENV)
    assert res.returncode == 0 and "usage: gyrojax montecarlo" in res.stdout
    assert "simulated arrays per size (default 32)" in res.stdout


@pytest.mark.slow
def test_demo_writes_plot_and_json(tmp_path, capsys):
    out = tmp_path / "demo"
    res = run_here(capsys, "demo", "--out", str(out), "--duration", "120")
    assert res.returncode == 0, res.stderr
    assert (out / "allan.png").stat().st_size > 20_000
    doc = json.loads((out / "allan.json").read_text())
    assert doc["channels"] == ["X", "Y"]
    assert len(doc["adev"]) == 2 and len(doc["adev"][0]) == len(doc["tau"])
    assert doc["unit"]["adev"] == "deg/s" and doc["unit"]["tau"] == "s"
    # ADEV at 1 s is the angle random walk: X axis N = 0.0079 deg/sqrt(h) = 1.317e-4 deg/s
    i = int(np.argmin(np.abs(np.array(doc["tau"]) - 1.0)))
    assert doc["adev"][0][i] == pytest.approx(0.0079 / 60, rel=0.1)
    assert "Table 3" in res.stdout or "Simulated noise" in res.stdout
    # the rate-table step: the Kalman filter beats each raw gyro and the plain average
    rt = json.loads((out / "rate_table.json").read_text())["scores"]
    kf = rt["Kalman filter"]["rmse"]
    assert kf < rt["average"]["rmse"] and kf < rt["raw gyro 1"]["rmse"]
    assert (out / "rate_table.png").stat().st_size > 20_000
    # the tuning step: tuned on the first half of its log, scored on the second; the verdict
    # follows from the two held-out RMSEs it reports
    tu = json.loads((out / "tuning.json").read_text())
    held = tu["scores"]["held_out"]
    a, b = held["Kalman filter, Allan-derived"]["rmse"], held["Kalman filter, tuned"]["rmse"]
    assert tu["verdict"]["not_worse"] == (b <= 1.01 * a)
    assert tu["tuning"]["params"]["N_1"]["held"] and tu["scores"]["unit"] == "deg/s"
    assert set(tu["independent_log"]["scores"]) == {"Kalman filter, Allan-derived",
                                                    "Kalman filter, tuned"}
    assert "Tuned filter on held-out data" in (out / "tuning.md").read_text()
    assert (out / "tuning_error.png").stat().st_size > 20_000


def test_allan_on_csv_with_header_and_columns(tmp_path):
    rng = np.random.default_rng(0)
    data = np.column_stack([np.arange(4000) / 100.0, rng.standard_normal(4000),
                            3.0 * rng.standard_normal(4000)])
    path = tmp_path / "log.csv"
    np.savetxt(path, data, delimiter=",", header="time,gx,gz", comments="")
    out = tmp_path / "allan.json"
    png = tmp_path / "allan.png"
    res = run("allan", str(path), "--rate", "100", "--columns", "gx,gz", "--json", str(out),
              "--plot", str(png), "--taus", "octave")
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["channels"] == ["gx", "gz"]
    assert doc["tau"][0] == pytest.approx(0.01)
    # white noise: ADEV(tau) = sigma / sqrt(m)
    assert doc["adev"][1][0] == pytest.approx(3.0, rel=0.05)
    assert png.stat().st_size > 10_000


def test_timestamps_give_the_rate_and_the_grid_of_a_log_with_a_dropout(tmp_path, capsys):
    """--time: the rate read from the timestamps gives the Allan variance of the other columns
    at that rate. A dropout: by default (auto) the log is placed on its grid with the missing
    samples marked (the library's masked Allan variance, `test_allan`); --gaps error stops
    before any output, naming the longest stretch without one; --gaps longest analyses it."""
    import gyrojax as gj
    from gyrojax._io import load_log

    n = 6000
    t = 1.7e9 + np.arange(n) / 100.0  # epoch seconds
    x = np.random.default_rng(3).standard_normal((n, 2))
    keep = np.ones(n, bool)
    keep[1500:1520] = False  # 20 samples lost
    full, gap = tmp_path / "log.csv", tmp_path / "gap.csv"
    for path, rows in ((full, slice(None)), (gap, keep)):
        np.savetxt(path, np.column_stack([t, x])[rows], delimiter=",", header="t,gx,gy",
                   comments="", fmt="%.6f")
    out = tmp_path / "a.json"
    res = run_here(capsys, "allan", full, "--time", "t", "--json", out)
    assert res.returncode == 0, res.stderr
    assert "timestamps: 100 Hz" in res.stderr and "no dropouts" in res.stderr
    doc = json.loads(out.read_text())
    data, _ = load_log(full, "gx,gy")
    ref = gj.allan_variance(data, 100.0, "log")
    assert doc["channels"] == ["gx", "gy"] and doc["clock"]["gaps"] == []
    assert doc["fs"] == pytest.approx(100.0, rel=1e-9)  # the printed times' rounding
    np.testing.assert_allclose(np.array(doc["avar"]).T, np.asarray(ref.avar), rtol=1e-8)

    out = tmp_path / "b.json"
    res = run_here(capsys, "allan", gap, "--time", "t", "--json", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["n_samples"] == n and doc["clock"]["missing_samples"] == 20
    assert doc["clock"]["gaps"] == [{"row": 1500, "samples": 20, "seconds": pytest.approx(0.21)}]
    assert doc["clock"]["rows_used"] == [0, n - 20]
    ref = gj.allan_variance(np.where(keep[:, None], data, 0.0), doc["fs"], "log", present=keep)
    np.testing.assert_allclose(np.array(doc["avar"]).T, np.asarray(ref.avar), rtol=1e-8)
    assert doc["interpolated"] == np.asarray(ref.filled).tolist()
    res = run_here(capsys, "allan", gap, "--time", "t", "--gaps", "error", "--json", out)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert ("20 sample(s) of the timestamps' grid are missing, in 1 dropout(s) (the first 20 "
            "sample(s) before data row 1501)" in res.stderr and "--gaps longest" in res.stderr
            and "rows 1501-5980" in res.stderr)
    res = run_here(capsys, "allan", gap, "--time", "t", "--gaps", "longest", "--json", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["clock"]["rows_used"] == [1500, 5980] and doc["n_samples"] == 4480
    ref = gj.allan_variance(load_log(gap, "gx,gy")[0][1500:], 100.0, "log")
    np.testing.assert_allclose(np.array(doc["avar"]).T, np.asarray(ref.avar), rtol=1e-8)


def test_with_time_only_the_columns_used_are_read_and_a_second_clock_is_no_gyro(tmp_path,
                                                                                capsys):
    """--time reads the time and the picked columns: a NaN in another column (a temperature
    sensor that dropped out) does not stop it, as it would not without --time. A second
    column of timestamps is refused as a channel, --time or not."""
    from gyrojax.cli import main
    from gyrojax.cli._filter_inputs import _check_at_rest

    n = 3000
    t = np.arange(n) / 100.0
    x = np.random.default_rng(6).standard_normal((n, 2))
    temp = np.full(n, 25.0)
    temp[17] = np.nan
    log = tmp_path / "log.csv"
    np.savetxt(log, np.column_stack([t, x, temp]), delimiter=",", header="t,gx,gy,aux",
               comments="")
    out = tmp_path / "a.json"
    assert main(["allan", str(log), "--time", "t", "--columns", "gx,gy", "--json", str(out),
                 "--quiet"]) == 0
    assert json.loads(out.read_text())["channels"] == ["gx", "gy"]
    assert "jitter" not in capsys.readouterr().err
    jittery = tmp_path / "jittery.csv"  # stamps jittered by 7% rms (+-0.1%: "7%")
    noisy_t = t + np.random.default_rng(8).normal(0.0, 0.1 / 100.0 / np.sqrt(2), n)
    np.savetxt(jittery, np.column_stack([noisy_t, x]), delimiter=",", header="t,gx,gy",
               comments="")
    assert main(["allan", str(jittery), "--time", "t", "--json", str(out), "--quiet"]) == 0
    assert ("the timestamps jitter by 7% of the sample interval (rms, stamp minus the sensor's "
            "grid)" in capsys.readouterr().err)
    assert main(["allan", str(log), "--time", "t", "--json", str(out), "--quiet"]) == 2
    assert "non-finite value nan at data row 18 (file line 19), column 'aux'" in \
        capsys.readouterr().err
    two = tmp_path / "two.csv"
    np.savetxt(two, np.column_stack([t, t + 1e9, x]), delimiter=",",
               header="t,timestamp_host,gx,gy", comments="")
    assert main(["allan", str(two), "--time", "t", "--json", str(out), "--quiet"]) == 2
    assert "column 'timestamp_host' looks like timestamps" in capsys.readouterr().err
    # with --gaps longest the stretch starts later: the rows named are the file's
    truth = np.r_[np.zeros(150), np.ones(100)]
    with pytest.raises(ValueError, match=r"from data row 651, up to 1 deg/s"):
        _check_at_rest(truth, 200, 2.0, "deg/s", first_row=500)


def _euroc_log(path, n=3000, gyro_unit="rad s^-1"):
    """A log in the EuRoC dataset's layout: '#timestamp [ns]' (epoch nanoseconds, beyond
    float64's exact integers), gyro and accelerometer columns with their units in brackets."""
    t = 1403636579758555392 + 5_000_000 * np.arange(n, dtype=np.int64)  # 200 Hz
    x = np.random.default_rng(3).standard_normal((n, 3))
    head = f"#timestamp [ns],w_RS_S_x [{gyro_unit}],w_RS_S_y [{gyro_unit}],a_RS_S_x [m s^-2]"
    rows = [f"{ti},{a:.9f},{b:.9f},{c:.9f}" for ti, (a, b, c) in zip(t, x)]
    path.write_text("\n".join([head, *rows]) + "\n")
    return x


def test_header_units_and_a_nanosecond_time_column_are_read(tmp_path, capsys):
    """Units in the header's brackets fill in --units and --time-unit (with a note) and
    contradict them with an error; a channel the header calls a time or an acceleration is
    left out where the others are rates by their headers, refused where not; bare names select
    columns; epoch nanoseconds are read exactly (as float64 they would jitter by ~100 ns)."""
    import gyrojax as gj
    from gyrojax.cli import main

    log, out = tmp_path / "imu.csv", tmp_path / "a.json"
    x = _euroc_log(log)
    assert main(["allan", str(log), "--time", "timestamp", "--columns", "w_RS_S_x,w_RS_S_y",
                 "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "--time-unit ns, from" in err and "--units rad/s, from" in err
    doc = json.loads(out.read_text())
    # exact integer nanoseconds: the grid fits them to float64 rounding (1e-13 s)
    assert doc["unit"]["adev"] == "rad/s" and doc["clock"]["jitter_rms"]["value"] < 1e-12
    assert doc["clock"]["rate"]["value"] == pytest.approx(200.0, rel=1e-12)
    ref = gj.allan_variance(np.round(x[:, :2], 9), 200.0, "log")
    np.testing.assert_allclose(np.array(doc["avar"]).T, np.asarray(ref.avar), rtol=1e-9)
    # `allan` analyses the accelerometer column too, in the unit its header gives
    assert main(["allan", str(log), "--time", "0", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["channel_units"] == ["rad/s", "rad/s", "m/s^2"]
    ref3 = gj.allan_variance(np.round(x, 9), 200.0, "log")
    np.testing.assert_allclose(np.array(doc["avar"]).T, np.asarray(ref3.avar), rtol=1e-9)
    mixed = tmp_path / "mixed.csv"  # 'gx' says nothing of its unit: read in --units' default
    np.savetxt(mixed, np.column_stack([np.arange(300) / 200.0, x[:300, :2]]), delimiter=",",
               header="t [s],gx,a_x [m s^-2]", comments="")
    assert main(["allan", str(mixed), "--time", "0", "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["channel_units"] == ["deg/s", "m/s^2"]
    refused = [
        (["--rate", "200"], "column '#timestamp [ns]' holds times (ns) by its header, not an "
                            "angular rate: give --time '#timestamp [ns]'"),
        (["--time", "0", "--columns", "1", "--units", "deg/s"],
         "the header gives column 'w_RS_S_x [rad s^-1]' in rad/s, but --units says deg/s"),
        (["--time", "0", "--columns", "1", "--time-unit", "us"],
         "the header gives column '#timestamp [ns]' in ns, but --time-unit says us"),
    ]
    for extra, message in refused:
        assert main(["allan", str(log), *extra, "--json", str(out), "--quiet"]) == 2
        assert message in capsys.readouterr().err
    # a batch whose files' headers disagree stops before the first file's work
    other = tmp_path / "other.csv"
    _euroc_log(other, gyro_unit="deg/s")
    fit_json = tmp_path / "fit.json"
    assert main(["fit", str(log), str(other), "--time", "timestamp", "--columns", "1,2",
                 "--json", str(fit_json), "--quiet"]) == 2
    assert (f"the files' columns give different --units: {log}: rad/s, {other}: deg/s; fit "
            "them in separate runs") in capsys.readouterr().err
    assert not fit_json.exists()
    # and one file's header does not decide another's unit
    plain = tmp_path / "plain.csv"
    np.savetxt(plain, np.column_stack([np.arange(3000) / 200.0, x[:, :2]]), delimiter=",",
               header="t,gx,gy", comments="")
    assert main(["fit", str(plain), str(log), "--time", "0", "--columns", "1,2", "--json",
                 str(fit_json), "--quiet"]) == 2
    assert (f"{log}'s columns give --units rad/s, but {plain} say(s) nothing of it: give "
            "--units rad/s if it holds for every file") in capsys.readouterr().err
    # microseconds since boot (PX4's `timestamp`), no unit given anywhere: not 0.00025 Hz
    px4 = tmp_path / "sensor_combined_0.csv"
    np.savetxt(px4, np.column_stack([4000 * np.arange(3000), x[:, :2]]), delimiter=",",
               header="timestamp,gyro_rad[0],gyro_rad[1]", comments="", fmt="%.9g")
    assert main(["allan", str(px4), "--time", "timestamp", "--json", str(out), "--quiet"]) == 2
    assert ("read in s gives 0.00025 Hz, a rate no gyro log has; in ms: 0.25 Hz, us: "
            "250 Hz, ns: 2.5e+05 Hz. Give --time-unit us") in capsys.readouterr().err
    assert main(["allan", str(px4), "--time", "timestamp", "--time-unit", "us", "--json",
                 str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["channels"] == ["gyro_rad[0]", "gyro_rad[1]"]


def test_an_ardupilot_imu_export_is_read_as_one_imu(tmp_path, capsys):
    """`mavlogdump.py --types IMU --format csv`: by default the gyros are read and every other
    IMU field is left out by name (T is its temperature there); the gyros are rad/s and
    TimeUS microseconds; rows of several interleaved IMU instances are refused, naming them,
    with or without --columns."""
    from gyrojax.cli import main

    n = 3000
    header = ("timestamp,TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz")
    rng = np.random.default_rng(5)
    t_us = 2500 * np.arange(n)
    cols = [1.7e9 + t_us / 1e6, t_us, np.zeros(n), rng.normal(0, 0.003, (n, 3)),
            rng.normal(0, 0.05, (n, 2)), np.full(n, -9.8), np.zeros((n, 2)), np.full(n, 41.5),
            np.ones((n, 2)), np.full((n, 2), 400.0)]
    path = tmp_path / "imu.csv"
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=header, comments="",
               fmt="%.10g")
    out = tmp_path / "a.json"

    def allan(*args):
        code = main(["allan", str(path), "--time", "TimeUS", *args, "--json", str(out)])
        return code, capsys.readouterr().err

    code, err = allan()  # every field but the gyros' is left out, by name
    assert code == 0 and ("reading the angular-rate columns ['GyrX', 'GyrY', 'GyrZ'] as the "
                          "gyros, leaving out 'I' (IMU instance numbers in ArduPilot's IMU "
                          "message), 'AccX' (acceleration by its name)") in err, err
    assert json.loads(out.read_text())["channels"] == ["GyrX", "GyrY", "GyrZ"]
    code, err = allan("--columns", "GyrX,GyrY,GyrZ")
    assert code == 0, err
    doc = json.loads(out.read_text())
    assert doc["unit"]["adev"] == "rad/s" and doc["clock"]["rate"]["value"] == pytest.approx(400)
    cols[2] = np.arange(n) % 3  # three IMUs, their rows interleaved
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=header, comments="",
               fmt="%.10g")
    out.unlink()
    code, err = allan("--columns", "GyrX,GyrY,GyrZ")
    assert code == 2 and "the rows interleave ArduPilot IMU instances 0, 1, 2 (column 'I')" \
        in err and "Traceback" not in err
    assert not out.exists()


def test_common_log_conventions(tmp_path, capsys):
    """What PX4, ArduPilot and ROS logs say by their column names alone: rad/s for PX4's
    `gyro_rad[i]` and ROS's `angular_velocity`, us for ArduPilot's `TimeUS`; accelerometer,
    counter and constant columns are not taken for gyros unnoticed."""
    from gyrojax.cli import main

    n = 3000
    x = np.random.default_rng(4).normal(0.0, 0.003, (n, 3))
    out = tmp_path / "a.json"

    def log(name, header, columns):
        path = tmp_path / name
        np.savetxt(path, np.column_stack(columns), delimiter=",", header=header, comments="",
                   fmt="%.10g")
        return str(path)

    def allan(*args):
        code = main(["allan", *args, "--json", str(out)])
        return code, capsys.readouterr().err

    px4 = log("px4.csv", "timestamp,gyro_rad[0],gyro_rad[1],accelerometer_m_s2[0]",
              [4000 * np.arange(n), x])
    code, err = allan(px4, "--time", "timestamp", "--time-unit", "us")  # the gyros, by name
    assert code == 0 and "reading the angular-rate columns ['gyro_rad[0]', 'gyro_rad[1]'] as " \
        "the gyros, leaving out 'accelerometer_m_s2[0]' (acceleration by its name)" in err
    assert json.loads(out.read_text())["channels"] == ["gyro_rad[0]", "gyro_rad[1]"]
    code, err = allan(px4, "--time", "timestamp", "--time-unit", "us", "--columns",
                      "gyro_rad[0],gyro_rad[1]")
    assert code == 0 and "--units rad/s, from the name of" in err
    assert json.loads(out.read_text())["unit"]["adev"] == "rad/s"
    code, err = allan(px4, "--time", "timestamp", "--time-unit", "us", "--columns", "1,3")
    assert code == 0 and "holds acceleration by its name, not an angular rate; it is " \
        "analysed as one" in err
    ardu = log("ardu.csv", "TimeUS,GyrX,GyrY", [2500 * np.arange(n), x[:, :2]])
    code, err = allan(ardu, "--time", "TimeUS")
    assert code == 0 and "--time-unit us, from the name of" in err
    assert "--units rad/s, from the name of" in err  # ArduPilot logs its gyros in rad/s
    assert json.loads(out.read_text())["clock"]["rate"]["value"] == pytest.approx(400.0)
    code, err = allan(ardu, "--time", "TimeUS", "--time-unit", "ms")
    assert code == 2 and "is named like us, but --time-unit says ms" in err
    assert "read in ms (--time-unit) gives 0.4 Hz, a rate no gyro log has" in err
    assert "if 0.4 Hz is right, --rate 0.4 as well" in err
    assert allan(ardu, "--time", "TimeUS", "--time-unit", "ms", "--rate", "0.4")[0] == 0
    ros = log("ros.csv", "%time,field.angular_velocity.x,field.linear_acceleration.x",
              [1e9 * np.arange(n) / 200, x[:, :2]])
    code, err = allan(ros, "--time", "%time", "--time-unit", "ns", "--columns", "1")
    assert code == 0 and "--units rad/s, from the name of" in err
    counter = log("counter.csv", "idx,gx,flag,w(t)", [np.arange(n), x[:, :1], np.ones(n),
                                                     x[:, 1:2]])
    code, err = allan(counter, "--rate", "100")
    assert code == 2 and "column 'idx' looks like timestamps or a counter (it only " \
        "increases)" in err
    code, err = allan(counter, "--rate", "100", "--columns", "gx,flag,w(t)", "--units",
                      "rad/sec")
    assert code == 0 and "column 'flag' is constant: its Allan deviation is 0" in err
    doc = json.loads(out.read_text())
    assert doc["unit"]["adev"] == "rad/s" and doc["channels"] == ["gx", "flag", "w(t)"]
    # integer stamps 0, 1, 2 read as seconds: 1 Hz, or 1 kHz in ms; a note says so
    code, err = allan(log("ms1k.csv", "time,gx", [np.arange(n), x[:, 0]]), "--time", "time")
    assert code == 0 and "read in s gives 1 Hz; in ms it would give 1000 Hz" in err
    code, err = allan(log("mixed.csv", "t,gx_rad_s,gy_deg_s", [np.arange(n) / 100, x[:, :2]]),
                      "--time", "t")
    assert code == 2 and "the names of the columns used suggest different rate units" in err
    odd = log("odd.csv", "gx [mm/s],gy", [x[:, :2]])
    code, err = allan(odd, "--rate", "100", "--units", "deg/s")
    assert code == 0 and "column 'gx [mm/s]' gives a unit gyrojax does not know (mm/s)" in err


def test_outputs_named_for_the_wrong_kind_are_refused(tmp_path, capsys):
    from gyrojax.cli import main

    log = tmp_path / "log.csv"
    np.savetxt(log, np.random.default_rng(0).normal(size=(3000, 2)), delimiter=",",
               header="gx,gy", comments="")
    for args, message in [
        (["allan", "--plot", str(tmp_path / "plot")], "give a file name ending in .png"),
        (["allan", "--plot", str(tmp_path / "plots") + "/"], "is a folder; give a file name"),
        (["fit", "--plot", str(tmp_path / "fit.png")], "names a folder (one plot per channel"),
    ]:
        cmd, *rest = args
        assert main([cmd, str(log), "--rate", "100", "--json", str(tmp_path / "o.json"),
                     *rest]) == 2
        assert message in capsys.readouterr().err
    short = tmp_path / "short.csv"
    np.savetxt(short, np.ones((50, 1)) + np.arange(50)[:, None] % 2, header="gx", comments="")
    assert main(["fit", str(short), "--rate", "100", "--json", str(tmp_path / "o.json")]) == 2
    assert "50 samples are too few to fit a noise model (at least 100" in \
        capsys.readouterr().err
    flat = tmp_path / "flat.csv"
    np.savetxt(flat, np.column_stack([np.random.default_rng(1).normal(size=3000),
                                      np.zeros(3000)]), delimiter=",", header="gx,I",
               comments="")
    assert main(["fit", str(flat), "--rate", "100", "--json", str(tmp_path / "o.json")]) == 2
    assert "column 'I' is constant: it has no noise to fit" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flat.csv", "log.csv", "short.csv"]


def test_channel_names_become_safe_file_names():
    from gyrojax.cli._output import _file_parts

    assert _file_parts(["gx [deg/s]", "gx (rad/s)", "a b/c", "#"]) == ["gx_0", "gx_1", "a_b_c",
                                                                      "channel"]
    # a bracket that is no unit stays; numbering never makes a name another already has
    assert _file_parts(["gyro_rad[2]", "gyro_rad[0]"]) == ["gyro_rad_2", "gyro_rad_0"]
    parts = _file_parts(["gx[0]", "gx[1]", "gx_1"])
    assert len(set(parts)) == 3


@pytest.mark.parametrize(("args", "message"), [
    (["allan", "{log}", "--json", "{out}"], "give the sample rate with --rate, or a timestamp "
                                            "column with --time"),
    (["allan", "{log}", "--time", "t", "--rate", "1000", "--json", "{out}"],
     "--time column 't': the timestamps give 100 Hz but the rate is 1000 Hz"),
    (["allan", "{log}", "--time", "t", "--columns", "t,gx", "--json", "{out}"],
     "--columns includes the --time column 't'"),
    (["allan", "{log}", "--time", "t,gx", "--json", "{out}"], "--time names one column"),
    (["fuse", "{log}", "--time", "t", "--truth", "t", "--params", "{params}", "--out", "{dir}"],
     "--truth and --time name the same column 't'"),
    (["tune", "{log}", "--time", "t", "--truth", "gx", "--columns", "gx", "--params", "{params}",
      "--out", "{dir}"], "--columns includes the --truth column 'gx': the truth is scored "
                         "against, not fused"),
    (["allan", "{log}", "--rate", "100", "--columns", "gx,1", "--json", "{out}"],
     "column 'gx' is selected twice ('gx,1')"),
    (["fuse", "{log}", "--rate", "100", "--truth", "3", "--params", "{params}", "--out", "{dir}"],
     "no column '3' for --truth (columns: ['t', 'gx', 'gy']; a name or a 0-based index)"),
    (["fit", "{log}", "--rate", "100", "--json", "{out}", "--plot-units", "rad/s"],
     "--plot-units sets the unit of the plots; give --plot too"),
    (["fit", "{log}", "--rate", "100", "--json", "{out}", "--terms", "N,X"],
     "--terms must be comma-separated names from Q,N,B,K,R,G, got 'N,X'"),
    (["allan", "{log}", "--rate", "100", "--json", "{out}"],
     "column 't' looks like timestamps or a counter (named so, and it only increases): give "
     "--time t"),
    (["allan", "{log}", "--rate", "100", "--columns", "gx", "--gaps", "longest", "--json",
      "{out}"], "--gaps set how --time is read; give --time too"),
    (["fuse", "{log}", "--rate", "100", "--columns", "gx", "--time-unit", "ms", "--params",
      "{params}", "--out", "{dir}"], "--time-unit set how --time is read; give --time too"),
])
def test_bad_timestamp_options(tmp_path, capsys, args, message):
    """In process (the messages; start-up is tested above): exit 2, the option named, nothing
    written."""
    from gyrojax.cli import main

    log = tmp_path / "log.csv"
    np.savetxt(log, np.column_stack([np.arange(50) / 100.0, np.ones((50, 2))]), delimiter=",",
               header="t,gx,gy", comments="")
    params = tmp_path / "fit.json"  # a usable --params: the errors are the log options'
    chan = {"params": {"N": {"value": 0.01}, "K": {"value": 1e-3, "kept": True}}}
    params.write_text(json.dumps({"unit": "deg/s", "channels": [{**chan, "name": "gx"},
                                                                {**chan, "name": "gy"}]}))
    paths = {"log": str(log), "out": str(tmp_path / "out.json"), "dir": str(tmp_path / "o"),
             "params": str(params)}
    assert main([a.format(**paths) for a in args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.json", "log.csv"]


def test_allan_says_how_it_took_the_taus_and_checks_options_first(tmp_path, capsys):
    """--taus are whole cluster sizes: a tau moved, merged or repeated is said; a --confidence
    given in percent and a --sizes of 0 are refused by option name before any work."""
    from gyrojax.cli import main

    path = tmp_path / "log.npy"
    np.save(path, np.random.default_rng(4).standard_normal((4000, 1)))
    out = tmp_path / "a.json"
    assert main(["allan", str(path), "--rate", "100", "--json", str(out), "--taus",
                 "0.1,1,10", "--quiet"]) == 0
    assert "computed at tau" not in capsys.readouterr().err
    assert main(["allan", str(path), "--rate", "100", "--json", str(out), "--taus",
                 "0.0123,1,1", "--quiet"]) == 0
    assert "--taus 0.0123,1,1: computed at tau = 0.01, 1 s" in capsys.readouterr().err
    assert json.loads(out.read_text())["tau"] == [0.01, 1.0]
    for args, message in ((["allan", str(path), "--rate", "100", "--json", str(out),
                            "--confidence", "95"], "--confidence is the intervals' level as a "
                           "fraction in (0, 1), 0.95 for 95%; got 95"),
                          (["allan", str(path), "--rate", "100", "--json", str(out), "--taus",
                            "0.001"], "--taus has 1 value(s) outside"),
                          (["montecarlo", "--sizes", "0,2", "--out", str(tmp_path / "mc")],
                           "--sizes: array sizes are numbers of gyros, 1 or more; got 0,2")):
        assert main(args) == 2
        assert message in capsys.readouterr().err


def test_allan_on_npy_and_out_of_core(tmp_path, capsys):
    x = np.random.default_rng(1).standard_normal((200_000, 2))
    path = tmp_path / "log.npy"
    np.save(path, x)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert run_here(capsys, "allan", path, "--rate", "50", "--json", a).returncode == 0
    res = run_here(capsys, "allan", path, "--rate", "50", "--json", b, "--chunk-size", "65536")
    assert res.returncode == 0, res.stderr
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    np.testing.assert_allclose(ja["adev"], jb["adev"], rtol=1e-12)
    # a column picked by name, read out of core, is that column of the in-memory result
    res = run_here(capsys, "allan", path, "--rate", "50", "--json", b, "--chunk-size", "65536",
                   "--columns", "col1")
    assert res.returncode == 0, res.stderr
    jb = json.loads(b.read_text())
    assert jb["channels"] == ["col1"] and "out of core: 100%" in res.stderr
    np.testing.assert_allclose(jb["adev"], [ja["adev"][1]], rtol=1e-12)
    res = run_here(capsys, "allan", path, "--rate", "50", "--json", b, "--chunk-size", "1000")
    assert res.returncode == 2 and "--chunk-size" in res.stderr and "Traceback" not in res.stderr


def test_host_stamped_npy_log_out_of_core_equals_in_memory(tmp_path, capsys, monkeypatch):
    """--time on a .npy read out of core: the time column alone is read for the grid, the
    channels are placed on it as they stream, and the JSON is the in-memory run's (jittered
    stamps, short and long dropouts across chunk edges, a repeated message); --gaps longest
    and error as in memory."""
    rng = np.random.default_rng(12)
    n, chunk = 200_000, 65536
    present = np.ones(n, bool)
    for lo, length in ((chunk - 2, 4), (2 * chunk - 30, 60), (150_000, 1)):
        present[lo : lo + length] = False
    grid = np.flatnonzero(present)
    t = 1.7e9 + (grid + rng.uniform(0.0, 0.4, grid.size)) / 100.0
    rows = np.column_stack([t, rng.standard_normal((grid.size, 2))])
    rows = np.insert(rows, 90_000, rows[89_999], axis=0)  # a repeated message
    path = tmp_path / "log.npy"
    np.save(path, rows)
    for gaps in ("auto", "longest"):
        docs = []
        for extra in ((), ("--chunk-size", str(chunk))):
            out = tmp_path / f"{gaps}{len(extra)}.json"
            res = run_here(capsys, "allan", path, "--time", "col0", "--gaps", gaps, "--json",
                           out, *extra)
            assert res.returncode == 0, res.stderr
            docs.append(json.loads(out.read_text()))
        assert "out of core" in res.stderr
        ram, ooc = docs
        assert ooc["channels"] == ram["channels"] == ["col1", "col2"]
        for key in ("n_samples", "interpolated", "missing_samples", "tau"):
            assert ooc.get(key) == ram.get(key), key
        for key in ("missing_samples", "rows_used", "repeated_rows", "gaps", "grid_samples"):
            assert ooc["clock"][key] == ram["clock"][key], key
        np.testing.assert_allclose(ooc["avar"], ram["avar"], rtol=1e-12)
    assert ram["clock"]["rows_used"] == [0, chunk - 2] and ram["n_samples"] == chunk - 2
    auto = json.loads((tmp_path / "auto2.json").read_text())
    assert auto["n_samples"] == n and auto["clock"]["missing_samples"] == 65
    assert auto["clock"]["repeated_rows"] == [90_000] and auto["missing_samples"] == 65
    res = run_here(capsys, "allan", path, "--time", "col0", "--gaps", "error", "--chunk-size",
                   str(chunk), "--json", tmp_path / "e.json")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "65 sample(s) of the timestamps' grid are missing" in res.stderr
    assert not (tmp_path / "e.json").exists()
    rows[5000, 2] = np.nan  # named by the file's row and column
    np.save(path, rows)
    res = run_here(capsys, "allan", path, "--time", "col0", "--chunk-size", str(chunk),
                   "--json", tmp_path / "n.json")
    assert res.returncode == 2 and "data row 5001 (index 5000), column index 2" in res.stderr
    # a grid that would not fit in memory stops before it is built
    from gyrojax.cli import _logs

    monkeypatch.setattr(_logs, "_available_memory", lambda: 10 * 2**20)
    res = run_here(capsys, "allan", path, "--time", "col0", "--chunk-size", str(chunk),
                   "--json", tmp_path / "m.json")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert ("the sample grid of its 199,936 timestamps needs about 0.0261 GiB of memory (140 "
            "bytes a row), and 0.00977 GiB are available: analyse it in parts of at most 74,898 "
            "rows" in res.stderr)
    assert not (tmp_path / "m.json").exists()


def test_large_npy_logs_are_read_out_of_core(tmp_path, monkeypatch):
    """Above IN_MEMORY_BYTES a .npy goes through the out-of-core reader (a 10^9-sample log
    held in memory as float64, a few copies of it, would not fit), with the same result."""
    from gyrojax import _allan_stream
    from gyrojax._allan import allan_variance
    from gyrojax.cli import _logs as _cli

    x = np.random.default_rng(2).standard_normal((150_000, 3)).astype(np.float32)
    path = tmp_path / "log.npy"
    np.save(path, x)
    said = []
    monkeypatch.setattr(_allan_stream, "IN_MEMORY_BYTES", x.size * 8 - 1)
    allan, names, clock = _cli._log_allan(path, 100.0, "2,col0", "log", 0.683, None,
                                          said.append)
    assert names == ["col2", "col0"] and "out of core" in said[-1] and clock is None
    ref = allan_variance(x[:, [2, 0]].astype(np.float64), 100.0, "log")
    np.testing.assert_allclose(allan.avar, ref.avar, rtol=1e-12)
    monkeypatch.setattr(_allan_stream, "IN_MEMORY_BYTES", x.size * 8)
    _, names, _ = _cli._log_allan(path, 100.0, None, "log", 0.683, None, said.append)
    assert names == ["col0", "col1", "col2"] and "out of core" not in said[-1]


def test_compiled_programs_are_kept_between_runs(tmp_path):
    """The CLI keeps what it compiles in $GYROJAX_CACHE_DIR (the test session's own JAX cache
    is taken out of its environment), and a run from that cache gives the same output;
    GYROJAX_CACHE_DIR=off keeps nothing."""
    path = tmp_path / "log.npy"
    np.save(path, np.random.default_rng(2).standard_normal((20_000, 1)))
    env = {k: v for k, v in ENV.items() if not k.startswith("JAX_")}
    cache = tmp_path / "cache"
    outs = []
    for name, where in (("a", cache), ("b", cache), ("c", tmp_path / "off")):
        out = tmp_path / f"{name}.json"
        setting = "off" if name == "c" else str(where)
        res = subprocess.run([sys.executable, "-m", "gyrojax.cli", "allan", str(path), "--rate",
                              "100", "--json", str(out)], capture_output=True, text=True,
                             env={**env, "GYROJAX_CACHE_DIR": setting})
        assert res.returncode == 0, res.stderr
        outs.append(json.loads(out.read_text())["adev"])
        if name == "a":
            kept = sorted(cache.iterdir())
            assert len(kept) > 0
    assert sorted(cache.iterdir()) == kept  # the second run compiled nothing new
    assert not (tmp_path / "off").exists()
    assert outs[0] == outs[1] == outs[2]


@pytest.mark.parametrize(
    "content,args,message",
    [
        ("gx,gy\n1,2\n3,nan\n5,6\n", [], "non-finite value nan at data row 2 (file line 3), "
                                         "column 'gy'"),
        ("gx,gy\n1,2\n3,abc\n5,6\n", [], "abc"),
        ("gx,gy\n1,2\n3,4\n5,6\n", ["--columns", "gq"], "column 'gq' not found"),
        ("gx,gy\n1,2\n3,4\n5,6\n", ["--units", "furlong/s"], "unknown rate unit 'furlong/s'"),
        ("gx,gy\n1,2\n3,4\n5,6\n", ["--taus", "100"], "outside [1/fs, T/(2 fs)]"),
        ("", [], "empty"),
    ],
)
def test_bad_input_exits_cleanly_without_output(tmp_path, capsys, content, args, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    out = tmp_path / "out.json"
    res = run_here(capsys, "allan", path, "--rate", "10", "--json", out, *args)
    assert res.returncode == 2
    assert message in res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_missing_file_and_bad_rate(tmp_path, capsys):
    """The first case as a user meets it, a process that exits 2 with a message and no
    traceback; the others in process."""
    res = run("allan", str(tmp_path / "nope.csv"), "--rate", "10", "--json", "x.json")
    assert res.returncode == 2 and "no such file" in res.stderr and "Traceback" not in res.stderr
    res = run_here(capsys, "allan", tmp_path / "nope.csv", "--rate", "-5", "--json", "x.json")
    assert res.returncode == 2 and "--rate must be a positive" in res.stderr
    res = run_here(capsys, "demo", "--out", tmp_path / "d", "--duration", "nan")
    assert res.returncode == 2 and "argument --duration: must be a finite number" in res.stderr
    res = run_here(capsys, "demo", "--out", tmp_path / "d", "--duration", "3")
    assert res.returncode == 2 and "--duration must be at least" in res.stderr
    assert not (tmp_path / "d").exists()


def test_fit_writes_json_plots_and_kalibr(tmp_path, capsys):
    import jax

    import gyrojax as gj

    p = gj.NoiseParams(N=np.array([0.02, 0.05]), K=np.array([2e-3, 5e-4]))
    x = np.asarray(gj.simulate(jax.random.key(3), p, 100.0, 1 << 18))
    path = tmp_path / "imu.npy"
    np.save(path, x)
    out = tmp_path / "fit.json"
    res = run_here(capsys, "fit", str(path), "--rate", "100", "--units", "deg/s", "--json",
                   str(out), "--plot", str(tmp_path / "plots"), "--kalibr",
                   str(tmp_path / "kalibr"))
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert [c["name"] for c in doc["channels"]] == ["col0", "col1"]
    for c, n_true in zip(doc["channels"], (0.02, 0.05)):
        assert c["status"].startswith("success")
        n = c["params"]["N"]
        assert n["unit"] == "deg/s/sqrt(Hz)" and n["low"] < n["value"] < n["high"]
        # the truth within 4 standard errors (the 95% interval is +-1.96 of them in ln N): a
        # plumbing check that fails by chance once in 10^4 logs, not a coverage test
        sd = np.log(n["high"] / n["low"]) / (2 * 1.96)
        assert abs(np.log(n["value"] / n_true)) < 4 * sd
        assert set(c["params"]) == {"Q", "N", "B", "K", "R", "f0", "G", "Tc"}
        assert set(c["quality"]) >= {"median_abs_log_avar", "max_abs_log_avar", "misspecified"}
    assert (tmp_path / "plots" / "imu_col0.png").stat().st_size > 20_000
    yaml = (tmp_path / "kalibr" / "imu.imu.yaml").read_text()
    n_si = max(c["kalibr"]["gyroscope_noise_density"] for c in doc["channels"])
    assert f"gyroscope_noise_density: {n_si:.6e}" in yaml
    assert n_si == pytest.approx(0.05 * np.pi / 180, rel=0.02)
    assert "gyroscope_random_walk:" in yaml and "col0" in yaml and "col1" in yaml
    assert "[" in res.stderr  # the progress bar
    # one axis, read out of core: the same fit as that axis's in memory
    one = tmp_path / "fit_col1.json"
    res = run_here(capsys, "fit", str(path), "--rate", "100", "--units", "deg/s", "--json",
                   str(one), "--columns", "col1", "--chunk-size", "65536")
    assert res.returncode == 0, res.stderr
    (c1,) = json.loads(one.read_text())["channels"]
    assert c1["name"] == "col1" and c1["terms"] == doc["channels"][1]["terms"]
    # The AVARs agree to ~1e-15; the solver stops within its tolerance (LM rtol 1e-8 on its
    # steps), which in a weakly determined term moves the values by up to ~1e-6 of them: far
    # below the intervals, whose width is the scale here.
    for t in c1["terms"]:
        ref = doc["channels"][1]["params"][t]
        width = ref["high"] - ref["low"]
        for k in ("value", "low", "high"):
            assert abs(c1["params"][t][k] - ref[k]) < 1e-4 * width, (t, k)


def test_files_of_one_name_get_outputs_of_their_own(tmp_path, capsys):
    """Plots and Kalibr files are named after each file's stem: where stems collide the
    folders, then the extension, tell them apart, and the same file twice is refused."""
    from gyrojax.cli import main
    from gyrojax.cli._output import _output_stems

    a, b = tmp_path / "d1" / "imu.csv", tmp_path / "d2" / "imu.csv"
    assert _output_stems([a, b, tmp_path / "x.csv"]) == ["d1_imu", "d2_imu", "x"]
    assert _output_stems([a, a.with_suffix(".npy")]) == ["imu_csv", "imu_npy"]
    assert _output_stems([a, a.with_suffix(".npy"), b]) == ["d1_imu_csv", "d1_imu_npy",
                                                            "d2_imu_csv"]
    with pytest.raises(ValueError, match="given twice"):
        _output_stems([a, tmp_path / "d2" / ".." / "d1" / "imu.csv"])
    # folders only, never the root: an absolute name would write outside --plot / --kalibr
    assert _output_stems(["/tmp/imu.csv", "/tmp/tmp/imu.csv"]) == ["tmp_imu", "tmp_tmp_imu"]
    # end to end (in process; a one-term fit): two logs of one name, two sets of outputs
    rng = np.random.default_rng(5)
    for path in (a, b):
        path.parent.mkdir()
        np.savetxt(path, rng.standard_normal((4096, 1)), header="gx", comments="")
    out, k, plots = tmp_path / "f.json", tmp_path / "k", tmp_path / "p"
    assert main(["fit", str(a), str(b), "--rate", "100", "--terms", "N", "--no-select",
                 "--json", str(out), "--kalibr", str(k), "--plot", str(plots), "--quiet"]) == 0
    assert "d1/imu.csv -> d1_imu" in capsys.readouterr().err
    assert sorted(p.name for p in k.iterdir()) == ["d1_imu.imu.yaml", "d2_imu.imu.yaml"]
    assert sorted(p.name for p in plots.iterdir()) == ["d1_imu_gx.png", "d2_imu_gx.png"]
    assert sorted(json.loads(out.read_text())["kalibr_files"].values()) == [
        str(k / "d1_imu.imu.yaml"), str(k / "d2_imu.imu.yaml")]


def test_fit_checks_every_files_columns_before_the_first_fit(tmp_path, capsys):
    """A batch stops at once, naming the file, when a later file lacks a picked column, not
    after the earlier files' Allan variances and fits."""
    from gyrojax.cli import main

    first, second = tmp_path / "a.csv", tmp_path / "b.csv"
    np.savetxt(first, np.random.default_rng(7).standard_normal((4096, 2)), delimiter=",",
               header="gx,gy", comments="")
    second.write_text("gx,gz\n1,2\n3,4\n")
    assert main(["fit", str(first), str(second), "--rate", "100", "--columns", "gx,gy",
                 "--json", str(tmp_path / "f.json")]) == 2
    err = capsys.readouterr().err
    assert "b.csv: column 'gy' not found; the file has columns ['gx', 'gz']" in err
    assert "Allan deviation" not in err and not (tmp_path / "f.json").exists()


def test_fit_bad_file_leaves_no_output(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("gx\n1\nnan\n")
    out = tmp_path / "fit.json"
    res = run_here(capsys, "fit", bad, "--rate", "100", "--json", out)
    assert res.returncode == 2 and "non-finite" in res.stderr and "Traceback" not in res.stderr
    assert not out.exists()


def _rate_table_files(tmp_path, duration, fs, seed=0):
    """A simulated two-gyro rate-table CSV (columns truth, g1, g2) and a `gyrojax fit`-style
    JSON with the simulated N and K (K as a dropped term at its upper bound)."""
    import jax

    from gyrojax._rate_experiment import simulate_paper_rate_table

    z, truth, params = simulate_paper_rate_table(jax.random.key(seed), duration=duration, fs=fs)
    log = tmp_path / "table.csv"
    np.savetxt(log, np.column_stack([truth, z]), delimiter=",", header="truth,g1,g2",
               comments="")
    fit_json = tmp_path / "fit.json"
    chans = []
    for i in range(2):
        p = {"N": {"value": float(params.N[i]), "kept": True},
             "K": {"value": None, "kept": False, "upper": float(params.K[i])}}
        chans.append({"name": f"g{i + 1}", "params": p})
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    return log, fit_json, z, truth, params


def test_fuse_scores_a_rate_table_log(tmp_path, capsys):
    """fit JSON + a 2-gyro rate-table CSV with a truth column -> fused CSV/JSON/plots."""
    import gyrojax as gj

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 12.0, 200.0)
    out = tmp_path / "fused"
    res = run_here(capsys, "fuse", str(log), "--rate", "200", "--params", str(fit_json), "--truth",
                   "truth", "--out", str(out))
    assert res.returncode == 0, res.stderr
    fused = np.loadtxt(out / "fused.csv", delimiter=",", skiprows=1)
    assert fused.shape == (len(truth), 3)
    scores = json.loads((out / "rate_table.json").read_text())["scores"]
    # with the zero-rate update over the rest the filter beats both gyros (the better one
    # by 4%: its white noise is 3.4x the other's, so the fused floor is 0.96x its own)
    assert scores["Kalman filter"]["rmse"] < min(scores["raw gyro 1"]["rmse"],
                                                 scores["raw gyro 2"]["rmse"])
    lp = json.loads((out / "rate_table.json").read_text())["lowpass_study"]
    assert lp["at_highest_cutoff"] == (lp["cutoff_hz"] >= max(lp["cutoffs_hz"]))
    assert any(("highest searched" in k) == lp["at_highest_cutoff"] for k in scores
               if k.startswith("low-pass"))
    doc = json.loads((out / "fused.json").read_text())
    assert doc["fused_noise_prediction"]["N"]["unit"] == "deg/s/sqrt(Hz)"
    assert "Allan deviation at 1/rate" not in res.stderr  # the fit is this log's sensor's
    assert gj.GyroArrayModel  # the library the CLI wraps
    for name in ("fused.png", "rate_table.png"):
        assert (out / name).stat().st_size > 10_000
    res = run_here(capsys, "fuse", str(log), "--rate", "200", "--params", str(fit_json), "--truth",
                   "truth", "--rest", "100", "--out", str(tmp_path / "none"))
    assert res.returncode == 2 and "--rest 100 s must be at least one sample and shorter than " \
        "the log (12 s)" in res.stderr, res.stderr
    assert not (tmp_path / "none").exists()


def test_fuse_says_when_params_look_like_another_sensor_or_rate(tmp_path, capsys):
    """A fit whose N is 10x the log's noise, or that was made at another rate, gets a note
    (the filter would weigh the gyros wrongly, silently); a fitted channel that is another
    gyro's in the log (the fit's g1 given as --truth) is refused, not matched by position."""
    from gyrojax.cli import main

    log, fit_json, *_ = _rate_table_files(tmp_path, 12.0, 200.0)
    doc = json.loads(fit_json.read_text())
    for c in doc["channels"]:
        c["params"]["N"]["value"] *= 10.0
        c["fs"] = 400.0
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    assert main(["fuse", str(log), "--rate", "200", "--params", str(other), "--truth", "truth",
                 "--out", str(tmp_path / "f1"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "other.json was fitted at 400 Hz, this log is read at 200 Hz" in err
    # the log's noise is 1.1x the right fit's (the simulation's bias instability): 0.11x here
    assert re.search(r"gyro 'g1': its Allan deviation at 1/rate.* 0\.1[01]x what", err), err
    assert main(["fuse", str(log), "--rate", "200", "--params", str(fit_json), "--truth", "g1",
                 "--columns", "g2,truth", "--out", str(tmp_path / "f2"), "--quiet"]) == 2
    assert "'g2' is fitted channel 2 but log gyro 1" in capsys.readouterr().err
    assert not (tmp_path / "f2").exists()


def test_fuse_and_tune_score_a_log_that_starts_moving_with_rest_0(tmp_path, capsys):
    """--rest 0: no offsets to calibrate, no zero-rate update, the first sample's rate unknown
    to the filter. With the at-rest prior instead, the filter took the table's 30 deg/s at the
    first sample for a common bias and kept it (RMSE 30 deg/s); now it carries the gyros'
    offsets as the average does (0.35 and -0.21 deg/s here: the average's error is 0.07)."""
    from gyrojax.cli import main

    log, fit_json, *_ = _rate_table_files(tmp_path, 12.0, 200.0)
    moving = tmp_path / "moving.csv"
    data = np.loadtxt(log, delimiter=",", skiprows=1)[500:]  # the rest cut off
    np.savetxt(moving, data, delimiter=",", header="truth,g1,g2", comments="")
    common = ["--rate", "200", "--params", str(fit_json), "--truth", "truth", "--quiet"]
    assert main(["fuse", str(moving), *common, "--out", str(tmp_path / "f")]) == 2
    assert "the truth column moves during the first --rest 2 s" in capsys.readouterr().err
    assert main(["fuse", str(moving), *common, "--rest", "0", "--out", str(tmp_path / "f")]) == 0
    assert "--rest 0: the log has no rest period" in capsys.readouterr().err
    scores = json.loads((tmp_path / "f" / "rate_table.json").read_text())["scores"]
    assert scores["Kalman filter"]["rmse"] < 1.1 * scores["average"]["rmse"] < 0.1
    assert json.loads((tmp_path / "f" / "fused.json").read_text())["rest"] == {
        "seconds": 0.0, "zero_rate_update": False}
    # three BFGS steps: not converged (exit 1), the outputs written all the same
    assert main(["tune", str(moving), *common, "--rest", "0", "--max-steps", "3", "--out",
                 str(tmp_path / "t")]) == 1
    assert "tuning did not converge" in capsys.readouterr().err
    doc = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert doc["rest_s"] == 0 and doc["scores"]["training_part_s"][0] == 0.0
    held = doc["scores"]["held_out"]
    assert held["Kalman filter, Allan-derived"]["rmse"] < 1.1 * held["average"]["rmse"]


def test_fuse_detects_a_failed_gyro(tmp_path, capsys):
    """fuse --detect-faults on a 4-gyro log drawn from the filter's model with a bias step on
    g3 and a NaN run on g1: fused.json lists both events (named gyros, samples and seconds),
    the fused rate is the library's `kalman_filter(fault_detection=True)`, and the plot is
    written; with --truth, or a single gyro, it stops with the reason and writes nothing."""
    import gyrojax as gj

    n, fs = 4, 100.0
    model = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, 0.02),
                                                        K=np.full(n, 2e-3)), fs, 4.0)
    z, _ = model.simulate(9, 6000)
    z[3000:, 2] += 0.5
    z[1000:1100, 0] = np.nan
    log = tmp_path / "array.csv"
    np.savetxt(log, z, delimiter=",", header="g1,g2,g3,g4", comments="")
    chans = [{"name": f"g{i + 1}", "params": {"N": {"value": 0.02, "kept": True},
                                              "K": {"value": 2e-3, "kept": True}}}
             for i in range(n)]
    fit_json = tmp_path / "fit.json"
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    out = tmp_path / "fused"
    res = run_here(capsys, "fuse", log, "--rate", "100", "--params", fit_json, "--q-omega",
                   "4", "--detect-faults", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "2 fault event(s) (drift, nonfinite), the first on g1 at 10 s" in res.stderr
    doc = json.loads((out / "fused.json").read_text())
    faults = doc["faults"]
    assert faults["p_false_alarm"] == 1e-6 and faults["samples_without_output"] == 0
    assert [(ev["gyro"], ev["kind"], ev["start"]) for ev in faults["events"]][0] == (
        "g1", "nonfinite", 1000)
    step = faults["events"][1]
    assert step["gyro"] == "g3" and 3000 <= step["start"] < 3020 and step["end"] == 6000
    assert step["start_s"] == pytest.approx(step["start"] / fs)
    fused = np.loadtxt(out / "fused.csv", delimiter=",", skiprows=1)
    ref = gj.kalman_filter(model, z, fault_detection=True)
    np.testing.assert_allclose(fused[:, 1], ref.omega, rtol=0,
                               atol=1e-9 * np.std(np.asarray(ref.omega)))
    assert (out / "fused.png").stat().st_size > 0
    dead = tmp_path / "dead.csv"
    z[:, 1] = np.nan  # a gyro that never gave a value: nothing to read q_omega from
    np.savetxt(dead, z, delimiter=",", header="g1,g2,g3,g4", comments="")
    res = run_here(capsys, "fuse", dead, "--rate", "100", "--params", fit_json,
                   "--detect-faults", "--out", tmp_path / "dead")
    assert res.returncode == 2 and "no sample where every gyro has a value" in res.stderr
    for extra, message in ((["--truth", "g4"], "--detect-faults does not go with --truth"),
                           (["--columns", "g2"], "it needs at least 2 gyros")):
        bad = tmp_path / "bad"
        res = run_here(capsys, "fuse", log, "--rate", "100", "--params", fit_json,
                       "--detect-faults", "--out", bad, *extra)
        assert res.returncode == 2 and message in res.stderr, res.stderr
        assert not bad.exists() or not any(bad.iterdir())


def test_fuse_carries_a_fitted_gauss_markov_term_as_a_state(tmp_path, capsys):
    """A fit JSON whose channel kept G with a resolved Tc gives that gyro a Gauss-Markov
    state (fused.json names it); a G whose Tc lies beyond the taus, or not kept, gives none.
    The fused rate is `kalman_filter`'s with the same model."""
    import gyrojax as gj

    fs, n = 100.0, 3
    p = gj.NoiseParams(N=np.full(n, 0.02), K=np.full(n, 2e-3), G=np.array([0.0, 0.05, 0.0]),
                       Tc=np.array([np.inf, 3.0, np.inf]))
    model = gj.GyroArrayModel.from_noise(p, fs, q_omega=4.0)
    z, _ = model.simulate(1, 3000)
    log = tmp_path / "array.csv"
    np.savetxt(log, z, delimiter=",", header="g1,g2,g3", comments="")
    markov = [({"value": 0.03, "kept": False}, {"value": 2.0}),
              ({"value": 0.05, "kept": True}, {"value": 3.0, "resolved": True}),
              ({"value": 0.04, "kept": True}, {"value": 400.0, "resolved": False})]
    chans = [{"name": f"g{i + 1}", "params": {"N": {"value": 0.02, "kept": True},
                                              "K": {"value": 2e-3, "kept": True},
                                              "G": g, "Tc": tc}}
             for i, (g, tc) in enumerate(markov)]
    fit_json = tmp_path / "fit.json"
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    out = tmp_path / "fused"
    res = run_here(capsys, "fuse", log, "--rate", "100", "--params", fit_json, "--q-omega",
                   "4", "--out", out)
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "fused.json").read_text())["gauss_markov_states"] == ["g2"]
    fused = np.loadtxt(out / "fused.csv", delimiter=",", skiprows=1)
    ref = np.asarray(gj.kalman_filter(model, z).omega)
    np.testing.assert_allclose(fused[:, 1], ref, rtol=0, atol=1e-9 * np.std(ref))


def test_fuse_fills_a_gap_with_masked_samples(tmp_path, capsys):
    """fuse --time --gaps fill: the samples that follow a gap land on their own slots of the
    uniform grid, and the fused rate is the masked filter's on the log with those slots
    missing (computed here from the log before its rows were dropped)."""
    import gyrojax as gj

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 6.0, 200.0)
    n = len(truth)
    t = 1.7e9 + np.arange(n) / 200.0 + np.random.default_rng(4).normal(0.0, 2e-5, n)
    keep = np.ones(n, bool)
    keep[300:340] = keep[700] = False  # a 0.2 s gap and a single lost sample
    gap_log = tmp_path / "gap.csv"
    np.savetxt(gap_log, np.column_stack([t, z])[keep], delimiter=",", header="t,g1,g2",
               comments="", fmt=["%.7f", "%.17g", "%.17g"])
    out = tmp_path / "fused"
    res = run_here(capsys, "fuse", str(gap_log), "--time", "t", "--gaps", "fill", "--params",
                   str(fit_json), "--q-omega", "10", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "41 masked sample(s) fill the dropouts" in res.stderr
    fused = np.loadtxt(out / "fused.csv", delimiter=",", skiprows=1)
    doc = json.loads((out / "fused.json").read_text())
    assert fused.shape == (n, 3) and doc["clock"]["filled_samples"] == 41
    model = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=params.N, K=params.K), doc["fs"],
                                         10.0)
    mask = np.repeat(keep[:, None], 2, axis=1)
    ref = gj.kalman_filter(model, np.where(mask, z, 0.0), mask)
    np.testing.assert_allclose(fused[:, 1], ref.omega, rtol=0, atol=1e-9 * np.std(ref.omega))
    # through the gap the rate is predicted: its variance grows
    assert np.all(np.diff(fused[300:340, 2]) > 0)


def test_fuse_rest_without_truth_is_a_zero_rate_update(tmp_path, capsys):
    """`fuse --rest S` without a truth: the filter takes its zero-rate update over the first
    S seconds (the fused rate equals `kalman_filter(..., at_rest=...)` on the same log, and is
    0 there), and fused.json says so. A log that moves during the declared rest earns a note:
    over the paper profile's first second the average varies far beyond the white noise."""
    import gyrojax as gj
    from gyrojax.cli import main

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 6.0, 200.0)
    static = tmp_path / "static.csv"
    np.savetxt(static, z, delimiter=",", header="g1,g2", comments="")
    out = tmp_path / "out"
    assert main(["fuse", str(static), "--rate", "200", "--params", str(fit_json), "--q-omega",
                 "10", "--rest", "2", "--out", str(out), "--quiet"]) == 0
    assert "the zero-rate update reads the motion" not in capsys.readouterr().err
    fused = np.loadtxt(out / "fused.csv", delimiter=",", skiprows=1)
    model = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=params.N, K=params.K), 200.0, 10.0)
    flags = np.arange(len(z)) < 400
    ref = np.asarray(gj.kalman_filter(model, z, at_rest=flags).omega)
    np.testing.assert_allclose(fused[:, 1], ref, rtol=0, atol=1e-9 * np.std(ref))
    assert np.all(fused[:400, 1:] == 0.0)
    assert json.loads((out / "fused.json").read_text())["rest"] == {
        "seconds": 2.0, "zero_rate_update": True}
    moving = tmp_path / "moving.csv"
    table = gj.rate_table("paper", 200.0, 6.0).rate
    np.savetxt(moving, z + np.asarray(table)[:, None], delimiter=",", header="g1,g2",
               comments="")
    assert main(["fuse", str(moving), "--rate", "200", "--params", str(fit_json), "--rest",
                 "1", "--out", str(tmp_path / "out2"), "--quiet"]) == 0
    assert "the zero-rate update reads the motion as bias" in capsys.readouterr().err


def test_fuse_rest_is_counted_from_the_file_start_when_gaps_cut_the_log(tmp_path, capsys):
    """With --gaps longest the part read may start after a gap; --rest S still means the
    first S s of the file. A rest that ends before that part is refused (read from the part's
    own start it would pin a moving log); one that reaches into it covers what is left, with
    a note. Log: at rest for 3 s, a 0.5 s gap at 1 s, then 5 deg/s from 3 s on."""
    from gyrojax.cli import main

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 6.0, 200.0)
    n = 1200
    t = np.arange(n) / 200.0
    rate = np.where(t >= 3.0, 5.0, 0.0)
    keep = (t < 1.0) | (t >= 1.5)
    noise = (z - truth[:, None])[:n]  # the simulated gyros' noise and offsets
    data = noise + rate[:, None]
    path = tmp_path / "cut.csv"
    np.savetxt(path, np.column_stack([t, data])[keep], delimiter=",", header="t,g1,g2",
               comments="", fmt="%.10g")
    base = ["fuse", str(path), "--time", "t", "--gaps", "longest", "--params", str(fit_json),
            "--q-omega", "10", "--quiet"]
    assert main([*base, "--rest", "1.2", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "--rest 1.2 s ends before the part of the log that is read: the longest stretch " \
           "without a gap starts 1.5 s after the first sample" in err
    assert not (tmp_path / "a").exists()
    assert main([*base, "--rest", "2.5", "--out", str(tmp_path / "b")]) == 0
    assert "its first 1 s are what is left of --rest 2.5 s" in capsys.readouterr().err
    fused = np.loadtxt(tmp_path / "b" / "fused.csv", delimiter=",", skiprows=1)
    assert np.all(fused[:200, 1] == 0.0) and fused[200, 1] != 0.0  # 1 s pinned, 200 Hz
    assert abs(np.mean(fused[-200:, 1]) - 5.0) < 0.05  # the moving part is not read as bias
    # tune counts --rest the same way (refused before any tuning)
    with_truth = tmp_path / "cut_truth.csv"
    np.savetxt(with_truth, np.column_stack([t, rate, data])[keep], delimiter=",",
               header="t,truth,g1,g2", comments="", fmt="%.10g")
    assert main(["tune", str(with_truth), "--time", "t", "--gaps", "longest", "--truth",
                 "truth", "--params", str(fit_json), "--rest", "1.2", "--out",
                 str(tmp_path / "c"), "--quiet"]) == 2
    assert "--rest 1.2 s ends before the part of the log that is read" in \
        capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    # --rest 2.5: 1 s of the part read pinned in the scores too, not 2.5 s (the table moves
    # from 3 s on: pinned there the Allan-derived filter's training-part RMSE was ~4 deg/s)
    assert main(["tune", str(with_truth), "--time", "t", "--gaps", "longest", "--truth",
                 "truth", "--params", str(fit_json), "--rest", "2.5", "--q-omega", "10",
                 "--max-steps", "2", "--out", str(tmp_path / "d"), "--quiet"]) in (0, 1)
    doc = json.loads((tmp_path / "d" / "tune.json").read_text())
    assert doc["rest_in_part_read_s"] == pytest.approx(1.0, rel=1e-12)
    assert doc["scores"]["training_part_s"][0] == pytest.approx(1.0, rel=1e-12)
    assert doc["scores"]["training_part"]["Kalman filter, Allan-derived"]["rmse"] < 0.5


@pytest.mark.parametrize("command", ["fuse", "tune"])
def test_a_truth_that_moves_during_the_rest_period_is_refused(tmp_path, capsys, command):
    """The raw gyros' offsets are read over --rest: a log whose table already turns there
    (the public rate_table starts moving at once unless given `rest`) would score every
    baseline against a wrong offset. The truth is given by its 0-based index here."""
    import gyrojax as gj
    from gyrojax.cli import main

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 6.0, 200.0)
    moving = gj.rate_table("paper", 200.0, 6.0).rate
    np.savetxt(log, np.column_stack([moving, z]), delimiter=",", header="truth,g1,g2",
               comments="")
    out = tmp_path / "out"
    assert main([command, str(log), "--rate", "200", "--params", str(fit_json), "--truth",
                 "0", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "the truth column moves during the first --rest 2 s (from data row 2" in err
    assert not out.exists()


def test_fuse_takes_a_log_without_motion_as_static(tmp_path, capsys):
    """A log whose increments have less than the white part is fused as a static log, whose
    datasheet a constant gyro cannot have: a clear error naming it, and nothing written."""
    from gyrojax.cli import main

    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 6.0, 200.0)
    static = tmp_path / "static.csv"
    white = np.random.default_rng(0).normal(0.0, float(params.N[0]) * np.sqrt(200.0), len(z))
    np.savetxt(static, np.column_stack([white, np.full(len(z), -0.2)]), delimiter=",",
               header="g1,g2", comments="")
    out = tmp_path / "out"
    assert main(["fuse", str(static), "--rate", "200", "--params", str(fit_json), "--out",
                 str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "shows no motion beyond the gyros' noise: fused as a static log" in err
    assert "gyro 'g2' is constant: it has no noise to characterise" in err
    assert not out.exists()


@pytest.mark.slow
def test_fuse_static_writes_the_virtual_gyros_datasheet(tmp_path, capsys):
    """`fuse --static`: the rate unfiltered (bandwidth 5 fs, in fused.json), datasheet.json
    with every gyro's and the fused output's fit and the predicted floors (the fused N within
    its 95% interval of N_f: one fixed seed), datasheet.png, the table on stderr, and a
    binned fused.png for a log of 60,000 samples."""
    import jax

    import gyrojax as gj

    n, k = np.array([3e-3, 4e-3, 5e-3]), np.full(3, 2e-4)
    z = np.asarray(gj.simulate(jax.random.key(5), gj.NoiseParams(N=n, K=k), 100.0, 60_000))
    log = tmp_path / "static.csv"
    np.savetxt(log, z, delimiter=",", header="gx1,gx2,gx3", comments="")
    fit_json = tmp_path / "fit.json"
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": [
        {"name": f"gx{i + 1}", "params": {"N": {"value": float(n[i]), "kept": True},
                                          "K": {"value": float(k[i]), "kept": True}}}
        for i in range(3)]}))
    out = tmp_path / "out"
    res = run_here(capsys, "fuse", str(log), "--rate", "100", "--params", str(fit_json),
                   "--static", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "puts the rate's bandwidth at 5 fs = 500 Hz" in res.stderr
    assert "| fused |" in res.stderr and "predicted floor" in res.stderr
    fused = json.loads((out / "fused.json").read_text())
    assert fused["static"] is True
    assert fused["rate_bandwidth"]["value"] == pytest.approx(500.0)
    sheet = json.loads((out / "datasheet.json").read_text())
    n_f = 1.0 / np.sqrt(np.sum(n ** -2.0))
    assert sheet["predicted"]["N"]["value"] == pytest.approx(n_f, rel=1e-12)
    got = sheet["curves"]["fused"]["params"]["N"]
    assert got["low"] <= n_f <= got["high"] and got["unit"] == "deg/s/sqrt(Hz)"
    assert set(sheet["curves"]) == {"gx1", "gx2", "gx3", "fused"}
    assert (out / "datasheet.png").stat().st_size > 10_000
    assert (out / "fused.png").stat().st_size > 10_000


def test_binned_plot_bins_match_their_definition():
    """fuse's plot bins: min, mean and max of each bin of k samples, NaN left out, a bin of
    NaN only NaN, the tail shorter than a bin dropped."""
    from gyrojax.cli.fuse import _binned

    x = np.random.default_rng(1).normal(size=(103, 2))
    x[10:20, 0] = np.nan
    x[3, 1] = np.nan
    lo, mean, hi = _binned(x, 10)
    assert lo.shape == (10, 2)
    for b in range(10):
        for c in range(2):
            part = x[10 * b:10 * b + 10, c]
            part = part[np.isfinite(part)]
            if part.size == 0:
                assert np.isnan(lo[b, c]) and np.isnan(mean[b, c]) and np.isnan(hi[b, c])
            else:
                assert (lo[b, c], hi[b, c]) == (part.min(), part.max())
                assert mean[b, c] == pytest.approx(part.mean(), rel=1e-12)


def test_fuse_bad_params_exit_cleanly(tmp_path, capsys):
    log = tmp_path / "log.csv"
    np.savetxt(log, np.zeros((100, 2)), delimiter=",")
    bad = tmp_path / "fit.json"
    bad.write_text(json.dumps({"unit": "deg/s", "channels": [{"params": {
        "N": {"value": 0.01}, "K": {"value": 1e-3, "kept": True}}}]}))
    out = tmp_path / "out"
    res = run_here(capsys, "fuse", log, "--rate", "100", "--params", bad, "--out", out)
    assert res.returncode == 2 and "1 fitted channel(s), the log has 2" in res.stderr
    assert "Traceback" not in res.stderr and not out.exists()


def test_options_that_do_not_go_together_are_refused(tmp_path, capsys, monkeypatch):
    """An option the command would ignore, or one out of range, is an error, not a no-op."""
    log = tmp_path / "log.csv"
    np.savetxt(log, np.zeros((100, 3)), delimiter=",", header="g1,g2,truth", comments="")
    cases = [
        (("demo", "--paper-length", "--duration", "600"), "not allowed with argument"),
        (("fuse", str(log), "--rate", "100", "--params", "fit.json", "--q-omega", "-1"),
         "argument --q-omega: must be a positive number"),
    ]
    monkeypatch.chdir(tmp_path)
    for args, message in cases:
        res = run_here(capsys, *args, "--out", tmp_path / "out")
        assert res.returncode == 2 and message in res.stderr, (args, res.stderr)
        assert "Traceback" not in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]


def test_tune_scores_the_held_out_part(tmp_path, capsys):
    """`gyrojax tune` on a 2 x 10^4-sample simulated rate-table log (100 s at 200 Hz).

    Checked against what can fail: the start values are the fit JSON's; N_1 is held (tracking
    fixes only ratios); every held-out and training-part RMSE in tune.json is recomputed here
    from the JSON's numbers through `kalman_filter` (to 1e-9), and so are the tuner's own
    training and held-out block losses of the start and of the chosen candidate; the chosen
    one is within one standard error of the best on the held-out blocks. On the held-out
    part the tuned filter must be within 1% of the Allan-derived one: measured over seeds 0-5
    at this size (both filters with the zero-rate update over the rest) the ratio was
    0.99994-1.00077: the Allan-derived filter is already at the tracking optimum here, and
    tuning moves only what the log barely sees.
    """
    import gyrojax as gj

    fs, rest = 200.0, 400
    log, fit_json, z, truth, params = _rate_table_files(tmp_path, 100.0, fs)
    out = tmp_path / "tuned"
    # the truth column by its index: recorded by its name
    res = run_here(capsys, "tune", str(log), "--rate", "200", "--truth", "0", "--params",
                   str(fit_json), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "evaluation" in res.stderr and "Traceback" not in res.stderr  # the loss progress
    doc = json.loads((out / "tune.json").read_text())
    assert doc["truth_column"] == "truth" and "truth column 'truth'" in res.stderr
    tune = doc["tuning"]
    assert tune["status"] == "success" and tune["loss"] == "tracking"
    p = tune["params"]
    assert p["N_1"]["unit"] == "deg/s/sqrt(Hz)" and p["K_2"]["unit"] == "deg/s/s/sqrt(Hz)"
    assert p["q_omega"]["unit"] == "(deg/s)^2/s^3"
    for i in range(2):
        assert p[f"N_{i + 1}"]["start"] == pytest.approx(float(params.N[i]), rel=1e-12)
        assert p[f"K_{i + 1}"]["start"] == pytest.approx(float(params.K[i]), rel=1e-12)
    assert p["N_1"]["held"] and not p["N_1"]["identifiable"]
    assert p["N_1"]["tuned"] == pytest.approx(p["N_1"]["start"], rel=1e-12)
    hist = tune["loss_history"]["values"]
    assert len(hist) == tune["evaluations"] and tune["loss_history"]["unit"].startswith("(deg/s)^2")
    assert doc["q_omega_start"]["value"] == pytest.approx(p["q_omega"]["start"], rel=1e-12)

    held, train = doc["scores"]["held_out"], doc["scores"]["training_part"]
    n_train = int(round(doc["scores"]["held_out_part_s"][0] * fs))
    assert n_train == len(truth) // 2
    allan, tuned = "Kalman filter, Allan-derived", "Kalman filter, tuned"
    for name, which in ((allan, "start"), (tuned, "tuned")):
        model = gj.GyroArrayModel.from_noise(
            gj.NoiseParams(N=np.array([p["N_1"][which], p["N_2"][which]]),
                           K=np.array([p["K_1"][which], p["K_2"][which]])), fs,
            p["q_omega"][which])
        flags = np.arange(len(truth)) < rest  # the zero-rate update over --rest
        e = np.asarray(gj.kalman_filter(model, z, at_rest=flags).omega) - truth
        assert held[name]["rmse"] == pytest.approx(np.sqrt(np.mean(e[n_train:] ** 2)), rel=1e-9)
        assert held[name]["max_error"] == pytest.approx(np.abs(e[n_train:]).max(), rel=1e-9)
        assert train[name]["rmse"] == pytest.approx(np.sqrt(np.mean(e[rest:n_train] ** 2)),
                                                    rel=1e-9)
        assert held[name]["units"] == {"rmse": "deg/s", "max_error": "deg/s",
                                       "angle_drift": "deg"}
        # the tuner's own training and held-out blocks within the training part
        length = tune["blocks"]["samples"]
        n_blocks = (n_train - rest) // length
        t = np.arange(rest, n_train)
        out_block = np.minimum((t - rest) // length, n_blocks - 1) % 3 == 2
        sq = e[rest:n_train] ** 2
        wanted = "start" if which == "start" else tune["validation"]["chosen"]
        row = next(r for r in tune["validation"]["candidates"] if r["name"] == wanted)
        assert row["train_loss"] == pytest.approx(sq[~out_block].mean(), rel=1e-9)
        assert row["validation_loss"] == pytest.approx(sq[out_block].mean(), rel=1e-9)
        if which == "start":
            assert hist[0] == pytest.approx(sq[~out_block].mean(), rel=1e-9)
    raw = z[:, 0] - z[:rest, 0].mean()  # offset removed over the rest period
    assert held["raw gyro 1"]["rmse"] == pytest.approx(
        np.sqrt(np.mean((raw - truth)[n_train:] ** 2)), rel=1e-9)
    assert "average" in held and any(k.startswith("low-pass") for k in held)
    assert tune["blocks"]["validation"] == n_blocks // 3
    rows = tune["validation"]["candidates"]
    chosen = next(r for r in rows if r["chosen"])
    best = min(r["validation_loss"] for r in rows if r["eligible"])
    assert chosen["validation_loss"] - best <= chosen["validation_se"]
    assert held[tuned]["rmse"] <= 1.01 * held[allan]["rmse"]
    assert doc["verdict"]["not_worse"] is True
    md = (out / "tune.md").read_text()
    assert "| N_2 | deg/s/sqrt(Hz) |" in md and "held-out RMSE [deg/s]" in md
    assert "N_1 is held" in md
    assert "## Validation within the training part" in md and "| start |" in md
    for name in ("tune_loss.png", "tune_intervals.png", "tune_error.png"):
        assert (out / name).stat().st_size > 10_000


@pytest.mark.parametrize(
    "edit,args,message",
    [
        (None, ["--truth", "omega"], "no column 'omega' for --truth"),
        ("nan", [], "non-finite value nan at data row 3 (file line 4), column 'truth'"),
        (None, ["--holdout", "1.5"], "--holdout must lie strictly between 0 and 1"),
        (None, ["--holdout", "0"], "--holdout must lie strictly between 0 and 1"),
        (None, ["--rest", "30"], "--rest 30 s (3000 samples in the part read) must be at "
                                 "least one sample"),
        (None, ["--params", "nope.json"], "nope.json: no such file"),
        (None, ["--validation-every", "1"], "--validation-every must be 0 (no validation) or "
                                            "at least 2, got 1"),
        (None, ["--block-seconds", "0"], "--block-seconds must be a positive duration [s]"),
        (None, ["--bootstrap", "1"], "--bootstrap must be 0 or at least 2, got 1"),
        (None, ["--noise-logs", "-2"], "--noise-logs must be 0 or at least 2, got -2"),
    ],
)
def test_tune_bad_input_exits_cleanly_without_output(tmp_path, capsys, edit, args, message):
    rng = np.random.default_rng(0)
    rows = np.column_stack([np.zeros(4000), 1e-3 * rng.standard_normal((4000, 2))])
    if edit == "nan":
        rows[2, 0] = np.nan
    log = tmp_path / "table.csv"
    np.savetxt(log, rows, delimiter=",", header="truth,g1,g2", comments="")
    fit_json = tmp_path / "fit.json"
    chans = [{"name": f"g{i}", "params": {"N": {"value": 1e-4, "kept": True},
                                          "K": {"value": 1e-6, "kept": True}}} for i in (1, 2)]
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    base = {"--truth": "truth", "--params": str(fit_json)}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = str(tmp_path / value) if flag == "--params" else value
    out = tmp_path / "out"
    res = run_here(capsys, "tune", log, "--rate", "100", "--out", out,
                   *[x for kv in base.items() for x in kv])
    assert res.returncode == 2, res.stderr
    assert message in res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()


def test_montecarlo_writes_json_table_and_plot(tmp_path, capsys):
    fit_json = tmp_path / "fit.json"
    chans = [{"name": "g", "params": {"N": {"value": 0.6, "kept": True},
                                      "K": {"value": 3.6, "kept": True}}}]
    fit_json.write_text(json.dumps({"unit": "deg/h", "channels": chans}))
    out = tmp_path / "mc"
    res = run_here(capsys, "montecarlo", "--sizes", "2", "--runs", "2", "--rho", "0.2", "--static",
                   "30", "--rate-table", "4", "--tune", "4", "--params", str(fit_json), "--out",
                   str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "montecarlo.json").read_text())
    # the fit's deg/h converted to the run's deg/s
    assert doc["gyro"]["N"] == {"value": pytest.approx(0.6 / 3600), "unit": "deg/s/sqrt(Hz)"}
    (scenario,) = doc["scenarios"]
    assert scenario["rho"] == 0.2 and [s["n_gyros"] for s in scenario["sizes"]] == [1, 2]
    # the top-level summary: measured and predicted fused ARW per size, the first --rho's
    assert doc["sizes"] == [1, 2] and doc["N_unit"] == "deg/s/sqrt(Hz)"
    assert doc["predicted_N"] == [s["arw_predicted"]["value"] for s in scenario["sizes"]]
    assert doc["fused_N"] == [s["arw_fit_median"]["value"] for s in scenario["sizes"]]
    two = scenario["sizes"][1]
    assert two["arw_predicted"]["unit"] == "deg/s/sqrt(Hz)"
    # with rho = 0.2 the white floor of 2 gyros is sqrt((1 + rho) / 2) of one gyro's
    assert two["arw_predicted"]["value"] == pytest.approx(0.6 / 3600 * np.sqrt(0.6), rel=1e-9)
    # --tune: each size's filter tuned on a training log and scored on every run
    assert two["rmse_tuned_mean"]["value"] > 0 and two["rmse_tuned_mean"]["unit"] == "deg/s"
    assert two["tuned_q_omega"]["unit"] == "(deg/s)^2/s^3" and two["tuned_q_omega"]["value"] > 0
    assert "| 2 |" in (out / "montecarlo.md").read_text()
    assert (out / "montecarlo.png").stat().st_size > 10_000


@pytest.mark.parametrize("leave_out", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_montecarlo_carries_a_fitted_gauss_markov_term(tmp_path, capsys, leave_out):
    """A Gauss-Markov term kept by the fit (with a resolved Tc) is simulated and, unless
    --no-markov-states, a state of the filters: said in the JSON with its units."""
    fit_json = tmp_path / "fit.json"
    chans = [{"name": "g", "params": {"N": {"value": 0.6, "kept": True},
                                      "K": {"value": 3.6, "kept": True},
                                      "G": {"value": 36.0, "kept": True},
                                      "Tc": {"value": 4.0, "resolved": True}}}]
    fit_json.write_text(json.dumps({"unit": "deg/h", "channels": chans}))
    out = tmp_path / "mc"
    res = run_here(capsys, "montecarlo", "--sizes", "2", "--runs", "2", "--static", "30",
                   "--rate-table", "4", "--params", str(fit_json), "--out", str(out),
                   *(["--no-markov-states"] if leave_out else []))
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "montecarlo.json").read_text())
    assert doc["gyro"]["G"] == {"value": pytest.approx(0.01), "unit": "deg/s"}
    assert doc["gyro"]["Tc"] == {"value": 4.0, "unit": "s"}
    assert doc["scenarios"][0]["gauss_markov_states"] is (not leave_out)


@pytest.mark.parametrize("args, message", [
    (["--rho", "-0.5", "--sizes", "1,4"], "does not give a positive definite correlation"),
    (["--sizes", "1,x"], "--sizes must be comma-separated ints"),
    (["--runs", "0"], "`runs` must be a positive integer"),
    (["--units", "rad/s"], "pass --params for another unit"),
    (["--params", "nope.json"], "nope.json: no such file"),
    (["--rate-table", "1"], "--rate-table 1 s must be longer than the 2 s at rest"),
    (["--static", "-5"], "argument --static: must be a positive number"),
    (["--q-omega", "0"], "argument --q-omega: must be a positive number"),
])
def test_montecarlo_bad_input_exits_cleanly_without_output(tmp_path, capsys, monkeypatch, args,
                                                          message):
    out = tmp_path / "mc"
    monkeypatch.chdir(tmp_path)
    res = run_here(capsys, "montecarlo", "--out", out, *args)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "content,message",
    [
        ("gx,gy\n1,2\n\n3,abc\n5,6\n", "line 4, column 'gy': 'abc' is not a number"),
        ("gx,gy\n1,nan\n,3\n", "line 3, column 'gx': '' is not a number; line 2, column 'gy' "
         "before it holds 'nan'"),
        ("1,2\n3,4\n5\n7,8\n", "line 3 has 1 column(s), the file 2"),
        ("0.1,abc\n1,2\n3,4\n", "line 1 mixes numbers and names"),
        ("gx,gx\n1,2\n3,4\n", "the header names a column twice"),
        ("gx,gy\n", "no data rows"),
        ("\n\n", "the file is empty"),
        ("#t [s],gx [deg/s]\n\n", "no data rows"),
        ("t;gx\n0,01;1,5\n", "line 2, column 't': '0,01' is not a number (a decimal comma"),
        ("Logged 2026-12-01, rig 3, 100 Hz\ngx,gy\n1,2\n", "line 1 reads as the header, 3 "
         "names (['Logged 2026-12-01', 'rig 3', '100 Hz']), but the data rows have 2 columns; "
         "a comment line before the header must start with '#', '%' or '//'"),
    ],
)
def test_a_bad_csv_is_named_by_its_file_line(tmp_path, content, message):
    """In process (no CLI start-up): the reader's messages point at the line a user must fix,
    counted as an editor counts them (blank lines included)."""
    from gyrojax._io import load_log

    path = tmp_path / "log.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=re.escape("log.csv: " + message)):
        load_log(path)


@pytest.mark.parametrize(("content", "names"), [
    ("\ufeffgx,gy\r\n1,2\r\n3,4\r\n", ["gx", "gy"]),  # a spreadsheet's byte-order mark, CRLF
    ("\ufeff1,2\n3,4\n", ["col0", "col1"]),
    ("gx,gy,\n1,2,\n3,4,\n", ["gx", "gy"]),  # every line ends with the delimiter
    ("gx,gy\n1,2,\n3,4,\n", ["gx", "gy"]),
    ("# logged by rig 3, 2026\n# gyro board v2\ngx,gy\n1,2\n3,4\n", ["gx", "gy"]),
    ("#t [s],gx [deg/s]\n1,2\n3,4\n", ["#t [s]", "gx [deg/s]"]),  # EuRoC: '#' header
    ("# free text\n1,2\n3,4\n", ["col0", "col1"]),
    ("# rig 3\n# gx gy\n1 2\n3 4\n", ["gx", "gy"]),  # whitespace: '#' a cell of its own
    ("\n#gx,gy\n\n1,2\n\n3,4\n", ["#gx", "gy"]),  # blank lines anywhere
    ("t;gx\n1;2\n3;4\n", ["t", "gx"]),
    ("1;2\n3;4\n", ["col0", "col1"]),
    ("gx\tgy, raw\n1\t2\n3\t4\n", ["gx", "gy, raw"]),  # a comma inside a tab file's name
    ('"gx","gy"\n"1","2"\n3,4\n', ["gx", "gy"]),  # quoted cells
    ("% exported by logger v1\n% 100 Hz\ngx,gy\n1,2\n3,4\n", ["gx", "gy"]),  # MATLAB-style
    ("// rig 3\ngx,gy\n1,2\n3,4\n", ["gx", "gy"]),
    ("%t,gx\n1,2\n3,4\n", ["%t", "gx"]),  # ROS's '%time,...'
    # EuRoC's header written with spaces: a bracketed unit stays with its name
    ("#timestamp [ns] w_x [rad s^-1]\n1 2\n3 4\n", ["#timestamp [ns]", "w_x [rad s^-1]"]),
])
def test_csv_exports_are_read_as_they_come(tmp_path, content, names):
    from gyrojax._io import load_log

    path = tmp_path / "log.csv"
    path.write_text(content, encoding="utf-8")
    data, got = load_log(path)
    assert got == names and np.array_equal(data, [[1.0, 2.0], [3.0, 4.0]])


def test_text_columns_not_selected_are_not_parsed(tmp_path):
    """A ROS `rostopic echo -p` export: frame_id is text; selecting around it reads the rest."""
    from gyrojax._io import load_log

    path = tmp_path / "imu.csv"
    rows = "".join(f"{i},imu_link,0.{i}\n" for i in range(1, 9))
    path.write_text("%time,field.header.frame_id,field.angular_velocity.x\n" + rows)
    data, names = load_log(path, "0,2")
    assert names == ["%time", "field.angular_velocity.x"] and data[2, 1] == 0.3
    assert load_log(path, "time,field.angular_velocity.x")[1] == names  # '%' a comment mark
    with pytest.raises(ValueError, match="line 2, column 'field.header.frame_id': 'imu_link' "
                                         "is not a number \\(columns of text are read only"):
        load_log(path)


def test_a_transposed_or_empty_npy_is_refused(tmp_path):
    from gyrojax._allan import allan_variance
    from gyrojax._io import load_log

    path = tmp_path / "log.npy"
    np.save(path, np.zeros((2, 500)))  # (C, T): 500 channels of 2 samples, were it read
    for read in (load_log, lambda p: allan_variance(p, 10.0, chunk_size=65536)):
        with pytest.raises(ValueError, match=r"one row per sample.*transposed\?"):
            read(str(path))
    np.save(path, np.zeros((0, 2)))
    with pytest.raises(ValueError, match="no data"):
        load_log(path)


def test_npy_columns_are_read_block_by_block(tmp_path, monkeypatch):
    """The reader copies and checks a block of rows at a time: blocks of 1000 rows here, so
    the selected column, the float32 -> float64 conversion and a NaN's row are checked across
    block boundaries against numpy on the whole array."""
    import gyrojax._io as io

    monkeypatch.setattr(io.checks, "_BLOCK_ROWS", 1000)
    x = np.random.default_rng(0).normal(size=(4321, 3)).astype(np.float32)
    path = tmp_path / "log.npy"
    np.save(path, x)
    data, names = io.load_log(path, "col2,0")
    assert names == ["col2", "col0"] and data.dtype == np.float64 and data.flags.c_contiguous
    assert np.array_equal(data, x[:, [2, 0]].astype(np.float64))
    x[3210, 0] = np.inf
    np.save(path, x)
    assert np.array_equal(io.load_log(path, "col1")[0], x[:, [1]].astype(np.float64))
    with pytest.raises(ValueError, match=r"non-finite value inf at data row 3211 .*'col0'"):
        io.load_log(path)


def test_outputs_are_written_together_or_not_at_all(tmp_path):
    import stat

    from gyrojax._io import atomic_write, outputs_together

    first, second = tmp_path / "new" / "a.txt", tmp_path / "b.txt"
    with pytest.raises(RuntimeError):
        with outputs_together():
            atomic_write(first, lambda tmp: Path(tmp).write_text("a"))
            assert not first.exists()  # held back until the block ends
            raise RuntimeError("the second output failed")
    assert not (tmp_path / "new").exists() and list(tmp_path.iterdir()) == []
    with outputs_together():
        atomic_write(first, lambda tmp: Path(tmp).write_text("a"))
        atomic_write(second, lambda tmp: Path(tmp).write_text("b"))
    assert first.read_text() == "a" and second.read_text() == "b"
    assert stat.S_IMODE(first.stat().st_mode) & stat.S_IRGRP  # not mkstemp's 0600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.txt", "new"]


def test_outputs_through_a_link_or_into_a_fifo_keep_what_the_path_is(tmp_path):
    """A symbolic link's target is replaced, not the link; a FIFO (or /dev/stdout) is written
    into, not replaced by a regular file; a folder that cannot be written is refused first."""
    import threading

    from gyrojax._io import atomic_write, outputs_together
    from gyrojax.cli._output import _check_outputs
    from gyrojax.cli.fit import run as _fit

    (tmp_path / "real").mkdir()
    target, link = tmp_path / "real" / "t.json", tmp_path / "link.json"
    target.write_text("old")
    link.symlink_to(target)
    with outputs_together():
        atomic_write(link, lambda tmp: Path(tmp).write_text("new"))
    assert link.is_symlink() and target.read_text() == "new"
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    atomic_write(fifo, lambda tmp: Path(tmp).write_text("streamed"))
    reader.join(10)
    assert got == ["streamed"] and stat_is_fifo(fifo) and list(tmp_path.glob(".out*")) == []
    if Path("/proc/self").is_dir():  # Linux's /proc: no new files there, even for root
        args = argparse.Namespace(func=_fit, out=None, kalibr=None, plot="/proc/gj/plots",
                                  json=str(tmp_path / "fit.json"))
        with pytest.raises(ValueError, match="--plot /proc/gj/plots: cannot write in /proc"):
            _check_outputs(args)


def stat_is_fifo(path) -> bool:
    import stat

    return stat.S_ISFIFO(os.stat(path).st_mode)


def test_a_failed_plot_leaves_no_json_and_the_plot_format_follows_its_name(tmp_path, capsys):
    path = tmp_path / "log.npy"
    np.save(path, np.random.default_rng(3).standard_normal((4000, 1)))
    (tmp_path / "adir").mkdir()
    out = tmp_path / "a.json"
    res = run_here(capsys, "allan", path, "--rate", "100", "--json", out, "--plot",
                   tmp_path / "adir")
    assert res.returncode == 2 and "adir" in res.stderr and "Traceback" not in res.stderr
    assert not out.exists()
    res = run_here(capsys, "allan", path, "--rate", "100", "--json", out, "--plot",
                   tmp_path / "a.pdf")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "a.pdf").read_bytes()[:4] == b"%PDF" and out.exists()


def test_fit_channels_are_matched_to_the_gyro_columns_by_name(tmp_path, capsys):
    from gyrojax.cli._filter_inputs import _params_from_fit_json

    chans = [{"name": g, "params": {"N": {"value": n, "kept": True},
                                    "K": {"value": 10 * n, "kept": True}}}
             for g, n in (("a", 0.01), ("b", 0.1))]
    fit_json = tmp_path / "fit.json"
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    p = _params_from_fit_json(fit_json, 2, "deg/s", ["b", "a"])
    np.testing.assert_allclose(p.N, [0.1, 0.01])
    p = _params_from_fit_json(fit_json, 1, "deg/s", ["b [deg/s]"])  # part of a fit, by name
    np.testing.assert_allclose(p.N, [0.1])
    assert "using its channels ['b'] (of ['a', 'b']) for the log's gyros" in \
        capsys.readouterr().err
    with pytest.raises(ValueError, match=r"has 2 fitted channel\(s\), the log has 1 gyro "
                                         r"column\(s\) \(\['c'\], not all of them among"):
        _params_from_fit_json(fit_json, 1, "deg/s", ["c"])
    p = _params_from_fit_json(fit_json, 2, "deg/s", ["g1", "g2"])
    np.testing.assert_allclose(p.N, [0.01, 0.1])
    assert "by position" in capsys.readouterr().err
    # a unit the log's header adds does not hide the name; an index in brackets is the name
    p = _params_from_fit_json(fit_json, 2, "deg/s", ["b [deg/s]", "a [deg/s]"])
    np.testing.assert_allclose(p.N, [0.1, 0.01])
    for c, g in zip(chans, ("gyro_rad[0]", "gyro_rad[1]")):
        c["name"] = g
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": chans}))
    p = _params_from_fit_json(fit_json, 2, "deg/s", ["gyro_rad[1]", "gyro_rad[0]"])
    np.testing.assert_allclose(p.N, [0.1, 0.01])
    assert "by position" not in capsys.readouterr().err
    fit_json.write_text(json.dumps({"unit": "deg/s", "channels": ["a", "b"]}))  # not fit records
    with pytest.raises(ValueError, match="not a `gyrojax fit` JSON"):
        _params_from_fit_json(fit_json, 2, "deg/s")
    fit_json.write_text(json.dumps({"unit": "furlong/s", "channels": chans}))
    with pytest.raises(ValueError, match="fit.json: its 'unit': unknown rate unit 'furlong/s'"):
        _params_from_fit_json(fit_json, 2, "deg/s")
    fit_json.write_text(json.dumps({"channels": chans}))
    with pytest.raises(ValueError, match="fit.json: not a `gyrojax fit` JSON: it has no 'unit'"):
        _params_from_fit_json(fit_json, 2, "deg/s")


def test_unwritable_outputs_and_bad_options_are_refused_before_the_work(tmp_path, capsys):
    """A fit or a Monte-Carlo takes minutes: where its outputs cannot go, or an option is
    invalid, it says so at once, before its first progress line (the data not even read)."""
    path = tmp_path / "log.npy"
    np.save(path, np.random.default_rng(4).standard_normal((4000, 1)))
    afile = tmp_path / "afile"
    afile.write_text("")
    cases = [
        (("fit", str(path), "--rate", "100", "--json", str(tmp_path / "f.json"), "--plot",
          str(afile)), "--plot"),
        (("fit", str(path), "--rate", "100", "--json", str(afile / "f.json")),
         "is a file, not a folder"),
        (("fit", str(path), "--rate", "100", "--json", str(tmp_path)), "is a folder"),
        (("fit", str(path), "--rate", "100", "--json", str(tmp_path / "f.json"),
          "--plot-units", "furlong"), "--plot-units"),
        (("montecarlo", "--sizes", "1,4", "--runs", "1", "--rho", "0,2", "--out",
          str(tmp_path / "mc")), "--rho 2"),
    ]
    for args, message in cases:
        res = run_here(capsys, *args)
        assert res.returncode == 2 and message in res.stderr, (args, res.stderr)
        assert "Traceback" not in res.stderr and "\n[" not in "\n" + res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "log.npy"]
