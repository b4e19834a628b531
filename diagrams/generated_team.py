"""Generated teams of any size for the scaling benchmark (issue 13): `n`
bearing-MPC followers around one quadrotor leader, one quadrotor to every
two unicycles (quadrotor, unicycle, unicycle, quadrotor, ...: the default
team's mix, the same in teams of 3, 6 and 12), every desired bearing
chosen so that nobody collides.

The leader starts on its reference (at its altitude, at its speed) and
each follower where its desired bearing to the leader holds, at rest in
the leader's frame: the run is the formation's steady motion, not the
team's climb and approach (a unicycle that starts at its formation point
holds it at once, and while the leader climbs it would back away, where
its free relative heading drifts: two unicycles met that way). The
quadrotor followers fly level with the leader on horizontal rings about
it (their range is set by where they start: a bearing fixes the direction
only), spread evenly in azimuth; the unicycles drive on the ground on arcs
behind the leader (a unicycle follower needs its leader ahead, g*_x > 0),
their horizontal range set by the leader's height. Rings and arcs are
filled up to `RING_CAPACITY` / `ARC_CAPACITY` followers and then the next,
wider one is started, so that neighbours stay more than `MIN_GAP` apart
between their bodies (`default_radius`).
"""

import dataclasses
import math

import numpy as np

from bearing_formation.diagrams.library import UAV_LEADER
from bearing_formation.diagrams.scenario import (
    AgentSpec,
    MpcSpec,
    ReferenceSpec,
    Scenario,
    default_radius,
)

#: Gap [m] kept between the bodies of neighbours at the start.
MIN_GAP = 0.3
#: Range [m] of the first quadrotor ring, and how much wider each next is.
QUADROTOR_RANGE, QUADROTOR_RING_STEP = 1.3, 0.9
#: Horizontal range [m] of the first unicycle arc, and how much wider each
#: next is.
UNICYCLE_RANGE, UNICYCLE_ARC_STEP = 2.5, 1.5
#: Half the arc the unicycles spread over [rad]: the leader well ahead.
ARC_HALF_WIDTH = math.radians(60.0)
RING_CAPACITY, ARC_CAPACITY = 6, 6


def follower_kinds(followers):
    """The kinds of `followers` generated followers: quadrotor, unicycle,
    unicycle, quadrotor, ..."""
    return ["quadrotor" if k % 3 == 0 else "unicycle"
            for k in range(followers)]


def _rings(count, capacity):
    """(ring index, index on the ring, followers on that ring) of `count`
    followers filling rings of `capacity`."""
    slots = []
    for ring in range(math.ceil(count / capacity)):
        on_ring = min(capacity, count - ring * capacity)
        slots += [(ring, k, on_ring) for k in range(on_ring)]
    return slots


def _leader(reference):
    """The quadrotor leader of `team`, started on `reference`."""
    x, y, heading = reference.start
    return dataclasses.replace(
        UAV_LEADER, position=(x, y, reference.altitude), heading=heading,
        velocity=(reference.speed * math.cos(heading),
                  reference.speed * math.sin(heading), 0.0))


def _quadrotor(name, leader, ring, k, on_ring, jacobian_interval):
    distance = QUADROTOR_RANGE + ring * QUADROTOR_RING_STEP
    # Rings offset by half a slot, so followers of two rings do not line up.
    azimuth = 2.0 * math.pi * (k + 0.5 * ring) / on_ring
    g = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    position = np.asarray(leader.position) - distance * g
    return AgentSpec(
        name=name, kind="quadrotor", role="follower",
        position=tuple(position), velocity=leader.velocity,
        heading=leader.heading,
        controller=MpcSpec(leader=leader.name, desired_bearing=tuple(g),
                           jacobian_interval=jacobian_interval))


def _unicycle(name, leader, ring, k, on_ring, jacobian_interval):
    horizontal = UNICYCLE_RANGE + ring * UNICYCLE_ARC_STEP
    azimuth = 0.0 if on_ring == 1 else \
        -ARC_HALF_WIDTH + 2.0 * ARC_HALF_WIDTH * k / (on_ring - 1)
    x, y, height = leader.position
    g = np.array([horizontal * math.cos(azimuth),
                  horizontal * math.sin(azimuth), height])
    g /= np.linalg.norm(g)
    position = (x - horizontal * math.cos(azimuth),
                y - horizontal * math.sin(azimuth), 0.0)
    return AgentSpec(
        name=name, kind="unicycle", role="follower", position=position,
        heading=leader.heading,
        controller=MpcSpec(leader=leader.name, desired_bearing=tuple(g),
                           jacobian_interval=jacobian_interval))


def generated_team(followers, jacobian_interval=MpcSpec.jacobian_interval):
    """A Scenario "generated-{followers}": the quadrotor leader of `team`
    on the default reference and `followers` MPC followers (see the
    module docstring), each with `jacobian_interval`. ValueError unless
    `followers` is a positive integer."""
    if isinstance(followers, bool) or not isinstance(followers, int) or \
            followers < 1:
        raise ValueError(f"followers must be a positive integer, got "
                         f"{followers!r}")
    kinds = follower_kinds(followers)
    reference = ReferenceSpec()
    leader = _leader(reference)
    quadrotors = _rings(kinds.count("quadrotor"), RING_CAPACITY)
    unicycles = _rings(kinds.count("unicycle"), ARC_CAPACITY)
    agents = [leader]
    for k, kind in enumerate(kinds):
        name = f"{'uav' if kind == 'quadrotor' else 'ugv'}_{k + 1}"
        if kind == "quadrotor":
            agents.append(_quadrotor(name, leader, *quadrotors.pop(0),
                                     jacobian_interval))
        else:
            agents.append(_unicycle(name, leader, *unicycles.pop(0),
                                    jacobian_interval))
    return Scenario(
        name=f"generated-{followers}",
        description=f"A generated team: {followers} bearing-MPC followers "
                    f"({kinds.count('quadrotor')} quadrotors, "
                    f"{kinds.count('unicycle')} unicycles) around one "
                    "quadrotor leader.", agents=agents, reference=reference)


def start_gaps(scenario):
    """The smallest gap [m] between two agents' bodies at the start."""
    agents = scenario.agents
    return min(
        float(np.linalg.norm(np.subtract(a.position, b.position)))
        - default_radius(a.kind) - default_radius(b.kind)
        for i, a in enumerate(agents) for b in agents[i + 1:])

