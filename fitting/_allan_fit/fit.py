"""`fit_allan`: the stages of a fit, channel by channel in one batch. Stage 1 fits every
candidate with independent weights; stage 2 refits them by GLS under the weights of a
model, iterated until the pick is a model its weights came from (`weights`, `select`);
where the residuals reject the model, the discrepancy fit (`misspecified`); then each
channel's intervals, bounds and model average (`intervals`, `select`).
"""

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri, polygamma

from gyrojax import AllanVariance, NoiseParams, estimator_covariance
from gyrojax._allan import check_allan
from gyrojax._args import check_fs, real
from gyrojax._noise import TERMS

from .candidates import (
    _candidate_masks,
    _markov_tangent,
    _markov_twins,
    _middle_cutoff,
    _middle_tau,
    _tangent_start,
    _term_mask,
    _unresolved_markov,
)
from .intervals import _f0_lower_bound, _interval, _param_cov, _profile_intervals, _upper_bounds
from .misspecified import (
    _MISFIT_MEDIAN,
    _ROBUST_ROUNDS,
    _discrepancy_correlation,
    _discrepancy_variance,
    _discrepancy_weights,
    _is_misspecified,
    _raw_residuals,
    _sandwich_cov,
)
from .model import (
    _F0,
    _G,
    _N_THETA,
    _TC,
    _TERM_IDX,
    _design,
    _log_avar_compiled,
    _params_from_theta,
)
from .result import AllanFit, FitError
from .select import (
    _better_start,
    _candidates,
    _model_average,
    _rate_walk_widened,
    _select,
    _selection_widened,
)
from .solve import _solve_all
from .weights import _bucket, _pad_w, _pad_y, _whitening

_FEW_CANDIDATES = 2  # up to this many candidates (the terms given), _EXTRA_CUTOFFS starts more


_EXTRA_CUTOFFS = 4


_WEIGHT_ROUNDS = 4  # at most this many weight models per fit (almost always 1 or 2)
_TWIN_ROUNDS = 2  # and this many more for a Gauss-Markov pick's twins


def _fit_all(allan, masks, fs, d, confidence, criterion):
    tau = np.asarray(allan.tau)
    avar = np.asarray(allan.avar).reshape(len(tau), -1).T  # (C, n_tau)
    edf = np.asarray(allan.edf).reshape(len(tau), -1).T
    n_ch, n_tau = avar.shape
    n_pad = d.tau.shape[0]
    penalty = {"bic": math.log(n_tau), "aic": 2.0}[criterion]
    k_free = masks.sum(axis=1)  # the terms, f0 where fitted, Tc with G
    # when selecting, a Gauss-Markov candidate whose Tc is outside the taus is its white-noise
    # or random-walk twin and is left to that one; told the terms, it stands, unresolved
    exclude_unresolved_markov = len(masks) > _FEW_CANDIDATES
    feasible = k_free + 1 <= n_tau
    if not feasible.any():
        raise FitError(f"{n_tau} taus are too few to fit any candidate model")
    # Starts per candidate and channel. Stage 1: each term at 1/2 and 1/10 of its tangent
    # value (and, with few candidates, more cutoffs). Stage 2: stage 1's solution and the
    # nested start (see below), in the same number of solves.
    start = np.stack([_tangent_start(tau, a) for a in avar])  # (C, 8)
    # the two starts' cutoffs: at the curve's minimum, and at the geometric middle of the taus
    # below it. A cutoff of 0.1 Hz put the minimum of one log at 2600 s (the bias instability
    # rolled off into white noise long before the random walk rose): every start from
    # 1/2600 s fell into a basin with f0 at 3e-4 Hz (chi^2 446 against 45 at the truth), and
    # a fit told the terms had no other candidate to recover from it.
    cutoffs = [start[:, 5], np.array([_middle_cutoff(tau, a) for a in avar])]
    # the Gauss-Markov correlation times likewise: at the curve's minimum and at the middle
    # of the taus below it (each with G at its tangent for that Tc)
    times = [np.exp(start[:, _TC]), np.array([_middle_tau(tau, a) for a in avar]) / 1.9]
    scales = [0.5, 0.1]
    if len(masks) <= _FEW_CANDIDATES:
        # with the terms given there are no other candidates to lead the weights to a better
        # basin (in another log of (b) both starts ran f0 to fs/2, chi^2 422 against 30):
        # more cutoffs, spread over the taus, at a small cost with so few candidates
        for t_k in np.geomspace(tau[0], tau[-1], _EXTRA_CUTOFFS):
            cutoffs.append(np.full(n_ch, -math.log(math.pi * t_k)))
            times.append(np.full(n_ch, t_k / 1.9))
            scales.append(0.5)
    scaled = []
    for scale, f0, tc in zip(scales, cutoffs, times):
        s_k = start + math.log(scale)
        s_k[:, 5] = f0
        s_k[:, _TC] = np.log(tc)
        s_k[:, _G] = [_markov_tangent(tau, a, t) + math.log(scale) for a, t in zip(avar, tc)]
        scaled.append(np.repeat(s_k[:, None], len(masks), 1))
    theta0 = np.concatenate(scaled, axis=1)
    all_masks = jnp.asarray(np.tile(masks, (len(scales), 1)))

    def run(w, y, theta0, masks_run=all_masks):
        theta, chi2, r, jac, ok = _solve_all(jnp.asarray(theta0), masks_run, y, w, d)
        if exclude_unresolved_markov:
            ok = ok & ~_unresolved_markov(theta, np.asarray(masks_run), d, jac, chi2, n_tau)
        best, bic = _select(chi2, ok, feasible, k_free, penalty)
        return dict(best=best, bic=bic, theta=theta, chi2=chi2, ok=ok, r=r, jac=jac)

    # Stage 1: each tau on its own, with the EDF of the measured curve's noise type.
    y = jnp.asarray(_pad_y(np.stack([np.log(avar), edf], axis=1), n_pad))  # (C, 2, n_pad)
    w_diag = jnp.asarray(_pad_w(np.broadcast_to(np.eye(n_tau), (n_ch, n_tau, n_tau)), n_pad))
    first = run(w_diag, y, theta0)
    all_masks_np = np.asarray(all_masks)
    nc = len(masks)
    # Stage 2: GLS under the exact EDFs and correlations of the estimates for one model, at
    # first stage 1's pick. Those weights depend on the model, and a wrong one (stage 1 treats
    # the taus as independent and can overfit the long taus) misweighs every candidate, so the
    # weight model is iterated: while the pick is not a model the weights already came from,
    # the weights are recomputed under it. Each weight model is scored under its own
    # covariance by the Gaussian likelihood of the ln AVAR estimates plus the penalty,
    # chi^2 + ln det Cov + k penalty. The fit is the best-scoring self-consistent one: a
    # weight model that is also the pick under its own weights. One whose own weights prefer
    # another model (in logs of benchmark (b), N + B, whose weights favour N + B + K by 16 in
    # BIC) can still score best, as its covariance is smaller at the long taus; only when no
    # weight model is self-consistent is the best of all taken.
    warm = theta0.copy()
    stage1 = np.take_along_axis(first["theta"], _better_start(first["chi2"], first["ok"], nc)[0][
        ..., None], axis=1)  # each candidate's best stage-1 solution
    warm[:, :nc] = np.where(np.isfinite(stage1), stage1, theta0[:, :nc])
    # The nested start: the weight model's own fit, with the terms it lacks at 1/10 of their
    # tangent value. Starts from the tangent values alone can all fall into a basin where a
    # rising term took over the curve (K large, B and f0 collapsed: chi^2 536 against 44 in a
    # log of benchmark (b)), and the better model then never gets its own weights.
    tenth = scaled[1][:, 0]  # stage 1's second start: each term at 1/10 of its tangent value
    ch = np.arange(n_ch)
    model = [int(first["best"][c] % nc) if np.isfinite(first["bic"][c]) else None
             for c in range(n_ch)]
    model_theta = first["theta"][ch, first["best"]]
    # channel -> {candidate: (score, iteration, self-consistent)}
    scored = [{} for _ in range(n_ch)]
    # channel -> (padded W, padded y, ln det) under its current weight model; a channel whose
    # model did not change keeps its weights (estimator_covariance is the costly part)
    weights = [(np.asarray(w_diag[c]), np.asarray(y[c]), 0.0) if model[c] is None else None
               for c in range(n_ch)]

    def weights_of(c, m, theta_m):
        """(padded W, padded y, ln det) of the estimates' covariance under model m."""
        p_m = _params_from_theta(jnp.asarray(theta_m), jnp.asarray(masks[m]))
        edf_model, cov_ln = _estimates_covariance(p_m, allan, tau, fs)
        w_c, logdet = _whitening(np.asarray(cov_ln), np.asarray(edf_model))
        return (_pad_w(w_c, n_pad),
                _pad_y(np.stack([np.log(avar[c]), np.asarray(edf_model)]), n_pad), logdet)

    def nested(c, m, theta_m):
        return np.where(masks[m] > 0.5, theta_m, tenth[c])

    def own_score(c, m, theta_m, w_m):
        """Candidate m's score under its own weights w_m, from the two starts a round would
        give it (stage 1's solution and the nested one): the solve of m alone."""
        starts = np.stack([warm[c, m], nested(c, m, theta_m)])[None]
        _, chi2_m, _, _, ok_m = _solve_all(jnp.asarray(starts), jnp.asarray(masks[[m, m]]),
                                           jnp.asarray(w_m[1][None]), jnp.asarray(w_m[0][None]),
                                           d)
        return float(np.min(np.where(ok_m, chi2_m, np.inf))) + w_m[2] + k_free[m] * penalty

    stale = [True] * n_ch  # channels whose weight model changed since their last solve
    rounds = []
    for it in range(_WEIGHT_ROUNDS + _TWIN_ROUNDS):
        # only the channels whose weight model changed are solved again: the others' solves
        # under unchanged weights and starts are the last round's
        todo = np.flatnonzero(stale)
        for c in todo:
            if weights[c] is None:
                weights[c] = weights_of(c, model[c], model_theta[c])
        w_gls, y_gls, logdet = zip(*weights)
        for c in range(n_ch):
            if model[c] is not None:
                warm[c, nc:] = nested(c, model[c], model_theta[c])
        solved = run(jnp.asarray(np.stack([w_gls[c] for c in todo])),
                     jnp.asarray(np.stack([y_gls[c] for c in todo])), warm[todo])
        out = {k: np.array(rounds[-1][k]) for k in solved} if rounds else solved
        for k in solved:
            out[k][todo] = solved[k]
        out["w"], out["y"] = w_gls, y_gls
        rounds.append(out)
        stale = [False] * n_ch
        settled = True
        for c in range(n_ch):
            if model[c] is None:
                continue
            m = model[c]
            own = _better_start(out["chi2"][c], out["ok"][c], nc)[1][m]
            new_pick = int(out["best"][c] % nc)
            scored[c].setdefault(m, (own + logdet[c] + k_free[m] * penalty, it, new_pick == m))
            if np.isfinite(out["bic"][c]) and new_pick not in scored[c]:
                model[c], model_theta[c] = new_pick, out["theta"][c, out["best"][c]]
                weights[c], stale[c] = None, True
                settled = False
            elif exclude_unresolved_markov:
                # a Gauss-Markov pick is scored against its twins under their own weights:
                # its flexibility fits any weights' curve, so they rarely become the pick
                # (in 2 of 50 ARW + RRW logs N + G stood, N + K scoring 20 lower). A twin is
                # first solved alone under its weights; only one that scores below the best
                # self-consistent model, so could become the fit, gets a round of every
                # candidate under them (to tell whether it is self-consistent)
                start_of = _better_start(out["chi2"][c], out["ok"][c], nc)[0]
                for t in _markov_twins(masks, new_pick):
                    if t in scored[c] or not out["ok"][c][start_of[t]]:
                        continue
                    theta_t = out["theta"][c, start_of[t]]
                    w_t = weights_of(c, t, theta_t)
                    score = own_score(c, t, theta_t, w_t)
                    best_consistent = min((v[0] for v in scored[c].values() if v[2]),
                                          default=np.inf)
                    if score >= best_consistent:
                        scored[c][t] = (score, None, False)  # cannot be the fit
                        continue
                    model[c], model_theta[c] = t, theta_t
                    weights[c], stale[c] = w_t, True
                    settled = False
                    break
        if settled:
            break
    # each channel's fit: its best-scoring (self-consistent) weight model, from the round that
    # used its weights
    chosen = []
    for c in range(n_ch):
        finite = {m: v for m, v in scored[c].items() if np.isfinite(v[0]) and v[1] is not None}
        if not finite:
            chosen.append((0, int(rounds[0]["best"][c])))
            continue
        finite = {m: v for m, v in finite.items() if v[2]} or finite
        m, (_, it, _) = min(finite.items(), key=lambda kv: kv[1][0])
        pick, _ = _better_start(rounds[it]["chi2"][c], rounds[it]["ok"][c], nc)
        chosen.append((it, int(pick[m])))

    def from_chosen(key):
        return np.stack([rounds[it][key][c] for c, (it, _) in enumerate(chosen)])

    best = np.array([b for _, b in chosen])
    theta_all, chi2_all, ok_all, jac_all = (from_chosen(k) for k in ("theta", "chi2", "ok", "jac"))
    theta, chi2, r, jac = (a[ch, best] for a in (theta_all, chi2_all, from_chosen("r"), jac_all))
    chi2 = np.where(ok_all[ch, best], chi2, np.inf)
    w_gls, y = jnp.asarray(from_chosen("w")), jnp.asarray(from_chosen("y"))
    # Misspecified channels: refit every candidate with independent weights 1 / (sd^2 + t^2),
    # t^2 the model discrepancy (Paule-Mandel) of the pick, until pick and t^2 settle
    gls_chi2 = chi2.copy()
    dof_gls = [max(n_tau - int(k_free[best[c] % nc]), 1) for c in range(n_ch)]
    mis = [bool(np.isfinite(chi2[c])) and _is_misspecified(r[c][:n_tau], chi2[c], dof_gls[c])
           for c in range(n_ch)]
    t2 = np.zeros(n_ch)
    w_fit = np.asarray(w_gls).copy()
    mis_ch = [c for c in range(n_ch) if mis[c]]
    if mis_ch:
        sd = {c: np.sqrt(np.asarray(polygamma(1, 0.5 * np.asarray(y[c][1][:n_tau]))))
              for c in mis_ch}
        for c in mis_ch:
            e = _raw_residuals(theta[c], all_masks_np[best[c]], y[c], d, n_tau)
            t2[c] = _discrepancy_variance(e, sd[c], int(k_free[best[c] % nc]))
        # one start per candidate, its best GLS solution: the discrepancy fit moves the
        # weights, not the basins, and half the solves
        def best_starts():
            return np.stack([np.take_along_axis(theta_all[c], _better_start(
                chi2_all[c], ok_all[c], nc)[0][:, None], axis=0) for c in mis_ch])

        starts = best_starts()
        for _ in range(_ROBUST_ROUNDS):
            w_r = np.stack([_discrepancy_weights(sd[c], t2[c], n_pad) for c in mis_ch])
            out = run(jnp.asarray(w_r), y[np.asarray(mis_ch)], starts, jnp.asarray(masks))
            settled = True
            for k, c in enumerate(mis_ch):
                b = int(out["best"][k])  # < nc: candidate b, the first start slot's mask
                e = _raw_residuals(out["theta"][k, b], all_masks_np[b], y[c], d, n_tau)
                new_t2 = _discrepancy_variance(e, sd[c], int(k_free[b % nc]))
                if b % nc != best[c] % nc or abs(new_t2 - t2[c]) > 1e-2 * max(t2[c], 1e-12):
                    settled = False
                best[c], t2[c] = b, new_t2
                # in the first start slot; the other slots hold no solution
                chi2_all[c] = np.inf
                ok_all[c] = False
                theta_all[c, :nc], chi2_all[c, :nc], ok_all[c, :nc], jac_all[c, :nc] = (
                    out["theta"][k], out["chi2"][k], out["ok"][k], out["jac"][k])
                theta[c], chi2[c], r[c], jac[c] = (out["theta"][k, b], out["chi2"][k, b],
                                                   out["r"][k, b], out["jac"][k, b])
            starts = best_starts()
            if settled:
                break
        # the weights the profiles and bounds below refit under: the final t^2's
        for c in mis_ch:
            w_fit[c] = _discrepancy_weights(sd[c], t2[c], n_pad)
    w_gls = jnp.asarray(w_fit)
    bic = chi2 + k_free[best % nc] * penalty  # under the fit's own weights
    requested = masks.max(axis=0) > 0.5
    z = float(ndtri(0.5 + confidence / 2.0))
    fits = []
    for c in range(n_ch):
        if not np.isfinite(chi2[c]):
            slope = np.diff(np.log(avar[c])) / np.diff(np.log(tau))
            why = (": its Allan variance rises as tau^2 at every tau, a ramp without noise (a "
                   "time or counter column?)" if np.allclose(slope, 2.0, atol=1e-6) else "")
            fits.append(FitError(f"channel {c}: no candidate model converged{why}"))
            continue
        mask = all_masks_np[best[c]]
        active = mask > 0.5
        cov_active, dof = _param_cov(jac[c], active, chi2[c], n_tau)
        cov = np.zeros((_N_THETA, _N_THETA))
        if mis[c]:
            # intervals of the discrepancy fit: Wald, from the sandwich covariance under the
            # estimates' own correlation and the discrepancy's
            p_c = _params_from_theta(jnp.asarray(theta[c]), jnp.asarray(mask))
            _, cov_ln = _estimates_covariance(p_c, allan, tau, fs)
            sd_c = sd[c]
            v = sd_c * sd_c + t2[c]
            e = _raw_residuals(theta[c], mask, y[c], d, n_tau)
            corr_delta = _discrepancy_correlation(e, v, np.log(tau))
            cov_active = _sandwich_cov(np.asarray(jac[c])[:n_tau], active, v,
                                       np.asarray(cov_ln), t2[c], corr_delta)
            cov[np.ix_(active, active)] = cov_active
            lo, hi = _interval(theta[c], cov, active, z)
        else:
            cov[np.ix_(active, active)] = cov_active
            lo, hi = _profile_intervals(theta[c], cov, mask, y[c], w_gls[c], d, chi2[c], dof, z)
        cands = _candidates(theta_all[c], chi2_all[c], ok_all[c], jac_all[c], all_masks_np,
                            feasible, k_free, penalty, n_tau)
        lo, hi = _selection_widened(theta[c], lo, hi, active, cands)
        if not mis[c]:
            lo, hi = _rate_walk_widened(lo, hi, mask, requested, (theta_all[c], chi2_all[c],
                                        ok_all[c], jac_all[c]), masks, feasible, n_tau, z, tau)
        m_j = jnp.asarray(mask)
        est, low, high = (_params_from_theta(jnp.asarray(t), m_j) for t in (theta[c], lo, hi))
        f0_resolved = bool(active[5]) and not (d.discrete and hi[5] >= math.log(fs / 2))
        if not f0_resolved and active[2]:
            bound = _f0_lower_bound(theta[c], mask, y[c], w_gls[c], d, chi2[c], confidence,
                                    tau, fs)
            est = eqx.tree_at(lambda p: p.f0, est, jnp.asarray(jnp.inf))
            low = eqx.tree_at(lambda p: p.f0, low, jnp.asarray(bound))
            high = eqx.tree_at(lambda p: p.f0, high, jnp.asarray(jnp.inf))
            cov[5, :] = cov[:, 5] = 0.0
        # Tc is resolved where the data bracket it: the estimate inside the taus and its
        # interval finite (a Tc beyond them makes the term a random walk or a white noise)
        tc_resolved = bool(active[_G]) and bool(
            tau[0] <= float(est.Tc) <= tau[-1] and np.isfinite(hi[_TC]) and np.isfinite(lo[_TC]))
        upper = _upper_bounds(theta[c], mask, requested, y[c], w_gls[c], d, chi2[c], dof, z,
                              start[c], high)
        averaged, tc_averaged = _model_average(cands, z)
        if tc_averaged is None:  # no candidate with G carries weight: Tc as in params
            tc_averaged = (est.Tc, low.Tc, high.Tc)
        avg, avg_low, avg_high = (NoiseParams(**dict(zip(TERMS, v)), f0=float(f), Tc=float(t))
                                  for v, f, t in zip(averaged, (est.f0, low.f0, high.f0),
                                                     tc_averaged))
        log_miss = np.abs(np.asarray(_log_avar_compiled(jnp.asarray(theta[c]), m_j, d))[:n_tau]
                          - np.log(avar[c]))
        med, worst = float(np.median(log_miss)), float(np.max(log_miss))
        status = "success"
        if mis[c]:
            status = (f"success (the model is not the curve's: chi^2/dof {gls_chi2[c]:.3g}/"
                      f"{dof_gls[c]} under the estimates' own covariance; fitted with "
                      f"independent weights and a model discrepancy of {math.sqrt(t2[c]):.2g} "
                      f"in ln AVAR, sandwich intervals)")
        if med > _MISFIT_MEDIAN:
            status = (f"misfit: the model misses the curve by a median {med:.2f} (largest "
                      f"{worst:.2f}) in ln AVAR; no combination of the terms "
                      f"{'+'.join(TERMS)} describes it")
        fits.append(AllanFit(
            params=est, ci_low=low, ci_high=high, upper=upper, averaged=avg,
            averaged_low=avg_low, averaged_high=avg_high, cov_log=jnp.asarray(cov),
            residuals=jnp.asarray(r[c][:n_tau]), tau=jnp.asarray(tau),
            avar=jnp.asarray(avar[c]),
            chi2=float(gls_chi2[c]), dof=dof, bic=float(bic[c]),
            terms=tuple(t for t, i in zip(TERMS, _TERM_IDX) if active[i]),
            f0_resolved=f0_resolved, tc_resolved=tc_resolved,
            status=status, confidence=confidence, fs=fs, discrete=d.discrete,
            misspecified=mis[c], discrepancy=math.sqrt(t2[c]), median_abs_log=med,
            max_abs_log=worst))
    return fits


def _estimates_covariance(params, allan: AllanVariance, tau, fs):
    """The EDFs and the covariance of ln AVAR at `tau` under `params` for a gap-free log of
    `allan.n_samples` (`estimator_covariance`), each point's share scaled by the windows it
    sums: a log with dropouts whose skipped points sum a fraction f of the windows has
    variances about 1 / f as large (conservative where the windows kept fall in runs apart,
    which are less correlated) and EDFs f as large."""
    _, edf, cov = estimator_covariance(params, tau * fs, allan.n_samples, fs)
    if allan.windows is None:
        return edf, cov
    kept = jnp.asarray(allan.window_fraction)
    scale = 1.0 / jnp.sqrt(kept)
    return edf * kept, cov * scale[:, None] * scale[None, :]


def filtered_prefix(allan: AllanVariance) -> int:
    """Number of leading taus bent by a sensor's internal low-pass filter.

    Below a filter's time constant white noise averages less than N^2/tau: the ADEV curve starts
    shallower than the -1/2 slope and only then steepens to it (no model term is shallower than
    -1/2 at the shortest taus while steeper ones follow). The leading taus whose local slope
    is above -0.4, when a slope of -0.4 or steeper follows within the first decade, are those.
    """
    tau = np.asarray(allan.tau)
    la = np.log(np.asarray(allan.avar).reshape(len(tau), -1)).mean(axis=1)
    if len(tau) < 4:
        return 0
    slope = np.gradient(la, np.log(tau)) / 2.0  # ADEV slope
    decade = tau <= 10.0 * tau[0]
    steep = np.flatnonzero((slope <= -0.4) & decade)
    if steep.size == 0 or steep[0] == 0:
        return 0
    return int(steep[0])


def _without_vanished(fit, allan, channel, terms, fs, d, confidence, criterion, fit_f0):
    """A fit told its terms whose every solve failed, redone by selecting among subsets of
    those terms. A told term the data do not support at all (a random walk that never rises
    above the other terms within the log) drifts towards 0 along a flat direction, and its
    solve is stopped unconverged (`_continue_passes`): the smaller model stands for it, and
    told the terms there was none. The status names the terms left out; `upper` bounds them."""
    if not (isinstance(fit, FitError) and "no candidate model converged" in str(fit)
            and len(terms) > 1):
        return fit
    one = allan.channel(channel) if np.ndim(allan.avar) == 2 else allan
    try:
        redo = _fit_all(one, _candidate_masks(terms, fit_f0), fs, d, confidence, criterion)[0]
    except FitError:
        return fit
    if not isinstance(redo, AllanFit):
        return fit
    left = [t for t in terms if t not in redo.terms]
    if not left:
        return redo
    note = (f"told {', '.join(terms)}: the data do not support {', '.join(left)} (its fit "
            "drifted to 0), so the terms were selected among those told; `upper` bounds it")
    rest = redo.status[len("success"):].strip().removeprefix("(").removesuffix(")")
    if redo.status.startswith("success"):
        status = f"success ({note}{'; ' + rest if rest else ''})"
    else:
        status = f"{redo.status} ({note})"
    return dataclasses.replace(redo, status=status)


def check_terms(terms) -> tuple:
    """`terms` as a tuple of names from TERMS, or a clear error."""
    if isinstance(terms, str) or not isinstance(terms, (tuple, list)):
        raise TypeError(f"`terms` must be a tuple of names from {TERMS}, got {terms!r}")
    terms = tuple(terms)
    bad = [t for t in terms if t not in TERMS]
    if bad or not terms:
        raise ValueError(f"`terms` must be a non-empty subset of {TERMS}, got {terms}")
    return terms


def fit_allan(
    allan: AllanVariance,
    terms=("Q", "N", "B", "K", "R", "G"),
    fs: float | None = None,
    *,
    select: bool = True,
    tau_min="auto",
    criterion: str = "bic",
    fit_f0: bool = True,
    continuous: bool = False,
    confidence: float = 0.95,
    throw: bool = True,
):
    """Fit the Allan-variance noise model to a measured Allan variance.

    **Arguments:**

    - `allan`: an `AllanVariance` (one or several channels).
    - `terms`: the candidate terms. With `select=True` (default) every subset is fitted and the
      one with the lowest BIC kept; with `select=False` exactly these terms are fitted (where
      the data do not support one of them at all, its fit drifting to 0, the fit selects
      among the told terms instead of failing and its status names the term left out).
    - `fs`: sample rate [Hz] of the discrete-time model; default `allan.fs`.
    - `criterion`: the information criterion of the term selection, `"bic"` (penalty ln n_tau
      per parameter) or `"aic"` (2 per parameter: keeps weakly supported terms more often).
    - `tau_min`: shortest tau [s] to fit; `"auto"` drops the taus bent by a sensor's internal
      filter (`filtered_prefix`), `None` fits every tau.
    - `fit_f0`: also try the bias instability with a fitted cutoff f0.
    - `continuous`: fit the continuous-time formulas instead of the exact sampled-data ones.
    - `confidence`: level of the parameter intervals (default 95%).
    - `throw`: raise `FitError` on a failed fit (else report it in `status`).

    **Returns:**

    An `AllanFit`, or a list of them (one per channel) for a multi-channel `allan`.
    """
    check_allan(allan)
    fs = check_fs(allan.fs if fs is None else fs)
    m = np.asarray(allan.tau) * fs
    if np.any(np.abs(m - np.round(m)) > 1e-6 * m) or np.any(m < 0.5):
        raise ValueError(f"`fs` = {fs:g} Hz does not match the Allan variance's taus (tau * fs "
                         f"must be whole cluster sizes; it was computed at {allan.fs:g} Hz)")
    terms = check_terms(terms)
    confidence = real(confidence, "confidence", "a number in (0, 1)", lambda v: 0 < v < 1)
    if criterion not in ("bic", "aic"):
        raise ValueError(f"`criterion` must be 'bic' or 'aic', got {criterion!r}")
    if select:
        masks = _candidate_masks(terms, fit_f0)
    else:
        full = _term_mask(terms)
        masks = [full]
        if fit_f0 and "B" in terms:
            with_f0 = full.copy()
            with_f0[_F0] = 1.0
            masks.append(with_f0)
        masks = np.array(masks)
    skip = 0
    if tau_min == "auto":
        skip = filtered_prefix(allan)
    elif tau_min is not None:
        tau_min = real(tau_min, "tau_min", "a number of seconds or 'auto'")
        skip = int(np.searchsorted(np.asarray(allan.tau), float(tau_min) * (1 - 1e-9)))
        if skip >= len(allan.tau):
            raise ValueError(f"`tau_min` = {tau_min:g} s leaves no taus (the longest is "
                             f"{float(allan.tau[-1]):g} s)")
    why = "internal filtering" if tau_min == "auto" else "tau_min"
    if skip:
        allan = allan.taus_from(skip)
    # the tau grid padded to a multiple of 32 (repeating the last tau, with zero weight): logs
    # of different lengths share one compiled fit
    n_pad = _bucket(len(allan.tau))
    d = _design(np.pad(np.asarray(allan.tau), (0, n_pad - len(allan.tau)), mode="edge"), fs,
                not continuous)
    try:
        fits = _fit_all(allan, masks, fs, d, confidence, criterion)
    except FitError as e:
        fits = [e] * allan.n_channels
    if not select:
        fits = [_without_vanished(fit, allan, i, terms, fs, d, confidence, criterion, fit_f0)
                for i, fit in enumerate(fits)]
    for i, fit in enumerate(fits):
        if skip and isinstance(fit, AllanFit):
            note = f"{skip} short taus below {float(allan.tau[0]):g} s excluded: {why}"
            if fit.status == "success":
                status = f"success ({note})"
            elif fit.status.startswith("success ("):
                status = f"success ({note}; {fit.status[len('success ('):]}"
            else:
                status = f"{fit.status} ({note})"
            fits[i] = dataclasses.replace(fit, status=status)
        if isinstance(fit, FitError):
            if throw:
                raise fit
            fits[i] = fit.args[0]
    return fits if np.ndim(allan.avar) == 2 else fits[0]
