"""gyrojax: noise characterisation and fusion of MEMS gyroscope arrays, in JAX.

Importing gyrojax turns on JAX's float64 mode (see `gyrojax._precision`).
"""

from importlib.metadata import PackageNotFoundError, version

from . import _precision as _precision  # first: sets jax_enable_x64
from . import units as units
from ._allan import AllanCovariance as AllanCovariance
from ._allan import AllanVariance as AllanVariance
from ._allan import allan_covariance as allan_covariance
from ._allan import allan_variance as allan_variance
from ._array_model import GyroArrayModel as GyroArrayModel
from ._array_model import van_loan as van_loan
from ._clock import SampleClock as SampleClock
from ._clock import sample_clock as sample_clock
from ._estimator_stats import estimator_covariance as estimator_covariance
from ._faults import inject_fault as inject_fault
from ._fusion import FUSION_METHODS as FUSION_METHODS
from ._fusion import FusedNoise as FusedNoise
from ._fusion import butterworth_sos as butterworth_sos
from ._fusion import fuse as fuse
from ._fusion import fused_noise as fused_noise
from ._fusion import lowpass as lowpass
from ._fusion import optimal_combination as optimal_combination
from ._fusion import rate_bandwidth as rate_bandwidth
from ._fusion import static_prior as static_prior
from ._fusion import static_q_omega as static_q_omega
from ._kalman import FilterResult as FilterResult
from ._kalman import kalman_filter as kalman_filter
from ._kalman import rts_smoother as rts_smoother
from ._kalman import settling_steps as settling_steps
from ._kalman import steady_state_gain as steady_state_gain
from ._noise import NoiseParams as NoiseParams
from ._noise import avar_model as avar_model
from ._noise import avar_terms as avar_terms
from ._noise import psd_model as psd_model
from ._plot import plot_allan as plot_allan
from ._rate_table import RateTable as RateTable
from ._rate_table import rate_table as rate_table
from ._simulate import simulate as simulate
from ._tau_grid import cluster_sizes as cluster_sizes

try:
    __version__ = version("gyrojax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"
