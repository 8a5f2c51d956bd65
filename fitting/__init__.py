"""fitting: the inverse side of gyrojax (noise-model fits, filter tuning, batch fitting)."""

from importlib.metadata import PackageNotFoundError, version

import gyrojax as _gyrojax  # noqa: F401  (float64 mode, shared types)

try:
    __version__ = version("gyrojax")
except PackageNotFoundError:
    __version__ = "0.0.0"
