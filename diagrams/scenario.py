"""Scenarios as data: agents, their initial states and controllers, the
leader's reference, sensing edges and noise. `bearing_formation.diagrams.build` turns one into
a Drake diagram; `bearing_formation.diagrams.library` holds the built-in ones.

Every dataclass validates itself on construction and raises a ValueError
whose message starts with the key path of the bad value (``agents[2].kind``),
so that scenario files get one-line errors.
"""

import dataclasses
import math
import warnings
from typing import Optional, Union

import numpy as np

from bearing_formation.systems.reference import THESIS_TURN_RATES

AGENT_KINDS = ("unicycle", "quadrotor")
# A quadrotor's plant: the analytic QuadrotorPlant (None: the default) or a
# free body of a MultibodyPlant (systems/multibody_quadrotor.py).
QUADROTOR_PLANTS = ("analytic", "multibody")
OBSTACLE_SHAPES = ("sphere", "cylinder", "box")
ROLES = ("tracker", "leader", "follower")
DISTANCE_MODES = ("true", "nominal", "estimated")
#: The longest MPC horizon a scenario may ask for (the thesis' is 80): the
#: QP's arrays grow with it, and a typo of 1e9 would exhaust the memory.
MAX_HORIZON = 10000


#: Drake's explicit integration schemes (no Newton iterations).
EXPLICIT_SCHEMES = ("bogacki_shampine3", "explicit_euler", "runge_kutta2",
                    "runge_kutta3", "runge_kutta5", "semi_explicit_euler")


def check_inactive(spec, path):
    """Every key acts or is rejected: a field that the other values make
    inert (`spec.inactive_fields()`: name -> why) must keep its default.
    Files leave such keys out (`formation export` omits them) and name
    them as an error when present (`scenario_io`)."""
    for name, why in spec.inactive_fields().items():
        default = next(f.default for f in dataclasses.fields(spec)
                       if f.name == name)
        if getattr(spec, name) != default:
            _fail(f"{path}.{name}", f"has no effect: {why}")


def _fail(path, message):
    raise ValueError(f"{path}: {message}")


def _vector(path, value, size):
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(path, f"must be a list of {size} numbers, got {value!r}")
    if array.shape != (size,):
        _fail(path, f"must be a list of {size} numbers, got {value!r}")
    if not np.all(np.isfinite(array)):
        _fail(path, f"must be finite, got {value!r}")
    return tuple(float(v) for v in array)


def _number(path, value, positive=False, nonnegative=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(path, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        _fail(path, f"must be finite, got {value!r}")
    if positive and value <= 0:
        _fail(path, f"must be positive, got {value!r}")
    if nonnegative and value < 0:
        _fail(path, f"must be non-negative, got {value!r}")
    return float(value)


def _choice(path, value, choices):
    if value not in choices:
        _fail(path, f"must be one of {', '.join(choices)}; got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class ReferenceSpec:
    """The leader's reference: unicycle kinematics at constant speed with a
    piecewise-constant turn rate; a quadrotor flies it at `altitude`."""

    speed: float = 0.05
    turn_rates: tuple = THESIS_TURN_RATES  # (start time, rate) pairs
    altitude: float = 2.0  # z of a quadrotor's reference [m]
    start: tuple = (0.0, 0.0, 0.0)  # x, y, heading

    def check(self, path="reference"):
        object.__setattr__(self, "speed", _number(f"{path}.speed", self.speed))
        object.__setattr__(self, "altitude",
                           _number(f"{path}.altitude", self.altitude))
        object.__setattr__(self, "start",
                           _vector(f"{path}.start", self.start, 3))
        rates = []
        for k, pair in enumerate(self.turn_rates):
            rates.append(_vector(f"{path}.turn_rates[{k}]", pair, 2))
        if not rates or rates[0][0] != 0.0 or any(
                b[0] <= a[0] for a, b in zip(rates, rates[1:])):
            _fail(f"{path}.turn_rates",
                  "start times must begin at 0 and increase")
        object.__setattr__(self, "turn_rates", tuple(rates))

    def __post_init__(self):
        self.check()


@dataclasses.dataclass(frozen=True)
class TrackingSpec:
    """Track the scenario's reference (Eq. 2.16-2.20 or 2.27-2.29)."""

    type: str = "tracking"


@dataclasses.dataclass(frozen=True)
class DistanceFollowerSpec:
    """Distance/angle leader-follower (Sec. 3.3) for a unicycle."""

    leader: str = ""
    desired_distance: float = 0.3
    desired_angle: float = math.pi / 6
    gain: float = 1.0
    type: str = "distance"

    def check(self, path):
        if not isinstance(self.leader, str) or not self.leader:
            _fail(f"{path}.leader", "must name the leader agent")
        _number(f"{path}.desired_distance", self.desired_distance,
                positive=True)
        _number(f"{path}.desired_angle", self.desired_angle)
        _number(f"{path}.gain", self.gain, positive=True)


@dataclasses.dataclass(frozen=True)
class MpcSpec:
    """A bearing-only follower MPC (SPEC 4.1 for quadrotors, 4.2 for
    unicycles). `weights` overrides entries of the follower's default
    weights by name (see `bearing_formation.systems.mpc`); `desired_bearing` is g* of the
    edge follower -> leader in the follower's heading frame."""

    leader: str = ""
    # The thesis' (0.6, 0.6, 0.52), normalised.
    desired_bearing: tuple = (0.6029009032936056, 0.6029009032936056,
                              0.5225141161877915)
    horizon: int = 80
    period: float = 0.001
    solver: str = "auto"  # the exact Riccati active-set QP solver
    distance: str = "true"
    nominal_distance: float = 1.0
    # MPC steps between refreshes of the Jacobians (and of OSQP's
    # factorisation); 1 is the thesis' full real-time iteration.
    jacobian_interval: int = 10
    # k [1/s] of the bearing-only guidance: for a quadrotor added to the
    # leader's velocity in the velocity-matching term (0 gives the thesis'
    # cost), for a unicycle the rate of the error dynamics its bearing
    # follows; None takes the follower's default (0 for a quadrotor, 1 for
    # a unicycle).
    bearing_velocity_gain: Optional[float] = None
    # Unicycle followers: time constant [s] of the low-pass filter on the
    # leader velocity they receive; None takes the follower's 0.2 s.
    leader_velocity_filter: Optional[float] = None
    # Unicycle followers: sigma per axis [m/s] of the noise on the leader
    # velocity they receive; given, they fuse it with the leader position
    # they see (own position + d times the bearing) in a Kalman filter.
    leader_velocity_noise: Optional[tuple] = None
    # ... and sigma [m] of the leader position they see, for that filter;
    # None takes the follower's 0.001 m.
    leader_position_sigma: Optional[float] = None
    weights: dict = dataclasses.field(default_factory=dict)
    # Quadrotor followers: the roll/pitch limit [rad] of the plan (a soft
    # bound); None takes the follower's 0.6 rad.
    max_tilt: Optional[float] = None
    # Quadrotor followers: integrate the wrench the plant lacks (a worn
    # rotor) and add it to the command; None: the follower's default (on).
    disturbance_observer: Optional[bool] = None
    # Bearing of the leader to the follower, in the leader's frame, when the
    # graph is undirected (App. D); None for the directed edge only.
    reverse_desired_bearing: Optional[tuple] = None
    # Clearance [m] the follower keeps from obstacles and the agents it
    # knows of (its leader, agents that broadcast their positions); None
    # takes 0.1 m; false: no clearance rows (the thesis' cost). See
    # `bearing_formation.systems.mpc.clearance`.
    clearance: Optional[float] = None
    type: str = "mpc"

    # Settings only a unicycle follower's MPC has.
    UNICYCLE_ONLY = ("reverse_desired_bearing", "leader_velocity_filter",
                     "leader_velocity_noise", "leader_position_sigma")

    def inactive_fields(self):
        if self.distance == "true":
            return {"nominal_distance": "distance: true uses the true "
                                        "distance, not a nominal one"}
        return {}

    def check(self, path):
        if not isinstance(self.leader, str) or not self.leader:
            _fail(f"{path}.leader", "must name the leader agent")
        for key in ("desired_bearing", "reverse_desired_bearing"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, _unit_bearing(
                    f"{path}.{key}", getattr(self, key)))
        if isinstance(self.horizon, bool) or not isinstance(
                self.horizon, int) or self.horizon < 1:
            _fail(f"{path}.horizon",
                  f"must be a positive integer, got {self.horizon!r}")
        if self.horizon > MAX_HORIZON:
            _fail(f"{path}.horizon", f"must be at most {MAX_HORIZON} "
                  f"intervals, got {self.horizon!r}")
        _number(f"{path}.period", self.period, positive=True)
        if isinstance(self.jacobian_interval, bool) or not isinstance(
                self.jacobian_interval, int) or self.jacobian_interval < 1:
            _fail(f"{path}.jacobian_interval", "must be a positive integer, "
                  f"got {self.jacobian_interval!r}")
        if self.bearing_velocity_gain is not None:
            _number(f"{path}.bearing_velocity_gain",
                    self.bearing_velocity_gain, nonnegative=True)
        if self.leader_velocity_filter is not None:
            _number(f"{path}.leader_velocity_filter",
                    self.leader_velocity_filter, positive=True)
        if self.leader_velocity_noise is not None:
            sigma = _vector(f"{path}.leader_velocity_noise",
                            self.leader_velocity_noise, 3)
            if min(sigma) < 0:
                _fail(f"{path}.leader_velocity_noise",
                      f"must be non-negative, got {sigma!r}")
        if self.clearance is not None and self.clearance is not False:
            if self.clearance is True:
                _fail(f"{path}.clearance", "a distance [m], or false for "
                      "no clearance rows (true is not a distance)")
            _number(f"{path}.clearance", self.clearance, nonnegative=True)
        if self.leader_position_sigma is not None:
            _number(f"{path}.leader_position_sigma",
                    self.leader_position_sigma, positive=True)
        if self.disturbance_observer is not None and not isinstance(
                self.disturbance_observer, bool):
            _fail(f"{path}.disturbance_observer", "must be true or false, "
                  f"got {self.disturbance_observer!r}")
        if self.max_tilt is not None and not 0 < _number(
                f"{path}.max_tilt", self.max_tilt) < math.pi / 2:
            _fail(f"{path}.max_tilt",
                  f"must be in (0, pi/2) rad, got {self.max_tilt!r}")
        from bearing_formation.systems.mpc.solvers import SOLVERS
        _choice(f"{path}.solver", self.solver, SOLVERS)
        _choice(f"{path}.distance", self.distance, DISTANCE_MODES)
        _number(f"{path}.nominal_distance", self.nominal_distance,
                positive=True)
        check_inactive(self, path)
        if not isinstance(self.weights, dict):
            _fail(f"{path}.weights",
                  f"must be a mapping of weight names, got {self.weights!r}")


def _unit_bearing(path, value):
    """A desired bearing as a tuple; one that is not a unit vector is
    normalised with a warning naming its key path."""
    g = np.array(_vector(path, value, 3))
    norm = np.linalg.norm(g)
    if norm < 1e-9:
        _fail(path, f"must be nonzero, got {value!r}")
    if abs(norm - 1.0) > 1e-6:
        warnings.warn(f"{path}: desired bearing {list(value)!r} has norm "
                      f"{norm:.6g}; normalised", stacklevel=4)
        g = g / norm
    return tuple(float(v) for v in g)


def _check_weights(kind, weights, path):
    """Weight overrides against the follower's weight names and sizes."""
    from bearing_formation.systems.mpc.follower import diagonal_weights
    if kind == "quadrotor":
        from bearing_formation.systems.mpc.quadrotor_follower import TUNED_WEIGHTS
    else:
        from bearing_formation.systems.mpc.unicycle_follower import TUNED_WEIGHTS
    try:
        diagonal_weights(TUNED_WEIGHTS, weights, f"{kind} follower")
    except ValueError as error:
        _fail(path, str(error))


ControllerSpec = Union[TrackingSpec, DistanceFollowerSpec, MpcSpec]


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One robot: its kind, role, initial state and controller."""

    name: str
    kind: str
    role: str
    position: tuple
    heading: float = 0.0
    velocity: tuple = (0.0, 0.0, 0.0)  # initial world velocity (quadrotor)
    controller: ControllerSpec = TrackingSpec()
    plant: str = None  # quadrotors: "analytic" (None) or "multibody"
    # Physical radius [m] of the sphere that holds the body; None takes the
    # kind's default (`default_radius`).
    radius: Optional[float] = None
    # True: it broadcasts its position and velocity, and every MPC follower
    # keeps clear of it (None or false: only its followers know where it is).
    broadcasts_position: Optional[bool] = None

    @property
    def body_radius(self):
        """The radius [m] clearances are measured from."""
        return default_radius(self.kind) if self.radius is None \
            else self.radius

    def check(self, path):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            _fail(f"{path}.name",
                  f"must be an identifier like ugv_1, got {self.name!r}")
        _choice(f"{path}.kind", self.kind, AGENT_KINDS)
        _choice(f"{path}.role", self.role, ROLES)
        position = _vector(f"{path}.position", self.position, 3)
        if self.kind == "unicycle" and position[2] != 0.0:
            _fail(f"{path}.position",
                  f"a unicycle lives at z = 0, got z = {position[2]!r}")
        object.__setattr__(self, "position", position)
        if self.radius is not None:
            object.__setattr__(self, "radius", _number(
                f"{path}.radius", self.radius, positive=True))
        if self.broadcasts_position is not None and not isinstance(
                self.broadcasts_position, bool):
            _fail(f"{path}.broadcasts_position", "must be true or false, got "
                  f"{self.broadcasts_position!r}")
        object.__setattr__(self, "heading",
                           _number(f"{path}.heading", self.heading))
        object.__setattr__(self, "velocity",
                           _vector(f"{path}.velocity", self.velocity, 3))
        if self.kind == "unicycle" and any(self.velocity):
            _fail(f"{path}.velocity", "a unicycle starts at rest (its "
                  f"velocity comes from its wheels), got {self.velocity!r}")
        if self.plant is not None:
            _choice(f"{path}.plant", self.plant, QUADROTOR_PLANTS)
            if self.kind != "quadrotor":
                _fail(f"{path}.plant", f"only a quadrotor has a choice of "
                      f"plant; {self.name} is a {self.kind}")
        controller = self.controller
        if isinstance(controller, DistanceFollowerSpec):
            if self.kind != "unicycle":
                _fail(f"{path}.controller",
                      "the distance follower drives a unicycle only")
            controller.check(f"{path}.controller")
        elif isinstance(controller, MpcSpec):
            controller.check(f"{path}.controller")
            _check_weights(self.kind, controller.weights,
                           f"{path}.controller")
            if self.kind == "unicycle" and \
                    float(controller.desired_bearing[0]) <= 0.0:
                warnings.warn(
                    f"{path}.controller.desired_bearing ({self.name}): a "
                    "unicycle follower with desired "
                    f"bearing {list(controller.desired_bearing)!r}, g*_x <= 0 "
                    "(its leader abeam or behind), is the singular case: it "
                    "cannot hold the range to a leader abeam, and with the "
                    "leader behind it holds g* only by driving backwards "
                    "(see the README)", stacklevel=2)
            for key in ("max_tilt", "disturbance_observer"):
                if self.kind != "quadrotor" and \
                        getattr(controller, key) is not None:
                    _fail(f"{path}.controller.{key}", "only a quadrotor "
                          f"follower's MPC has it; {self.name} is a "
                          f"{self.kind}")
            for key in MpcSpec.UNICYCLE_ONLY:
                if self.kind != "unicycle" and \
                        getattr(controller, key) is not None:
                    _fail(f"{path}.controller.{key}",
                          f"only a unicycle follower's MPC has it; "
                          f"{self.name} is a {self.kind}")
        elif not isinstance(controller, TrackingSpec):
            _fail(f"{path}.controller", f"unknown controller {controller!r}")
        if self.role == "follower" and isinstance(controller, TrackingSpec):
            _fail(f"{path}.controller",
                  "a follower needs a distance or mpc controller")
        if self.role != "follower" and not isinstance(controller,
                                                      TrackingSpec):
            _fail(f"{path}.role",
                  f"only a follower can use a {controller.type} controller")


def default_radius(kind):
    """An agent's radius [m] from its geometry (`systems.geometry`): a
    quadrotor's farthest rotor centre plus the rotor disc (0.2555 + 0.07), a
    unicycle's half diagonal over body and wheels (0.18 m long, 0.215 m
    across the wheels' outer faces)."""
    if kind == "quadrotor":
        from bearing_formation.systems.geometry import ROTOR_RADIUS
        from bearing_formation.systems.quadrotor import QuadrotorParams
        arm = max(math.hypot(x, y)
                  for x, y in QuadrotorParams().rotor_positions)
        return arm + ROTOR_RADIUS
    from bearing_formation.systems.unicycle import UnicycleParams
    params = UnicycleParams()
    return math.hypot(0.09, params.wheel_distance / 2 + 0.0075)


@dataclasses.dataclass(frozen=True)
class ObstacleSpec:
    """A fixed obstacle: a sphere (`radius`), a vertical cylinder, a pillar
    (`radius`, `height`, its axis along z) or an axis-aligned box (`size`,
    the full extents along x, y, z). `center` is the shape's centre: a
    pillar standing on the ground to 3 m has z = 1.5."""

    name: str
    shape: str
    center: tuple
    radius: Optional[float] = None
    height: Optional[float] = None
    size: Optional[tuple] = None

    # The fields each shape takes (besides name, shape, center).
    FIELDS = {"sphere": ("radius",), "cylinder": ("radius", "height"),
              "box": ("size",)}

    def check(self, path):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            _fail(f"{path}.name",
                  f"must be an identifier like pillar_1, got {self.name!r}")
        _choice(f"{path}.shape", self.shape, OBSTACLE_SHAPES)
        object.__setattr__(self, "center",
                           _vector(f"{path}.center", self.center, 3))
        fields = self.FIELDS[self.shape]
        for key in ("radius", "height", "size"):
            value = getattr(self, key)
            if key not in fields:
                if value is not None:
                    _fail(f"{path}.{key}", f"a {self.shape} has no {key} "
                          f"(it takes {', '.join(fields)})")
                continue
            if value is None:
                _fail(f"{path}.{key}", f"missing: a {self.shape} needs it")
            if key == "size":
                size = _vector(f"{path}.size", value, 3)
                if min(size) <= 0:
                    _fail(f"{path}.size", f"must be positive, got {value!r}")
                object.__setattr__(self, "size", size)
            else:
                object.__setattr__(self, key, _number(f"{path}.{key}", value,
                                                      positive=True))

    def signed_distance(self, points):
        """Signed distance [m] (negative inside) from points (3, n) or (3,)
        to the obstacle's surface, exact for every shape."""
        p = np.asarray(points, dtype=float)
        q = p - np.reshape(self.center, (3,) + (1,) * (p.ndim - 1))
        if self.shape == "sphere":
            return np.linalg.norm(q, axis=0) - self.radius
        if self.shape == "cylinder":
            outside = np.stack([np.hypot(q[0], q[1]) - self.radius,
                                np.abs(q[2]) - self.height / 2])
        else:
            half = np.reshape(self.size, (3,) + (1,) * (p.ndim - 1)) / 2
            outside = np.abs(q) - half
        return np.linalg.norm(np.maximum(outside, 0.0), axis=0) \
            + np.minimum(np.max(outside, axis=0), 0.0)

    def signed_distance_gradient(self, point):
        """The signed distance at one point (3,) and its gradient (a unit
        vector away from the obstacle; central differences of the exact
        distance, which is smooth except on the medial surface)."""
        point = np.asarray(point, dtype=float)
        h = 1e-6
        steps = np.eye(3) * h
        gradient = (self.signed_distance((point + steps).T)
                    - self.signed_distance((point - steps).T)) / (2 * h)
        norm = np.linalg.norm(gradient)
        if norm < 1e-9:  # the medial surface: any direction will do
            gradient, norm = np.array([1.0, 0.0, 0.0]), 1.0
        return float(self.signed_distance(point)), gradient / norm

    def __post_init__(self):
        self.check("obstacle")


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """White noise on what followers receive (Sec. 5.5, SPEC 4.4).

    ``velocity`` maps a follower name to the standard deviation per axis of
    the noise added to the leader velocity it receives [m/s]; ``bearing``
    is the standard deviation added to every bearing measurement before it
    is normalised again. Samples are drawn every ``period`` seconds."""

    velocity: dict = dataclasses.field(default_factory=dict)
    bearing: float = 0.0
    period: float = 0.001

    def check(self, path="noise"):
        if not isinstance(self.velocity, dict):
            _fail(f"{path}.velocity", "must map follower names to sigmas")
        for name, sigma in self.velocity.items():
            _vector(f"{path}.velocity.{name}", sigma, 3)
            if min(sigma) < 0:
                _fail(f"{path}.velocity.{name}",
                      f"must be non-negative, got {sigma!r}")
        _number(f"{path}.bearing", self.bearing, nonnegative=True)
        _number(f"{path}.period", self.period, positive=True)
        check_inactive(self, path)

    @property
    def active(self):
        return self.bearing > 0 or any(
            max(s) > 0 for s in self.velocity.values())

    def inactive_fields(self):
        return {} if self.active else {
            "period": "no noise is drawn (bearing 0, no velocity noise)"}


@dataclasses.dataclass(frozen=True)
class SimulatorSpec:
    """How Drake's `Simulator` integrates the plants (its `SimulatorConfig`).

    The default, RK3 with fixed 1-ms steps (the MPC period, so one step
    between discrete updates), differs from error-controlled RK3 at
    accuracy 1e-4 by about 1e-5 in the team's state after 1 s and costs 40 %
    fewer derivative evaluations: that integrator halves its steps below
    the MPC period on the wheels' 10-ms low-pass filters.
    """

    integration_scheme: str = "runge_kutta3"
    max_step_size: float = 0.001
    accuracy: float = 1e-4
    use_error_control: bool = False

    def check(self, path="simulator"):
        from pydrake.systems.analysis import GetIntegrationSchemes
        _choice(f"{path}.integration_scheme", self.integration_scheme,
                tuple(GetIntegrationSchemes()))
        _number(f"{path}.max_step_size", self.max_step_size, positive=True)
        _number(f"{path}.accuracy", self.accuracy, positive=True)
        if not isinstance(self.use_error_control, bool):
            _fail(f"{path}.use_error_control",
                  f"must be true or false, got {self.use_error_control!r}")
        check_inactive(self, path)

    def inactive_fields(self):
        # Explicit schemes at fixed steps never read the accuracy (the
        # implicit ones use it for their Newton iterations).
        if self.use_error_control or \
                self.integration_scheme not in EXPLICIT_SCHEMES:
            return {}
        return {"accuracy": f"{self.integration_scheme} at fixed steps "
                            "(use_error_control: false) ignores it"}

    def config(self):
        from pydrake.systems.analysis import SimulatorConfig
        return SimulatorConfig(
            integration_scheme=self.integration_scheme,
            max_step_size=self.max_step_size, accuracy=self.accuracy,
            use_error_control=self.use_error_control)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A team of agents, the reference the tracker or leader follows, and
    the default duration of a run."""

    name: str
    description: str
    agents: tuple
    reference: ReferenceSpec = ReferenceSpec()
    duration: float = 50.0
    noise: NoiseSpec = NoiseSpec()
    log_period: float = 0.01
    simulator: SimulatorSpec = SimulatorSpec()
    faults: tuple = ()  # FaultSpec, in scenario files `faults:`
    obstacles: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "agents", tuple(self.agents))
        if not self.agents:
            _fail("agents", "a scenario needs at least one agent")
        names = []
        for k, agent in enumerate(self.agents):
            if not isinstance(agent, AgentSpec):
                _fail(f"agents[{k}]", f"must be an agent, got {agent!r}")
            agent.check(f"agents[{k}]")
            if agent.name in names:
                _fail(f"agents[{k}].name", f"duplicate name {agent.name!r}")
            names.append(agent.name)
        self._check_sensing_graph()
        self.noise.check()
        for name in self.noise.velocity:
            if name not in names:
                _fail(f"noise.velocity.{name}", f"unknown agent {name!r}")
            agent = self.agent(name)
            if not isinstance(agent.controller, MpcSpec):
                _fail(f"noise.velocity.{name}", "only an MPC follower "
                      f"receives the leader's velocity; {name} is a "
                      f"{agent.role} with a {agent.controller.type} "
                      "controller")
        if self.noise.bearing > 0 and not any(
                isinstance(a.controller, MpcSpec) for a in self.agents):
            _fail("noise.bearing", "no MPC follower measures a bearing")
        self.reference.check()
        if not isinstance(self.simulator, SimulatorSpec):
            _fail("simulator", f"must be a simulator setting, got "
                  f"{self.simulator!r}")
        self.simulator.check()
        _number("duration", self.duration, positive=True)
        _number("log_period", self.log_period, positive=True)
        check_faults(self)
        self._check_obstacles(names)

    def faults_of(self, agent, *types):
        """The faults on `agent` (by name), of `types` if given."""
        return [f for f in self.faults if f.agent == agent
                and (not types or f.type in types)]

    def _check_obstacles(self, agent_names):
        """Obstacles are obstacles, named apart from each other and from the
        agents, and none overlaps an agent's start."""
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        names = set(agent_names)
        for k, obstacle in enumerate(self.obstacles):
            path = f"obstacles[{k}]"
            if not isinstance(obstacle, ObstacleSpec):
                _fail(path, f"must be an obstacle, got {obstacle!r}")
            obstacle.check(path)
            if obstacle.name in names:
                _fail(f"{path}.name", f"duplicate name {obstacle.name!r} "
                      "(agents and obstacles are named apart)")
            names.add(obstacle.name)
            for agent in self.agents:
                clearance = float(obstacle.signed_distance(
                    np.array(agent.position))) - agent.body_radius
                if clearance <= 0.0:
                    _fail(path, f"{obstacle.shape} {obstacle.name!r} "
                          f"overlaps the start of agent {agent.name!r} at "
                          f"{list(agent.position)!r} (clearance "
                          f"{clearance:.3f} m with the agent's radius "
                          f"{agent.body_radius:.3f} m)")

    def _check_sensing_graph(self):
        """Every follower's leader is another agent, and following the
        leaders from any follower ends at a tracker or leader."""
        agents = {a.name: a for a in self.agents}
        if all(a.role == "follower" for a in self.agents):
            _fail("agents", "no leader: every agent is a follower (give one "
                  "the role leader or tracker)")
        followers = [(k, a) for k, a in enumerate(self.agents)
                     if a.role == "follower"]
        for k, agent in followers:
            leader = agent.controller.leader
            if leader not in agents:
                _fail(f"agents[{k}].controller.leader",
                      f"unknown agent {leader!r}")
            if leader == agent.name:
                _fail(f"agents[{k}].controller.leader",
                      "an agent cannot follow itself")
        for k, agent in followers:
            chain = [agent.name]
            while agents[chain[-1]].role == "follower":
                leader = agents[chain[-1]].controller.leader
                if leader in chain:
                    _fail(f"agents[{k}].controller.leader", "a cycle of "
                          f"leaders: {' -> '.join(chain + [leader])}")
                chain.append(leader)

    def reference_agent(self):
        """The first tracker or leader: the agent on the reference."""
        return next(a for a in self.agents if a.role != "follower")

    def agent(self, name):
        for agent in self.agents:
            if agent.name == name:
                return agent
        raise KeyError(name)

    def followers(self):
        return [a for a in self.agents if a.role == "follower"]

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def with_quadrotor_plant(self, plant):
        """The scenario with every quadrotor on `plant` ("analytic" or
        "multibody"); ValueError naming it otherwise, or when the scenario
        has no quadrotor."""
        _choice("plant", plant, QUADROTOR_PLANTS)
        if not any(a.kind == "quadrotor" for a in self.agents):
            raise ValueError(f"{self.name} has no quadrotor: plant "
                             f"{plant!r} would not act")
        return self.replace(agents=[
            dataclasses.replace(agent, plant=plant)
            if agent.kind == "quadrotor" else agent
            for agent in self.agents])

    def with_mpc_settings(self, **changes):
        """The scenario with `changes` (MpcSpec fields) made to every MPC
        follower; ValueError when it has none (the settings would not
        act)."""
        if not any(isinstance(a.controller, MpcSpec) for a in self.agents):
            raise ValueError(f"{self.name} has no MPC follower: "
                             f"{', '.join(changes)} would not act")
        def changed(controller):
            if changes.get("distance") == "true":
                # The true distance makes a nominal one inert.
                controller = dataclasses.replace(
                    controller, nominal_distance=MpcSpec.nominal_distance)
            return dataclasses.replace(controller, **changes)
        return self.replace(agents=[dataclasses.replace(
            agent, controller=changed(agent.controller))
            if isinstance(agent.controller, MpcSpec) else agent
            for agent in self.agents])


#: Fault types and the fields each takes (required, optional).
FAULT_FIELDS = {
    "bearing_dropout": (("agent", "start", "duration"), ()),
    "bearing_outliers": (("agent", "probability", "magnitude"), ()),
    "message_loss": (("agent",), ("probability", "bursts")),
    "message_delay": (("agent", "seconds"), ()),
    "solver_failure": (("agent", "probability"), ()),
    "rotor_efficiency": (("agent", "rotor", "factor", "start"), ()),
    "wheel_limit": (("agent", "limit", "start"), ()),
}
FAULT_TYPES = tuple(FAULT_FIELDS)


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """One injected fault (issue 16; README "Faults"). ``type`` says which;
    each type takes the fields of `FAULT_FIELDS`, the others stay None.
    ``bursts`` is a list of ``{start, duration}`` windows of certain loss.
    Random faults draw from the run's seed."""

    type: str
    agent: str
    start: Optional[float] = None
    duration: Optional[float] = None
    probability: Optional[float] = None
    magnitude: Optional[float] = None
    bursts: Optional[tuple] = None
    seconds: Optional[float] = None
    rotor: Optional[int] = None
    factor: Optional[float] = None
    limit: Optional[float] = None

    def check(self, path):
        _choice(f"{path}.type", self.type, FAULT_TYPES)
        if not isinstance(self.agent, str) or not self.agent:
            _fail(f"{path}.agent", f"must name an agent, got {self.agent!r}")
        required, optional = FAULT_FIELDS[self.type]
        for field in dataclasses.fields(self):
            key = field.name
            if key in ("type", "agent"):
                continue
            value = getattr(self, key)
            if key in required and value is None:
                _fail(f"{path}.{key}", f"missing (a {self.type} needs "
                      f"{', '.join(required)})")
            if key not in required + optional and value is not None:
                _fail(f"{path}.{key}", f"a {self.type} has no {key} (it "
                      f"takes {', '.join(required + optional)})")
        for key in ("start", "duration", "seconds", "magnitude"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, _number(
                    f"{path}.{key}", getattr(self, key),
                    positive=key in ("duration", "seconds"),
                    nonnegative=True))
        for key in ("probability", "factor"):
            value = getattr(self, key)
            if value is not None:
                value = _number(f"{path}.{key}", value, nonnegative=True)
                if value > 1.0:
                    _fail(f"{path}.{key}", f"must be in [0, 1], got {value!r}")
                object.__setattr__(self, key, value)
        if self.factor is not None and self.factor <= 0.0:
            _fail(f"{path}.factor", f"must be positive, got {self.factor!r}")
        if self.limit is not None:
            object.__setattr__(self, "limit", _number(
                f"{path}.limit", self.limit, positive=True))
        if self.rotor is not None and (
                isinstance(self.rotor, bool) or not isinstance(self.rotor, int)
                or not 0 <= self.rotor <= 3):
            _fail(f"{path}.rotor", f"must be 0, 1, 2 or 3, got {self.rotor!r}")
        if self.type == "message_loss":
            if self.probability is None:
                object.__setattr__(self, "probability", 0.0)
            if self.bursts is None:
                object.__setattr__(self, "bursts", ())
            if not isinstance(self.bursts, (list, tuple)):
                _fail(f"{path}.bursts", "must be a list of {start, "
                      f"duration}}, got {self.bursts!r}")
            bursts = []
            for k, burst in enumerate(self.bursts):
                where = f"{path}.bursts[{k}]"
                if not isinstance(burst, dict) or \
                        set(burst) != {"start", "duration"}:
                    _fail(where, f"must be {{start, duration}}, got {burst!r}")
                bursts.append({
                    "start": _number(f"{where}.start", burst["start"],
                                     nonnegative=True),
                    "duration": _number(f"{where}.duration",
                                        burst["duration"], positive=True)})
            object.__setattr__(self, "bursts", tuple(bursts))

    def windows(self):
        """The (start, end) windows of this fault [s]: a dropout's, the
        bursts of a loss, (start, start) for a step change; none for the
        faults spread over the run."""
        if self.type == "bearing_dropout":
            return [(self.start, self.start + self.duration)]
        if self.type == "message_loss":
            return [(b["start"], b["start"] + b["duration"])
                    for b in self.bursts]
        if self.type in ("rotor_efficiency", "wheel_limit"):
            return [(self.start, self.start)]
        return []


def check_faults(scenario):
    """Every fault of `scenario` names an agent it can act on."""
    if not isinstance(scenario.faults, (list, tuple)):
        _fail("faults", f"must be a list of faults, got {scenario.faults!r}")
    object.__setattr__(scenario, "faults", tuple(scenario.faults))
    for k, fault in enumerate(scenario.faults):
        path = f"faults[{k}]"
        if not isinstance(fault, FaultSpec):
            _fail(path, f"must be a fault, got {fault!r}")
        fault.check(path)
        try:
            agent = scenario.agent(fault.agent)
        except KeyError:
            _fail(f"{path}.agent", f"unknown agent {fault.agent!r}")
        mpc = isinstance(agent.controller, MpcSpec)
        if fault.type in ("bearing_dropout", "bearing_outliers",
                          "message_loss", "message_delay",
                          "solver_failure") and not mpc:
            _fail(f"{path}.agent", f"a {fault.type} acts on an MPC follower; "
                  f"{agent.name} is a {agent.role} with a "
                  f"{agent.controller.type} controller")
        if fault.type in ("bearing_dropout", "bearing_outliers") and \
                agent.controller.distance == "estimated":
            _fail(f"{path}.agent", f"a {fault.type} needs the true or "
                  f"nominal distance; {agent.name}'s distance estimator "
                  "reads every bearing")
        kind = {"rotor_efficiency": "quadrotor", "wheel_limit": "unicycle"}
        if fault.type in kind and agent.kind != kind[fault.type]:
            _fail(f"{path}.agent", f"a {fault.type} needs a "
                  f"{kind[fault.type]}; {agent.name} is a {agent.kind}")
    for k, fault in enumerate(scenario.faults):
        for j, other in enumerate(scenario.faults[:k]):
            if (fault.type, fault.agent) == (other.type, other.agent) and \
                    fault.type not in ("bearing_dropout", "rotor_efficiency"):
                _fail(f"faults[{k}]", f"a second {fault.type} on "
                      f"{fault.agent} (faults[{j}]); give one")
