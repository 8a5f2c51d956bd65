"""Reference implementations the tests compare against."""

import numpy as np


def brute_force_avar(rate: np.ndarray, fs: float, m: int) -> float:
    """The paper's eq. (4), term by term, from theta_k = dt * sum_{i<=k} rate_i (theta_0 = 0)."""
    dt = 1.0 / fs
    theta = np.concatenate([[0.0], np.cumsum(rate) * dt])
    tau = m * dt
    n_terms = len(theta) - 2 * m
    total = 0.0
    for k in range(n_terms):
        total += (theta[k + 2 * m] - 2.0 * theta[k + m] + theta[k]) ** 2
    return total / (2.0 * tau**2 * n_terms)


def sampled_random_walk_avar(m: int, k_rrw: float, dt: float) -> float:
    """Expected AVAR at cluster size m of b_k = b_{k-1} + K sqrt(dt) w_k, by exact linear algebra.

    The second difference of theta is a linear combination of the driving w's; its variance is
    the squared norm of the coefficient vector (stationary increments, so any k will do).
    """
    n = 3 * m + 2
    # rate_j = K sqrt(dt) sum_{i<=j} w_i ; theta_k = dt sum_{j<=k} rate_j
    rate_coef = np.tril(np.ones((n, n))) * k_rrw * np.sqrt(dt)
    theta_coef = np.vstack([np.zeros(n), np.cumsum(rate_coef, axis=0) * dt])
    k = 1
    d = theta_coef[k + 2 * m] - 2.0 * theta_coef[k + m] + theta_coef[k]
    return float(d @ d) / (2.0 * (m * dt) ** 2)


def extended_precision_filter(model, z: np.ndarray) -> np.ndarray:
    """Filtered means (T, N + 1) of a textbook Kalman filter (Joseph-form covariance) on the
    model's discrete matrices in numpy's extended precision (80-bit long double on x86-64:
    rounding 1e-19, three digits below float64's), the reference that shows how close a
    float64 filter gets. Where numpy's long double is float64 (arm64 macOS, Windows) it is only
    another float64 filter. numpy's solvers stop at float64, so the gain comes from a
    Gauss-Jordan elimination written out."""
    ld = np.longdouble
    f, q, h, r = (np.asarray(a).astype(ld) for a in model.discrete())
    n = z.shape[1]
    x, p = np.asarray(model.x0).astype(ld), np.asarray(model.P0).astype(ld)
    eye = np.eye(n + 1, dtype=ld)
    xs = np.empty((len(z), n + 1), ld)
    for k, zk in enumerate(np.asarray(z).astype(ld)):
        s, hp = h @ p @ h.T + r, h @ p
        for i in range(n):  # S^-1 H P = K^T
            hp[i] /= s[i, i]
            s[i] /= s[i, i]
            col = s[:, i].copy()
            col[i] = 0
            hp -= np.outer(col, hp[i])
            s -= np.outer(col, s[i])
        gain = hp.T
        x = x + gain @ (zk - h @ x)
        a = eye - gain @ h
        p = a @ p @ a.T + gain @ r @ gain.T
        xs[k] = x
        x, p = f @ x, f @ p @ f.T + q
    return xs.astype(np.float64)


def brute_force_avar_with_dropouts(rate: np.ndarray, present: np.ndarray, fs: float,
                                   m: int) -> tuple[float, int]:
    """Eq. (4) over the windows k whose 2m samples rate[k .. k + 2m - 1] are all present:
    (the AVAR, the windows used). Each window's second difference is the difference of its
    two cluster means, taken from the samples themselves (no phase, no mean removed)."""
    total, used = 0.0, 0
    for k in range(len(rate) - 2 * m + 1):
        if present[k:k + 2 * m].all():
            d = rate[k + m:k + 2 * m].mean() - rate[k:k + m].mean()
            total += d * d
            used += 1
    return (total / (2.0 * used) if used else float("nan")), used


def interpolate_dropouts(x: np.ndarray, present: np.ndarray, which=None) -> np.ndarray:
    """(T, C) `x` with each run of missing samples (those of `which` only, where given)
    replaced by the straight line between the present samples on either side (np.interp)."""
    at = np.flatnonzero(present)
    out = np.array(x, dtype=np.float64, copy=True)
    gaps = np.flatnonzero(~present if which is None else which)
    for j in range(out.shape[1]):
        out[gaps, j] = np.interp(gaps, at, out[at, j])
    return out


def clean_windows(present: np.ndarray, ms) -> np.ndarray:
    """For each m, the windows k = 0 .. T - 2m whose 2m samples are all present, counted
    window by window (from the running count of missing samples)."""
    missing = np.r_[0, np.cumsum(~present)]
    return np.array([np.sum(missing[2 * m:] - missing[: -2 * m] == 0) for m in ms])


def numpy_kalman_filter(model, z, mask=None, at_rest=None):
    """Textbook covariance-form Kalman filter on the same discrete matrices. A sample at rest
    adds the row e^T of the rate (the last state) to H, measuring 0 with no noise, in one
    joint update."""
    f, q, h, r = (np.asarray(a) for a in model.discrete())
    n, d = z.shape[1], f.shape[0]
    x, p = np.asarray(model.x0).copy(), np.asarray(model.P0).copy()
    xs, ps = [], []
    for k in range(len(z)):
        keep = np.ones(n, bool) if mask is None else mask[k]
        hk, rk, zk = h[keep], r[np.ix_(keep, keep)], z[k, keep]
        if at_rest is not None and at_rest[k]:
            hk = np.vstack([hk, np.eye(d)[-1]])
            rk = np.pad(rk, ((0, 1), (0, 1)))
            zk = np.r_[zk, 0.0]
        if len(zk):
            s = hk @ p @ hk.T + rk
            gain = p @ hk.T @ np.linalg.inv(s)
            x = x + gain @ (zk - hk @ x)
            p = p - gain @ hk @ p
        xs.append(x.copy())
        ps.append(p.copy())
        x, p = f @ x, f @ p @ f.T + q
    return np.array(xs), np.array(ps)
