"""The built-in scenarios of SPEC 4, by name; `load_scenario` takes a
built-in name or a scenario file."""

import dataclasses
import math
import os

from bearing_formation.diagrams.formation import FORMATION_SCENARIOS
from bearing_formation.diagrams.scenario import (
    FaultSpec,
    AgentSpec,
    DistanceFollowerSpec,
    MpcSpec,
    NoiseSpec,
    ObstacleSpec,
    Scenario,
)
from bearing_formation.systems.bearing import normalized_desired_bearing


def unit(*g):
    """A desired bearing as a unit vector: the thesis' values (0.6, 0.6,
    0.52) have norm 0.995, and built-in scenarios load without the
    normalisation warning a user's file gets."""
    return tuple(float(v) for v in normalized_desired_bearing(g, warn=False))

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


UAV_FOLLOWER = AgentSpec(
    name="uav_follower", kind="quadrotor", role="follower",
    position=(-0.15, 0.0, 1.04), velocity=(0.1, 0.0, -0.46),
    # The thesis' start overlaps the leader (0.15 m apart, radii 0.33 m):
    # its clearance row separates the two within 1 s, and the follower then
    # holds its bearing at about 0.77 m instead of the thesis' 0.13 m, where
    # the bearing terms alone converge slowly: the bearing guidance k = 1/s.
    controller=MpcSpec(leader="uav_leader",
                       desired_bearing=(0.6, 0.6, 0.52915),
                       bearing_velocity_gain=1.0))
UGV_1 = AgentSpec(
    name="ugv_1", kind="unicycle", role="follower", position=(-0.3, 0.0, 0.0),
    controller=MpcSpec(leader="uav_leader",
                       desired_bearing=unit(0.6, 0.6, 0.52)))
# The thesis gives no g* for ugv_2: the mirror of ugv_1's keeps the two
# apart (one bearing would bring both to one point).
UGV_2 = AgentSpec(
    name="ugv_2", kind="unicycle", role="follower", position=(0.3, 0.0, 0.0),
    controller=MpcSpec(leader="uav_leader",
                       desired_bearing=unit(0.6, -0.6, 0.52)))

# Sec. 5.5: Simulink band-limited white noise of power 0.001 sampled every
# 1 ms has sigma = sqrt(0.001 / 0.001) = 1 m/s per sample.
THESIS_NOISE = NoiseSpec(velocity={"ugv_1": (1.0, 0.0, 0.0),
                                   "ugv_2": (1.0, 1.0, 0.0)},
                         period=0.001)


def ugv_ugv():
    g_star = (1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 0.0)
    return Scenario(
        name="ugv-ugv",
        description="Unicycle follower with a bearing MPC behind a unicycle "
                    "leader, undirected edge (App. D).",
        agents=[
            AgentSpec(name="ugv_leader", kind="unicycle", role="leader",
                      position=(0.0, 0.0, 0.0)),
            AgentSpec(name="ugv_follower", kind="unicycle", role="follower",
                      position=(0.15, 0.15, 0.0),
                      controller=MpcSpec(
                          leader="ugv_leader", desired_bearing=g_star,
                          reverse_desired_bearing=tuple(-v for v in g_star))),
        ])


def uav_uav():
    return Scenario(
        name="uav-uav",
        description="Quadrotor follower with a bearing MPC behind the "
                    "quadrotor leader (Sec. 5.1).",
        agents=[UAV_LEADER, UAV_FOLLOWER])


def uav_ugv():
    return Scenario(
        name="uav-ugv",
        description="Unicycle follower with a bearing MPC below the "
                    "quadrotor leader (Sec. 5.2).",
        agents=[UAV_LEADER, UGV_1])


def uav_2ugv():
    return Scenario(
        name="uav-2ugv",
        description="Two unicycle followers, one MPC each, below the "
                    "quadrotor leader (Sec. 5.3).",
        agents=[UAV_LEADER, UGV_1, UGV_2])


def team():
    return Scenario(
        name="team",
        description="The whole team in one diagram: quadrotor leader, "
                    "quadrotor follower and two unicycle followers (Sec. 5.4).",
        agents=[UAV_LEADER, UAV_FOLLOWER, UGV_1, UGV_2])


def team_noise():
    # The noise (1 m/s per 1-ms sample) is 20 times the leader's speed: the
    # unicycles are told how noisy their link is and fuse it with the leader
    # position they see (`LeaderVelocityFusion`), trusted to 0.1 mm (the
    # bearings are exact here). The course rate they derive from it drives
    # a feed-forward of the arm's length (about 3 m): it is filtered over
    # 1 s (over 0.2 s ugv_2 wobbles by 0.02-0.04 in bearing).
    agents = [dataclasses.replace(a, controller=dataclasses.replace(
        a.controller,
        leader_velocity_noise=THESIS_NOISE.velocity[a.name],
        leader_position_sigma=1e-4, leader_velocity_filter=1.0))
        if a.name in THESIS_NOISE.velocity else a for a in team().agents]
    return team().replace(
        name="team-noise",
        description="The team with white noise on the leader velocity the "
                    "unicycles receive (Sec. 5.5).",
        agents=agents, noise=THESIS_NOISE)


def team_faults():
    """The team through several faults at once (issue 16; README "Faults")."""
    fault = FaultSpec
    return team().replace(
        name="team-faults",
        description="The team with faults: bearing dropouts, outliers, "
                    "message loss and delay, forced solver failures, a worn "
                    "rotor and a lower wheel limit.",
        faults=[
            fault(type="bearing_dropout", agent="uav_follower", start=25.0,
                  duration=1.0),
            fault(type="solver_failure", agent="uav_follower",
                  probability=0.02),
            fault(type="rotor_efficiency", agent="uav_follower", rotor=0,
                  factor=0.9, start=30.0),
            fault(type="bearing_outliers", agent="ugv_1", probability=0.01,
                  magnitude=0.5),
            fault(type="message_loss", agent="ugv_1", probability=0.1,
                  bursts=[{"start": 35.0, "duration": 0.5}]),
            fault(type="message_delay", agent="ugv_2", seconds=0.05),
            fault(type="wheel_limit", agent="ugv_2", limit=10.0, start=20.0),
            fault(type="bearing_dropout", agent="ugv_2", start=40.0,
                  duration=1.0),
        ])


def team_obstacles():
    # Two pillars 3 m tall, 0.1 m in radius, where the unicycles would be
    # about 25 s into the team's run: each must go around its pillar (its
    # range to the leader is fixed by the leader's height). The quadrotor
    # follower starts clear of its leader, at its place in the formation
    # (0.78 m, clearance 0.125 m), not at the thesis' overlapping start
    # (that is `team`).
    pillars = [ObstacleSpec(name=f"pillar_{k}", shape="cylinder",
                            center=(x, y, 1.5), radius=0.1, height=3.0)
               for k, (x, y) in enumerate([(-1.65, -1.41), (-1.3, 1.92)],
                                          1)]
    # Kept clear of its leader the follower flies at 0.78 m instead of the
    # thesis' 0.13 m, where the bearing terms alone converge slowly (0.62
    # after 10 s): the bearing guidance k = 1/s.
    follower = dataclasses.replace(
        UAV_FOLLOWER, position=(-0.45, -0.48, 0.59), velocity=(0.1, 0.0, 0.0),
        controller=dataclasses.replace(UAV_FOLLOWER.controller,
                                       bearing_velocity_gain=1.0))
    return team().replace(
        name="team-obstacles",
        description="The team with a pillar on each unicycle's path: the "
                    "followers keep 0.1 m of clearance from the pillars and "
                    "their leader while they hold their bearings.",
        agents=[UAV_LEADER, follower, UGV_1, UGV_2], obstacles=pillars)


SCENARIOS = {
    "ugv-tracking": ugv_tracking,
    "uav-tracking": uav_tracking,
    "ugv-distance-lf": ugv_distance_lf,
    "ugv-ugv": ugv_ugv,
    "uav-uav": uav_uav,
    "uav-ugv": uav_ugv,
    "uav-2ugv": uav_2ugv,
    "team": team,
    "team-noise": team_noise,
    "team-faults": team_faults,
    "team-obstacles": team_obstacles,
    **FORMATION_SCENARIOS,
}

DEFAULT_SCENARIO = "team"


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


def load_scenario(name_or_path):
    """A built-in scenario by name, or a scenario file (.yaml or .yml, or
    any path that exists). ValueError naming the known scenarios, or the
    key path of a bad value in a file."""
    name = os.fspath(name_or_path)
    if name in SCENARIOS:
        return get_scenario(name)
    if name.endswith((".yaml", ".yml")) or os.path.sep in name or \
            os.path.exists(name):
        from bearing_formation.diagrams.scenario_io import load_scenario
        return load_scenario(name)
    return get_scenario(name)
