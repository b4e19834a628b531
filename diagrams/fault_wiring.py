"""Wires a scenario's faults (issue 16) into its diagram: the injectors of
`bearing_formation.systems.faults` between a follower's sensor or radio
link and its MPC, their random draws from Drake `RandomSource`s (seeded by
the run's seed), and the MPC's own fault settings. Plant faults (rotors,
wheels) are built into the agents (`plant_faults`)."""

from pydrake.common import RandomDistribution
from pydrake.systems.primitives import RandomSource

from bearing_formation.systems.faults import BearingFaults, MessageLink


def plant_faults(scenario, agent):
    """The keyword arguments of `make_quadrotor` / `make_unicycle` for the
    faults on `agent` (a spec)."""
    if agent.kind == "quadrotor":
        changes = [(f.rotor, f.factor, f.start) for f in
                   scenario.faults_of(agent.name, "rotor_efficiency")]
        return {"rotor_efficiency": changes} if changes else {}
    limits = scenario.faults_of(agent.name, "wheel_limit")
    return {"wheel_limit": (limits[0].limit, limits[0].start)} \
        if limits else {}


def _uniform(builder, name, size, period):
    return builder.AddNamedSystem(
        name, RandomSource(RandomDistribution.kUniform, size,
                           period)).get_output_port()


def add_message_faults(builder, built, follower, message, period):
    """The leader's message through a `MessageLink` when `follower` has a
    message_loss or message_delay; returns (message port, the link or
    None)."""
    faults = built.scenario.faults_of(follower.spec.name, "message_loss",
                                      "message_delay")
    if not faults:
        return message, None
    loss = next((f for f in faults if f.type == "message_loss"), None)
    delay = next((f for f in faults if f.type == "message_delay"), None)
    name = follower.name
    link = builder.AddNamedSystem(f"{name}_message_link", MessageLink(
        message.size(), period,
        loss_probability=0.0 if loss is None else loss.probability,
        bursts=() if loss is None else [
            (b["start"], b["start"] + b["duration"]) for b in loss.bursts],
        delay=0.0 if delay is None else delay.seconds))
    builder.Connect(message, link.GetInputPort("message"))
    if link.loss_probability > 0:
        builder.Connect(_uniform(builder, f"{name}_message_loss_draw", 1,
                                 period), link.GetInputPort("draw"))
    built.fault_systems.setdefault(follower.spec.name, {})["message"] = link
    return link.GetOutputPort("message"), link


def add_bearing_faults(builder, built, follower, bearing, period):
    """The bearing through `BearingFaults` when `follower` has a dropout or
    outliers; returns (bearing port, valid port or None)."""
    faults = built.scenario.faults_of(follower.spec.name, "bearing_dropout",
                                      "bearing_outliers")
    if not faults:
        return bearing, None
    outliers = next((f for f in faults if f.type == "bearing_outliers"),
                    None)
    name = follower.name
    injector = builder.AddNamedSystem(f"{name}_bearing_faults", BearingFaults(
        period, dropouts=[w for f in faults for w in f.windows()],
        outlier_probability=0.0 if outliers is None else outliers.probability,
        outlier_magnitude=0.0 if outliers is None else outliers.magnitude))
    builder.Connect(bearing, injector.GetInputPort("bearing"))
    if injector.outlier_probability > 0:
        builder.Connect(_uniform(builder, f"{name}_bearing_outlier_draw", 4,
                                 period), injector.GetInputPort("draw"))
    built.fault_systems.setdefault(follower.spec.name, {})["bearing"] = \
        injector
    return injector.GetOutputPort("bearing"), \
        injector.GetOutputPort("bearing_valid")


def add_mpc_faults(builder, built, follower, mpc, valid, link, period):
    """Connects the fault inputs of a follower's MPC: the bearing's
    validity, the message's age, the draws of forced solver failures."""
    if valid is not None:
        builder.Connect(valid, mpc.GetInputPort("bearing_valid"))
    if link is not None:
        builder.Connect(link.GetOutputPort("message_age"),
                        mpc.GetInputPort("message_age"))
    failures = built.scenario.faults_of(follower.spec.name, "solver_failure")
    if failures and failures[0].probability > 0:
        mpc.forced_failure_probability = failures[0].probability
        builder.Connect(_uniform(builder, f"{follower.name}_solver_failure_draw",
                                 1, period), mpc.GetInputPort("fault_draw"))
