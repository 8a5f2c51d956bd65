"""The numbers of Cho & Kwag (2021): the AM-GYRO V02 noise coefficients of their Table 3."""

from . import units
from ._noise import NoiseParams

# Table 3, in Table 2's units: N [deg/sqrt(h)], K [deg/h/sqrt(h)], B [deg/h]. The paper does not
# give the bias-instability cutoff, so f0 is left at its plateau default (infinite).
TABLE3_DATASHEET = {
    "X": {"N": 0.0079, "K": 0.0472, "B": 0.0587},
    "Y": {"N": 0.0023, "K": 0.0578, "B": 0.0490},
}
AXES = tuple(TABLE3_DATASHEET)
SAMPLE_RATE = 1000.0  # Hz
PAPER_DURATION = 6 * 3600 + 40 * 60  # s, 6 h 40 min


def am_gyro_v02(unit: str = "deg/s") -> NoiseParams:
    """Both AM-GYRO V02 axes (X, Y) as one `NoiseParams` with fields of shape (2,), in `unit`."""
    table = TABLE3_DATASHEET
    datasheet = NoiseParams(
        N=[table[a]["N"] for a in AXES],
        K=[table[a]["K"] for a in AXES],
        B=[table[a]["B"] for a in AXES],
    )
    return units.from_datasheet(datasheet, unit)
