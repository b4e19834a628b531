"""The leader's velocity from what a follower sees and what it is told.

A follower that knows d sees where its leader is: p_l = p_f + d Rz(theta) g
(its own position, heading and bearing). `LeaderVelocityFusion` fuses that
position with the velocity the leader communicates in a steady-state Kalman
filter (constant-velocity model, each world axis on its own). When the link
is noisy (Sec. 5.5: 1 m/s per 1-ms sample, twenty times the leader's speed)
the estimate then rests on the seen position, not on an average of the
messages, which lags the leader's turns.
"""

import numpy as np
import scipy.linalg

from bearing_formation.systems.checks import require_nonnegative, require_positive, \
    require_shape

# Below this the DARE is ill-posed; a noise-free axis uses this floor.
_SIGMA_FLOOR = 1e-4


class LeaderVelocityFusion:
    """Steady-state Kalman filter of the leader's position and velocity.

    ``period`` [s] is the update period h; ``velocity_sigma`` (3 entries,
    m/s) the standard deviation per axis of the communicated velocity per
    sample; ``position_sigma`` [m] that of the seen position (1 mm: a
    bearing good to 3e-4 rad at 3 m; the course rate the unicycle follower
    derives from the estimate is five times noisier at 1 cm);
    ``acceleration_sigma`` [m/s^2] how fast the leader's velocity may
    change (the model's white acceleration). The gains come from the
    discrete algebraic Riccati equation, once.
    """

    def __init__(self, period, velocity_sigma, position_sigma=1e-3,
                 acceleration_sigma=0.5):
        h = self.period = float(require_positive("period", period))
        sigma_v = require_nonnegative(
            "velocity_sigma", require_shape("velocity_sigma", velocity_sigma,
                                            (3,)))
        sigma_p = float(require_positive("position_sigma", position_sigma))
        sigma_a = float(require_positive("acceleration_sigma",
                                         acceleration_sigma))
        F = np.array([[1.0, h], [0.0, 1.0]])
        Q = sigma_a**2 * np.array([[h**4 / 4, h**3 / 2], [h**3 / 2, h**2]])
        gains = []
        for sigma in np.maximum(sigma_v, _SIGMA_FLOOR):
            R = np.diag([sigma_p**2, sigma**2])
            prior = scipy.linalg.solve_discrete_are(F.T, np.eye(2), Q, R)
            gains.append(prior @ np.linalg.inv(prior + R))
        self.gains = np.array(gains)  # (axis, [p, v], [p meas, v meas])

    def update(self, position, velocity, seen_position, message_velocity):
        """One predict-and-correct step; returns (position, velocity)."""
        predicted = position + self.period * velocity
        dp = seen_position - predicted
        dv = message_velocity - velocity
        K = self.gains
        return (predicted + K[:, 0, 0] * dp + K[:, 0, 1] * dv,
                velocity + K[:, 1, 0] * dp + K[:, 1, 1] * dv)
