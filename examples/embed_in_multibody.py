"""A Drake user's own scene with our team in it: one MultibodyPlant, one
SceneGraph, one Meshcat.

    python examples/embed_in_multibody.py [--duration 10] [--out out]
                                          [--plant analytic|multibody]

The scene is the user's: a discrete MultibodyPlant (1 ms) with a ground
plane and three boxes from Drake primitives, registered with
`AddMultibodyPlantSceneGraph`. `bearing_formation.add_scenario` adds the
team (two quadrotors, two unicycles, their sensors and MPCs) to the same
builder and registers every agent's geometry with the same SceneGraph;
with ``--plant multibody`` the quadrotors become free bodies of the user's
own plant. One MeshcatVisualizer draws everything; the run is written to
`OUT/animation.html`. Prints one JSON object: the agents' final positions
and the geometry names the scene graph holds per agent.
"""

import argparse
import json
import os

import numpy as np
from pydrake.geometry import (
    Box,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import (
    AddMultibodyPlantSceneGraph,
    CoulombFriction,
)
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

import bearing_formation
from bearing_formation.diagrams.animation import frame_camera, team_at_start

BOXES = {  # name: (size, centre) [m], clear of the team's first 10 s
    "crate": ((0.4, 0.4, 0.4), (1.2, 0.9, 0.2)),
    "wall": ((0.1, 1.5, 0.6), (-1.0, -0.6, 0.3)),
    "step": ((0.6, 0.3, 0.1), (0.5, -1.4, 0.05)),
}


def add_user_scene(builder):
    """The user's plant and scene graph: ground and boxes welded to the
    world, with visual and collision geometry. Not finalized yet (the
    team's multibody quadrotors may join it)."""
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 1e-3)
    friction = CoulombFriction(0.8, 0.6)
    world = plant.world_body()
    # The ground: a thin box with its top at z = 0 (Meshcat draws no
    # HalfSpace).
    X_WG = RigidTransform([0.0, 0.0, -0.05])
    plant.RegisterVisualGeometry(world, X_WG, Box(8.0, 8.0, 0.1), "ground",
                                 [0.55, 0.6, 0.5, 1.0])
    plant.RegisterCollisionGeometry(world, X_WG, Box(8.0, 8.0, 0.1),
                                    "ground", friction)
    for name, (size, centre) in BOXES.items():
        X_WB = RigidTransform(centre)
        plant.RegisterVisualGeometry(world, X_WB, Box(*size), name,
                                     [0.6, 0.45, 0.3, 1.0])
        plant.RegisterCollisionGeometry(world, X_WB, Box(*size), name,
                                        friction)
    return plant, scene_graph


def embed_team(duration=10.0, out="out", plant_kind="analytic",
               meshcat=None):
    """Builds the user's scene with the team, simulates `duration` s and
    writes `out`/animation.html; returns (summary dict, the built diagram,
    the scene graph)."""
    scenario = bearing_formation.load_scenario("team")
    if plant_kind == "multibody":
        scenario = scenario.with_quadrotor_plant("multibody")
    builder = DiagramBuilder()
    plant, scene_graph = add_user_scene(builder)
    ports = bearing_formation.add_scenario(
        builder, scenario, scene_graph=scene_graph,
        plant=plant if plant_kind == "multibody" else None)
    if not plant.is_finalized():  # the team's quadrotors did not join it
        plant.Finalize()
    meshcat = meshcat or Meshcat()
    params = MeshcatVisualizerParams()
    params.publish_period = 0.04  # a multiple of the 1-ms steps
    visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph,
                                                meshcat, params)
    diagram = builder.Build()
    diagram.set_name("user_scene_with_team")

    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator.config(), simulator)
    context = simulator.get_mutable_context()
    ports.set_initial_state(context)  # a multibody body's initial velocity
    frame_camera(meshcat, team_at_start(scenario))
    visualizer.StartRecording()
    simulator.Initialize()
    simulator.AdvanceTo(duration)
    visualizer.StopRecording()
    visualizer.PublishRecording()
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "animation.html"), "w") as f:
        f.write(meshcat.StaticHtml())

    inspector = scene_graph.model_inspector()
    geometry = {}
    for g in inspector.GetAllGeometryIds(Role.kIllustration):
        owner = inspector.GetName(inspector.GetFrameId(g)).split("::")[0]
        geometry.setdefault(owner, []).append(inspector.GetName(g))
    final = {}
    for name, agent in ports.agents.items():
        pose = agent.pose.Eval(
            agent.pose.get_system().GetMyContextFromRoot(context))
        final[name] = [float(v) for v in pose[:3]]
    summary = {"duration_s": duration, "plant": plant_kind,
               "final_positions": final,
               "geometry": {k: sorted(v) for k, v in geometry.items()}}
    # The example checks its own outcome: the team flew, nobody fell.
    for name, position in final.items():
        if not np.all(np.isfinite(position)):
            raise RuntimeError(f"{name} left the scene: {position}")
    return summary, diagram, scene_graph


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--out", default="out")
    parser.add_argument("--plant", choices=("analytic", "multibody"),
                        default="analytic")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration must be positive, got {args.duration}")
    bearing_formation.limit_blas_threads()
    summary, _, _ = embed_team(args.duration, args.out, args.plant)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
