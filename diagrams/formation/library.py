"""The built-in formation scenarios of Ch. 4."""

from bearing_formation.diagrams.formation.scenario import FormationScenario


def bearing_leaderless():
    square = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0))
    return FormationScenario(
        name="bearing-leaderless",
        description="Four single integrators reach a square from bearings "
                    "only, no leader (Eq. 4.5); centroid and scale invariant.",
        target=square, edges=((0, 1), (1, 2), (2, 3), (3, 0), (0, 2)),
        initial=((0.3, -0.4), (1.6, 0.5), (2.4, 1.2), (-0.5, 1.5)),
        law="leaderless", duration=30.0)


def bearing_tracking():
    target = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (1.0, 3.0))
    return FormationScenario(
        name="bearing-tracking",
        description="Two leaders, stationary for 10 s then at constant "
                    "velocity; three followers track p_f*(t) with the PI law "
                    "(Eq. 4.26).",
        target=target,
        edges=((2, 1), (2, 3), (3, 0), (3, 2), (2, 0), (4, 2), (4, 3)),
        initial=((0.0, 0.0), (2.0, 0.0), (2.6, 1.2), (-0.4, 2.5), (1.5, 2.4)),
        law="proportional-integral", leaders=(0, 1),
        leader_velocity=((0.0, (0.0, 0.0)), (10.0, (0.1, 0.05))),
        gain=3.0, integral_gain=3.0, duration=40.0)


def bearing_quadrotors():
    target = ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.0, 1.8, 0.0),
              (1.0, 0.6, 1.6))
    edges = tuple((i, j) for i in range(4) for j in range(4) if i != j)
    return FormationScenario(
        name="bearing-quadrotors",
        description="Four quadrotors on the simplified model 4.6 reach a "
                    "tetrahedron from bearings in their own yaw frames "
                    "(Eq. 4.13-4.14).",
        target=target, edges=edges,
        initial=((0.3, -0.3, 0.2), (2.2, 0.4, -0.2), (0.6, 2.1, 0.3),
                 (1.3, 0.9, 1.2)),
        target_headings=(0.0, 0.0, 0.0, 0.0),
        initial_headings=(0.2, -0.3, 0.4, 0.1),
        law="yaw", gain=1.0, duration=30.0)


FORMATION_SCENARIOS = {
    "bearing-leaderless": bearing_leaderless,
    "bearing-tracking": bearing_tracking,
    "bearing-quadrotors": bearing_quadrotors,
}
