"""What a QP or NLP backend returns, and the one exception that counts as
a failed solve (`FollowerMpc.step` applies its fallback for it and for an
unsuccessful or non-finite result; any other exception is a bug and
propagates)."""

import dataclasses

import numpy as np


class SolverError(RuntimeError):
    """A solver could not solve the problem it was given (a library error
    of OSQP, Drake's solvers or LAPACK, or non-finite problem data)."""


@dataclasses.dataclass
class SolveResult:
    z: np.ndarray  # stacked [X, U]
    y: np.ndarray  # constraint duals (QP backends), or None
    success: bool
    iterations: int
    status: str

    @property
    def usable(self):
        """Solved, with finite values."""
        return bool(self.success and np.all(np.isfinite(self.z)))
