"""The array Kalman filter, its steady state and the RTS smoother: jit + `lax.scan` over time,
vectorised over gyros, float64.

Convention: `model.x0`, `model.P0` are the prior at the first sample; each step updates with
z_k, records the filtered state, then predicts to k + 1.

The update. With the white noise uncorrelated between gyros (or whitened once by R's Cholesky
factor, z' = L^-1 z, H' = L^-1 H), the N measurements of a step are processed one at a time as
scalar updates in Joseph form: no matrix inverse, the covariance positive semi-definite, and
re-symmetrised every step (exactly symmetric, so it cannot drift over 10^8 steps). A masked
sample is a scalar update that is skipped. With correlated white noise and a mask, whitening
would mix a missing gyro into the others, so that case takes a joint update (Cholesky of S,
Joseph form) with the masked rows removed.

Gauss-Markov bias states (`GyroArrayModel`, `markov`) add one state g_i per such gyro before
the rate, which stays the last entry, and H = [I | S | 1]; F stays diagonal. The array's own
H = [I | 1] is then read as a dense row.

The common mode [1_N; -1] is unobservable: P grows along it without bound while the gain
converges. `steady_state_gain` gets the converged gain from the observable part alone (see its
docstring), and `kalman_filter(..., steady_state=True)` runs the fixed-gain recursion.

The covariance recursion does not depend on the data, and without a mask the model is the same
at every step, so its gain settles in float64 after some tens of the filter's time constants.
The full filter checks it every 1024 steps and, once a whole chunk no longer changes it, stops
the recursion and reuses the gain (`_converging_scan`): the same numbers as the recursion run
to the end, at the cost of the fixed-gain step (0.6 against 12 us/step at N = 16).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._args import whole
from ._array_model import GyroArrayModel
from ._faults import (
    FaultTests,
    Statistics,
    fault_events,
    fault_step,
    innovation_cov,
    parity_all,
    parity_sd,
    tests_block,
)
from ._precision import require_float64


class FilterResult(eqx.Module):
    """Output of `kalman_filter` / `rts_smoother` over T samples of N gyros.

    - `omega` (T,) [u]: the fused rate; `omega_var` (T,) [u^2] its error variance.
    - `bias` (T, N) [u]: each gyro's estimated bias (b_i, plus g_i where it has a
      Gauss-Markov state).
    - `mean` (T, S), `cov` (T, S, S): the full state (S = `model.n_states`), only with
      `full=True`.
    - `gain`: the steady-state gain (S, N) with `steady_state=True`, else None.
    - `converged_at`: the sample from which the full filter reused its converged gain
      (`kalman_filter`'s `converged_gain`; T where the gain never settled); None where the
      recursion was not checked (a mask, `full=True`, a log of 16,384 samples or fewer).
    - With `fault_detection` (else None): `excluded` (T, N), the gyros left out of each
      step's update; `fault_started` (T, N), the kind (1 + index in `_faults.KINDS`) where an
      exclusion starts, else 0; `nonfinite` (T, N), the samples that were NaN or inf;
      `valid` (T,), False where no gyro was used (every one excluded or missing, and not at
      rest): `omega` is NaN there. `faults()` lists the events.
    """

    omega: Float[Array, " T"]
    omega_var: Float[Array, " T"]
    bias: Float[Array, "T n"]
    mean: Float[Array, "T n1"] | None = None
    cov: Float[Array, "T n1 n1"] | None = None
    gain: Float[Array, "n1 n"] | None = None
    converged_at: Int[Array, ""] | None = None
    excluded: Bool[Array, "T n"] | None = None
    fault_started: Int[Array, "T n"] | None = None
    nonfinite: Bool[Array, "T n"] | None = None
    valid: Bool[Array, " T"] | None = None

    def faults(self) -> list[dict]:
        """With `fault_detection`: each gyro's runs of exclusion, as dicts of `gyro`,
        `start`, `end` (samples, end exclusive) and `kind` (the test that fired:
        `gyrojax._faults.KINDS`), and the runs of samples that were not finite (kind
        "nonfinite"), in order of start."""
        if self.excluded is None:
            raise ValueError("the filter ran without `fault_detection`: no faults were looked "
                             "for")
        if np.ndim(self.excluded) != 2:
            raise ValueError(f"`faults()` lists one log's events; this result holds a batch "
                             f"(`excluded` has shape {np.shape(self.excluded)}, from vmap): "
                             "index it first, e.g. jax.tree.map(lambda a: a[i], result)")
        return fault_events(np.asarray(self.excluded), np.asarray(self.fault_started),
                            np.asarray(self.nonfinite))


def _concrete_true(x) -> bool | None:
    """bool(x) for a concrete array; None under jit/vmap tracing, where values are unknown."""
    return None if isinstance(x, jax.core.Tracer) else bool(x)


def check_model(model) -> None:
    if not isinstance(model, GyroArrayModel):
        raise TypeError(f"`model` must be a GyroArrayModel (GyroArrayModel.from_noise), got "
                        f"{type(model).__name__}")


def _check_inputs(model: GyroArrayModel, z, mask, finite_checked: bool = False):
    """(z as float64, mask) checked against the model, or a clear error; `finite_checked`:
    the caller has found z finite (no second pass over the log)."""
    require_float64()
    check_model(model)
    try:
        z = jnp.asarray(z)
    except TypeError:
        raise TypeError(f"`z` must be an array of rates, got {type(z).__name__}") from None
    if not (jnp.issubdtype(z.dtype, jnp.floating) or jnp.issubdtype(z.dtype, jnp.integer)):
        raise TypeError(f"`z` must hold real numbers (rates), got dtype {z.dtype}")
    if z.ndim != 2 or z.shape[1] != model.n_gyros:
        raise ValueError(f"`z` must have shape (T, {model.n_gyros}) (one column per gyro), got "
                         f"{z.shape}")
    if z.shape[0] < 1:
        raise ValueError("`z` has no samples")
    if mask is None:
        if not finite_checked and _concrete_true(_any_nonfinite(z)):
            r, c = np.argwhere(~np.isfinite(np.asarray(z)))[0]
            raise ValueError(f"`z` is not finite at row {r}, column {c}; pass `mask` (False "
                             "there) to skip missing samples")
        # every sample present: z itself (no masked copy) and a mask of ones
        return z.astype(jnp.float64), jnp.ones(z.shape, dtype=bool)
    mask = _checked_mask(mask, z.shape)
    bad = mask & ~jnp.isfinite(z)
    if _concrete_true(jnp.any(bad)):
        r, c = np.argwhere(np.asarray(bad))[0]
        raise ValueError(f"`z` is not finite at row {r}, column {c}, where `mask` is True")
    return jnp.where(mask, z, 0.0).astype(jnp.float64), mask


def _checked_mask(mask, shape):
    mask = jnp.asarray(mask)
    if mask.shape != shape or mask.dtype != jnp.bool_:
        raise ValueError(f"`mask` must be a boolean array of shape {shape}, got "
                         f"{mask.dtype} {mask.shape}")
    return mask


@jax.jit
def _nonfinite_on_device(z):  # one fused pass, no temporary the size of the log
    return jnp.any(~jnp.isfinite(z))


def _any_nonfinite(z):
    """Whether z holds a NaN or inf: traced or on an accelerator, the jitted check (inside
    the caller's program, or where the log is); in host memory, by numpy (the jitted check
    compiled anew for every log shape, 0.3 s each)."""
    if isinstance(z, jax.core.Tracer) or any(d.platform != "cpu" for d in z.devices()):
        return _nonfinite_on_device(z)
    return not np.isfinite(np.asarray(z)).all()


def _mv(a, x):
    """a @ x written elementwise: XLA:CPU fuses it into the step's loop, where a dot on a
    3 x 3 matrix would be a library call costing more than the whole step."""
    return jnp.sum(a * x[None, :], axis=1)


DEFAULT_P_FALSE_ALARM = 1e-6  # per gyro and sample
_SMALL = 4  # up to this many gyros the rows are unrolled into the step; beyond, a scan
_SCALAR = 2  # up to this many gyros the step is written entry by entry (see _scalar_update)


def _scalar_update(x, p, z, m, h, r_diag):
    """`_sequential_update` written on the individual entries of x and of P's upper triangle.

    For one or two gyros XLA:CPU fuses this whole step into a single loop kernel: 0.045
    against 0.49 us/step for the array form at N = 2, whose reductions and transposes split
    the step into about ten kernels, each with its own launch cost. From three gyros on, XLA
    stops duplicating the divisions into their many consumers and the entry form splits into
    dozens of kernels (1.6 us/step at N = 3), so larger arrays take the array form. P comes
    back exactly symmetric: only one triangle is stored."""
    n_rows, dim = z.shape[0], x.shape[0]
    xs = [x[a] for a in range(dim)]
    tri = {(a, b): p[a, b] for a in range(dim) for b in range(a, dim)}

    def pe(a, b):
        return tri[(a, b) if a <= b else (b, a)]

    nll = jnp.zeros((), x.dtype)
    for i in range(n_rows):
        if h is None:  # row i of H = [I | 1] reads x_i + x_N
            ph = [pe(a, i) + pe(a, n_rows) for a in range(dim)]
            s = ph[i] + ph[n_rows] + r_diag[i]
            e = z[i] - xs[i] - xs[n_rows]
        else:
            hi = [h[i, b] for b in range(dim)]
            ph = [sum(pe(a, b) * hi[b] for b in range(dim)) for a in range(dim)]
            s = sum(hi[a] * ph[a] for a in range(dim)) + r_diag[i]
            e = z[i] - sum(hi[a] * xs[a] for a in range(dim))
        w = jnp.where(m[i], 1.0 / s, 0.0)
        k = [ph[a] * w for a in range(dim)]
        xs = [xs[a] + k[a] * e for a in range(dim)]
        # Joseph form (I - k h^T) P (I - k h^T)^T + r k k^T, expanded
        tri = {(a, b): v - k[a] * ph[b] - ph[a] * k[b] + s * k[a] * k[b]
               for (a, b), v in tri.items()}
        nll = nll + jnp.where(m[i], jnp.log(s) + e * e / s, 0.0)
    p_new = jnp.stack([jnp.stack([pe(a, b) for b in range(dim)]) for a in range(dim)])
    return jnp.stack(xs), p_new, nll


def _sequential_update(x, p, z, m, h, r_diag, unrolled: int = _SMALL):
    """Scalar Joseph-form updates, one per measurement row; rows with m False are skipped.
    Also returns the step's innovation negative log-likelihood sum(ln s + e^2 / s) (without
    the 2 pi constant): exact for the joint update, as the rows are processed in sequence.
    `h` None means the array's own H = [I | 1] (row i reads x_i + x_N), without products.
    Up to `unrolled` rows the updates are unrolled into the step; beyond, a scan over rows."""
    n_rows = z.shape[0]
    if n_rows <= _SCALAR:
        return _scalar_update(x, p, z, m, h, r_diag)

    def one(x, p, nll, i, hi, zi, ri, mi):
        if hi is None:  # i is a Python int when unrolled, a tracer inside the scan
            if isinstance(i, int):
                ph = p[:, i] + p[:, n_rows]
                s, e = ph[i] + ph[n_rows] + ri, zi - x[i] - x[n_rows]
            else:
                ph = jax.lax.dynamic_index_in_dim(p, i, 1, False) + p[:, n_rows]
                s = jax.lax.dynamic_index_in_dim(ph, i, 0, False) + ph[n_rows] + ri
                e = zi - jax.lax.dynamic_index_in_dim(x, i, 0, False) - x[n_rows]
        else:
            ph = _mv(p, hi)
            s = jnp.sum(hi * ph) + ri
            e = zi - jnp.sum(hi * x)
        k = jnp.where(mi, ph / s, 0.0)
        x = x + k * e
        # Joseph form (I - k h^T) P (I - k h^T)^T + r k k^T, expanded: O(n^2)
        kph = jnp.outer(k, ph)
        p = p - kph - kph.T + s * jnp.outer(k, k)
        return x, p, nll + jnp.where(mi, jnp.log(s) + e * e / s, 0.0)

    nll = jnp.zeros((), x.dtype)
    if n_rows <= unrolled:  # unrolled: XLA fuses the whole step
        for i in range(n_rows):
            x, p, nll = one(x, p, nll, i, None if h is None else h[i], z[i], r_diag[i], m[i])
    else:
        def body(c, row):
            i, hi, zi, ri, mi = row
            return one(*c, i, None if h is None else hi, zi, ri, mi), None

        hs = jnp.zeros((n_rows, 1)) if h is None else h
        (x, p, nll), _ = jax.lax.scan(body, (x, p, nll),
                                      (jnp.arange(n_rows), hs, z, r_diag, m))
    return x, 0.5 * (p + p.T), nll


def _joint_update(x, p, z, m, h, r):
    """One Joseph-form update with every unmasked row; masked rows carry no information."""
    mf = m.astype(x.dtype)
    hm = h * mf[:, None]
    rm = r * (mf[:, None] * mf[None, :]) + jnp.diag(1.0 - mf)
    s = hm @ p @ hm.T + rm
    cho = jax.scipy.linalg.cho_factor(s, lower=True)
    k = jax.scipy.linalg.cho_solve(cho, hm @ p).T
    x = x + k @ (z * mf - hm @ x)
    a = jnp.eye(x.shape[0]) - k @ hm
    p = a @ p @ a.T + k @ rm @ k.T
    return x, 0.5 * (p + p.T)


_UNROLL = 2


def _whitened(h, r):
    """(L^-1 H, L^-1, diag ones) for R = L L^T."""
    chol = jnp.linalg.cholesky(r)
    li = jax.scipy.linalg.solve_triangular(chol, jnp.eye(r.shape[0]), lower=True)
    return li @ h, li


def _update_constants(h, r, diagonal_r: bool):
    """What the sequential update takes from H and R, computed once: R's diagonal, or the
    whitening (L^-1 H, L^-1) of the rows by R's Cholesky factor."""
    return (jnp.diagonal(r),) if diagonal_r else _whitened(h, r)


def _sequential_from(constants, diagonal_r: bool, unrolled: int = _SMALL):
    """The sequential measurement update (x, p, z_k, mask_k) -> (x, p) on `_update_constants`."""
    if diagonal_r:
        (r_diag,) = constants

        def update(x, p, zk, mk):
            return _sequential_update(x, p, zk, mk, None, r_diag, unrolled)[:2]
    else:
        hw, li = constants
        ones = jnp.ones(hw.shape[0])

        def update(x, p, zk, mk):
            return _sequential_update(x, p, _mv(li, zk), mk, hw, ones, unrolled)[:2]
    return update


def _make_update(h, r, joint: bool, diagonal_r: bool, unrolled: int = _SMALL):
    """The filter's measurement update (x, p, z_k, mask_k) -> (x, p) for the three cases
    (see the module docstring)."""
    if joint:
        def update(x, p, zk, mk):
            return _joint_update(x, p, zk, mk, h, r)
        return update
    return _sequential_from(_update_constants(h, r, diagonal_r), diagonal_r, unrolled)


def check_at_rest(at_rest, t_len: int):
    """`at_rest` as a (T,) boolean array (None stays None), or a clear error."""
    if at_rest is None:
        return None
    try:
        flags = jnp.asarray(at_rest)
    except TypeError:
        raise TypeError(f"`at_rest` must be an array of booleans, got "
                        f"{type(at_rest).__name__}") from None
    if flags.shape != (t_len,) or flags.dtype != jnp.bool_:
        raise ValueError(f"`at_rest` must be a boolean array of shape ({t_len},) (one flag per "
                         f"sample, True where the rate is known to be 0), got {flags.dtype} "
                         f"{flags.shape}")
    return flags


def _rest_end(at_rest) -> int:
    """One past the last sample at rest (0 without any): where the fixed gain may take over."""
    if at_rest is None:
        return 0
    if isinstance(at_rest, jax.core.Tracer):
        raise ValueError("`steady_state=True` needs concrete `at_rest` flags (not traced "
                         "under jit or vmap) to place its warm-up after the rest")
    idx = np.flatnonzero(np.asarray(at_rest))
    return int(idx[-1]) + 1 if idx.size else 0


def pin_rate(x, p, at_rest):
    """Condition the filtered state on omega = 0 exactly where `at_rest` (a zero-rate update):
    a noise-free measurement of the last state entry, in Joseph form (I - g e^T) P (I - g e^T)^T,
    which is P - g P[n] here. Unchanged where `at_rest` is False or the rate's variance is
    already 0. Conditioning on z_k and then on omega = 0 is conditioning on both, in any order;
    after the gyros' update P is positive definite, so the information form can go first."""
    n = x.shape[0] - 1
    g, keep = rest_gain(p, at_rest)
    return jnp.where(keep, x - g * x[n], 0.0), pinned_covariance(p, at_rest, keep)


def rest_gain(p, at_rest):
    """`pin_rate`'s gain g = P e / (e^T P e) (0 where not at rest), and the state entries it
    leaves free (all but the rate where at rest): x <- x - g x[n], then the rate entry set 0."""
    n = p.shape[0] - 1
    return p[n] * _inverse_rate_variance(p, at_rest), ~(at_rest & (jnp.arange(n + 1) == n))


def _inverse_rate_variance(p, at_rest):
    pww = p[-1, -1]
    ok = at_rest & (pww > 0)
    return jnp.where(ok, 1.0 / jnp.where(ok, pww, 1.0), 0.0)


def pinned_covariance(p, at_rest, keep):
    """P - P e e^T P / (e^T P e), written so it stays exactly symmetric, with the rate's row
    and column exactly 0 (rounding would leave +-eps there)."""
    pw = p[-1]
    p = p - (pw[:, None] * pw[None, :]) * _inverse_rate_variance(p, at_rest)
    return jnp.where(keep[:, None] & keep[None, :], p, 0.0)


@eqx.filter_jit
def _filter_scan(f, q, h, r, x0, p0, z, mask, joint: bool, full: bool,
                 diagonal_r: bool = False, at_rest=None):
    update = _make_update(h, r, joint, diagonal_r)
    fd = jnp.diagonal(f)  # the model's F is diagonal: predict elementwise
    ff = jnp.outer(fd, fd)

    def run(pick):
        filter_step = _filter_step(update, fd, ff, q)

        def step(carry, inp):
            (x, p), (xn, pn) = filter_step(*carry, *inp)
            return (xn, pn), ((x, p) if pick is None else pick(xn, pn))

        inputs = (z, mask) if at_rest is None else (z, mask, at_rest)
        return jax.lax.scan(step, (x0, p0), inputs)[1]

    if full:
        return run(None)
    # One stacked output, read from the new carry, and the filtered values recovered outside
    # the loop (F is diagonal and invertible): on XLA:CPU a step that writes several outputs,
    # or values the carry does not hold, ran about 2x slower (measured at N = 2).
    out = run(lambda xn, pn: jnp.concatenate([xn, pn[-1, -1][None]]))
    xs, pw = out[:, :-1], out[:, -1]
    return xs / fd, (pw - q[-1, -1]) / fd[-1] ** 2


def _filter_step(update, fd, ff, q):
    """One step of the filter: (x, p, z_k, mask_k[, at_rest_k]) -> the filtered (x, p) and
    the predicted (F x, F P F^T + Q) (F diagonal)."""
    def step(x, p, zk, mk, rest_k=None):
        x, p = update(x, p, zk, mk)
        if rest_k is not None:
            x, p = pin_rate(x, p, rest_k)
        return (x, p), (fd * x, ff * p + q)
    return step


def _fixed_gain_step(fd, a, gain):
    """x <- F ((I - K H) x + K z_k), output the new carry (see `_filter_scan`)."""
    def step(x, zk):
        xn = fd * (_mv(a, x) + _mv(gain, zk))
        return xn, xn
    return step


_CHUNK = 1024  # steps between `_converging_scan`'s checks of the gain
# Shorter logs run the recursion to the end: the gain seldom settles in fewer steps (18,432 at
# a 10 s bias time constant and 100 Hz), and compiling the check costs more than it saves.
_MIN_CHUNKS = 16
# A chunk that changes the gain by less (relative, largest entry) ends the recursion: a few
# units in the last place, where the recursion settles in float64 (measured 1e-16 to 5e-16
# between chunks at N = 2 to 16), so nothing is left for it to converge.
_GAIN_TOL = 4e-15


@eqx.filter_jit
def _converging_scan(f, q, h, r, x0, p0, z, diagonal_r: bool, at_rest=None, rest_end=0):
    """`_filter_scan` without a mask, the covariance recursion stopped once the gain has
    converged: same outputs, to rounding, at the fixed-gain cost per step after that.

    The log runs in chunks of `_CHUNK` steps (the last one shorter), each sliced from z in
    the loop, so the log is never copied. A chunk either runs the full filter and then
    compares its gain (the update's derivative with respect to z_k: the update is linear in z)
    with the previous chunk's, or, once a chunk changed the gain by less than `_GAIN_TOL`
    relative and no rest update follows (`rest_end`: one past the last sample at rest), runs
    x <- F (x + K (z_k - H x)) with that gain (the sample it starts at is returned; T where
    the recursion ran to the end). Nothing else of P is output except the rate's
    variance, which from then on grows by the last full chunk's mean increment per step (the
    unobservable common mode's growth; 0 for a Gauss-Markov rate, whose P converges)."""
    update = _make_update(h, r, False, diagonal_r)
    fd = jnp.diagonal(f)
    ff = jnp.outer(fd, fd)
    n_steps, n = z.shape
    d = f.shape[0]
    present = jnp.ones(n, bool)
    x_zero, z_zero = jnp.zeros(d), jnp.zeros(n)

    def gain_of(p):
        return jax.jacfwd(lambda zk: update(x_zero, p, zk, present)[0])(z_zero)

    def full_chunk(c, zk, rest_k, chunk_end):
        x, p, gain, _, pww, _, _ = c
        p_start = p[-1, -1]
        filter_step = _filter_step(update, fd, ff, q)

        def step(carry, inp):
            _, (xn, pn) = filter_step(*carry, inp[0], present, inp[1])
            return (xn, pn), jnp.concatenate([xn, pn[-1, -1][None]])

        (x, p), out = jax.lax.scan(step, (x, p), (zk, rest_k))
        new_gain = gain_of(p)
        change = jnp.max(jnp.abs(new_gain - gain)) / jnp.max(jnp.abs(new_gain))
        done = (change < _GAIN_TOL) & (chunk_end >= rest_end)
        growth = (p[-1, -1] - p_start) / zk.shape[0]
        return (x, p, new_gain, done, p[-1, -1], growth, chunk_end), out

    def fixed_chunk(c, zk, rest_k, chunk_end):
        x, p, gain, done, pww, growth, at = c
        x, xs = jax.lax.scan(_fixed_gain_step(fd, jnp.eye(d) - gain @ h, gain), x, zk)
        steps = jnp.arange(1, zk.shape[0] + 1, dtype=z.dtype)
        out = jnp.concatenate([xs, (pww + steps * growth)[:, None]], axis=1)
        return (x, p, gain, done, pww + zk.shape[0] * growth, growth, at), out

    def run(c, start, length):
        zk = jax.lax.dynamic_slice_in_dim(z, start, length)
        rk = None if at_rest is None else jax.lax.dynamic_slice_in_dim(at_rest, start, length)
        return jax.lax.cond(c[3], fixed_chunk, full_chunk, c, zk, rk, start + length)

    gain0 = jnp.full((d, n), jnp.inf)
    carry = (x0, p0, gain0, jnp.asarray(False), p0[-1, -1], jnp.zeros((), z.dtype),
             jnp.asarray(n_steps))
    n_full, tail = divmod(n_steps, _CHUNK)

    def into(start, length):  # each chunk's output written in place into one (T, d + 1) buffer
        def body(i, state):
            c, buf = state
            c, out = run(c, start(i), length)
            return c, jax.lax.dynamic_update_slice_in_dim(buf, out, start(i), 0)
        return body

    state = (carry, jnp.zeros((n_steps, d + 1), z.dtype))
    state = jax.lax.fori_loop(0, n_full, into(lambda i: i * _CHUNK, _CHUNK), state)
    if tail:
        state = into(lambda i: n_full * _CHUNK, tail)(0, state)
    carry, out = state
    xs, pw = out[:, :-1], out[:, -1]
    return (*_fields(xs / fd, (pw - q[-1, -1]) / fd[-1] ** 2, h),
            jnp.minimum(carry[6], n_steps))


def _traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


def kalman_filter(model: GyroArrayModel, z, mask=None, *, steady_state: bool = False,
                  warmup: int | None = None, full: bool = False,
                  at_rest=None, converged_gain: bool = True, fault_detection: bool = False,
                  p_false_alarm: float | None = None) -> FilterResult:
    """Fuse an array log into one rate with the Kalman filter of `model`.

    **Arguments:**

    - `model`: a `GyroArrayModel` (`GyroArrayModel.from_noise`).
    - `z`: (T, N) rates [u], one column per gyro.
    - `mask`: optional (T, N) booleans; False samples contribute nothing (missing data, a
      failed gyro, padding so arrays of different sizes share one compiled function).
    - `steady_state`: run the full filter for `warmup` samples (default
      `settling_steps(model)`: ten of the filter's slowest observable time constants), then
      the fixed-gain recursion with `steady_state_gain(model)` from its state (no mask). The
      warm-up is needed: the full filter's early, large gains are what pin the biases and the
      unobservable common mode, and a fixed-gain filter started cold would keep that error.
      After the warm-up `omega_var` grows linearly at the common-mode rate. Under `jit` or
      `vmap` pass `warmup`: the default is read from the model's values.
    - `full`: also return the full state mean and covariance per step.
    - `at_rest`: optional (T,) booleans, True where the true rate is known to be 0 (the rest
      period that starts a rate-table log, or a vehicle standing still): a zero-rate update
      there conditions the state on omega = 0 exactly (`pin_rate`), so every gyro's bias is
      read over the whole rest, not from the prior of the first sample alone. The filtered
      rate is 0 there, with variance 0. With `steady_state`, the warm-up is counted from
      the sample after the last one at rest.
    - `converged_gain`: on a log of more than 16,384 samples without a mask (every gyro at
      every step), once the gain has converged (a chunk of 1024 steps changes it by less than
      4e-15 relative: the recursion has settled in float64) and no sample at rest follows,
      the remaining steps reuse it. The outputs are the full recursion's to rounding (4e-11
      of the rate's spread or less over 10^6 steps), at the fixed-gain cost per step;
      `converged_at` says where it switched. False runs the covariance recursion to the end,
      as `full=True` and a mask always do.
    - `fault_detection`: test every gyro at every step against the others and leave a gyro
      that fails out of the update until it passes again (`gyrojax._faults` says how; N >= 2,
      and with N = 2 a disagreement flags both). NaN or inf samples are then masked and
      reported instead of refused. `p_false_alarm` (default 1e-6; only with
      `fault_detection`): the probability, per gyro and sample,
      that a healthy gyro is excluded. The result's `excluded`, `valid` and `faults()` say
      what happened. With `converged_gain`, on a log of more than 16,384 samples with every
      gyro at every step and no rest, the converged gain is reused while no gyro is excluded
      (`_converging_detecting_scan`: the same results to rounding); else the covariance
      recursion runs at every step.
    """
    if fault_detection:
        p = DEFAULT_P_FALSE_ALARM if p_false_alarm is None else p_false_alarm
        return _with_fault_detection(model, z, mask, steady_state, full, at_rest,
                                     FaultTests.for_rate(p), converged_gain)
    if p_false_alarm is not None:
        raise ValueError("`p_false_alarm` sets the fault tests: pass `fault_detection=True` "
                         "with it (without, no gyro is tested)")
    given = mask
    z, mask = _check_inputs(model, z, mask)
    # "every sample present" is read from the mask as given (and checked): under jit, a
    # concrete all-True mask is still known to be one, while what jit derives from it is traced
    all_present = given is None or (not _traced(given) and bool(np.all(np.asarray(given))))
    at_rest = check_at_rest(at_rest, z.shape[0])
    f, q, h, r = model.discrete()
    n = model.n_gyros
    # traced values (under jit / vmap) take the general paths, which are right for any input
    correlated = _traced(model.corr_white) or not np.array_equal(model.corr_white, np.eye(n))
    # H = [I | 1] read directly for a few uncorrelated gyros; beyond, whitened dense rows
    # measured faster (9.4 against 11.4 us/step at N = 16)
    structured = not correlated and n <= _SMALL and not model.markov
    if steady_state:
        if not all_present:
            raise ValueError("`steady_state=True` assumes every gyro at every step; use the "
                             "full filter with a mask")
        gain, growth, _ = _steady_state(model)
        if warmup is not None:
            warmup = whole(warmup, "warmup", 1, "a positive number of samples")
        elif _traced(gain):
            raise ValueError("`steady_state=True` under jit or vmap needs `warmup` (samples): "
                             "the default warm-up, settling_steps(model), is read from the "
                             "model's values, which are not known while tracing")
        # the gain settles again after a rest, so the warm-up is counted from where it ends
        end_rest = _rest_end(at_rest)
        w = max(end_rest + (settling_steps(model, gain) if warmup is None else warmup), 1)
        w = int(min(w, z.shape[0]))
        head = None if at_rest is None else at_rest[:w]
        if full and model.markov:
            raise ValueError("`steady_state=True` with `full=True` returns [bias, omega]: "
                             "for the Gauss-Markov states run the full filter")
        omega, omega_var, bias = _steady_scan(f, q, h, r, model.x0, model.P0, z, gain,
                                              growth, w, structured, head)
        mean = jnp.concatenate([bias, omega[:, None]], axis=1) if full else None
        return FilterResult(omega=omega, omega_var=omega_var, bias=bias, mean=mean, gain=gain)
    joint = correlated and not all_present
    if (converged_gain and all_present and not full and z.shape[0] > _MIN_CHUNKS * _CHUNK
            and not _traced(model) and not _traced(at_rest)):
        omega, pw, bias, at = _converging_scan(f, q, h, r, model.x0, model.P0, z, structured,
                                               at_rest, jnp.asarray(_rest_end(at_rest)))
        return FilterResult(omega=omega, omega_var=pw, bias=bias, converged_at=at)
    if full:
        xs, ps = _filter_scan(f, q, h, r, model.x0, model.P0, z, mask, joint, True,
                              structured, at_rest)
        return FilterResult(omega=xs[:, -1], omega_var=ps[:, -1, -1],
                            bias=_gyro_biases(xs, h), mean=xs, cov=ps)
    omega, pw, bias = _filtered_fields(f, q, h, r, model.x0, model.P0, z, mask, joint,
                                       structured, at_rest)
    return FilterResult(omega=omega, omega_var=pw, bias=bias)


def _with_fault_detection(model, z, mask, steady_state, full, at_rest, tests,
                          converged_gain: bool) -> FilterResult:
    if steady_state or full:
        raise ValueError("`fault_detection` runs the full filter (the mask changes where a "
                         "gyro is excluded): not with `steady_state` or `full`")
    check_model(model)
    n = model.n_gyros
    if n < 2:
        raise ValueError("`fault_detection` compares each gyro with the others: the array "
                         "needs at least 2 gyros")
    try:
        raw = jnp.asarray(z)
    except TypeError:
        raise TypeError(f"`z` must be an array of rates, got {type(z).__name__}") from None
    f, q, h, r = model.discrete()
    correlated = _traced(model.corr_white) or not np.array_equal(model.corr_white, np.eye(n))
    structured = not correlated and n <= _SMALL and not model.markov
    floating = jnp.issubdtype(raw.dtype, jnp.floating)
    real_valued = floating or jnp.issubdtype(raw.dtype, jnp.integer)
    if (mask is None and at_rest is None and converged_gain and real_valued
            and not _traced(model) and not _traced(raw) and raw.ndim == 2
            and raw.shape[0] > _MIN_CHUNKS * _CHUNK and not _any_nonfinite(raw)):
        # every gyro at every step (the usual log): one check on the host, then the
        # converged gain while every gyro is used, and the result's fields in the same program
        z, _ = _check_inputs(model, raw, None, finite_checked=True)
        return FilterResult(**_converging_detecting_scan(f, q, h, r, model.x0, model.P0, z,
                                                         tests, correlated, structured))
    finite = jnp.isfinite(raw) if floating else None
    if finite is not None and mask is not None:
        mask = _checked_mask(mask, raw.shape)
    given = mask
    if finite is not None:
        mask = finite if mask is None else mask & finite
    z, mask = _check_inputs(model, raw, mask)
    at_rest = check_at_rest(at_rest, z.shape[0])
    xs, pw, excluded, started = _detecting_scan(f, q, h, r, model.x0, model.P0, z, mask,
                                                tests, correlated, structured, at_rest)
    used = jnp.any(mask & ~excluded, axis=1)
    valid = used if at_rest is None else used | at_rest
    nonfinite = (jnp.zeros(z.shape, bool) if finite is None else
                 ~finite if given is None else ~finite & jnp.asarray(given))
    return FilterResult(omega=jnp.where(valid, xs[:, -1], jnp.nan),
                        omega_var=jnp.where(valid, pw, jnp.nan), bias=_gyro_biases(xs, h),
                        excluded=excluded, fault_started=started, nonfinite=nonfinite,
                        valid=valid)


@eqx.filter_jit
def _detecting_scan(f, q, h, r, x0, p0, z, mask, tests, joint: bool, diagonal_r: bool,
                    at_rest=None):
    """`_filter_scan` with the fault tests before every update (`gyrojax._faults`): the
    filtered states, the rate's variance, and per step the gyros excluded and the kind of
    each exclusion that starts there."""
    update = _make_update(h, r, joint, diagonal_r)
    n = h.shape[0]
    step = _detecting_step(update, f, q, h, r, tests)
    inputs = (z, mask) if at_rest is None else (z, mask, at_rest)
    _, (out, flags) = jax.lax.scan(step, (x0, p0, Statistics.start(n)), inputs)
    return _unpacked(out, flags, f, q)


def _predicted_measurement(x, h):
    """H x: for H = [I | 1] its entries x_i + x_N, else the product (Gauss-Markov states)."""
    n = h.shape[0]
    return x[:n] + x[n] if x.shape[0] == n + 1 else _mv(h, x)


def _detecting_step(update, f, q, h, r, tests):
    """One step of `_detecting_scan`: the tests on the predicted state, then the update
    without the gyros excluded, then the prediction; outputs the predicted state and rate
    variance, and the exclusions packed with the kinds that start (two outputs)."""
    fd = jnp.diagonal(f)
    filter_step = _filter_step(update, fd, jnp.outer(fd, fd), q)

    def step(carry, inp):
        x, p, stats = carry
        zk, mk = inp[0], inp[1]
        e = jnp.where(mk, zk - _predicted_measurement(x, h), 0.0)
        stats, started = fault_step(stats, e, innovation_cov(p, r, h), mk, tests)
        _, (xn, pn) = filter_step(x, p, zk, mk & ~stats.excluded, *inp[2:])
        flags = started + jnp.int8(_EXCLUDED) * stats.excluded.astype(jnp.int8)
        return (xn, pn, stats), (jnp.concatenate([xn, pn[-1, -1][None]]), flags)

    return step


def _unpacked(out, flags, f, q):
    """(filtered states, rate variance, excluded, kinds started) from the scans' outputs."""
    fd = jnp.diagonal(f)
    n = fd.shape[0] - 1
    return (out[:, :n + 1] / fd, (out[:, n + 1] - q[n, n]) / fd[n] ** 2,
            flags >= _EXCLUDED, flags % _EXCLUDED)


@eqx.filter_jit
def _converging_detecting_scan(f, q, h, r, x0, p0, z, tests, joint: bool, diagonal_r: bool):
    """`_detecting_scan` on a log with every gyro at every step, the covariance recursion
    stopped while no gyro is excluded and the gain has converged (as `_converging_scan`);
    returns `FilterResult`'s fields.

    In chunks of `_CHUNK` steps, each one of three kinds:

    - with a gyro excluded at its start: `_detecting_step`, step by step;
    - else, while the gain settles: the full recursion without tests, then the tests over
      the chunk on each step's S (`tests_block`);
    - once the gain has changed by less than `_GAIN_TOL` over a chunk with every gyro used:
      the fixed-gain step, then the tests on residuals scaled by the converged S, which are
      the full step's numbers to rounding.

    The tests over a chunk run as a loop of their own, beside the filter's: one small fused
    kernel a step instead of the dozen the tests cost inside the filter's step (XLA:CPU).
    A chunk of the third kind in which a test alarms is run again as one of the second (with
    the covariance grown by the unobservable common mode's steady increment since the last
    full chunk, which moves no gain), and one of the second in which a test alarms, step by
    step from its start; the full chunks go on until the gain has settled again with every
    gyro back. Step by step, correlated white noise (`joint`) takes the joint update, as in
    `_detecting_scan`: a whitened row mixes the gyros, so leaving an excluded gyro's row out
    of the sequential update would leave its sample in the others'."""
    update = _make_update(h, r, False, diagonal_r)
    fd = jnp.diagonal(f)
    n_steps, n = z.shape
    d = f.shape[0]
    step = _detecting_step(_make_update(h, r, joint, diagonal_r), f, q, h, r, tests)
    present = jnp.ones(n, bool)
    x_zero, z_zero = jnp.zeros(d), jnp.zeros(n)

    def gain_of(p):
        return jax.jacfwd(lambda zk: update(x_zero, p, zk, present)[0])(z_zero)

    filter_step = _filter_step(update, fd, jnp.outer(fd, fd), q)

    def tests_on(x, xs, zk, sd, stats):
        # the tests over a chunk, each step's residuals on the state before its update
        # (x the chunk's first, then the predictions xs but the last), scaled by sd (L, N)
        predicted = jnp.concatenate([x[None], xs[:-1]])
        u = jax.vmap(parity_all)(
            zk - jax.vmap(_predicted_measurement, in_axes=(0, None))(predicted, h), sd)
        return tests_block(stats, u, tests)

    def step_by_step(x, p, stats, zk):
        return jax.lax.scan(step, (x, p, stats), (zk, jnp.ones(zk.shape, bool)))

    def tested_after(x, p, stats, zk):
        # every gyro healthy at the start: the full recursion, then the tests over the chunk
        # at once on each step's S (`tests_block`); run again step by step on an alarm
        def plain(carry, zk_):
            _, (xn, pn) = filter_step(*carry, zk_, present)
            return (xn, pn), (xn, pn)

        (x1, p1), (xs, ps) = jax.lax.scan(plain, (x, p), zk)
        sd = jax.vmap(lambda pk: parity_sd(innovation_cov(pk, r, h)))(
            jnp.concatenate([p[None], ps[:-1]]))
        stats1, alarm = tests_on(x, xs, zk, sd, stats)
        out = jnp.concatenate([xs, ps[:, -1, -1][:, None]], axis=1)
        return jax.lax.cond(alarm, step_by_step, lambda *_: (
            (x1, p1, stats1), (out, jnp.zeros(zk.shape, jnp.int8))), x, p, stats, zk)

    def full_chunk(c, zk):
        x, p, stats, gain, _, _, _ = c
        (x1, p1, stats1), (out, flags) = jax.lax.cond(
            jnp.any(stats.excluded), step_by_step, tested_after, x, p, stats, zk)
        new_gain = gain_of(p1)
        change = jnp.max(jnp.abs(new_gain - gain)) / jnp.max(jnp.abs(new_gain))
        done = (change < _GAIN_TOL) & ~jnp.any(stats1.excluded)
        growth = (p1 - p) / zk.shape[0]
        return (x1, p1, stats1, new_gain, done, growth, jnp.zeros((), z.dtype)), (out, flags)

    def fixed_chunk(c, zk):
        x, p, stats, gain, done, growth, since = c
        sd = jnp.broadcast_to(parity_sd(innovation_cov(p, r, h)), zk.shape)
        x1, xs = jax.lax.scan(_fixed_gain_step(fd, jnp.eye(d) - gain @ h, gain), x, zk)
        stats1, alarm = tests_on(x, xs, zk, sd, stats)
        steps = jnp.arange(1, zk.shape[0] + 1, dtype=z.dtype)
        out = jnp.concatenate([xs, (p[-1, -1] + (since + steps) * growth[-1, -1])[:, None]],
                              axis=1)
        flags = jnp.zeros(zk.shape, jnp.int8)
        grown = p + since * growth
        # an alarm here excludes a gyro: the chunk is run again with the full step
        return jax.lax.cond(
            alarm, lambda: full_chunk((x, grown, stats, gain, done, growth, since), zk),
            lambda: ((x1, p, stats1, gain, done, growth, since + zk.shape[0]), (out, flags)))

    def run(c, start, length):
        zk = jax.lax.dynamic_slice_in_dim(z, start, length)
        return jax.lax.cond(c[4], fixed_chunk, full_chunk, c, zk)

    carry = (x0, p0, Statistics.start(n), jnp.full((d, n), jnp.inf), jnp.asarray(False),
             jnp.zeros_like(p0), jnp.zeros((), z.dtype))
    n_full, tail = divmod(n_steps, _CHUNK)

    def into(start, length):
        def body(i, state):
            c, out_buf, flag_buf = state
            c, (out, flags) = run(c, start(i), length)
            return (c, jax.lax.dynamic_update_slice_in_dim(out_buf, out, start(i), 0),
                    jax.lax.dynamic_update_slice_in_dim(flag_buf, flags, start(i), 0))
        return body

    state = (carry, jnp.zeros((n_steps, d + 1), z.dtype), jnp.zeros((n_steps, n), jnp.int8))
    state = jax.lax.fori_loop(0, n_full, into(lambda i: i * _CHUNK, _CHUNK), state)
    if tail:
        state = into(lambda i: n_full * _CHUNK, tail)(0, state)
    _, out, flags = state
    xs, pw, excluded, started = _unpacked(out, flags, f, q)
    valid = jnp.any(~excluded, axis=1)
    return dict(omega=jnp.where(valid, xs[:, -1], jnp.nan),
                omega_var=jnp.where(valid, pw, jnp.nan), bias=_gyro_biases(xs, h),
                excluded=excluded, fault_started=started, nonfinite=jnp.zeros(z.shape, bool),
                valid=valid)


_EXCLUDED = 8  # the flag of an excluded gyro, above the kind codes


def _gyro_biases(xs, h):
    """Each gyro's whole bias (T, N) from the states: b_i, plus g_i where it has a
    Gauss-Markov state (H x - omega)."""
    n = h.shape[0]
    if xs.shape[1] == n + 1:
        return xs[:, :n]
    return xs[:, :n] + xs[:, n:-1] @ h[:, n:-1].T


def _fields(xs, pw, h):
    """(omega, omega_var, bias) from the stacked state: sliced inside the compiled function,
    where it fuses with the step that wrote xs (outside, each slice was another pass)."""
    return xs[:, -1], pw, _gyro_biases(xs, h)


@eqx.filter_jit
def _filtered_fields(f, q, h, r, x0, p0, z, mask, joint: bool, diagonal_r: bool, at_rest):
    return _fields(*_filter_scan(f, q, h, r, x0, p0, z, mask, joint, False, diagonal_r,
                                 at_rest), h)


@eqx.filter_jit
def _steady_scan(f, q, h, r, x0, p0, z, gain, growth, warmup: int, structured: bool,
                 at_rest=None):
    """The full filter over the first `warmup` samples (with the rest updates `at_rest`
    (warmup,), if any), then the fixed-gain recursion from its state; one compiled function,
    so the two parts and their joins fuse."""
    mask = jnp.ones((warmup, z.shape[1]), dtype=bool)
    xs_head, pw_head = _filter_scan(f, q, h, r, x0, p0, z[:warmup], mask, False, False,
                                    structured, at_rest)
    xs_tail = _fixed_gain_scan(f, h, gain, jnp.diagonal(f) * xs_head[-1], z[warmup:])
    k = jnp.arange(1, z.shape[0] - warmup + 1, dtype=z.dtype)
    return _fields(jnp.concatenate([xs_head, xs_tail]),
                   jnp.concatenate([pw_head, pw_head[-1] + k * growth]), h)


@jax.jit
def _fixed_gain_scan(f, h, gain, x0, z):
    fd = jnp.diagonal(f)
    _, xs = jax.lax.scan(_fixed_gain_step(fd, jnp.eye(f.shape[0]) - gain @ h, gain), x0, z)
    return xs / fd


def _dare_filter(f, q, h, r, iterations: int = 80):
    """Stabilising solution of P = F P F^T - F P H^T (H P H^T + R)^-1 H P F^T + Q (the
    predicted covariance) by the structured doubling algorithm: quadratic convergence, each
    iteration doubling the horizon, so 80 iterations cover any time constant."""
    n = f.shape[0]
    g = h.T @ jnp.linalg.solve(r, h)

    def body(_, c):
        a, gg, hh = c
        w = jnp.eye(n) + gg @ hh
        wa = jnp.linalg.solve(w, a)
        wg = jnp.linalg.solve(w, gg)
        a_new = a @ wa
        g_new = gg + a @ wg @ a.T
        h_new = hh + a.T @ hh @ wa
        return a_new, 0.5 * (g_new + g_new.T), 0.5 * (h_new + h_new.T)

    _, _, x = jax.lax.fori_loop(0, iterations, body, (f.T, g, q))
    return x


@eqx.filter_jit
def _steady_state(model: GyroArrayModel):
    """(gain, growth per step of the rate's error variance, filtered covariance) at steady
    state, without forming the diverging covariance."""
    f, q, h, r = model.discrete()
    n, d = model.n_gyros, model.n_states
    if model.omega_model == "gauss_markov":
        # omega decays while the biases do not, so the full state is observable
        pm = _dare_filter(f, q, h, r)
        s = h @ pm @ h.T + r
        gain = jnp.linalg.solve(s, h @ pm).T
        a = jnp.eye(d) - gain @ h
        post = a @ pm @ a.T + gain @ r @ gain.T
        return gain, jnp.zeros(()), post
    # Random-walk rate: y = (d, g) with d = b + 1 omega (an N-dim random walk) and g the
    # Gauss-Markov states is observed as z = H_y y + v, H_y = [I | S], and fully observable:
    # its predicted covariance P_y from the DARE, its gain K_y. c = omega is unobservable, but
    # its predicted cross-covariance p with y obeys p <- p A_y^T + q_cy, A_y = F_y (I - K_y H_y)
    # the (stable) predicted error dynamics and q_cy = (q_w 1^T, 0): p = q_cy (I - A_y^T)^-1,
    # and c's gain is p H_y^T S^-1. Without Gauss-Markov states p = q_w 1^T P_d^-1 S. The
    # biases' gain is then K_d - 1 K_c.
    m = d - n - 1
    ones = jnp.ones(n)
    qw = q[-1, -1]
    fy = f[:-1, :-1]
    hy = h[:, :-1]
    qy = q[:-1, :-1].at[:n, :n].add(qw * jnp.outer(ones, ones))
    pm = _dare_filter(fy, qy, hy, r)
    s = hy @ pm @ hy.T + r
    k_y = jnp.linalg.solve(s, hy @ pm).T
    a_y = fy @ (jnp.eye(d - 1) - k_y @ hy)
    q_cy = jnp.concatenate([qw * ones, jnp.zeros(m)])
    p_cy = jnp.linalg.solve(jnp.eye(d - 1) - a_y, q_cy)  # (I - A_y^T)^-T q_cy^T, transposed
    k_c = jnp.linalg.solve(s, hy @ p_cy)
    k_d = k_y[:n]
    gain = jnp.concatenate([k_d - jnp.outer(ones, k_c), k_y[n:], k_c[None, :]], axis=0)
    growth = qw - p_cy @ hy.T @ jnp.linalg.solve(s, hy @ p_cy)
    post_yy = pm - k_y @ hy @ pm
    post_cy = p_cy - k_c @ hy @ pm
    # filtered covariance of (y, c) mapped to x = (d - 1 c, g, c); the c-c entry is the
    # steady-state part at the first step (the growth is added per step by the caller)
    p_cc = jnp.asarray(model.P0[-1, -1])
    t = jnp.eye(d).at[:n, -1].set(-1.0)
    pyc = jnp.block([[post_yy, post_cy[:, None]], [post_cy[None, :], p_cc[None, None]]])
    return gain, growth, t @ pyc @ t.T


def settling_steps(model: GyroArrayModel, gain=None) -> int:
    """Ten times the slowest time constant [samples] of the steady-state filter's observable
    error dynamics (I - K H) F; the unobservable common mode (eigenvalue 1) is left out."""
    f, _, h, _ = (np.asarray(m) for m in model.discrete())
    gain = np.asarray(steady_state_gain(model) if gain is None else gain)
    lam = np.abs(np.linalg.eigvals((np.eye(f.shape[0]) - gain @ h) @ f))
    lam = lam[lam < 1.0 - 1e-12]
    if lam.size == 0:
        return 1
    return int(np.ceil(10.0 / -np.log(lam.max())))


def steady_state_gain(model: GyroArrayModel):
    """The converged Kalman gain (`model.n_states`, N) of `model`, without forming the
    diverging P."""
    check_model(model)
    return _steady_state(model)[0]


@eqx.filter_jit
def _smoother_scan(f, q, xs, ps):
    def step(carry, inp):
        x_next, p_next = carry
        x, p = inp
        pp = f @ p @ f.T + q
        c = jnp.linalg.solve(pp, f @ p).T  # P F^T Pp^-1 (Pp symmetric)
        xs_ = x + c @ (x_next - f @ x)
        ps_ = p + c @ (p_next - pp) @ c.T
        ps_ = 0.5 * (ps_ + ps_.T)
        return (xs_, ps_), (xs_, ps_)

    _, (xsm, psm) = jax.lax.scan(step, (xs[-1], ps[-1]), (xs[:-1], ps[:-1]), reverse=True)
    return jnp.concatenate([xsm, xs[-1:]]), jnp.concatenate([psm, ps[-1:]])


def rts_smoother(model: GyroArrayModel, z, mask=None, *, full: bool = False,
                 at_rest=None) -> FilterResult:
    """Rauch-Tung-Striebel smoothing of an offline log: the filter forward, then the backward
    pass; each estimate uses the whole log. `at_rest` as in `kalman_filter` (a zero-rate
    update is a measurement like the others, so the backward pass is unchanged)."""
    res = kalman_filter(model, z, mask, full=True, at_rest=at_rest)
    f, q, _, _ = model.discrete()
    xs, ps = _smoother_scan(f, q, res.mean, res.cov)
    return FilterResult(omega=xs[:, -1], omega_var=ps[:, -1, -1],
                        bias=_gyro_biases(xs, model.discrete()[2]),
                        mean=xs if full else None, cov=ps if full else None)
