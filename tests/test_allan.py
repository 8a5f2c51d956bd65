import math
import os
import subprocess
import sys
import textwrap
import warnings

import allantools
import jax
import numpy as np
import pytest
from helpers import (
    brute_force_avar,
    brute_force_avar_with_dropouts,
    clean_windows,
    interpolate_dropouts,
)
from scipy import stats

import gyrojax as gj
from gyrojax import _allan_kernel
from gyrojax._confidence import chi2_ppf, edf_overlapping


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(1234)


def test_matches_brute_force_eq4_for_every_cluster_size(rng):
    x = 0.3 * rng.standard_normal(301) + np.cumsum(rng.standard_normal(301)) * 0.05 + 2.0
    r = gj.allan_variance(x, 10.0, "all")
    assert np.array_equal(np.asarray(r.m), np.arange(1, 151))
    want = [brute_force_avar(x, 10.0, m) for m in range(1, 151)]
    np.testing.assert_allclose(np.asarray(r.avar), want, rtol=1e-11)


def test_multichannel_equals_each_channel(rng):
    x = rng.standard_normal((5000, 3)) * [1.0, 2.0, 0.5]
    r = gj.allan_variance(x, 100.0, "octave")
    assert r.avar.shape == (len(r.tau), 3)
    for i in range(3):
        np.testing.assert_allclose(r.avar[:, i], gj.allan_variance(x[:, i], 100.0, "octave").avar,
                                   rtol=1e-13)
        np.testing.assert_allclose(r.channel(i).ci_high, gj.allan_variance(
            x[:, i], 100.0, "octave").ci_high, rtol=1e-13)


def test_channel_major_phase_is_the_out_of_core_phase_bit_for_bit(rng):
    """The in-memory phase (channel-major, threaded) holds the numbers the out-of-core path
    writes row-major block by block: the two paths' sums differ only by the windows."""
    k = _allan_kernel
    x = 3.0 + rng.standard_normal((3 * k.PHASE_BLOCK + 123, 3))
    mean = k.exact_mean(k.subblock_sums(x), len(x))
    rows = k.phase_rows(x, mean, 7)
    row_major = np.empty_like(x)
    carry = np.zeros(3)
    for lo in range(0, len(x), 2 * k.PHASE_BLOCK):  # as if read in 2-block chunks
        piece = row_major[lo : lo + 2 * k.PHASE_BLOCK]
        k.local_phase(x[lo : lo + 2 * k.PHASE_BLOCK], mean, piece)
        carry = k.add_carries(piece, carry)
    np.testing.assert_array_equal(rows[:, 1 : len(x) + 1], row_major.T)
    assert np.all(rows[:, 0] == 0.0) and np.all(rows[:, len(x) + 1 :] == 0.0)
    mid = len(x) // 2  # the phase itself: theta_mid is the sum of the first mid samples
    np.testing.assert_allclose(rows[:, mid], [math.fsum(c) for c in (x[:mid] - mean).T],
                               rtol=1e-12)


def test_matches_allantools_oadev_on_a_million_samples(rng):
    n = 1_000_000
    x = 5.0 + 0.01 * rng.standard_normal(n) + 1e-5 * np.cumsum(rng.standard_normal(n))
    ours = gj.allan_variance(x, 200.0, "octave")
    taus, adev, _, _ = allantools.oadev(x, rate=200.0, data_type="freq", taus=np.asarray(ours.tau))
    np.testing.assert_allclose(taus, ours.tau)
    np.testing.assert_allclose(np.asarray(ours.adev), adev, rtol=1e-9)


@pytest.mark.slow
def test_float32_input_on_paper_length_log_matches_float64(rng):
    n = 24_000_000
    x64 = 0.25 + 1e-3 * rng.standard_normal(n) + 1e-6 * np.cumsum(rng.standard_normal(n))
    x32 = x64.astype(np.float32)
    r32 = gj.allan_variance(x32, 1000.0, "octave")
    r64 = gj.allan_variance(x32.astype(np.float64), 1000.0, "octave")
    assert r32.avar.dtype == np.float64
    np.testing.assert_allclose(np.asarray(r32.avar), np.asarray(r64.avar), rtol=1e-6)
    # and against the unrounded data: float32 storage of the input costs < 1e-6 too
    r_orig = gj.allan_variance(x64, 1000.0, "octave")
    np.testing.assert_allclose(np.asarray(r32.avar), np.asarray(r_orig.avar), rtol=1e-6)


def test_one_compilation_serves_every_tau(rng):
    x = rng.standard_normal(20_000)
    gj.allan_variance(x, 50.0, np.arange(1, 41) / 50.0)
    before = _allan_kernel._kernel_jit._cache_size()
    gj.allan_variance(x, 50.0, np.arange(101, 141) / 50.0)
    gj.allan_variance(x + 1.0, 50.0, np.arange(3, 43) * 2 / 50.0)
    # a log a little shorter, and a tau grid a little smaller, share the compilation too
    short = gj.allan_variance(x[:19_000], 50.0, np.arange(1, 35) / 50.0)
    assert _allan_kernel._kernel_jit._cache_size() == before
    np.testing.assert_allclose(short.avar, [brute_force_avar(x[:19_000], 50.0, m)
                                            for m in range(1, 35)], rtol=1e-11)


def test_allan_covariance(rng):
    common = rng.standard_normal(4000)
    x = np.stack([common + rng.standard_normal(4000), -common + 0.5 * rng.standard_normal(4000)],
                 axis=1)
    ac = gj.allan_covariance(x, 20.0, "octave")
    av = gj.allan_variance(x, 20.0, "octave")
    assert ac.acov.shape == (len(ac.tau), 2, 2)
    np.testing.assert_allclose(np.diagonal(ac.acov, axis1=1, axis2=2), av.avar, rtol=1e-13)
    np.testing.assert_allclose(ac.acov[:, 0, 1], ac.acov[:, 1, 0], rtol=1e-15)
    theta = np.concatenate([np.zeros((1, 2)), np.cumsum(x - x.mean(axis=0), axis=0)]) / 20.0
    for i, m in enumerate(np.asarray(ac.m)):
        d = theta[2 * m:] - 2 * theta[m:-m] + theta[: -2 * m]
        want = np.sum(d[:, 0] * d[:, 1]) / (2 * (m / 20.0) ** 2 * len(d))
        np.testing.assert_allclose(ac.acov[i, 0, 1], want, rtol=1e-10)


def test_out_of_core_equals_in_memory(tmp_path, rng):
    n = 1 << 21
    x = (0.7 + 0.02 * rng.standard_normal((n, 2)) + 1e-4 * np.cumsum(rng.standard_normal((n, 2)),
                                                                      axis=0)).astype(np.float32)
    path = tmp_path / "log.npy"
    np.save(path, x)
    chunk = 1 << 16  # the log is 32 chunks long
    for taus in ("log", "octave"):
        streamed = gj.allan_variance(str(path), 400.0, taus, chunk_size=chunk)
        in_memory = gj.allan_variance(x, 400.0, taus)
        np.testing.assert_array_equal(streamed.m, in_memory.m)
        np.testing.assert_allclose(streamed.avar, in_memory.avar, rtol=1e-12)
    mm = np.load(path, mmap_mode="r")
    full = gj.allan_variance(x, 400.0).avar
    np.testing.assert_allclose(gj.allan_variance(mm, 400.0, chunk_size=chunk).avar, full,
                               rtol=1e-12)
    # a column read on its own (an int: a single-channel result; a list keeps the axis)
    ref = gj.allan_variance(x[:, 1], 400.0)
    for source in (str(path), mm):
        seen = []
        one = gj.allan_variance(source, 400.0, chunk_size=chunk, columns=1, progress=seen.append)
        assert len(seen) > 32 and np.all(np.diff(seen) >= 0) and seen[-1] == 1.0
        assert one.avar.shape == ref.avar.shape
        np.testing.assert_allclose(one.avar, ref.avar, rtol=1e-12)
        both = gj.allan_variance(source, 400.0, chunk_size=chunk, columns=[-1, 0])
        np.testing.assert_allclose(both.avar, full[:, ::-1], rtol=1e-12)
    with pytest.raises(ValueError, match=r"log\.npy.*0-based indices of its 2 column"):
        gj.allan_variance(str(path), 400.0, columns=[0, 2])
    with pytest.raises(ValueError, match="index an in-memory array"):
        gj.allan_variance(x, 400.0, columns=0)


@pytest.mark.slow
def test_out_of_core_peak_memory_is_bounded_by_the_chunk(tmp_path):
    """A 20 M-sample (160 MB) log read in 1 MB chunks raises the process's peak resident memory
    by far less than the log: the in-memory path would need 160 MB for the phase alone."""
    path = tmp_path / "big.npy"
    small = tmp_path / "small.npy"
    script = textwrap.dedent(f"""
        import numpy as np, gyrojax as gj
        n = 20_000_000
        mm = np.lib.format.open_memmap({str(path)!r}, mode="w+", dtype=np.float64, shape=(n,))
        rng = np.random.default_rng(0)
        for lo in range(0, n, 1 << 20):
            mm[lo:lo + (1 << 20)] = rng.standard_normal(min(1 << 20, n - lo))
        mm.flush(); del mm
        np.save({str(small)!r}, rng.standard_normal(1 << 19))
        def hwm():
            for line in open("/proc/self/status"):
                if line.startswith("VmHWM"):
                    return int(line.split()[1]) * 1024
        gj.allan_variance({str(small)!r}, 100.0, chunk_size=1 << 17)  # compile outside
        base = hwm()
        gj.allan_variance({str(path)!r}, 100.0, chunk_size=1 << 17)
        print(hwm() - base)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    growth = int(out.stdout.split()[-1])
    assert growth < 64 * 2**20, f"peak memory grew by {growth / 2**20:.1f} MiB"


def test_edf_matches_sp1065_as_in_allantools():
    n, ms = 100_001, np.array([1, 2, 10, 100, 1000, 10000])
    for alpha in (2, 0, -1, -2):
        ours = edf_overlapping(np.full(ms.shape, alpha), n, ms)
        ref = [allantools.edf_simple(n, m, alpha) for m in ms]
        np.testing.assert_allclose(ours, np.clip(ref, 1, n - 2 * ms), rtol=1e-12)
    # a 2-sample log (3 phase points, one cluster pair): one degree of freedom, and no numpy
    # warning from the formulas np.select does not pick
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for alpha in (2, 0, -1, -2):
            assert edf_overlapping(np.array([alpha]), 3, np.array([1])) == 1.0


def test_noise_type_never_turns_whiter_at_long_taus():
    """A chance dip in the last few points of a random-walk curve (a slope of -2 there) must
    not read as white phase noise, whose EDF would be n/2 where one or two clusters remain."""
    from gyrojax._confidence import alpha_from_slope

    tau = np.geomspace(1.0, 1000.0, 16)
    avar = 1e-2 / tau + 1e-4 * tau
    avar[-4:] = avar[-5] * (tau[-5] / tau[-4:]) ** 2
    alpha = alpha_from_slope(tau, avar)
    assert np.all(np.diff(alpha) <= 0), alpha
    assert alpha[-1] == -2, alpha
    assert alpha[0] == 0


def test_chi2_ppf_matches_scipy():
    q = np.array([0.0005, 0.1585, 0.5, 0.8415, 0.9995])
    for df in (1.0, 2.7, 30.0, 1e3, 9999.0):  # exact branch
        np.testing.assert_allclose(chi2_ppf(q, np.full(5, df)), stats.chi2.ppf(q, df), rtol=1e-9)
    for df in (1.0001e4, 1e6, 1e8):  # Wilson-Hilferty branch: its stated 1e-6
        np.testing.assert_allclose(chi2_ppf(q, np.full(5, df)), stats.chi2.ppf(q, df), rtol=1e-6)


@pytest.mark.parametrize("params,noise", [(gj.NoiseParams(N=0.1), "arw"),
                                          (gj.NoiseParams(K=0.01), "rrw"),
                                          (gj.NoiseParams(N=0.1), "auto")])
def test_confidence_intervals_cover_at_their_level(params, noise):
    """Over 400 independent logs the 68.3% interval must contain the true AVAR in 68.3% of
    them; the binomial standard error of that fraction is sqrt(.683 .317 / 400) = 2.3%, and
    the check allows 4 of them."""
    runs, n, fs = 400, 4096, 10.0
    keys = jax.random.split(jax.random.key(11), runs)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, fs, n))(keys))
    taus = np.array([1, 4, 16, 64]) / fs
    truth = np.asarray(gj.avar_model(params, taus, fs=fs))
    inside = np.zeros(len(taus))
    for x in logs:
        r = gj.allan_variance(x, fs, taus, noise=noise)
        inside += (np.asarray(r.ci_low) <= truth) & (truth <= np.asarray(r.ci_high))
    coverage = inside / runs
    se = np.sqrt(0.683 * 0.317 / runs)
    assert np.all(np.abs(coverage - 0.683) < 4 * se), coverage


def test_auto_noise_identification(rng):
    fs, n = 100.0, 1 << 18
    white = gj.allan_variance(rng.standard_normal(n), fs, "octave")
    assert np.mean(np.asarray(white.alpha)[:12] == 0) == 1.0
    walk = gj.allan_variance(np.cumsum(rng.standard_normal(n)), fs, "octave")
    assert np.all(np.asarray(walk.alpha)[2:12] == -2)


def test_tau_grids():
    assert np.array_equal(gj.cluster_sizes("octave", 1000, 1.0), 2 ** np.arange(9))
    assert np.array_equal(gj.cluster_sizes("decade", 1000, 1.0), [1, 2, 4, 10, 20, 40, 100,
                                                                   200, 400])
    log = gj.cluster_sizes("log", 10**6, 1.0)
    assert log[0] == 1 and log[-1] == 500_000 and 50 <= len(log) <= 58
    assert np.array_equal(gj.cluster_sizes("all", 11, 1.0), np.arange(1, 6))
    # seconds rounded to whole clusters, sorted, duplicates removed
    assert np.array_equal(gj.cluster_sizes([0.5, 0.1, 0.52, 0.01], 1000, 100.0), [1, 10, 50, 52])


@pytest.mark.parametrize(
    "rate,fs,taus,exc,match",
    [
        (np.array([1.0, np.nan, 2.0, 3.0]), 1.0, "octave", ValueError, "NaN or inf at row 1"),
        (np.array([[1.0, 2.0], [np.inf, 1.0], [0.0, 0.0]]), 1.0, "octave", ValueError,
         "row 1, column 0"),
        (np.array([]), 1.0, "octave", ValueError, "empty"),
        (np.array([1.0]), 1.0, "octave", ValueError, "at least 2"),
        (np.ones(100), 0.0, "octave", ValueError, "`fs` must be a positive"),
        (np.ones(100), float("nan"), "octave", ValueError, "`fs` must be a positive"),
        (np.ones(100), 10.0, [0.05], ValueError, r"outside \[1/fs, T/\(2 fs\)\]"),
        (np.ones(100), 10.0, [6.0], ValueError, "outside"),
        (np.ones(100), 10.0, "weekly", ValueError, "`taus` must be"),
        (np.ones((10, 2, 2)), 10.0, "octave", ValueError, r"shape \(T,\) or \(T, C\)"),
        (np.array(["a", "b"]), 10.0, "octave", TypeError, "real numeric"),
        (np.ones(100), 10.0, ["a", "b"], TypeError, "`taus` must be a grid name"),
        (np.ones(100) * 1e200 + np.arange(100) * 1e198, 10.0, "octave", ValueError,
         "overflows float64"),
    ],
)
def test_bad_input_is_named(rate, fs, taus, exc, match):
    with pytest.raises(exc, match=match):
        gj.allan_variance(rate, fs, taus)


def test_bad_out_of_core_input(tmp_path):
    x = np.ones(100_000)
    x[76_543] = np.nan
    path = tmp_path / "gap.npy"
    np.save(path, x)
    where = r"gap.npy.*data row 76544 \(index 76543\), column index 0"
    with pytest.raises(ValueError, match=where):
        gj.allan_variance(str(path), 10.0, chunk_size=1 << 16)
    with pytest.raises(ValueError, match="no such file|cannot open"):
        gj.allan_variance(str(tmp_path / "missing.npy"), 10.0)


def test_bad_options_are_named(rng):
    x = rng.standard_normal((400, 2))
    av = gj.allan_variance(x, 100.0, "octave")
    with pytest.raises(IndexError, match="channel 5 of a 2-channel result"):
        av.channel(5)  # jax would clamp the index to the last channel
    np.testing.assert_array_equal(av.channel(-1).avar, av.avar[:, 1])
    with pytest.raises(ValueError, match="`noise` alphas"):
        gj.allan_variance(x, 100.0, noise=0.5)  # would truncate to 0
    with pytest.raises(ValueError, match="one alpha or one per tau"):
        gj.allan_variance(x, 100.0, "octave", noise=[0, 0, 0])  # 8 taus x 2 channels
    with pytest.raises(TypeError, match="`confidence` must be a number"):
        gj.allan_variance(x, 100.0, confidence="high")
    with pytest.raises(ValueError, match="`rates` has 1 sample"):
        gj.allan_covariance(np.zeros((1, 2)), 100.0)
    tau, adev = np.asarray(av.tau), np.asarray(av.adev)[:, 0]
    for n_samples, exc in ((-5, ValueError), (float("nan"), TypeError), (400.5, TypeError)):
        with pytest.raises(exc, match="`n_samples` must be the log's length"):
            gj.AllanVariance.from_adev(tau, adev, 100.0, n_samples)
    with pytest.raises(ValueError, match="`tau` is empty"):
        gj.AllanVariance.from_adev([], [], 100.0, 1000)


def test_plot_note_sits_under_the_data():
    """A panel's note (the fitted values, up to a dozen lines) is placed in room left under the
    curve: it used to cover the curve's minimum on the real sensors' plots."""
    t = np.arange(1, 200001) / 100.0
    x = 0.01 * np.random.default_rng(5).standard_normal(t.size) + 1e-6 * t  # a minimum, a rise
    av = gj.allan_variance(x, 100.0)
    note = "\n".join(f"line {k}: N = 0.123 deg/sqrt(h) [0.120, 0.126]" for k in range(12))
    fig = gj.plot_allan(av, gj.NoiseParams(N=0.01, R=1e-6), notes=[note])
    fig.canvas.draw()
    ax = fig.axes[0]
    box = ax.texts[0].get_window_extent()
    ch = av.channel(0)
    scale = gj.units.convert_rate(1.0, "deg/s", "deg/h")
    low = np.asarray(ch.adev_low) * scale
    points = ax.transData.transform(np.column_stack([np.asarray(av.tau), low]))
    assert box.y1 < points[:, 1].min()  # the lowest interval's foot is above the note
    assert box.y0 > ax.get_window_extent().y0  # and the note inside the panel


def _dropouts(n, rng, burst_at=(), single=12):
    """(T,) present mask: `single` scattered single dropouts (never adjacent) and bursts of 5
    at `burst_at`."""
    present = np.ones(n, bool)
    present[rng.choice(np.arange(5, n - 5, 3), single, replace=False)] = False
    for b in burst_at:
        present[b:b + 5] = False
    return present


def test_dropouts_skipped_match_the_brute_force_definition(rng):
    """--gaps skip: the AVAR over the windows without a missing sample equals eq. (4) summed
    term by term over those windows (rtol 1e-10: float64 sums of 10^3 terms), for every
    cluster size; the missing samples' values (NaN here) are never read; the EDF is that of a
    gap-free log with as many windows; a tau left without any window is left out."""
    n = 600
    x = 0.3 * rng.standard_normal(n) + np.cumsum(rng.standard_normal(n)) * 0.05 + 2.0
    present = _dropouts(n, rng, burst_at=(200,))
    r = gj.allan_variance(np.where(present, x, np.nan), 10.0, "all", present=present,
                          gaps="skip")
    want = [brute_force_avar_with_dropouts(x, present, 10.0, m) for m in range(1, n // 2 + 1)]
    used = np.array([w[1] for w in want])
    assert np.array_equal(np.asarray(r.m), np.flatnonzero(used > 0) + 1)
    np.testing.assert_allclose(np.asarray(r.avar), [w[0] for w in want if w[1]], rtol=1e-10)
    edf = edf_overlapping(np.asarray(r.alpha), used[used > 0] + 2 * np.asarray(r.m),
                          np.asarray(r.m))
    np.testing.assert_allclose(np.asarray(r.edf), edf)
    assert r.n_samples == n and r.n_missing == int((~present).sum())
    assert not np.asarray(r.filled).any()
    # two channels: each as it is alone
    two = gj.allan_variance(np.column_stack([x, 2 * x]), 10.0, "all", present=present,
                            gaps="skip")
    np.testing.assert_allclose(np.asarray(two.avar)[:, 1], 4 * np.asarray(r.avar), rtol=1e-12)


def test_dropouts_interpolated_and_auto(rng):
    """--gaps interpolate is the plain AVAR of the log with each dropout filled by the straight
    line between its neighbours; auto takes, per tau, the skipped estimate where at least half
    of a gap-free log's windows are free of dropouts and the interpolated one beyond. A log
    whose every sample is present gives the plain AVAR, bit for bit."""
    n = 4000
    x = rng.standard_normal(n) + 3.0
    present = _dropouts(n, rng)
    filled = interpolate_dropouts(x[:, None], present)[:, 0]
    at = np.flatnonzero(~present)
    np.testing.assert_allclose(filled[at], 0.5 * (x[at - 1] + x[at + 1]))
    interp = gj.allan_variance(x, 10.0, present=present, gaps="interpolate")
    plain = gj.allan_variance(filled, 10.0)
    np.testing.assert_allclose(np.asarray(interp.avar), np.asarray(plain.avar), rtol=1e-12)
    assert np.asarray(interp.filled).all()
    auto = gj.allan_variance(x, 10.0, present=present)
    skip = gj.allan_variance(x, 10.0, present=present, gaps="skip")
    m = np.asarray(auto.m)
    kept = clean_windows(present, m)
    use_fill = kept < 0.5 * (n + 1 - 2 * m)
    assert use_fill.any() and not use_fill.all()
    assert np.array_equal(np.asarray(auto.filled), use_fill)
    np.testing.assert_allclose(np.asarray(auto.avar)[use_fill],
                               np.asarray(plain.avar)[use_fill], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(auto.avar)[~use_fill],
                               np.asarray(skip.avar)[: (~use_fill).sum()], rtol=1e-12)
    whole = gj.allan_variance(x, 10.0, present=np.ones(n, bool))
    assert np.array_equal(np.asarray(whole.avar), np.asarray(gj.allan_variance(x, 10.0).avar))
    # and so allantools' overlapping ADEV where no sample is missing
    taus, adev, _, _ = allantools.oadev(x, rate=10.0, data_type="freq",
                                        taus=np.asarray(whole.tau))
    assert len(taus) >= len(whole.tau) - 1  # it leaves out the one-term tau
    np.testing.assert_allclose(np.asarray(whole.adev)[:len(adev)], adev, rtol=1e-9)


def test_dropouts_out_of_core_equal_in_memory(tmp_path, rng):
    """A log with dropouts read out of core gives the in-memory result (rtol 1e-12: the same
    phase, summed in other groups) for skip, interpolate and auto, with dropouts across chunk
    edges (a short one, to be filled from both chunks, and a long one), periodic dropouts,
    NaN at the missing samples, cluster sizes above the chunk (their own masked path), and
    `present` as an array or a memmap."""
    n, chunk = 1 << 18, 1 << 16
    x = 0.02 * rng.standard_normal((n, 2)) + 1e-4 * np.cumsum(rng.standard_normal((n, 2)),
                                                              axis=0) + 0.5
    present = _dropouts(n, rng, burst_at=(chunk - 2, 3 * chunk - 4), single=40)
    present[2 * chunk - 20 : 2 * chunk + 20] = False  # 40: skipped, never filled
    present[200_000:210_000:17] = False  # one sample in 17
    path = tmp_path / "log.npy"
    np.save(path, np.where(present[:, None], x, np.nan))
    np.save(tmp_path / "present.npy", present)
    mask = np.load(tmp_path / "present.npy", mmap_mode="r")
    for gaps in ("skip", "interpolate", "auto"):
        want = gj.allan_variance(x, 100.0, present=present, gaps=gaps)
        for given in (present, mask):
            seen = []
            got = gj.allan_variance(str(path), 100.0, chunk_size=chunk, present=given,
                                    gaps=gaps, progress=seen.append)
            np.testing.assert_array_equal(got.m, want.m)
            np.testing.assert_array_equal(got.filled, want.filled)
            np.testing.assert_array_equal(got.edf, want.edf)
            np.testing.assert_allclose(got.avar, want.avar, rtol=1e-12)
            assert got.n_missing == want.n_missing == int((~present).sum())
            assert np.all(np.diff(seen) >= 0) and seen[-1] == 1.0
    assert np.asarray(want.filled).any() and not np.asarray(want.filled).all()
    assert np.max(np.asarray(want.m)) > chunk // 2  # the large-cluster path was taken
    one = gj.allan_variance(str(path), 100.0, chunk_size=chunk, present=present, columns=1)
    np.testing.assert_allclose(one.avar, gj.allan_variance(x[:, 1], 100.0,
                                                           present=present).avar, rtol=1e-12)
    with pytest.raises(ValueError, match=r"`present` must be a \(T,\) bool mask of the rate's "
                                         r"262144 samples, got float64 \(262144,\)"):
        gj.allan_variance(str(path), 100.0, present=present.astype(float))
    nan_row = x.copy()
    nan_row[5000, 1] = np.nan  # a present sample
    np.save(path, nan_row)
    with pytest.raises(ValueError, match=r"NaN or inf at data row 5001 \(index 5000\), column "
                                         r"index 1"):
        gj.allan_variance(str(path), 100.0, chunk_size=chunk, present=present, gaps="auto")


def test_free_runs_of_present_samples_match_their_definition(rng):
    """`Dropouts.free(lo, L)`, the mask of windows without a missing sample, against its
    definition sample by sample (the next missing index minus k) at any offset, including
    a grid longer than int32 counts (there in int64, 3e9 - k past the last dropout)."""
    from gyrojax._dropouts import Dropouts

    n = 5000
    present = rng.random(n) > 0.05
    present[[0, -1]] = True
    drops = Dropouts.from_present(present)
    missing = np.flatnonzero(~present)
    for lo, length in ((0, n + 300), (1234, 777), (n - 10, 50), (17, 1)):
        k = np.arange(lo, lo + length)
        want = [0 if j >= n else (missing[missing >= j].min() if (missing >= j).any() else n)
                - j for j in k]
        np.testing.assert_array_equal(drops.free(lo, length), want)
    big = Dropouts(3_000_000_000, np.array([10, 2_900_000_000]))
    got = big.free(1 << 20, 4)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, 2_900_000_000 - (1 << 20) - np.arange(4))
    np.testing.assert_array_equal(big.free(2_999_999_998, 4), [2, 1, 0, 0])


def test_rows_placed_on_their_grid(tmp_path, rng):
    """`grid=` (each row's sample index, -1 for a repeated message) places the rows, in
    memory and out of core, as `present=` on the placed log does; a NaN is named by its row
    in the file, not its place on the grid."""
    n, chunk = 300_000, 1 << 16
    present = _dropouts(n, rng, burst_at=(chunk - 3, 150_000), single=30)
    placed = np.where(present[:, None], rng.standard_normal((n, 2)), np.nan)
    grid = np.flatnonzero(present)
    repeat = np.sort(rng.choice(np.arange(10, grid.size - 10), 20, replace=False))
    rows = np.insert(placed[grid], repeat + 1, 7.0, axis=0)  # a repeated message after each
    grid = np.insert(grid, repeat + 1, -1)
    path = tmp_path / "rows.npy"
    np.save(path, rows)
    want = gj.allan_variance(placed, 200.0, present=present)
    for got in (gj.allan_variance(rows, 200.0, grid=grid),
                gj.allan_variance(str(path), 200.0, grid=grid, chunk_size=chunk)):
        np.testing.assert_array_equal(got.filled, want.filled)
        np.testing.assert_allclose(got.avar, want.avar, rtol=1e-12)
        assert got.n_missing == want.n_missing and got.n_samples == n
    rows[200_000, 0] = np.inf
    np.save(path, rows)
    for source, match in ((rows, r"row 200000, column 0"),
                          (str(path), r"data row 200001 \(index 200000\), column index 0")):
        with pytest.raises(ValueError, match=match):
            gj.allan_variance(source, 200.0, grid=grid, chunk_size=None if source is rows
                              else chunk)
    rows[200_000, 0] = 1.0
    rows[repeat[3] + 4, 1] = np.nan  # a repeated message, left out, is still checked
    np.save(path, rows)
    nan_row = int(repeat[3] + 4)
    for source, match in ((rows, rf"row {nan_row}, column 1"),
                          (str(path), rf"data row {nan_row + 1} \(index {nan_row}\), column "
                                      r"index 1")):
        with pytest.raises(ValueError, match=match):
            gj.allan_variance(source, 200.0, grid=grid, chunk_size=None if source is rows
                              else chunk, columns=None if source is rows else [1])
    rows[nan_row, 1] = 7.0
    np.save(path, rows)
    swapped = grid.astype(np.uint64)
    swapped[[100, 101]] = swapped[[101, 100]]
    for bad, match in ((grid[:-1], r"`grid` must be the \(T,\) integer grid index"),
                       (grid.astype(float), r"`grid` must be the \(T,\) integer grid index"),
                       (grid[::-1], r"`grid` must .*increasing"),
                       (swapped, r"`grid` must .*increasing")):
        for source in (rows, str(path)):
            with pytest.raises(ValueError, match=match):
                gj.allan_variance(source, 200.0, grid=bad)
    with pytest.raises(ValueError, match="not both"):
        gj.allan_variance(rows, 200.0, grid=grid, present=present)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"present": np.ones(10, bool)}, r"`present` must be a \(T,\) bool mask of the rate's 100"),
    ({"present": np.r_[False, np.ones(99, bool)]}, r"True at the first and last sample"),
    ({"present": np.r_[np.tile([True, False], 49), False, True], "gaps": "skip"},
     r"every window of every tau holds a missing sample"),
    ({"present": np.r_[True, np.zeros(98, bool), True]},
     r"every window of every tau .* in dropouts too long to interpolate"),
    ({"gaps": "fill"}, r"`gaps` must be one of"),
    ({"present": np.ones(100, bool), "gaps": "fill"}, r"`gaps` must be one of"),
])
def test_bad_dropout_masks_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gj.allan_variance(np.ones(100), 10.0, **kwargs)


def test_interpolated_dropouts_bias_white_noise_by_about_1_5_p():
    """The bias `interpolate` states: a filled sample is the mean of its neighbours, so at
    m = 1 each of the 2 differences it enters loses 3/4 of its variance (AVAR x (1 - 1.5 p)),
    and inside a long cluster the two neighbours carry its weight (variance 4.5 for 3: AVAR
    x (1 + 1.5 p)). White noise, 2% isolated dropouts, against the same log with every
    sample: (ratio - 1) / p at m = 1 is -1.5 (its spread over seeds is 0.01: tolerance 0.1),
    and at m = 8 and 64 between 0.5 and 2.5 (the spread there is 0.2, from the windows'
    sampling: 5 of it)."""
    n, p = 200_000, 0.02
    rng = np.random.default_rng(11)
    x = rng.standard_normal(n)
    present = np.ones(n, bool)
    present[rng.choice(np.arange(2, n - 2, 3), int(p * n), replace=False)] = False
    taus = np.array([1, 8, 64]) / 100.0
    full = np.asarray(gj.allan_variance(x, 100.0, taus).avar)
    interp = np.asarray(gj.allan_variance(x, 100.0, taus, present=present,
                                          gaps="interpolate").avar)
    bias = (interp / full - 1) / p
    assert bias[0] == pytest.approx(-1.5, abs=0.1)
    assert np.all((bias[1:] > 0.5) & (bias[1:] < 2.5)), bias


def test_long_dropouts_are_skipped_while_short_ones_are_interpolated(rng):
    """A log with short dropouts and one of 40 samples (beyond MAX_INTERPOLATED): interpolate
    fills the short ones and skips the windows that hold the long one, which equals the
    skip estimate of the log with its short dropouts filled."""
    n = 3000
    x = rng.standard_normal(n)
    present = _dropouts(n, rng)
    present[1000:1040] = False
    r = gj.allan_variance(x, 10.0, present=present, gaps="interpolate")
    after_fill = np.ones(n, bool)
    after_fill[1000:1040] = False  # only the long dropout stays missing
    filled = interpolate_dropouts(x[:, None], present, ~present & after_fill)[:, 0]
    want = gj.allan_variance(np.where(after_fill, filled, 0.0), 10.0, present=after_fill,
                             gaps="skip")
    np.testing.assert_allclose(np.asarray(r.avar), np.asarray(want.avar), rtol=1e-12)
    assert np.asarray(r.filled).all() and r.n_missing == int((~present).sum())
