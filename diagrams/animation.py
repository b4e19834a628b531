"""3-D replay of a run as a standalone Meshcat recording (animation.html).

Drake's `QuadrotorGeometry` downloads meshes at run time and fails offline,
so the agents are drawn with Meshcat primitives: a quadrotor as a body with
four rotors, a unicycle as a body with two wheels, each with a heading
marker; the leader's reference path and each agent's path as lines; and
the bearing of every sensing edge as a thin rod from observer to observed.
"""

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from bearing_formation.diagrams.metrics import edges_of

COLOURS = [Rgba(0.12, 0.47, 0.71, 1), Rgba(1.0, 0.5, 0.05, 1),
           Rgba(0.17, 0.63, 0.17, 1), Rgba(0.84, 0.15, 0.16, 1),
           Rgba(0.58, 0.4, 0.74, 1), Rgba(0.55, 0.34, 0.29, 1)]


def _draw_quadrotor(meshcat, path, colour, params):
    meshcat.SetObject(f"{path}/body", Box(0.16, 0.16, 0.05), colour)
    for k, (x, y) in enumerate(params.rotor_positions):
        meshcat.SetObject(f"{path}/rotor_{k}", Cylinder(0.07, 0.01),
                          Rgba(0.2, 0.2, 0.2, 0.8))
        meshcat.SetTransform(f"{path}/rotor_{k}",
                             RigidTransform([x, y, 0.04]))
        meshcat.SetObject(f"{path}/arm_{k}", Box(np.hypot(x, y), 0.015,
                                                 0.015), colour)
        meshcat.SetTransform(f"{path}/arm_{k}", RigidTransform(
            RotationMatrix.MakeZRotation(np.arctan2(y, x)),
            [x / 2, y / 2, 0.0]))
    meshcat.SetObject(f"{path}/heading", Box(0.12, 0.02, 0.02),
                      Rgba(0.9, 0.1, 0.1, 1))
    meshcat.SetTransform(f"{path}/heading", RigidTransform([0.14, 0, 0]))


def _draw_unicycle(meshcat, path, colour, params):
    meshcat.SetObject(f"{path}/body", Box(0.18, 0.12, 0.05), colour)
    meshcat.SetTransform(f"{path}/body", RigidTransform(
        [0.0, 0.0, params.wheel_radius + 0.03]))
    for side in (1, -1):
        name = f"{path}/wheel_{'left' if side > 0 else 'right'}"
        meshcat.SetObject(name, Cylinder(params.wheel_radius, 0.015),
                          Rgba(0.1, 0.1, 0.1, 1))
        meshcat.SetTransform(name, RigidTransform(
            RotationMatrix.MakeXRotation(np.pi / 2),
            [0.0, side * params.wheel_distance / 2, params.wheel_radius]))
    meshcat.SetObject(f"{path}/heading", Box(0.1, 0.02, 0.02),
                      Rgba(0.9, 0.1, 0.1, 1))
    meshcat.SetTransform(f"{path}/heading", RigidTransform(
        [0.14, 0.0, params.wheel_radius + 0.03]))


def _draw_obstacles(meshcat, obstacles):
    """Each obstacle at its place, grey and half transparent."""
    for obstacle in obstacles:
        if obstacle.shape == "sphere":
            shape = Sphere(obstacle.radius)
        elif obstacle.shape == "cylinder":
            shape = Cylinder(obstacle.radius, obstacle.height)
        else:
            shape = Box(*obstacle.size)
        path = f"/obstacles/{obstacle.name}"
        meshcat.SetObject(path, shape, Rgba(0.5, 0.5, 0.5, 0.5))
        meshcat.SetTransform(path, RigidTransform(list(obstacle.center)))


def _rod_pose(a, b):
    """Pose of a unit rod (along z) from a to b, and its length."""
    direction = b - a
    length = np.linalg.norm(direction)
    R = RotationMatrix.MakeFromOneVector(direction / max(length, 1e-9), 2)
    return RigidTransform(R, (a + b) / 2), length


def record_run(run, fps=20.0, meshcat=None):
    """Records the run into a Meshcat; returns the Meshcat."""
    meshcat = meshcat or Meshcat()
    meshcat.Delete()
    agents = list(run.agents)
    leader = next(a for a in run.scenario.agents if a.role != "follower")
    reference = run.reference_positions(leader.name)
    meshcat.SetLine("/reference", reference, 2.0, Rgba(0, 0, 0, 0.6))
    for k, name in enumerate(agents):
        colour = COLOURS[k % len(COLOURS)]
        handles = run.built.agents[name]
        path = f"/agents/{name}"
        if handles.spec.kind == "quadrotor":
            _draw_quadrotor(meshcat, f"{path}/model", colour,
                            handles.plant.params)
        else:
            _draw_unicycle(meshcat, f"{path}/model", colour,
                           handles.plant.params)
        meshcat.SetLine(f"/trails/{name}", run.agents[name].pose[:3], 1.5,
                        Rgba(colour.r(), colour.g(), colour.b(), 0.7))
    edges = edges_of(run.scenario)
    for observer, target, _, _ in edges:
        meshcat.SetObject(f"/bearings/{observer}_to_{target}",
                          Cylinder(0.006, 1.0), Rgba(0.9, 0.6, 0.0, 0.9))
    meshcat.SetObject("/origin", Sphere(0.02), Rgba(0.3, 0.3, 0.3, 1))
    _draw_obstacles(meshcat, run.scenario.obstacles)
    # Frame the whole run: look at the centre of all paths from above and
    # behind, far enough to see every path.
    points = np.hstack([run.agents[n].pose[:3] for n in agents])
    centre = 0.5 * (points.min(axis=1) + points.max(axis=1))
    extent = max(1.0, float(np.max(points.max(axis=1) - points.min(axis=1))))
    meshcat.SetCameraPose(centre + extent * np.array([-0.9, -1.2, 0.9]),
                          centre)
    times = run.agents[agents[0]].times
    frames = np.arange(0.0, times[-1] + 1e-9, 1.0 / fps)
    indices = np.searchsorted(times, frames).clip(0, times.size - 1)
    meshcat.StartRecording(frames_per_second=fps, set_visualizations_while_recording=False)
    for t, i in zip(frames, indices):
        for name in agents:
            log = run.agents[name]
            if run.built.agents[name].spec.kind == "quadrotor":
                # The log holds yaw; roll and pitch are small and not drawn.
                R = RollPitchYaw(0.0, 0.0, log.pose[3, i]).ToRotationMatrix()
            else:
                R = RotationMatrix.MakeZRotation(log.pose[3, i])
            meshcat.SetTransform(f"/agents/{name}",
                                 RigidTransform(R, log.pose[:3, i]), t)
        for observer, target, _, _ in edges:
            pose, length = _rod_pose(run.agents[observer].pose[:3, i],
                                     run.agents[target].pose[:3, i])
            path = f"/bearings/{observer}_to_{target}"
            meshcat.SetTransform(path, pose, t)
            meshcat.SetProperty(path, "scale", [1.0, 1.0, length], t)
    meshcat.StopRecording()
    meshcat.PublishRecording()
    return meshcat


def write_animation(run, path, fps=20.0):
    """Writes a standalone HTML replay of `run` to `path`."""
    meshcat = record_run(run, fps)
    with open(path, "w") as f:
        f.write(meshcat.StaticHtml())
    return path
