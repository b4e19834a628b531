"""Fault injectors as Drake systems (issue 16): what a faulty sensor, radio
link, rotor or wheel does to the signal that passes through it.

Random faults draw from an input the caller connects to a Drake
`RandomSource` (uniform on [0, 1]), so they follow the context's random
state: `diagram.SetRandomContext(context, RandomGenerator(seed))` gives the
same run for the same seed. The injectors that sample (`BearingFaults`,
`MessageLink`) hold their output in discrete state, updated every
``period``: their output is not direct feedthrough and lags the input by
one period. Float only (they are not plants).
"""

import numpy as np
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.checks import require_positive


def _in_windows(t, windows):
    return any(start <= t < end for start, end in windows)


class BearingFaults(LeafSystem):
    """A bearing sensor's faults: dropouts (no measurement) and outliers.

    .. pydrake_system::

        name: BearingFaults
        input_ports:
        - bearing
        - draw (optional)
        output_ports:
        - bearing
        - bearing_valid
        - counts

    Every ``period`` it samples ``bearing`` (3). Inside a dropout window
    ``[start, end)`` it delivers nothing: ``bearing`` is zero and
    ``bearing_valid`` is 0 (1 otherwise), so a reader knows it has no
    measurement. Outside, with probability ``outlier_probability`` (``draw``
    [0] below it; ``draw`` is 4 uniform samples) the bearing is replaced by
    the unit vector of g + magnitude * e, e the unit vector of
    2 draw[1:4] - 1. ``counts = [outliers injected, steps without a
    measurement]``. Discrete state: [bearing (3), valid, counts (2)].
    """

    def __init__(self, period=0.001, dropouts=(), outlier_probability=0.0,
                 outlier_magnitude=0.0):
        super().__init__()
        self.period = float(require_positive("period", period))
        self.dropouts = tuple((float(a), float(b)) for a, b in dropouts)
        for start, end in self.dropouts:
            if not 0 <= start < end < np.inf:
                raise ValueError(f"dropout window ({start!r}, {end!r}) must "
                                 "satisfy 0 <= start < end")
        if not 0.0 <= outlier_probability <= 1.0:
            raise ValueError("outlier_probability must be in [0, 1], got "
                             f"{outlier_probability!r}")
        if not 0.0 <= outlier_magnitude < np.inf:
            raise ValueError("outlier_magnitude must be finite and "
                             f"non-negative, got {outlier_magnitude!r}")
        self.outlier_probability = float(outlier_probability)
        self.outlier_magnitude = float(outlier_magnitude)
        self._bearing = self.DeclareVectorInputPort("bearing", 3)
        self._draw = self.DeclareVectorInputPort("draw", 4)
        index = self.DeclareDiscreteState(6)
        self.DeclareVectorOutputPort(
            "bearing", 3, lambda c, o: o.SetFromVector(
                c.get_discrete_state(index).get_value()[0:3]),
            {self.discrete_state_ticket(index)})
        self.DeclareVectorOutputPort(
            "bearing_valid", 1, lambda c, o: o.SetFromVector(
                c.get_discrete_state(index).get_value()[3:4]),
            {self.discrete_state_ticket(index)})
        self.DeclareVectorOutputPort(
            "counts", 2, lambda c, o: o.SetFromVector(
                c.get_discrete_state(index).get_value()[4:6]),
            {self.discrete_state_ticket(index)})
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._update)

    def _update(self, context, discrete_state):
        state = context.get_discrete_state(0).get_value()
        outliers, missing = state[4], state[5]
        g = np.asarray(self._bearing.Eval(context), dtype=float)
        valid = 1.0
        if _in_windows(context.get_time(), self.dropouts):
            g, valid, missing = np.zeros(3), 0.0, missing + 1
        elif self.outlier_probability > 0:
            draw = self._draw.Eval(context)
            if draw[0] < self.outlier_probability:
                e = 2.0 * np.asarray(draw[1:4]) - 1.0
                e = e / max(np.linalg.norm(e), 1e-9)
                bad = g + self.outlier_magnitude * e
                norm = np.linalg.norm(bad)
                if norm > 1e-9:
                    g = bad / norm
                outliers += 1
        discrete_state.get_mutable_vector(0).SetFromVector(
            np.concatenate([g, [valid, outliers, missing]]))


class MessageLink(LeafSystem):
    """A radio link: delay, random loss and bursts of loss; the receiver
    holds the last message it got and knows its age.

    .. pydrake_system::

        name: MessageLink
        input_ports:
        - message
        - draw (optional)
        output_ports:
        - message
        - message_age
        - counts

    Every ``period`` the link takes the ``message`` sent now and delivers
    the one sent ``delay`` seconds ago (rounded to periods), unless it is
    lost: inside a burst ``[start, end)`` or with ``loss_probability``
    (``draw`` [0], uniform, below it). The output holds the last delivered
    message; ``message_age`` is the time since it was sent; ``counts =
    [messages lost, largest age seen]``. Discrete state: [the delay line
    (delay steps x size), held message (size), time it was sent, counts].
    """

    def __init__(self, size, period=0.001, loss_probability=0.0, bursts=(),
                 delay=0.0):
        super().__init__()
        self.size = int(size)
        self.period = float(require_positive("period", period))
        if not 0.0 <= loss_probability <= 1.0:
            raise ValueError("loss_probability must be in [0, 1], got "
                             f"{loss_probability!r}")
        if not 0.0 <= delay < np.inf:
            raise ValueError(f"delay must be finite and non-negative, got "
                             f"{delay!r}")
        self.loss_probability = float(loss_probability)
        self.bursts = tuple((float(a), float(b)) for a, b in bursts)
        self.delay_steps = int(round(delay / self.period))
        self._message = self.DeclareVectorInputPort("message", self.size)
        self._draw = self.DeclareVectorInputPort("draw", 1)
        n, D = self.size, self.delay_steps
        self._held = slice(D * n, D * n + n)
        self._sent = D * n + n
        index = self.DeclareDiscreteState(D * n + n + 3)
        ticket = {self.discrete_state_ticket(index)}
        self.DeclareVectorOutputPort(
            "message", n, lambda c, o: o.SetFromVector(
                c.get_discrete_state(index).get_value()[self._held]), ticket)
        self.DeclareVectorOutputPort(
            "message_age", 1, self._age,
            ticket | {self.time_ticket()})
        self.DeclareVectorOutputPort(
            "counts", 2, lambda c, o: o.SetFromVector(
                c.get_discrete_state(index).get_value()[-2:]), ticket)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)

    def _age(self, context, output):
        sent = context.get_discrete_state(0).get_value()[self._sent]
        output.SetFromVector([max(0.0, context.get_time() - sent)])

    def _initialize(self, context, discrete_state):
        message = np.asarray(self._message.Eval(context), dtype=float)
        t = context.get_time()
        discrete_state.get_mutable_vector(0).SetFromVector(np.concatenate(
            [np.tile(message, self.delay_steps + 1), [t, 0.0, 0.0]]))

    def _update(self, context, discrete_state):
        state = context.get_discrete_state(0).get_value()
        n, D, t = self.size, self.delay_steps, context.get_time()
        message = np.asarray(self._message.Eval(context), dtype=float)
        line = np.concatenate([state[:D * n], message])
        arriving, line = line[:n], line[n:]
        held, sent = state[self._held], state[self._sent]
        lost, oldest = state[-2], state[-1]
        dropped = _in_windows(t, self.bursts) or (
            self.loss_probability > 0
            and self._draw.Eval(context)[0] < self.loss_probability)
        if dropped:
            lost += 1
        else:
            held, sent = arriving, t - D * self.period
        oldest = max(oldest, t - sent)
        discrete_state.get_mutable_vector(0).SetFromVector(
            np.concatenate([line, held, [sent, lost, oldest]]))


class RotorEfficiency(LeafSystem):
    """Worn rotors: each rotor's thrust (and drag torque) times a factor
    from a start time on.

    .. pydrake_system::

        name: RotorEfficiency
        input_ports:
        - rotor_speeds_squared
        output_ports:
        - rotor_speeds_squared

    ``changes`` is a list of (rotor, factor, start); thrust and torque are
    c u^2, so the factor multiplies u_i^2 for t >= start.
    """

    def __init__(self, changes):
        super().__init__()
        self.changes = tuple((int(r), float(f), float(s))
                             for r, f, s in changes)
        for rotor, factor, start in self.changes:
            if rotor not in range(4) or not 0 < factor <= 1 or start < 0:
                raise ValueError(f"rotor efficiency change {rotor, factor, start!r}:"
                                 " rotor 0-3, factor in (0, 1], start >= 0")
        self._input = self.DeclareVectorInputPort("rotor_speeds_squared", 4)
        self.DeclareVectorOutputPort("rotor_speeds_squared", 4, self._calc)

    def factors(self, t):
        factors = np.ones(4)
        for rotor, factor, start in self.changes:
            if t >= start:
                factors[rotor] = factor
        return factors

    def _calc(self, context, output):
        output.SetFromVector(self.factors(context.get_time())
                             * self._input.Eval(context))


class WheelLimit(LeafSystem):
    """Wheels whose speed limit drops to ``limit`` at ``start``.

    .. pydrake_system::

        name: WheelLimit
        input_ports:
        - wheel_speeds
        output_ports:
        - wheel_speeds

    Clips both wheel speeds to [-limit, limit] for t >= start; passes them
    through before.
    """

    def __init__(self, limit, start):
        super().__init__()
        self.limit = float(require_positive("limit", limit))
        if not 0 <= start < np.inf:
            raise ValueError(f"start must be finite and >= 0, got {start!r}")
        self.start = float(start)
        self._input = self.DeclareVectorInputPort("wheel_speeds", 2)
        self.DeclareVectorOutputPort("wheel_speeds", 2, self._calc)

    def _calc(self, context, output):
        u = self._input.Eval(context)
        if context.get_time() >= self.start:
            u = np.clip(u, -self.limit, self.limit)
        output.SetFromVector(u)


__all__ = ["BearingFaults", "MessageLink", "RotorEfficiency",
           "WheelLimit"]
