"""Distance/angle leader-follower for two unicycles (Sec. 3.3).

The thesis' Eq. 3.18-3.21 are damaged and sign-inconsistent, so the polar
kinematics are derived again here from the definitions (Eq. 3.15-3.17):

    rho   = ||p_L - p_F||
    alpha = atan2(y_L - y_F, x_L - x_F) - theta_F
    phi   = alpha + theta_F - theta_L

Differentiating with x_F' = v_F cos(theta_F), ... gives

    rho'   = v_L cos(phi) - v_F cos(alpha)
    alpha' = (v_F sin(alpha) - v_L sin(phi)) / rho - w_F
    phi'   = (v_F sin(alpha) - v_L sin(phi)) / rho - w_L

Imposing rho' = k (rho_d - rho) and alpha' = k (alpha_d - alpha) (Eq. 3.19)
and solving for the follower's inputs:

    v_F = (v_L cos(phi) - k (rho_d - rho)) / cos(alpha)     (damped near 0)
    w_F = (v_F sin(alpha) - v_L sin(phi)) / rho - k (alpha_d - alpha)
"""

import dataclasses

import numpy as np
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.checks import require_finite, require_positive
from bearing_formation.systems.tracking import wrap_angle


def polar_coordinates(follower_pose, leader_pose):
    """(rho, alpha, phi) from two poses [x, y, z, heading]."""
    dx = leader_pose[0] - follower_pose[0]
    dy = leader_pose[1] - follower_pose[1]
    rho = np.hypot(dx, dy)
    line = np.arctan2(dy, dx)
    alpha = wrap_angle(line - follower_pose[3])
    phi = wrap_angle(line - leader_pose[3])
    return rho, alpha, phi


def polar_rates(rho, alpha, phi, follower_speeds, leader_speeds):
    """(rho', alpha', phi') for speeds (v, w) of the follower and leader."""
    v_f, w_f = follower_speeds
    v_l, w_l = leader_speeds
    lateral = (v_f * np.sin(alpha) - v_l * np.sin(phi)) / rho
    return np.array([v_l * np.cos(phi) - v_f * np.cos(alpha),
                     lateral - w_f, lateral - w_l])


@dataclasses.dataclass(frozen=True)
class DistanceFollowerGains:
    """Set-points and gain of Sec. 3.3 (Table 3.1 with its swapped rows
    put right): rho_d = 0.3 m, alpha_d = pi/6 rad, k = 1."""

    desired_distance: float = 0.3
    desired_angle: float = np.pi / 6
    gain: float = 1.0
    # The law is singular at alpha = +-pi/2, which a follower starting
    # behind the leader must cross: v_F uses the damped inverse
    # cos(alpha) / (cos(alpha)^2 + damping^2), equal to 1 / cos(alpha) away
    # from the singularity and 0 on it (the turn rate then carries alpha
    # across).
    singularity_damping: float = 0.1

    def validate(self):
        require_positive("desired_distance", self.desired_distance)
        require_finite("desired_angle", self.desired_angle)
        if abs(np.cos(self.desired_angle)) <= self.singularity_damping:
            raise ValueError(
                "desired_angle must keep cos(alpha_d) away from 0, got "
                f"{self.desired_angle!r}")
        require_positive("gain", self.gain)
        require_positive("singularity_damping", self.singularity_damping)
        return self


class DistanceFollowerController(LeafSystem):
    """Distance/angle leader-follower law for a unicycle follower.

    .. pydrake_system::

        name: DistanceFollowerController
        input_ports:
        - follower_pose
        - leader_pose
        - leader_velocity
        output_ports:
        - command

    Poses are ``[x, y, z, heading]``; ``leader_velocity = [x', y', z',
    heading']`` (world frame) gives the leader's speed v_L (projected on its
    heading) and turn rate w_L. Output ``command = [v_F, w_F]`` from the
    inversion in the module docstring. Stateless, direct feedthrough.
    """

    def __init__(self, gains=None):
        super().__init__()
        self.gains = (gains or DistanceFollowerGains()).validate()
        self.DeclareVectorInputPort("follower_pose", 4)
        self.DeclareVectorInputPort("leader_pose", 4)
        self.DeclareVectorInputPort("leader_velocity", 4)
        self.DeclareVectorOutputPort("command", 2, self._calc_command)

    def command(self, follower_pose, leader_pose, leader_velocity):
        g = self.gains
        rho, alpha, phi = polar_coordinates(follower_pose, leader_pose)
        if rho < 1e-9:
            raise RuntimeError(
                f"leader and follower coincide at {follower_pose[:2]!r}: the "
                "distance/angle law is undefined at rho = 0")
        heading = leader_pose[3]
        v_l = leader_velocity[0] * np.cos(heading) \
            + leader_velocity[1] * np.sin(heading)
        rho_rate = g.gain * (g.desired_distance - rho)
        alpha_rate = g.gain * wrap_angle(g.desired_angle - alpha)
        cos_alpha = np.cos(alpha)
        v_f = (v_l * np.cos(phi) - rho_rate) * cos_alpha \
            / (cos_alpha**2 + g.singularity_damping**2)
        w_f = (v_f * np.sin(alpha) - v_l * np.sin(phi)) / rho - alpha_rate
        return np.array([v_f, w_f])

    def _calc_command(self, context, output):
        output.SetFromVector(self.command(
            *(self.get_input_port(i).Eval(context) for i in range(3))))
