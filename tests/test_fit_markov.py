"""The fit of a Gauss-Markov term on simulated logs: white noise + Gauss-Markov + random walk,
correlation times from 1 s to 100 s, the term kept by the default selection and its G and Tc
inside their intervals.

The random walk (K = 1e-5) crosses the bump at about 25 Tc, 2500 s for Tc = 100 s: that log
is 11.7 h, so that its taus reach half a decade beyond (in 2.9 h, two logs of six kept a plateau
B for the bump: as good a description of what the log showed). Six logs per correlation time;
with 95% intervals, 4 or more of 6 covering has probability
0.998 (binomial), so a failure says the intervals are too narrow, not chance. The benchmark
(`benchmarks/bench_fit_markov.py`) measures coverage and bias on many more logs.
"""

import jax
import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting._report import fit_note

FS = 100.0
LOGS = 6


@pytest.mark.slow
@pytest.mark.parametrize("tc, n_samples", [(1.0, 1 << 18), (10.0, 1 << 19), (100.0, 1 << 22)])
def test_gauss_markov_is_kept_and_covered(tc, n_samples):
    n = 0.005
    truth = gj.NoiseParams(N=n, G=2 * n / np.sqrt(tc), Tc=tc, K=1e-5)  # the bump 3x the white
    logs = np.stack([np.asarray(gj.simulate(jax.random.key(100 + i), truth, FS, n_samples))
                     for i in range(LOGS)], 1)
    fits = fitting.fit_allan(gj.allan_variance(logs, FS))
    covered = {"G": 0, "Tc": 0, "N": 0, "averaged G": 0, "averaged Tc": 0}
    for fit in fits:
        assert "G" in fit.terms and "N" in fit.terms, fit.terms
        assert fit.tc_resolved
        for t in ("G", "Tc", "N"):
            v = float(getattr(truth, t))
            covered[t] += float(getattr(fit.ci_low, t)) <= v <= float(getattr(fit.ci_high, t))
            if t != "N":  # Tc averaged over the candidates with G, not taken from the pick
                covered["averaged " + t] += (float(getattr(fit.averaged_low, t)) <= v
                                             <= float(getattr(fit.averaged_high, t)))
        assert fit.to_json("deg/s")["Tc"]["unit"] == "s"
    assert all(v >= 4 for v in covered.values()), covered


def test_a_gauss_markov_beyond_the_taus_is_said_so():
    """Tc far beyond the log: the term is a random walk to the data, G and Tc only told as
    their ratio; where the fit is told to keep G, its Tc is flagged as unresolved."""
    truth = gj.NoiseParams(N=0.005, G=0.01, Tc=1e6)
    x = np.asarray(gj.simulate(jax.random.key(5), truth, FS, 1 << 18))
    fit = fitting.fit_allan(gj.allan_variance(x, FS), terms=("N", "G"), select=False)
    assert not fit.tc_resolved
    # one candidate: the averaged Tc is the fit's own
    assert float(fit.averaged.Tc) == pytest.approx(float(fit.params.Tc), rel=1e-12)
    assert "outside the taus" in fit_note(fit, "deg/s")


def test_a_markov_pick_without_the_random_walk_spans_the_fit_with_it(monkeypatch):
    """At Tc = 10 s the random walk (crossing the bump at 250 s of a 5243 s log) is weak, and
    the selection keeps N + G: its G and Tc intervals are those `_rate_walk_widened` returned,
    the selected ones stretched to the N + K + G candidate's (in this log, Tc's lower end
    from 9.04 s to 8.92 s)."""
    from fitting._allan_fit import fit as F
    from fitting._allan_fit.model import THETA

    seen = []
    original = F._rate_walk_widened

    def spy(lo, hi, *args):
        out = original(lo, hi, *args)
        seen.append((np.array(lo), np.array(hi), out))
        return out

    monkeypatch.setattr(F, "_rate_walk_widened", spy)
    tc = 10.0
    truth = gj.NoiseParams(N=0.005, G=0.01 / np.sqrt(tc), Tc=tc, K=1e-5)
    x = np.asarray(gj.simulate(jax.random.key(101), truth, FS, 1 << 19))
    fit = fitting.fit_allan(gj.allan_variance(x, FS))
    assert "G" in fit.terms and "K" not in fit.terms, fit.terms
    (lo, hi, (lo_w, hi_w)), = seen
    for t in ("G", "Tc"):
        i = THETA.index(t)
        np.testing.assert_allclose(float(getattr(fit.ci_low, t)), np.exp(lo_w[i]), rtol=1e-12)
        np.testing.assert_allclose(float(getattr(fit.ci_high, t)), np.exp(hi_w[i]), rtol=1e-12)
        assert lo_w[i] <= lo[i] and hi_w[i] >= hi[i]
    i_tc = THETA.index("Tc")
    assert lo_w[i_tc] < lo[i_tc] - 0.005  # 9.04 -> 8.92 s: by 0.014 in ln
