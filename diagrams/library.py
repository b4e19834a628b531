"""The built-in scenarios of SPEC 4, by name."""

import math

from diagrams.scenario import (
    AgentSpec,
    DistanceFollowerSpec,
    MpcSpec,
    NoiseSpec,
    Scenario,
)

UAV_LEADER = AgentSpec(name="uav_leader", kind="quadrotor", role="leader",
                       position=(0.0, 0.0, 1.0), velocity=(0.1, 0.0, 0.0))


def ugv_tracking():
    return Scenario(
        name="ugv-tracking",
        description="A unicycle tracks the reference with the law of "
                    "Eq. 2.16-2.20 (Sec. 2.1.4).",
        agents=[AgentSpec(name="ugv", kind="unicycle", role="tracker",
                          position=(0.10, 0.10, 0.0))])


def uav_tracking():
    return Scenario(
        name="uav-tracking",
        description="A quadrotor tracks the reference at z = 2 m with the "
                    "cascaded PID of Eq. 2.27-2.29 (Sec. 2.1.6).",
        agents=[AgentSpec(name="uav", kind="quadrotor", role="tracker",
                          position=(0.0, 0.0, 1.0))])


def ugv_distance_lf():
    return Scenario(
        name="ugv-distance-lf",
        description="Two unicycles: the follower keeps rho = 0.3 m and "
                    "alpha = pi/6 to the leader (Sec. 3.3).",
        agents=[
            AgentSpec(name="ugv_leader", kind="unicycle", role="leader",
                      position=(0.0, 0.0, 0.0)),
            AgentSpec(name="ugv_follower", kind="unicycle", role="follower",
                      position=(0.05, 0.05, 0.0),
                      controller=DistanceFollowerSpec(
                          leader="ugv_leader", desired_distance=0.3,
                          desired_angle=math.pi / 6, gain=1.0)),
        ])


SCENARIOS = {
    "ugv-tracking": ugv_tracking,
    "uav-tracking": uav_tracking,
    "ugv-distance-lf": ugv_distance_lf,
}

DEFAULT_SCENARIO = "ugv-distance-lf"


def scenario_names():
    return list(SCENARIOS)


def get_scenario(name):
    """The built-in scenario `name`; ValueError naming the known ones."""
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: "
                         f"{', '.join(SCENARIOS)}") from None
    return factory()
