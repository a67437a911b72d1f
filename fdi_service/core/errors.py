"""Errors and warnings of the numerical core.

Hierarchy::

    CoreError(Exception)
     +-- CalibrationError(CoreError, ValueError)   not enough or degenerate reference data
     +-- DimensionError(CoreError, ValueError)     arrays of the wrong shape
    NumericalWarning(RuntimeWarning)               a result is valid but numerically doubtful
"""


class CoreError(Exception):
    """Base of the core's errors."""


class CalibrationError(CoreError, ValueError):
    """The reference data cannot calibrate the tests (too few samples, rank deficiency)."""


class DimensionError(CoreError, ValueError):
    """Arrays of incompatible shapes."""


class NumericalWarning(RuntimeWarning):
    """A result was computed but is numerically doubtful (e.g. S had to be regularised)."""
