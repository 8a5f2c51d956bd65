"""Cross-correlations of gyro noise from the Allan covariance of an array log.

For gyros i, j with correlated white rate noise (covariance N_i N_j rho^w_ij) and correlated
random-walk drivers (K_i K_j rho^k_ij), the Allan covariance is the same combination of the
model's tau-shapes as the Allan variance: AC_ij(tau) = c^w_ij / tau + c^k_ij (tau/3 +
dt^2/(6 tau)) + ..., so each pair's coefficients follow from a weighted linear least-squares fit
on the tau-shapes of the terms the per-gyro fits kept. The weight of each tau is
edf / (AV_ii AV_jj + AC_ij^2), the inverse variance of a cross-AVAR estimate (taus treated as
independent). The correlations are then projected onto the nearest valid (positive
semi-definite, unit-diagonal) correlation matrix, so the filter's Q and R built from them are
valid covariances.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax import AllanCovariance
from gyrojax._confidence import edf_overlapping

from ._allan_fit import AllanFit


class CovarianceFit(eqx.Module):
    """Noise correlations between the gyros of an array.

    **Fields:** `N` [u/sqrt(Hz)] and `K` [u/sqrt(s)] per gyro (from the per-gyro fits),
    `white_correlation` and `rrw_correlation` (n, n), valid correlation matrices (identity where
    a term was not resolved), and `white_cov` = N_i N_j rho^w_ij [u^2/Hz], `rrw_cov` =
    K_i K_j rho^k_ij [u^2/s].
    """

    N: Float[Array, " gyro"]
    K: Float[Array, " gyro"]
    white_correlation: Float[Array, "gyro gyro"]
    rrw_correlation: Float[Array, "gyro gyro"]

    @property
    def white_cov(self):
        return self.white_correlation * jnp.outer(self.N, self.N)

    @property
    def rrw_cov(self):
        return self.rrw_correlation * jnp.outer(self.K, self.K)


def nearest_correlation(c: np.ndarray) -> np.ndarray:
    """Eigenvalues clipped at 0 and the diagonal rescaled to 1 (iterated to a fixed point)."""
    c = 0.5 * (c + c.T)
    for _ in range(100):
        ev, vec = np.linalg.eigh(c)
        if ev.min() >= -1e-12:
            break
        c = (vec * np.clip(ev, 0.0, None)) @ vec.T
        d = np.sqrt(np.clip(np.diagonal(c), 1e-300, None))
        c = c / np.outer(d, d)
    np.fill_diagonal(c, 1.0)
    return c


def _shapes(tau, dt):
    return {
        "Q": 3.0 / tau**2,
        "N": 1.0 / tau,
        "B": np.full_like(tau, 2.0 * math.log(2.0) / math.pi),
        "K": tau / 3.0 + dt**2 / (6.0 * tau),
        "R": tau**2 / 2.0,
    }


def fit_allan_covariance(acov: AllanCovariance, fits: list[AllanFit]) -> CovarianceFit:
    """Correlations of the white-noise and random-walk terms between gyros.

    **Arguments:**

    - `acov`: the Allan covariance of the array log (`gyrojax.allan_covariance`).
    - `fits`: each gyro's `AllanFit` (from `fit_allan` on the same log); their N and K set the
      diagonal, and their kept terms the tau-shapes of the cross fits.

    **Returns:** a `CovarianceFit`.
    """
    if not isinstance(acov, AllanCovariance):
        raise TypeError(f"`acov` must be an AllanCovariance (`gyrojax.allan_covariance`), got "
                        f"{type(acov).__name__}")
    if not isinstance(fits, (list, tuple)):
        raise TypeError(f"`fits` must be a list of AllanFits, one per gyro, got "
                        f"{type(fits).__name__}")
    ac = np.asarray(acov.acov)
    n = ac.shape[1]
    if len(fits) != n:
        raise ValueError(f"`fits` has {len(fits)} entries for {n} gyros")
    if any(not isinstance(f, AllanFit) for f in fits):
        raise ValueError("every gyro needs a successful `AllanFit`")
    if not np.all(np.isfinite(ac)):
        i = np.argwhere(~np.isfinite(ac))[0]
        raise ValueError(f"`acov` is not finite at tau index {i[0]}, gyros {i[1]} and {i[2]}")
    for i, f in enumerate(fits):
        if not math.isclose(f.fs, acov.fs, rel_tol=1e-9):
            raise ValueError(f"`fits[{i}]` was fitted at {f.fs:g} Hz, `acov` computed at "
                             f"{acov.fs:g} Hz: fit the same log at the same rate")
    tau = np.asarray(acov.tau)
    dt = 1.0 / acov.fs
    terms = [t for t in ("Q", "N", "B", "K", "R") if any(t in f.terms for f in fits)]
    shapes = _shapes(tau, dt)
    basis = np.stack([shapes[t] for t in terms], axis=1)
    av = np.diagonal(ac, axis1=1, axis2=2)
    edf = edf_overlapping(np.zeros(len(tau), dtype=np.int64), acov.n_samples + 1,
                          np.asarray(acov.m))
    coef = np.zeros((len(terms), n, n))
    for i in range(n):
        for j in range(i, n):
            w = np.sqrt(edf / (av[:, i] * av[:, j] + ac[:, i, j] ** 2))
            sol, *_ = np.linalg.lstsq(basis * w[:, None], ac[:, i, j] * w, rcond=None)
            coef[:, i, j] = coef[:, j, i] = sol
    n_g = np.array([float(f.params.N) for f in fits])
    k_g = np.array([float(f.params.K) for f in fits])

    def corr(term, scale):
        if term not in terms or np.any(scale <= 0):
            return np.eye(n)
        c = coef[terms.index(term)] / np.outer(scale, scale)
        np.fill_diagonal(c, 1.0)
        return nearest_correlation(np.clip(c, -1.0, 1.0))

    return CovarianceFit(N=jnp.asarray(n_g), K=jnp.asarray(k_g),
                         white_correlation=jnp.asarray(corr("N", n_g)),
                         rrw_correlation=jnp.asarray(corr("K", k_g)))

