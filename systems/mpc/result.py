"""What a QP or NLP backend returns, and the one exception that counts as
a failed solve (`FollowerMpc.step` applies its fallback for it, raised by
a backend or for an unsuccessful, non-finite or out-of-bounds result; any
other exception is a bug and propagates)."""

import dataclasses

import numpy as np


class SolverFailure(RuntimeError):
    """A solve that did not produce a usable plan: the solver library
    rejected the problem (OSQP, Drake's solvers) or its result is
    unusable."""


@dataclasses.dataclass
class SolveResult:
    z: np.ndarray  # stacked [X, U]
    y: np.ndarray  # constraint duals (QP backends), or None
    success: bool
    iterations: int
    status: str
