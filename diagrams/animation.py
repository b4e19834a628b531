"""3-D replay of a run as a standalone Meshcat recording (animation.html).

The agents and obstacles are the SceneGraph geometry of the run's own
diagram (`systems/geometry.py`, or the multibody quadrotors' bodies;
`obstacle_geometry.py`), drawn and
recorded by its `MeshcatVisualizer` with their full attitude
(`build(scenario, meshcat=...)`, `simulate(record=True)`). What SceneGraph
does not hold is added here: the leader's reference path and each agent's
path as lines, and the bearing of every sensing edge as a thin rod from
observer to observed, posed in the recording's animation frames. The camera
looks at the team from a few metres, so that the robots, not the whole
path, fill the view.
"""

import numpy as np
from pydrake.geometry import Cylinder, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix

from bearing_formation.diagrams.metrics import edges_of

COLOURS = [Rgba(0.12, 0.47, 0.71, 1), Rgba(1.0, 0.5, 0.05, 1),
           Rgba(0.17, 0.63, 0.17, 1), Rgba(0.84, 0.15, 0.16, 1),
           Rgba(0.58, 0.4, 0.74, 1), Rgba(0.55, 0.34, 0.29, 1)]
BEARING_COLOUR = Rgba(0.85, 0.1, 0.85, 0.9)  # magenta: no agent's colour
# The camera: this far [m] from the team's centre at the start, at least.
CAMERA_DISTANCE = 2.5


def _rod_pose(a, b):
    """Pose of a unit rod (along z) from a to b, and its length."""
    direction = b - a
    length = np.linalg.norm(direction)
    R = RotationMatrix.MakeFromOneVector(direction / max(length, 1e-9), 2)
    return RigidTransform(R, (a + b) / 2), length


_CAMERA_DIRECTION = np.array([-0.45, -0.6, 0.95]) / np.linalg.norm(
    [-0.45, -0.6, 0.95])  # from the team: behind, left and above


def add_paths_and_bearings(run, meshcat, animation, fps):
    """Reference path, trails and bearing rods of `run` into `meshcat`,
    the rods posed in `animation` (a MeshcatAnimation) at `fps`."""
    leader = next(a for a in run.scenario.agents if a.role != "follower")
    reference = run.reference_positions(leader.name)
    meshcat.SetLine("/reference", reference, 2.0, Rgba(0, 0, 0, 0.6))
    for k, name in enumerate(run.agents):
        colour = COLOURS[k % len(COLOURS)]
        meshcat.SetLine(f"/trails/{name}", run.agents[name].pose[:3], 1.5,
                        Rgba(colour.r(), colour.g(), colour.b(), 0.7))
    meshcat.SetObject("/origin", Sphere(0.02), Rgba(0.3, 0.3, 0.3, 1))
    edges = edges_of(run.scenario)
    for observer, target, _, _ in edges:
        meshcat.SetObject(f"/bearings/{observer}_to_{target}",
                          Cylinder(0.004, 1.0), BEARING_COLOUR)
    times = run.agents[next(iter(run.agents))].times
    frames = np.arange(0.0, times[-1] + 1e-9, 1.0 / fps)
    indices = np.searchsorted(times, frames).clip(0, times.size - 1)
    for t, i in zip(frames, indices):
        frame = animation.frame(t)
        for observer, target, _, _ in edges:
            pose, length = _rod_pose(run.agents[observer].pose[:3, i],
                                     run.agents[target].pose[:3, i])
            path = f"/bearings/{observer}_to_{target}"
            animation.SetTransform(frame, path, pose)
            animation.SetProperty(frame, path, "scale", [1.0, 1.0, length])


def write_animation(run, path):
    """Publishes the recording of `run` (simulated with `record=True` on a
    diagram built with a Meshcat) with the paths and bearings, frames the
    camera and writes the standalone HTML to `path`."""
    built = run.built
    if built.visualizer is None:
        raise ValueError("write_animation needs a run of build(scenario, "
                         "meshcat=...) simulated with record=True")
    meshcat = built.meshcat
    animation = built.visualizer.get_mutable_recording()
    add_paths_and_bearings(run, meshcat, animation,
                           animation.frames_per_second())
    built.visualizer.PublishRecording()
    frame_camera(meshcat, team_midway(run))
    with open(path, "w") as f:
        f.write(meshcat.StaticHtml())
    return path


def frame_camera(meshcat, points, distance=CAMERA_DISTANCE):
    """Points `meshcat`'s camera at the agents at `points` (n x 3) from
    behind, left and above, at `distance` or, for a wide team, at 1.2
    times its extent: the robots fill the view, not the whole path."""
    points = np.atleast_2d(points)
    target = 0.5 * (points.min(axis=0) + points.max(axis=0))
    extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
    meshcat.SetCameraPose(target + max(distance, 1.2 * extent)
                          * _CAMERA_DIRECTION, target)


def team_at_start(scenario):
    """Where the live view looks: the agents' initial positions, the
    quadrotors at the reference altitude they climb to."""
    return np.array([
        (a.position[0], a.position[1], scenario.reference.altitude)
        if a.kind == "quadrotor" else a.position for a in scenario.agents])


def team_midway(run):
    """Where the replay looks: the agents at the middle of the run."""
    first = run.agents[next(iter(run.agents))]
    i = int(np.searchsorted(first.times, 0.5 * first.times[-1]))
    return np.array([log.pose[:3, min(i, log.times.size - 1)]
                     for log in run.agents.values()])
