"""What `add_scenario` returns: the ports of every agent it added."""

import dataclasses


@dataclasses.dataclass
class AgentPorts:
    """The output ports of one agent in the caller's builder."""

    pose: object  # OutputPort [x, y, z, heading]
    state: object  # OutputPort: the plant's state (its documented layout)


@dataclasses.dataclass
class ScenarioPorts:
    """The agents of a scenario added to a builder: `agents` maps each
    agent's name (without the prefix) to its `AgentPorts`; `mpcs` maps each
    MPC follower to its controller system (for `statistics()`);
    `scene_graph` holds the agents' geometry (None unless asked for);
    `multibody_plant` is the MultibodyPlant of the ``plant: multibody``
    quadrotors (None without any)."""

    agents: dict
    mpcs: dict = dataclasses.field(default_factory=dict)
    # The family's handles (plants, loggers, controllers) used by `build`.
    handles: object = dataclasses.field(default=None, repr=False)
    scene_graph: object = None
    multibody_plant: object = None

    def set_initial_state(self, root_context):
        """Writes every agent's initial state into `root_context` (a new
        context holds it already, except a multibody quadrotor's initial
        velocity: a MultibodyPlant has no default velocity)."""
        from bearing_formation.diagrams.build import set_initial_states
        set_initial_states(self.handles.agents, root_context)


def check_free_names(builder, roots):
    """ValueError when a system of `builder` has one of the names we would
    add: a root (an agent's name, with the prefix) or root + "_..."."""
    for system in builder.GetSystems():
        name = system.get_name()
        for root in roots:
            if name == root or name.startswith(root + "_"):
                raise ValueError(
                    f"add_scenario: the builder already holds a system "
                    f"named {name!r}; pass prefix= to keep the scenario's "
                    f"names apart")
