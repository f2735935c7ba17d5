"""Potential energy surfaces: the protocol (``base.Potential``) and its implementations."""

from .analytic import MullerBrown, Paper2D
from .base import Potential
from .softdisks import SoftDisks, check_positions

__all__ = ["MullerBrown", "Paper2D", "Potential", "SoftDisks", "check_positions"]
