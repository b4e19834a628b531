"""The bearing-only formation scenarios of Ch. 4 as data: a target
configuration (which defines the desired bearings), the sensing edges, the
initial positions and the control law."""

import dataclasses

import numpy as np

from bearing_formation.systems.formation_control import LAWS
from bearing_formation.systems.rigidity import (
    bearing_vectors,
    check_edges,
    check_positions,
    heading_bearings,
    target_formation,
)

FORMATION_LAWS = LAWS + ("yaw",)


def _at(path, check, *args):
    """check(*args), its ValueError prefixed with the key path."""
    try:
        return check(*args)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


@dataclasses.dataclass(frozen=True)
class FormationScenario:
    """A bearing-only formation: the target configuration defines the
    desired bearings g*_ij of the edges; agents start at `initial`.

    ``law``: leaderless, proportional, proportional-integral (single
    integrators) or yaw (model 4.6). ``leader_velocity`` is
    ((start time, velocity), ...), piecewise constant."""

    name: str
    description: str
    target: tuple  # (n, d) target positions
    edges: tuple
    initial: tuple  # (n, d) initial positions
    law: str
    leaders: tuple = ()
    leader_velocity: tuple = ()
    target_headings: tuple = ()  # yaw law: desired yaw of each agent
    initial_headings: tuple = ()
    gain: float = 1.0
    integral_gain: float = 0.5
    duration: float = 30.0
    log_period: float = 0.01

    def __post_init__(self):
        target = _at("target", check_positions, self.target)
        n, d = target.shape
        _at("initial", check_positions, self.initial, d)
        if len(self.initial) != n:
            raise ValueError(f"initial: has {len(self.initial)} agents, "
                             f"target {n}")
        _at("edges", check_edges, n, self.edges)
        if self.law not in FORMATION_LAWS:
            raise ValueError(f"law: must be one of {', '.join(FORMATION_LAWS)}"
                             f"; got {self.law!r}")
        if self.law == "yaw" and d != 3:
            raise ValueError("law: the yaw law works in 3-D")
        for key in ("target_headings", "initial_headings"):
            value = getattr(self, key)
            if value and (self.law != "yaw" or len(value) != n):
                raise ValueError(f"{key}: {n} headings for the yaw law only, "
                                 f"got {value!r}")
        for k, i in enumerate(self.leaders):
            if not isinstance(i, int) or not 0 <= i < n:
                raise ValueError(f"leaders[{k}]: must be an agent index "
                                 f"0..{n - 1}, got {i!r}")
        if self.leader_velocity and not self.leaders:
            raise ValueError("leader_velocity: the formation has no leaders")

    def with_mpc_settings(self, **changes):
        """As `Scenario.with_mpc_settings`: a formation has no MPC."""
        raise ValueError(f"{self.name} has no MPC follower: "
                         f"{', '.join(changes)} would not act")

    @property
    def n(self):
        return len(self.target)

    @property
    def dimension(self):
        return len(self.target[0])

    def desired_bearings(self):
        if self.law == "yaw":
            return heading_bearings(self.target, self.target_headings,
                                    self.edges)
        return bearing_vectors(self.target, self.edges)

    def leader_velocity_at(self, t):
        velocity = np.zeros(self.dimension)
        for start, value in self.leader_velocity:
            if t >= start:
                velocity = np.asarray(value, dtype=float)
        return velocity

    def target_at(self, t):
        """Target positions (n, d) at time t: leaders where they are
        driven, followers at p_f* = -B_ff^-1 B_fl p_l (Eq. 4.21)."""
        if not self.leaders:
            return None
        p_l = np.array([self.leader_position(i, t) for i in self.leaders])
        result = target_formation(self.desired_bearings(), self.edges,
                                  self.leaders, p_l, self.n)
        if not result["unique"]:
            raise ValueError(f"{self.name}: the target formation is not "
                             "unique (B_ff is singular)")
        target = np.zeros((self.n, self.dimension))
        target[list(self.leaders)] = p_l
        target[result["followers"]] = result["follower_positions"]
        return target

    def leader_position(self, i, t):
        """Exact position of leader i at time t (piecewise-constant v)."""
        p = np.asarray(self.initial[i], dtype=float).copy()
        segments = list(self.leader_velocity) + [(np.inf, None)]
        for (start, value), (end, _) in zip(segments, segments[1:]):
            if t > start:
                p += np.asarray(value) * (min(t, end) - start)
        return p


