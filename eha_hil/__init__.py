"""eha-hil: hardware-in-the-loop EHA position control over CAN."""

from . import _blas  # noqa: F401  (one BLAS thread: see eha_hil/_blas.py)

__version__ = "0.1.0"
