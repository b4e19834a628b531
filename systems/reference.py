"""Leader reference trajectories: unicycle kinematics integrated exactly over
piecewise-constant speed commands (Sec. 2.1.4, 2.1.6)."""

import bisect
import dataclasses
import math

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Demultiplexer

from bearing_formation.systems.checks import require_finite

# The thesis' turn-rate profile: (start time [s], w [rad/s]).
THESIS_TURN_RATES = ((0.0, 0.0), (10.0, 0.02), (20.0, 0.0), (30.0, -0.02),
                     (40.0, 0.0))


def _along(x, y, theta, c0, s0, w, ratio, straight, v, dt):
    """(x, y, theta, cos theta, sin theta) dt after a segment's start
    (x, y, theta) with c0, s0 its heading's cosine and sine, ratio = v / w
    and `straight` for |w| < 1e-12: the arc in closed form, floats through
    math (numpy scalars cost ten times more at every integrator stage)."""
    theta1 = theta + w * dt
    c, s = math.cos(theta1), math.sin(theta1)
    if straight:
        return x + v * dt * c0, y + v * dt * s0, theta1, c, s
    return x + ratio * (s - s0), y - ratio * (c - c0), theta1, c, s


@dataclasses.dataclass(frozen=True)
class UnicycleReference:
    """Reference pose, velocity and acceleration of a unicycle driven by a
    constant speed and a piecewise-constant turn rate.

    ``turn_rates`` holds (start time, w) pairs with increasing start times,
    the first at 0; the last rate holds forever. ``altitude`` is the z of the
    reference (0 for a ground robot, 2 m for the thesis' quadrotor). Each arc
    is integrated in closed form, so the trajectory is exact.
    """

    speed: float = 0.05
    turn_rates: tuple = THESIS_TURN_RATES
    start: tuple = (0.0, 0.0, 0.0)  # x, y, heading
    altitude: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "turn_rates",
                           tuple(tuple(float(v) for v in pair)
                                 for pair in self.turn_rates))
        object.__setattr__(self, "start", tuple(float(v) for v in self.start))
        self.validate()
        object.__setattr__(self, "_times",
                           tuple(pair[0] for pair in self.turn_rates))
        # Knots: the state at the start of every segment (floats).
        knots = [self.start]
        for (t0, w), (t1, _) in zip(self.turn_rates, self.turn_rates[1:]):
            knots.append(self._advance(knots[-1], w, t1 - t0))
        object.__setattr__(self, "_knots", knots)
        # What `ReferenceTrajectory` needs of each segment, its products
        # taken once (`_along`'s arguments as `_advance` makes them).
        v = self.speed
        object.__setattr__(self, "_segments", tuple(
            (t0, x, y, theta, w, abs(w) < 1e-12, v / w if w else 0.0,
             math.cos(theta), math.sin(theta), v * w, -v * w)
            for (t0, w), (x, y, theta) in zip(self.turn_rates, knots)))

    def validate(self):
        require_finite("speed", self.speed)
        require_finite("altitude", self.altitude)
        if len(self.start) != 3:
            raise ValueError(f"start must be (x, y, heading), got {self.start!r}")
        require_finite("start", self.start)
        if not self.turn_rates:
            raise ValueError("turn_rates must not be empty")
        times = np.array([pair[0] for pair in self.turn_rates])
        require_finite("turn_rates", [list(p) for p in self.turn_rates])
        if any(len(pair) != 2 for pair in self.turn_rates):
            raise ValueError(
                f"turn_rates must be (start time, rate) pairs, got "
                f"{self.turn_rates!r}")
        if times[0] != 0.0 or np.any(np.diff(times) <= 0):
            raise ValueError(
                "turn_rates start times must begin at 0 and increase, got "
                f"{times.tolist()!r}")
        return self

    def _advance(self, state, w, dt):
        x, y, theta = state
        v = self.speed
        return _along(x, y, theta, math.cos(theta), math.sin(theta), w,
                      v / w if w else 0.0, abs(w) < 1e-12, v, dt)[:3]

    def _segment(self, t):
        times = self._times
        k = max(bisect.bisect_right(times, t) - 1, 0)
        return k, times[k], self.turn_rates[k][1]

    def speed_commands(self, t):
        """(v, w) at time t."""
        _, _, w = self._segment(t)
        return np.array([self.speed, w])

    def _pose(self, t):
        t = max(float(t), 0.0)
        k, t0, w = self._segment(t)
        return self._advance(self._knots[k], w, t - t0)

    def pose(self, t):
        """[x, y, heading] at time t (t < 0 is treated as 0)."""
        return np.array(self._pose(t))

    def evaluate(self, t):
        """(position (3), velocity (3), acceleration (3), heading, v, w)."""
        x, y, theta = self._pose(t)
        v, w = self.speed, self._segment(t)[2]
        c, s = math.cos(theta), math.sin(theta)
        position = np.array([x, y, self.altitude])
        velocity = np.array([v * c, v * s, 0.0])
        acceleration = np.array([-v * w * s, v * w * c, 0.0])
        return position, velocity, acceleration, theta, v, w


#: The layout of `ReferenceTrajectory`'s output: (name, size), in order.
REFERENCE_SIGNALS = (("position", 3), ("velocity", 3), ("acceleration", 3),
                     ("pose", 4), ("speed_commands", 2))


class ReferenceTrajectory(LeafSystem):
    """A `UnicycleReference` as one vector of time (what `ReferenceSource`
    splits into its ports).

    .. pydrake_system::

        name: ReferenceTrajectory
        output_ports:
        - trajectory

    ``trajectory = [position (3), velocity (3), acceleration (3), pose (4),
    speed_commands (2)]`` (`REFERENCE_SIGNALS`), exact at every time.
    """

    def __init__(self, reference=None):
        super().__init__()
        self.reference = reference or UnicycleReference()
        self._segments = self.reference._segments
        self._times = self.reference._times
        self._speed = self.reference.speed
        self._altitude = self.reference.altitude
        self.DeclareVectorOutputPort(
            "trajectory", sum(size for _, size in REFERENCE_SIGNALS),
            self._calc, prerequisites_of_calc={self.time_ticket()})

    def _calc(self, context, output):
        # `evaluate` over the segment's constants (three calls a simulated
        # ms); floats, one list, no arrays.
        t = max(context.get_time(), 0.0)
        t0, x, y, theta, w, straight, ratio, c0, s0, vw, minus_vw = \
            self._segments[bisect.bisect_right(self._times, t) - 1]
        v = self._speed
        x, y, theta1, c, s = _along(x, y, theta, c0, s0, w, ratio, straight,
                                    v, t - t0)
        z = self._altitude
        output.SetFromVector([x, y, z, v * c, v * s, 0.0, minus_vw * s,
                              vw * c, 0.0, x, y, z, theta1, v, w])


class ReferenceSource(Diagram):
    """Publishes a `UnicycleReference` as a function of time.

    .. pydrake_system::

        name: ReferenceSource
        output_ports:
        - position
        - velocity
        - acceleration
        - pose
        - speed_commands

    ``pose = [x, y, z, heading]`` and ``speed_commands = [v, w]`` are what a
    unicycle tracker needs; position, velocity and acceleration (world frame)
    feed the quadrotor controller. No state; exact at every time. A
    `ReferenceTrajectory` evaluated once per time and a ``Demultiplexer``
    (one Python evaluation per integrator stage instead of one per port).
    """

    def __init__(self, reference=None):
        super().__init__()
        self.reference = reference or UnicycleReference()
        builder = DiagramBuilder()
        trajectory = builder.AddNamedSystem(
            "trajectory", ReferenceTrajectory(self.reference))
        split = builder.AddNamedSystem(
            "signals", Demultiplexer([size for _, size in REFERENCE_SIGNALS]))
        builder.Connect(trajectory.get_output_port(), split.get_input_port())
        for k, (name, _) in enumerate(REFERENCE_SIGNALS):
            builder.ExportOutput(split.get_output_port(k), name)
        builder.BuildInto(self)
