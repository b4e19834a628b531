"""`report.md`: one run at a glance (scenario, key numbers, figures)."""

import os


def _fmt(value):
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_report(summary, description, figures, folder):
    """Writes folder/report.md from a summary and the figure paths."""
    lines = [f"# {summary['scenario']}", "", description, "",
             f"Simulated {summary['duration_s']:g} s in "
             f"{summary['wall_time_s']:.1f} s"
             + (f", seed {summary['seed']}" if summary.get("seed") is not None
                else "") + ".", "", "## Agents", "",
             "| agent | kind | role | final position [m] | tracking error "
             "final / max after 10 s [m] | actuator peak / limit [rad/s] |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, agent in summary["agents"].items():
        tracking = agent.get("tracking_error_m")
        lines.append(
            f"| {name} | {agent['kind']} | {agent['role']} | "
            + ", ".join(f"{v:.3f}" for v in agent["final_position"]) + " | "
            + (f"{_fmt(tracking['final'])} / {_fmt(tracking['max_after_10s'])}"
               if tracking else "-") + " | "
            + (f"{_fmt(agent['actuator_peak'])} / "
               f"{_fmt(agent['actuator_limit'])}"
               if "actuator_peak" in agent else "-") + " |")
    if summary["edges"]:
        lines += ["", "## Edges (observer -> observed)", "",
                  "Bearing error: the chord ||g* - g|| (0 to 2); the angle "
                  "between g and g* in degrees; settled: the first time "
                  "after which the chord stays below 0.05.", "",
                  "| edge | bearing error final / max after 20 s / max last "
                  "10 s | angle final / max after 20 s / max last 10 s "
                  "[deg] | settled [s] | velocity error final [m/s] | "
                  "distance final / min [m] |",
                  "| --- | --- | --- | --- | --- | --- |"]
        keys = ("final", "max_after_20s", "max_last_10s")
        for edge in summary["edges"]:
            bearing = edge.get("bearing_error")
            angle = edge.get("bearing_angle_deg")
            velocity = edge.get("velocity_error_mps")
            lines.append(
                f"| {edge['from']} -> {edge['to']} | "
                + (" / ".join(_fmt(bearing.get(k)) for k in keys)
                   if bearing else "-") + " | "
                + (" / ".join(_fmt(angle[k]) for k in keys)
                   if angle else "-") + " | "
                + (_fmt(bearing.get("settling_time_s")) if bearing else "-")
                + f" | {_fmt(velocity['final']) if velocity else '-'} | "
                + f"{_fmt(edge['distance_m']['final'])} / "
                + f"{_fmt(edge['distance_m']['min'])} |")
    if summary.get("mpc"):
        lines += ["", "## MPC", "", "| follower | solver | solves | failures "
                  "| step median / p95 / max [ms] |", "| --- | --- | --- | "
                  "--- | --- |"]
        for name, stats in summary["mpc"].items():
            step = stats["step_time_s"]
            times = " / ".join("-" if step[k] is None else f"{1e3 * step[k]:.3f}"
                               for k in ("median", "p95", "max"))
            lines.append(f"| {name} | {stats.get('solver', '-')} | "
                         f"{stats['solves']} | {stats['failures']} | "
                         f"{times} |")
    if summary.get("min_separation_m") is not None:
        lines += ["", f"Minimum separation between agents: "
                  f"{summary['min_separation_m']:.3f} m."]
    if summary.get("min_clearance_m") is not None:
        lines += ["", "## Clearance", "",
                  "Clearance: centre distance minus the bodies' radii "
                  "(agents and obstacles); below zero they collide.", "",
                  f"Minimum clearance: {summary['min_clearance_m']:.3f} m; "
                  + ", ".join(f"{name} {_fmt(agent['min_clearance_m'])} m "
                              f"(radius {agent['radius_m']:.3f} m)"
                              for name, agent in summary["agents"].items()
                              if "min_clearance_m" in agent) + "."]
        collisions = summary.get("collisions", [])
        if collisions:
            lines += ["", f"**{len(collisions)} collision(s):**", "",
                      "| between | first [s] | duration [s] |",
                      "| --- | --- | --- |"]
            lines += [f"| {' / '.join(c['between'])} | "
                      f"{c['first_time_s']:.2f} | {c['duration_s']:.2f} |"
                      for c in collisions]
        else:
            lines += ["", "No collision."]
    if figures:
        lines += ["", "## Figures", ""]
        for path in figures:
            name = os.path.basename(path)
            lines += [f"![{name}]({name})", ""]
    path = os.path.join(folder, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path
