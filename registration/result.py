"""The one result type every registration backend returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of registering a source cloud onto a target cloud.

    ``T_target_source`` maps source points into the target frame. ``information`` is the 6x6
    information matrix of the estimate over a right perturbation ``[rotation, translation]``
    of ``T_target_source`` (source-frame coordinates), as used by pose graphs. ``converged``
    False means the estimate must not be trusted; it is never a silent identity.
    """

    T_target_source: np.ndarray
    fitness: float  # fraction of source points with a correspondence
    inlier_rmse: float  # m, over the correspondences
    information: np.ndarray
    iterations: int  # -1 when the backend does not report it (Open3D's legacy ICP)
    converged: bool
    history: list[float] = field(default_factory=list)
    reason: str = ""  # why it did not converge, when it did not
