"""Learned noise tuning: the array filter's noise parameters refined by gradient descent through
the filter, on a rate-table log with a known true rate (tracking error) or on the innovations
alone (likelihood).

Parameters are theta = (ln N_1..N_N, ln K_1..K_N, ln q_omega): every iterate is a valid model.

Scale. The tracking loss only sees the filter's gains, and the gains are unchanged when Q, R
(and P0, which is held) are scaled together: tracking error fixes ratios, not the scale. With
`loss="tracking"` the first gyro's N is therefore held at its starting value and the
identifiable quantities are the ratios to it (K_i^2 / N_1^2, N_i^2 / N_1^2, q_omega / N_1^2).
The innovation likelihood (`loss="nll"`) fixes the absolute scale as well.

Generalisation. A tuning that lowers the loss on its log can still do worse on the next one:
it fits that log's realisation. `tune_filter` therefore works in four steps.

1. Blocks. The scored samples of every log are cut into time blocks (30 s by default, at least
   12 in all), and every third block of a log is held out. The filter runs over the whole log
   in one pass (the held-out blocks' samples update it as usual); only their errors are kept
   out of the training loss. BFGS minimises the training loss under a weak prior centred on
   the start (`PRIOR_WEIGHT`).
2. The loss's noise. Each free ln parameter's standard error is a sandwich H^-1 J H^-1, the
   larger of two:
   - over the training blocks: J the long-run (Bartlett) covariance of the blocks' scores,
     H the expected Hessian estimated on the log (`_noise._scores`: Gauss-Newton for
     tracking, the scores' outer products for the NLL). The exact Hessian will not do: at an
     optimum that fitted the log's realisation it was measured far more curved along K than
     the expected one (standard errors of ln K 0.13 and 0.21, "identified", against 2.1 and
     2000). The blocks' J holds where the model is not exact, but it cannot see an error
     that all blocks of a log share. One log has such an error: once the table moves, the
     common mode of the biases is unobservable, and the filter carries the error it had at the
     end of the rest through the whole log. Measured on the issue's example (2 gyros, 10^5
     samples, 20 s rest, `benchmarks/RESULTS.md`), the blocks put the spread of K's score at
     1/5 of its spread over independent logs (the shared error drives it), and the N and
     q_omega scores' at 2/3 to 1.
   - over `noise_logs` logs simulated from the tuned model with the log's true rate, rest and
     length: J the covariance of their training-loss gradients, H their mean Hessian (for
     tracking, the Gauss-Newton form, which is the expected Hessian under the model). It sees
     the shared error, and assumes the model.
   A parameter is identified when that standard error of ln(value) is below ln(2) / 2: a
   change by a factor of 2 then moves the loss by more than its own noise (for a quadratic
   loss the rise at a step d is d / (2 s.e.) of the noise's standard deviations). With
   `bootstrap`, refits on simulated logs (a parametric bootstrap) must agree.
3. Candidates. The start; where a parameter is not identified, the refit with it held at
   its start (`HOLD_WEIGHT`) and the others free; and the optimum of step 1, which moves it
   as well. The parameters are held one at a time, the least identified first, and step 2
   measured again at each refit until every free one is identified: an optimum that ran a
   parameter off simulates a noisier world than the log's, which alone would leave nothing
   identified (two logs as one batch in notebook 04: K_1 identified once K_2 is held).
   The optimum of step 1 is scored, but is not eligible while a parameter is not identified:
   no evidence from the log itself can license moving one. The held-out blocks share the
   log's realisation with the training blocks, and a tuning that fitted it (the common-mode
   error above) looks better on them too. Measured on the issue's example
   (`benchmarks/RESULTS.md`, training log seed 3): the free K's beat K held at the start by
   3.5% of the loss on the held-out blocks, 2.9 standard errors of that difference over the
   blocks; over 8 logs simulated from the true model K held was the better by 5% on average;
   on independent logs the free K's gave a 4.6% larger RMSE than the true model's filter, K
   held 1.0%.
4. Choice. Each eligible candidate's loss on the held-out blocks, and the standard error of
   its difference from the best's: the larger of its spreads over the held-out blocks
   (long-run) and over logs simulated from the tuned model. The most conservative candidate
   within one standard error of the best is chosen (the "one-standard-error rule"), so the
   tuned model never does worse than its start on held-out data by more than the loss's
   noise.

Several logs (a batch of rate-table runs) are tuned as one: their samples' errors are summed,
each log with its own blocks, and the simulated logs copy each of them.

Gradients are reverse mode through the scan, checkpointed in chunks of about sqrt(T) steps so
memory grows like sqrt(T), not T.
"""

from ._loss import LOSSES as LOSSES
from ._loss import _cut_blocks, _loss_parts, _prepare, _Problem, _sums_jit, _with_theta
from ._loss import filter_losses as filter_losses
from ._noise import IDENTIFIED_SE_LN, _long_run_cov, _scores
from ._result import TuneResult as TuneResult
from ._result import _flat
from ._tuner import PRIOR_WEIGHT as PRIOR_WEIGHT
from ._tuner import tune_filter as tune_filter

__all__ = ["LOSSES", "PRIOR_WEIGHT", "IDENTIFIED_SE_LN", "TuneResult", "filter_losses",
           "tune_filter", "_Problem", "_cut_blocks", "_flat", "_loss_parts", "_long_run_cov",
           "_prepare", "_scores", "_sums_jit", "_with_theta"]
