"""fitting: the inverse side of gyrojax (noise-model fits, filter tuning, batch fitting)."""

from importlib.metadata import PackageNotFoundError, version

import gyrojax as _gyrojax  # noqa: F401  (float64 mode, shared types)

from ._allan_fit import AllanFit as AllanFit
from ._allan_fit import FitError as FitError
from ._allan_fit import filtered_prefix as filtered_prefix
from ._allan_fit import fit_allan as fit_allan
from ._batch import FileFit as FileFit
from ._batch import fit_files as fit_files
from ._covariance_fit import CovarianceFit as CovarianceFit
from ._covariance_fit import fit_allan_covariance as fit_allan_covariance
from ._covariance_fit import nearest_correlation as nearest_correlation
from ._montecarlo import MonteCarloResult as MonteCarloResult
from ._montecarlo import monte_carlo as monte_carlo
from ._montecarlo import plot_monte_carlo as plot_monte_carlo
from ._processes import initialize_processes as initialize_processes
from ._slope import slope_method as slope_method
from ._tune import LOSSES as LOSSES
from ._tune import TuneResult as TuneResult
from ._tune import filter_losses as filter_losses
from ._tune import tune_filter as tune_filter
from ._virtual_gyro import VirtualGyro as VirtualGyro
from ._virtual_gyro import plot_virtual_gyro as plot_virtual_gyro
from ._virtual_gyro import virtual_gyro as virtual_gyro

try:
    __version__ = version("gyrojax")
except PackageNotFoundError:
    __version__ = "0.0.0"
