"""The string engine: climbing strings, descents, saddle refinement and index verification.

Public API (see docs/ARCHITECTURE.md):

- :func:`descend` -- to a local minimum (``unjammed`` status for flat zero-energy packings);
- :func:`climb` -- one climbing string from a minimum to a verified, linked index-1 saddle;
- :func:`descend_from_saddle` -- from a saddle along its unstable mode to the next minimum (MEP half);
- :func:`verify` -- Hessian index over the free DOF, zero modes counted separately;
- :func:`hydra_step` -- n_strings climbs, deduplication, descents: one Hydra step without a database.

The engine never imports storage, service or command code.
"""

from .climbing import ClimbingString, climb, extension_end, initial_string
from .descent import descend, descend_from_saddle
from .hydra import hydra_step, string_seed
from .results import (
    ClimbResult,
    DescentResult,
    HydraStepResult,
    MinimizeResult,
    Status,
    StringRecord,
    Verification,
)
from .verification import verify

__all__ = [
    "ClimbResult", "ClimbingString", "DescentResult", "HydraStepResult", "MinimizeResult", "Status", "StringRecord",
    "Verification", "climb", "descend", "descend_from_saddle", "extension_end", "hydra_step", "initial_string",
    "string_seed", "verify",
]
