"""The gyro-array state-space model (the paper's eqs. 13-17 for N gyros measuring one axis).

State X = [b_1 .. b_N, omega]; measurement z_i = omega + b_i + v_i, so H = [I_N | 1_N].
Each bias b_i is a random walk driven by its rate random walk K_i; v_i is white with the angle
random walk N_i; omega is a random walk with driving PSD q_omega (or, as an option, a
first-order Gauss-Markov rate with correlation time tau_omega and the same driving PSD).
Continuous Q = blkdiag(Q_b, q_omega), Q_b = D_K C_b D_K, R = D_N C_v D_N; at dt = 1/fs the
discrete model is exact: Van Loan's matrix exponential, which for the random walks is just
Q dt, and R_d = R / dt (the variance of a white-noise sample of PSD N^2 at rate fs).

Gauss-Markov bias states. A gyro whose noise has a first-order Gauss-Markov term (G_i, Tc_i:
stationary standard deviation and correlation time, `NoiseParams.G`, `.Tc`) carries it as a
state g_i of its own: dg = -g / Tc dt + sqrt(2 G^2 / Tc) dW, and z_i = omega + b_i + g_i + v_i.
The state becomes X = [b_1 .. b_N, g_(each gyro with one), omega] (the rate stays last) and
H = [I_N | S | 1_N], S selecting each g's gyro. Exactly discretised, g_(k+1) = e^(-dt/Tc) g_k
with the stationary variance G^2 (1 - e^(-2 dt / Tc)) per step. Bias instability (flicker) has
no finite-state form; one or two Gauss-Markov terms fitted in its place
(`fitting.fit_allan(..., terms=("N", "K", "G"))`) carry most of it.

Units: rates in the log's unit u, time in s. N_i [u/sqrt(Hz)] = [u sqrt(s)], K_i [u/s/sqrt(Hz)],
q_omega [u^2/s^3] (the rate's random-walk PSD: Var(omega(t + dt) - omega(t)) = q_omega dt),
G_i [u], Tc_i [s].
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._args import check_fs, real, real_array, whole
from ._noise import NoiseParams

OMEGA_MODELS = ("random_walk", "gauss_markov")


def van_loan(a, g_qc_g, dt):
    """Exact discretisation of dx = A x dt + dW, Cov dW = G Qc G^T dt: returns (Phi, Q_d)."""
    n = a.shape[0]
    m = jnp.block([[-a, g_qc_g], [jnp.zeros((n, n)), a.T]]) * dt
    e = jax.scipy.linalg.expm(m)
    phi = e[n:, n:].T
    q = phi @ e[:n, n:]
    return phi, 0.5 * (q + q.T)


def _float_array(value, name: str) -> np.ndarray:
    return np.asarray(real_array(value, name))


def _check_correlation(c, n, name):
    c = _float_array(c, name)
    if c.shape != (n, n):
        raise ValueError(f"`{name}` must be {n} x {n} (one row per gyro), got shape {c.shape}")
    if not np.allclose(c, c.T, atol=1e-12):
        raise ValueError(f"`{name}` must be symmetric")
    if not np.allclose(np.diagonal(c), 1.0, atol=1e-12):
        raise ValueError(f"`{name}` must have a unit diagonal (it is a correlation matrix)")
    lo = float(np.linalg.eigvalsh(c).min())
    if lo <= 1e-12:
        raise ValueError(f"`{name}` must be positive definite; its smallest eigenvalue is "
                         f"{lo:.3g}")
    return c


class GyroArrayModel(eqx.Module):
    """N gyros measuring one rate: noise parameters, discretisation and prior.

    **Fields** (use `from_noise` to build one):

    - `N`: each gyro's angle random walk [u/sqrt(Hz)]; `K`: its rate random walk
      [u/s/sqrt(Hz)].
    - `q_omega`: driving PSD of the rate omega [u^2/s^3].
    - `corr_white`, `corr_rrw`: correlation between gyros of the white noise and of the bias
      random walks (identity: independent gyros).
    - `x0` [u], `P0` [u^2]: the state's prior mean and covariance at the first sample.
    - `G` [u], `Tc` [s]: each gyro's Gauss-Markov bias term (G 0 where it has none);
      `markov`: the gyros that carry one as a state, in state order.
    - `fs` [Hz], `omega_model` ("random_walk" or "gauss_markov"), `tau_omega` [s] (Gauss-Markov
      correlation time).
    """

    N: Float[Array, " n"]
    K: Float[Array, " n"]
    q_omega: Float[Array, ""]
    corr_white: Float[Array, "n n"]
    corr_rrw: Float[Array, "n n"]
    x0: Float[Array, " n1"]
    P0: Float[Array, "n1 n1"]
    tau_omega: Float[Array, ""]
    fs: float = eqx.field(static=True)
    G: Float[Array, " n"] | None = None
    Tc: Float[Array, " n"] | None = None
    omega_model: str = eqx.field(static=True, default="random_walk")
    markov: tuple = eqx.field(static=True, default=())

    @property
    def n_gyros(self) -> int:
        return int(self.N.shape[-1])

    @property
    def n_states(self) -> int:
        """The state's dimension: N biases, one Gauss-Markov state per gyro in `markov`, the
        rate."""
        return self.n_gyros + len(self.markov) + 1

    @classmethod
    def from_noise(cls, params, fs: float, q_omega: float, *, corr_white=None, corr_rrw=None,
                   omega_model: str = "random_walk", tau_omega: float = np.inf,
                   bias_sd: float = 10.0, omega_sd: float = 1e-3, x0=None, P0=None,
                   markov_states: bool = True):
        """The array model from fitted noise, in one call.

        **Arguments:**

        - `params`: a `NoiseParams` with one entry per gyro (`N`, `K` of shape (N,)), an
          `AllanFit` fitted on an array log, or a list of per-gyro `AllanFit`s. N and K enter
          the filter, and a Gauss-Markov term (G, Tc) as a state of its own (bias instability
          has no finite-state form; it is left out, as in the paper). A K the fit dropped is
          taken at its upper bound (`AllanFit.upper`), the conservative choice.
        - `fs` [Hz]; `q_omega` [u^2/s^3]: how fast the true rate may wander (the filter's
          bandwidth knob; it has no Allan counterpart).
        - `corr_white`, `corr_rrw`: N x N correlation matrices (validated positive definite).
        - `omega_model`: "random_walk" (default) or "gauss_markov" with `tau_omega` [s].
        - `bias_sd` [u], `omega_sd` [u]: the default prior P0 = diag(bias_sd^2 .., G_j^2 ..,
          omega_sd^2) with x0 = 0: biases unknown, each Gauss-Markov state at its stationary
          variance, the log starting at rest (the usual bias-initialisation period). `x0`,
          `P0` override it (one entry per state, `n_states`).
        - `markov_states`: carry the Gauss-Markov terms as states (default); False leaves
          them out, as the filter without them.
        """
        arw, rrw, gm, tc = _noise_arrays(params)
        if arw.ndim != 1 or arw.shape != rrw.shape:
            raise ValueError(f"`params` must hold one N and one K per gyro (1-D, equal "
                             f"lengths), got N {arw.shape} and K {rrw.shape}")
        n = arw.shape[0]
        q_omega = real(q_omega, "q_omega", "a positive PSD [u^2/s^3]", lambda v: v > 0)
        fs = check_fs(fs)
        if n < 1:
            raise ValueError("`params` holds no gyro: the array needs at least one")
        if not np.all(np.isfinite(arw)) or np.any(arw <= 0):
            raise ValueError(f"every gyro needs an angle random walk N > 0, got {arw}")
        if not np.all(np.isfinite(rrw)) or np.any(rrw <= 0):
            raise ValueError(f"every gyro needs a rate random walk K > 0 (its bias must be "
                             f"allowed to drift), got {rrw}")
        if omega_model not in OMEGA_MODELS:
            raise ValueError(f"`omega_model` must be one of {OMEGA_MODELS}, got {omega_model!r}")
        if omega_model == "gauss_markov" and not (np.isfinite(tau_omega) and tau_omega > 0):
            raise ValueError("a Gauss-Markov rate needs a finite `tau_omega` > 0 [s]")
        cw = np.eye(n) if corr_white is None else _check_correlation(corr_white, n, "corr_white")
        cb = np.eye(n) if corr_rrw is None else _check_correlation(corr_rrw, n, "corr_rrw")
        if gm.shape != (n,) or tc.shape != (n,):
            raise ValueError(f"`params` must hold one G and one Tc per gyro ({n}), got G "
                             f"{gm.shape} and Tc {tc.shape}")
        bad = (gm < 0) | ~np.isfinite(gm) | ((gm > 0) & ~(np.isfinite(tc) & (tc > 0)))
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"gyro {i}'s Gauss-Markov term needs G >= 0 [u] and, where G > 0, "
                             f"a finite Tc > 0 [s]; got G {gm[i]:g}, Tc {tc[i]:g}")
        markov = tuple(int(i) for i in np.flatnonzero(gm > 0)) if markov_states else ()
        dim = n + len(markov) + 1
        x0 = np.zeros(dim) if x0 is None else _float_array(x0, "x0")
        if P0 is None:
            bias_sd, omega_sd = (real(v, name, "a positive prior standard deviation [u]",
                                      lambda v: v > 0)
                                 for name, v in (("bias_sd", bias_sd), ("omega_sd", omega_sd)))
            P0 = np.diag(np.r_[np.full(n, bias_sd ** 2), gm[list(markov)] ** 2, omega_sd ** 2])
        P0 = _float_array(P0, "P0")
        if x0.shape != (dim,) or P0.shape != (dim, dim):
            states = f"b_1 .. b_{n}, " + "".join(f"g_{i + 1}, " for i in markov) + "omega"
            raise ValueError(f"`x0` must have shape ({dim},) and `P0` ({dim}, {dim}): the "
                             f"state is [{states}]")
        if not np.allclose(P0, P0.T, rtol=1e-12, atol=0.0):
            raise ValueError("`P0` must be symmetric")
        if np.linalg.eigvalsh(0.5 * (P0 + P0.T)).min() <= 0:
            raise ValueError("`P0` must be positive definite")
        return cls(N=jnp.asarray(arw), K=jnp.asarray(rrw),
                   q_omega=jnp.asarray(float(q_omega)), corr_white=jnp.asarray(cw),
                   corr_rrw=jnp.asarray(cb), x0=jnp.asarray(x0), P0=jnp.asarray(P0),
                   tau_omega=jnp.asarray(float(tau_omega)), G=jnp.asarray(gm),
                   Tc=jnp.asarray(np.where(gm > 0, tc, np.inf)), fs=float(fs),
                   omega_model=omega_model, markov=markov)

    def continuous(self):
        """Continuous-time (A, Q_c, H, R_c): dX = A X dt + dW, Cov dW = Q_c dt."""
        n, d = self.n_gyros, self.n_states
        qb = self.K[:, None] * self.corr_rrw * self.K[None, :]
        qc = jnp.zeros((d, d)).at[:n, :n].set(qb).at[-1, -1].set(self.q_omega)
        a = jnp.zeros((d, d))
        if self.omega_model == "gauss_markov":
            a = a.at[-1, -1].set(-1.0 / self.tau_omega)
        select = np.zeros((n, len(self.markov)))
        if self.markov:
            idx = np.array(self.markov)
            g, tc = self.G[idx], self.Tc[idx]
            on = np.arange(n, n + idx.size)
            a = a.at[on, on].set(-1.0 / tc)
            qc = qc.at[on, on].set(2.0 * g ** 2 / tc)
            select[idx, np.arange(idx.size)] = 1.0
        h = jnp.concatenate([jnp.eye(n), jnp.asarray(select), jnp.ones((n, 1))], axis=1)
        r = self.N[:, None] * self.corr_white * self.N[None, :]
        return a, qc, h, r

    def discrete(self):
        """Discrete (F, Q, H, R) at dt = 1/fs: exact (Van Loan); R = R_c fs."""
        return _discrete(self)

    def simulate(self, seed, n_samples: int, omega=None) -> tuple[np.ndarray, np.ndarray]:
        """A log drawn from this model: the state starts from the prior (x0, P0) and follows
        x_{k+1} = F x_k + w_k, w ~ N(0, Q), and each sample is z_k = H x_k + v_k,
        v ~ N(0, R) (`discrete`): exactly what the filter assumes. `omega` ((T,) [u]), where
        given, replaces the modelled rate (a rate-table profile). `seed`: an int or a
        `np.random.Generator`. Returns (z (T, N) [u], the states (T, `n_states`): the
        biases, the Gauss-Markov states, then the rate)."""
        rng = np.random.default_rng(seed)
        n_samples = whole(n_samples, "n_samples", 1, "a positive number of samples")
        f, q, h, r = (np.asarray(a) for a in self.discrete())
        n, d = self.n_gyros, self.n_states
        fd = np.diagonal(f)
        lq, lr = _factor(q), _factor(r)
        x = np.empty((n_samples, d))
        x[0] = np.asarray(self.x0) + _factor(np.asarray(self.P0)) @ rng.standard_normal(d)
        steps = rng.standard_normal((n_samples - 1, d)) @ lq.T
        walk = fd == 1.0  # F is diagonal: each entry a random walk, or an AR(1) (Gauss-Markov)
        x[1:, walk] = x[0, walk] + np.cumsum(steps[:, walk], axis=0)
        if not walk.all():
            x[:, ~walk] = np.asarray(_ar1(jnp.asarray(fd[~walk]), jnp.asarray(x[0, ~walk]),
                                          jnp.asarray(steps[:, ~walk])))
        if omega is not None:
            omega = np.asarray(omega, dtype=np.float64)
            if omega.shape != (n_samples,):
                raise ValueError(f"`omega` must have shape ({n_samples},), got {omega.shape}")
            x[:, -1] = omega
        z = x @ np.asarray(h).T + rng.standard_normal((n_samples, n)) @ lr.T
        return z, x


@jax.jit
def _ar1(a, x0, steps):
    """x_0 = x0, x_k = a x_(k-1) + steps_(k-1), per column: (T, C) with T = len(steps) + 1."""
    def step(x, e):
        x = a * x + e
        return x, x

    return jnp.concatenate([x0[None], jax.lax.scan(step, x0, steps)[1]])


def _factor(a: np.ndarray) -> np.ndarray:
    """L with L L^T = a for a positive semi-definite a (an eigen-factor where Cholesky fails
    on a singular one)."""
    try:
        return np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(0.5 * (a + a.T))
        return v * np.sqrt(np.clip(w, 0.0, None))


# compiled: op by op, the few small matrices took 5.6 ms a call, more than the fixed-gain
# filter's whole 10^5-step run
@eqx.filter_jit
def _discrete(model: GyroArrayModel):
    a, qc, h, r = model.continuous()
    dt = 1.0 / model.fs
    if model.omega_model == "random_walk" and not model.markov:
        f, q = jnp.eye(a.shape[0]), qc * dt  # Van Loan's result for A = 0, exactly
    else:
        f, q = van_loan(a, qc, dt)
    return f, q, h, r * model.fs


def _is_fit(obj) -> bool:
    """An `fitting.AllanFit`, recognised by its fields (gyrojax never imports fitting)."""
    return all(hasattr(obj, a) for a in ("params", "terms", "upper"))


def _noise_arrays(params):
    """(N_i, K_i, G_i, Tc_i) per gyro from NoiseParams, an AllanFit, or a list of AllanFits
    (G 0 where a gyro has no Gauss-Markov term)."""
    def arrays(p: NoiseParams, k):
        g = np.atleast_1d(np.asarray(p.G, dtype=np.float64))
        n = np.atleast_1d(np.asarray(p.N, dtype=np.float64))
        return (n, np.atleast_1d(np.asarray(k, dtype=np.float64)),
                np.broadcast_to(g, n.shape).copy(),
                np.broadcast_to(np.atleast_1d(np.asarray(p.Tc, dtype=np.float64)),
                                n.shape).copy())

    def from_fit(fit):
        p = fit.params if "G" in fit.terms else eqx.tree_at(lambda q: q.G, fit.params,
                                                            jnp.zeros_like(fit.params.G))
        return arrays(p, fit.params.K if "K" in fit.terms else fit.upper.K)

    if isinstance(params, NoiseParams):
        p = params.broadcast()
        return arrays(p, p.K)
    if _is_fit(params):
        return from_fit(params)
    if isinstance(params, (list, tuple)) and params and all(_is_fit(f) for f in params):
        return tuple(np.concatenate(a) for a in zip(*(from_fit(f) for f in params)))
    raise TypeError("`params` must be a NoiseParams with one entry per gyro, an AllanFit, or a "
                    f"list of AllanFits; got {type(params).__name__}")
