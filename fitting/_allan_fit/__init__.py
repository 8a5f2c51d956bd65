"""Noise-model identification from an Allan variance: weighted nonlinear least squares in log
space with optimistix, automatic term selection, and parameter uncertainty.

The stages, one module each:

- `model.py`: theta, the model's ln AVAR and the residuals;
- `candidates.py`: the term sets compared and their starts (the Gauss-Markov term's place);
- `solve.py`: the batched Levenberg-Marquardt solves, continued passes, held terms;
- `weights.py`: how the fit weighs its taus (the estimates' EDF and correlations, GLS);
- `select.py`: the term selection and the model average;
- `misspecified.py`: detecting a model that is not the curve's, and the fit then;
- `intervals.py`: profile intervals, bounds, the parameter covariance;
- `result.py`: `AllanFit` and `FitError`;
- `fit.py`: `fit_allan`, which runs the stages.
"""

from .fit import filtered_prefix as filtered_prefix
from .fit import fit_allan as fit_allan
from .result import AllanFit as AllanFit
from .result import FitError as FitError
