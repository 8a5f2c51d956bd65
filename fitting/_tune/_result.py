"""The outcome of a tuning (`TuneResult`): values, intervals, the validation's candidates,
tables and JSON."""


import equinox as eqx
import jax
import numpy as np

from gyrojax import GyroArrayModel

from ._noise import IDENTIFIED_SE_LN


class TuneResult(eqx.Module):
    """Outcome of `tune_filter`.

    - `model`: the tuned `GyroArrayModel` (the chosen candidate); `start`: the model it
      started from.
    - `loss_history` (also `history`): the training loss at every evaluation (line-search
      trials and every refit included); `validation_history`: the held-out loss at each.
    - `status`: the solvers' result ("success" or why not); `steps`: iterations taken.
    - `validation`: one row per candidate (name, prior weight, whether eligible, training and
      held-out loss, the held-out loss's standard error against the best, whether within it,
      chosen);
      `chosen`: the chosen candidate's name; `blocks`: how the logs were cut.
    - `identifiable`: per parameter name (N_i, K_i, q_omega), whether the data constrain it:
      its standard error of ln(value) (`stderr_log`: the larger of the blocks' and the
      simulated logs' sandwich; inf where the loss has no curvature) below ln(2) / 2, and the
      bootstrap's as well where one was run.
    - `intervals`: per free parameter, the 95% interval (value x exp(+-1.96 s.e.), the s.e.
      measured at the last refit; given the parameters held at their start, so a held value
      that is far off biases the others beyond them);
      `bootstrap`: None, or the refits' s.e. of ln(value) and 2.5-97.5% interval.
    - `ratios`: the scale-free quantities K_i^2/N_1^2, N_i^2/N_1^2, q_omega/N_1^2, tuned and
      start, with a standard error of ln(ratio) where it is identified.
    """

    model: GyroArrayModel
    start: GyroArrayModel
    loss_history: jax.Array
    validation_history: jax.Array
    loss: str = eqx.field(static=True)
    status: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    identifiable: dict = eqx.field(static=True)
    stderr_log: dict = eqx.field(static=True)
    ratios: dict = eqx.field(static=True)
    seconds: float = eqx.field(static=True)
    intervals: dict = eqx.field(static=True)
    validation: list = eqx.field(static=True)
    chosen: str = eqx.field(static=True)
    bootstrap: dict | None = eqx.field(static=True)
    blocks: dict = eqx.field(static=True)

    @property
    def history(self) -> jax.Array:
        """`loss_history`: the loss at every evaluation."""
        return self.loss_history

    def comparison(self, unit: str = "u") -> str:
        """A Markdown table: start (Allan-derived) vs tuned, per parameter, with units (rates
        in `unit`, time in s), the 95% interval (and the bootstrap's, where run); a parameter
        the loss holds is marked "held"."""
        units = _units(unit)
        boot = (self.bootstrap or {}).get("params", {})
        head = ("| parameter | unit | start | tuned | tuned / start | identified | s.e. of ln | "
                "95% interval |" + (" bootstrap 95% |" if boot else ""))
        rows = [head, "|" + "---|" * head.count(" |")]
        for name, a, b in zip(self.names, _flat(self.start), _flat(self.model)):
            se = self.stderr_log[name]
            ident = "held" if self._held(name) else ("yes" if self.identifiable[name] else "no")
            lo, hi = self.intervals.get(name, (np.nan, np.nan))
            span = "" if not np.isfinite(lo) else f"{lo:.4g} - {hi:.4g}"
            row = (f"| {name} | {units[_kind(name)]} | {a:.4g} | {b:.4g} | {b / a:.3g} | "
                   f"{ident} | {'' if np.isnan(se) else f'{se:.3g}'} | {span} |")
            if boot:
                bb = boot.get(name)
                row += f" {bb['low']:.4g} - {bb['high']:.4g} |" if bb else " |"
            rows.append(row)
        return "\n".join(rows)

    def validation_table(self) -> str:
        """A Markdown table of the candidates scored on the held-out blocks, the chosen one
        marked (the losses in `to_json`'s loss unit; "held-out - best" against the best
        eligible one)."""
        rows = ["| candidate | training loss | held-out loss | held-out - best | its s.e. | "
                "chosen |", "|---|---|---|---|---|---|"]
        best = min(r["validation_loss"] for r in self.validation if r["eligible"])
        for r in self.validation:
            mark = "**yes**" if r["chosen"] else ("" if r["eligible"] else "not eligible")
            rows.append(f"| {r['name']} | {r['train_loss']:.6g} | {r['validation_loss']:.6g} | "
                        f"{r['validation_loss'] - best:.3g} | {r['validation_se']:.3g} | "
                        f"{mark} |")
        return "\n".join(rows)

    def ratio_table(self) -> str:
        """A Markdown table of the scale-free ratios (what tracking error can fix)."""
        rows = ["| ratio | unit | start | tuned | tuned / start | s.e. of ln |",
                "|---|---|---|---|---|---|"]
        for label, r in self.ratios.items():
            se = r["stderr_ln"]
            rows.append(f"| {label} | {_RATIO_UNITS[_kind(label)]} | {r['start']:.4g} | "
                        f"{r['tuned']:.4g} | {r['tuned'] / r['start']:.3g} | "
                        f"{'' if not np.isfinite(se) else f'{se:.3g}'} |")
        return "\n".join(rows)

    def _held(self, name: str) -> bool:
        return self.loss == "tracking" and name == "N_1"

    def to_json(self, unit: str = "u") -> dict:
        """Start and tuned value of every parameter with its unit (rates in `unit`, time in
        s) and interval, the ratios, identifiability, the validation's candidates, the
        bootstrap and the solvers' outcome; standard JSON (NaN and inf -> null)."""
        from gyrojax._io import json_number

        units = _units(unit)
        params = {}
        for name, a, b in zip(self.names, _flat(self.start), _flat(self.model)):
            params[name] = {"start": json_number(a), "tuned": json_number(b),
                            "tuned_over_start": json_number(b / a), "unit": units[_kind(name)],
                            "held": self._held(name),
                            "identifiable": bool(self.identifiable[name]),
                            "stderr_ln": json_number(self.stderr_log[name])}
        ratios = {label: {"start": json_number(r["start"]), "tuned": json_number(r["tuned"]),
                          "stderr_ln": json_number(r["stderr_ln"]),
                          "unit": _RATIO_UNITS[_kind(label)]}
                  for label, r in self.ratios.items()}
        loss_unit = {"tracking": f"({unit})^2 (mean squared rate error)",
                     "nll": f"1 per sample (sum of ln s + e^2 / s over the rows, s in ({unit})^2;"
                            " -2 ln L up to a constant)",
                     "combined": "1 (nll + weight x tracking / its start value)"}[self.loss]
        for name, (lo, hi) in self.intervals.items():
            params[name]["interval_95"] = [json_number(lo), json_number(hi)]
        boot = None
        if self.bootstrap is not None:
            boot = {"replicates": self.bootstrap["replicates"],
                    "converged": self.bootstrap["converged"],
                    "params": {k: {"stderr_ln": json_number(v["stderr_ln"]),
                                   "interval_95": [json_number(v["low"]),
                                                   json_number(v["high"])],
                                   "unit": units[_kind(k)]}
                               for k, v in self.bootstrap["params"].items()}}
        validation = [{k: (json_number(v) if isinstance(v, float) else v) for k, v in r.items()}
                      for r in self.validation]
        return {"loss": self.loss, "status": self.status, "steps": self.steps,
                "evaluations": int(self.loss_history.shape[0]), "seconds": self.seconds,
                "params": params, "ratios": ratios,
                "blocks": {**self.blocks, "unit": {"seconds": "s", "samples": "1"}},
                "validation": {"candidates": validation, "chosen": self.chosen,
                               "loss_unit": loss_unit},
                "identified_below_stderr_ln": IDENTIFIED_SE_LN,
                "bootstrap": boot,
                "loss_history": {"values": [json_number(v) for v in
                                            np.asarray(self.loss_history)],
                                 "validation": [json_number(v) for v in
                                                np.asarray(self.validation_history)],
                                 "unit": loss_unit}}


_RATIO_UNITS = {"N": "1", "K": "1/s^2", "q_omega": "1/s^4"}  # N_i^2, K_i^2, q_omega over N_1^2


def _units(unit: str) -> dict:
    return {"N": f"{unit}/sqrt(Hz)", "K": f"{unit}/s/sqrt(Hz)", "q_omega": f"({unit})^2/s^3"}


def _kind(name: str) -> str:
    """"N", "K" or "q_omega" for a parameter name (N_2) or a ratio label (K_2^2 / N_1^2)."""
    return "q_omega" if name.startswith("q_omega") else name[0]


def _flat(model: GyroArrayModel) -> np.ndarray:
    return np.r_[np.asarray(model.N), np.asarray(model.K), float(model.q_omega)]


def _names(n: int) -> tuple:
    return (*[f"N_{i + 1}" for i in range(n)], *[f"K_{i + 1}" for i in range(n)], "q_omega")


def _ratios(start, tuned, names, ident, free, covs):
    """Scale-free quantities relative to N_1^2, start and tuned, with s.e. of ln(ratio): the
    larger over the covariances `covs` (the blocks' and the simulated logs')."""
    n = start.n_gyros
    a, b = _flat(start), _flat(tuned)
    pos = {i: j for j, i in enumerate(np.flatnonzero(free))}
    out = {}
    for i in range(1, 2 * n + 1):
        name = names[i]
        label = f"{name}^2 / N_1^2"
        va, vb = a[i] ** 2 / a[0] ** 2, b[i] ** 2 / b[0] ** 2
        if name == "q_omega":
            label, va, vb = "q_omega / N_1^2", a[i] / a[0] ** 2, b[i] / b[0] ** 2
        w = np.zeros(len(pos))
        if i in pos:
            w[pos[i]] = 1.0 if name == "q_omega" else 2.0
        if 0 in pos:
            w[pos[0]] -= 2.0
        # a ratio to a free N_1 is known only where N_1 is identified too
        known = ident[name] and (0 not in pos or ident[names[0]])
        se = float(np.sqrt(max(max(w @ c @ w for c in covs), 0.0))) if known else float("nan")
        out[label] = {"start": float(va), "tuned": float(vb),
                      "stderr_ln": se if np.isfinite(se) else float("nan")}
    return out


def _bootstrap_summary(boot, free_names) -> dict:
    """Per free parameter: the bootstrap's s.e. of ln(value) and its 2.5-97.5% interval."""
    phis = boot["phi"]
    lo, hi = np.percentile(phis, [2.5, 97.5], axis=0)
    return {"replicates": int(phis.shape[0]),
            "converged": int(np.sum(boot["converged"])),
            "params": {name: {"stderr_ln": float(boot["se"][j]), "low": float(np.exp(lo[j])),
                              "high": float(np.exp(hi[j]))}
                       for j, name in enumerate(free_names)}}
