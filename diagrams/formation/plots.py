"""PNG figures of a formation run: trajectories and bearing errors."""

import os

import numpy as np
from matplotlib.figure import Figure


def plot_formation(run, folder):
    """Writes trajectories.png and errors.png into `folder`."""
    os.makedirs(folder, exist_ok=True)
    s = run.scenario
    fig = Figure(figsize=(7, 6))
    three_d = s.dimension == 3
    ax = fig.add_subplot(111, projection="3d" if three_d else None)
    for i in range(s.n):
        p = run.positions[i]
        line, = ax.plot(*p, label=f"agent_{i}" +
                        (" (leader)" if i in s.leaders else ""))
        ax.plot(*p[:, :1], "o", color=line.get_color())
    final = run.positions[:, :, -1]
    for i, j in np.asarray(s.edges):
        ax.plot(*np.stack([final[i], final[j]], axis=1), "k:", lw=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if three_d:
        ax.set_zlabel("z [m]")
    else:
        ax.axis("equal")
    ax.set_title(f"{s.name}: trajectories (o start, dotted: final edges)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths = [os.path.join(folder, "trajectories.png")]
    fig.savefig(paths[0], dpi=110)
    fig = Figure(figsize=(9, 4))
    ax = fig.subplots()
    errors = run.bearing_errors()
    for k, (i, j) in enumerate(np.asarray(s.edges)):
        ax.plot(run.times, errors[k], label=f"{i}->{j}")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("||g* - g|| [-]")
    ax.set_title("bearing errors")
    ax.grid(True)
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    paths.append(os.path.join(folder, "errors.png"))
    fig.savefig(paths[1], dpi=110)
    return paths
