"""The `formation` command line."""

import argparse
import json
import os
import subprocess
import sys

USAGE_ERROR = 2


#: Exit code of a run stopped at an Euler singularity (`diagrams.monitor`).
SINGULARITY_STOP = 3


class UsageError(Exception):
    """A bad argument or input file: printed on one line, exit code 2."""


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _writable_folder(path):
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create output folder {path!r}: "
                         f"{error.strerror}") from None
    if not os.access(path, os.W_OK):
        raise UsageError(f"output folder {path!r} is not writable")
    return path


def _load_scenario(name):
    """A built-in scenario by name, or a scenario file (.yaml/.yml)."""
    import bearing_formation
    try:
        return bearing_formation.load_scenario(name)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _apply_overrides(scenario, args):
    """--distance, --mpc-solver, --horizon, --mpc-period on every MPC."""
    changes = {key: value for key, value in (
        ("distance", getattr(args, "distance", None)),
        ("solver", getattr(args, "mpc_solver", None)),
        ("horizon", getattr(args, "horizon", None)),
        ("period", getattr(args, "mpc_period", None))) if value is not None}
    if not changes:
        return scenario
    try:
        return scenario.with_mpc_settings(**changes)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _apply_plant(scenario, plant):
    """--plant on every quadrotor."""
    if plant is None:
        return scenario
    if not hasattr(scenario, "with_quadrotor_plant"):  # Ch. 4 formations
        raise UsageError(f"--plant: {scenario.name} has no quadrotor")
    try:
        return scenario.with_quadrotor_plant(plant)
    except ValueError as error:
        raise UsageError(f"--plant: {error}") from None


def _progress_printer(enabled):
    if not enabled:
        return None

    def show(sim_time, duration, wall):
        width = 30
        done = int(width * sim_time / duration)
        rate = sim_time / wall if wall > 0 else float("inf")
        sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] "
                         f"{sim_time:6.1f}/{duration:.1f} s  "
                         f"real-time factor {rate:5.2f}")
        if sim_time >= duration:
            sys.stderr.write("\n")
        sys.stderr.flush()
    return show


def command_list(args):
    from bearing_formation.diagrams.library import SCENARIOS
    for name, factory in SCENARIOS.items():
        print(f"{name:20s} {factory().description}")
    return 0


def command_run(args):
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.library import DEFAULT_SCENARIO
    scenario = _load_scenario(args.scenario or DEFAULT_SCENARIO)
    scenario = _apply_overrides(scenario, args)
    scenario = _apply_plant(scenario, args.plant)
    out = _writable_folder(args.out)
    if args.realtime and not args.meshcat:
        raise UsageError("--realtime paces the live view: give --meshcat")
    meshcat = None
    if args.meshcat or args.animate:
        from bearing_formation.diagrams.formation import FormationScenario
        if isinstance(scenario, FormationScenario):
            flag = "--animate" if args.animate else "--meshcat"
            raise UsageError(f"{flag} works for the robot scenarios, not "
                             "the kinematic formations of Ch. 4")
        from pydrake.geometry import Meshcat
        meshcat = Meshcat()  # a local server: no network needed
        if args.meshcat:
            print(f"meshcat: {meshcat.web_url()}", flush=True)
    try:
        built = build(scenario, meshcat=meshcat)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if meshcat is not None and args.meshcat:
        from bearing_formation.diagrams.animation import (
            frame_camera,
            team_at_start,
        )
        frame_camera(meshcat, team_at_start(scenario))
    duration = args.duration or scenario.duration
    show_progress = not args.quiet and sys.stderr.isatty() and duration > 2
    live = {}  # the robot runs' options (kinematic formations have none)
    if args.realtime:
        live["realtime_rate"] = 1.0
    if args.animate:
        live["record"] = True
    run = built.simulate(duration, seed=args.seed,
                         progress=_progress_printer(show_progress), **live)
    summary = run.summary()
    path = os.path.join(out, "summary.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
    written = [path]
    figures = []
    if not args.no_plots:
        figures = run.plot(out)
    if args.animate:
        from bearing_formation.diagrams.animation import write_animation
        written.append(write_animation(run, os.path.join(out,
                                                         "animation.html")))
    from bearing_formation.diagrams.report import write_report
    written += figures + [write_report(summary, scenario.description,
                                       figures, out)]
    if not args.quiet:
        print(f"{scenario.name}: {duration:g} s simulated in "
              f"{run.wall_time:.1f} s")
        for item in written:
            print(f"wrote {item}")
    return 0


def command_export(args):
    from bearing_formation.diagrams.scenario_io import dump_scenario
    print(dump_scenario(_load_scenario(args.scenario)), end="")
    return 0


def command_graph(args):
    from bearing_formation.diagrams.build import build
    scenario = _apply_plant(_load_scenario(args.scenario), args.plant)
    if not args.out.endswith((".svg", ".dot")):
        raise UsageError(f"--out must end in .svg or .dot, got {args.out!r}")
    folder = os.path.dirname(os.path.abspath(args.out))
    _writable_folder(folder)
    dot = build(scenario).diagram.GetGraphvizString(max_depth=args.depth)
    if args.out.endswith(".dot"):
        with open(args.out, "w") as f:
            f.write(dot)
    else:
        try:
            result = subprocess.run(["dot", "-Tsvg", "-o", args.out],
                                    input=dot, text=True,
                                    capture_output=True, check=False)
        except FileNotFoundError:
            raise UsageError("SVG output needs Graphviz's `dot` (apt-get "
                             "install graphviz); or write .dot") from None
        if result.returncode != 0:
            raise UsageError(f"dot failed: {result.stderr.strip()}")
    if not args.quiet:
        print(f"wrote {args.out}")
    return 0


def command_bench(args):
    from bearing_formation.diagrams.bench import format_table, run_bench
    report = run_bench(steps=args.steps, duration=args.duration,
                       quick=args.quick,
                       scaling_duration=args.scaling_duration,
                       solver_steps=args.solver_steps)
    print(format_table(report))
    if args.json:
        folder = os.path.dirname(os.path.abspath(args.json))
        _writable_folder(folder)
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
    return 0


RIGIDITY_KEYS = ("dimension", "positions", "edges")
RIGIDITY_OPTIONAL = ("headings", "leaders", "leader_positions")


def command_rigidity(args):
    """Checks a formation file; prints one JSON object."""
    from bearing_formation.diagrams.yaml_files import read_yaml
    from bearing_formation.systems.rigidity import analyze_formation
    data = read_yaml(args.file, UsageError)
    if not isinstance(data, dict):
        raise UsageError(f"{args.file}: expected a mapping with keys "
                         f"{', '.join(RIGIDITY_KEYS)}")
    for key in RIGIDITY_KEYS:
        if key not in data:
            raise UsageError(f"{args.file}: missing key {key!r}")
    unknown = set(data) - set(RIGIDITY_KEYS) - set(RIGIDITY_OPTIONAL)
    if unknown:
        raise UsageError(f"{args.file}: unknown key {sorted(unknown)[0]!r}")
    if data["dimension"] not in (2, 3):
        raise UsageError(f"{args.file}: dimension must be 2 or 3, got "
                         f"{data['dimension']!r}")
    if ("leaders" in data) != ("leader_positions" in data):
        raise UsageError(f"{args.file}: leaders and leader_positions go "
                         "together")
    try:
        import numpy as np
        positions = np.asarray(data["positions"], dtype=float)
        if positions.ndim != 2 or positions.shape[1] != data["dimension"]:
            raise ValueError(
                f"positions must be points of dimension {data['dimension']}, "
                f"got {data['positions']!r}")
        report = analyze_formation(
            positions, data["edges"], data.get("headings"),
            data.get("leaders"), data.get("leader_positions"))
    except (TypeError, ValueError) as error:
        raise UsageError(f"{args.file}: {error}") from None
    print(json.dumps(report, indent=2))
    return 0


# --- formation sweep (Monte Carlo and parameter studies on Dask) ---------


def command_sweep(args):
    if args.example:
        from bearing_formation.diagrams.sweep_file import EXAMPLE
        print(EXAMPLE, end="")
        return 0
    if args.bench:
        from bearing_formation.diagrams.sweep_bench import (
            format_bench,
            run_sweep_bench,
        )
        print(format_bench(run_sweep_bench(runs=args.bench_runs,
                                           duration=args.bench_duration)))
        return 0
    if args.file is None or args.out is None:
        raise UsageError("sweep needs a SWEEP.yaml and --out DIR (or "
                         "--example, or --bench)")
    if args.workers is not None and args.scheduler is not None:
        raise UsageError("--workers sizes the local cluster; with "
                         "--scheduler the cluster has its own workers")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise UsageError(f"--scheduler must be an address like "
                         f"tcp://HOST:8786, got {args.scheduler!r}")
    from bearing_formation.diagrams.sweep import SchedulerError, run_sweep
    from bearing_formation.diagrams.sweep_file import load_sweep
    try:
        sweep = load_sweep(args.file)
    except ValueError as error:
        raise UsageError(f"{args.file}: {error}") from None
    out = _writable_folder(args.out)
    try:
        outcome = run_sweep(sweep, out, workers=args.workers,
                            scheduler=args.scheduler,
                            progress=not args.quiet)
    except SchedulerError as error:
        raise UsageError(str(error)) from None
    except KeyboardInterrupt:
        print(f"formation: interrupted; finished runs are kept in {out}; "
              "the same command resumes", file=sys.stderr)
        return 130
    if not args.quiet:
        counts = outcome.counts
        print(f"{sweep.name}: {outcome.runs} runs ({outcome.skipped} done "
              f"before), {counts['ok']} ok, {counts['failed']} failed, "
              f"{counts['rejected']} rejected, in {outcome.wall_time_s:.1f} s")
        for item in outcome.written:
            print(f"wrote {item}")
    return 1 if outcome.counts["failed"] else 0


def _add_sweep_parser(commands):
    sweep = commands.add_parser(
        "sweep", help="run a Monte Carlo or parameter study on Dask; write "
        "runs.parquet, sweep.json and sweep.md")
    sweep.add_argument("file", nargs="?", metavar="SWEEP.yaml",
                       help="the sweep file (see --example)")
    sweep.add_argument("--out", help="output folder (reruns resume it)")
    sweep.add_argument("--workers", type=_positive_int,
                       help="local worker processes (default: the cores)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="an existing Dask scheduler, tcp://HOST:PORT")
    sweep.add_argument("--quiet", action="store_true",
                       help="no progress bar and no messages")
    sweep.add_argument("--example", action="store_true",
                       help="print a commented example sweep file")
    sweep.add_argument("--bench", action="store_true",
                       help="measure sweep throughput with 1 and 2 workers")
    # 24 runs of 4 s: each run's wall time well above the cluster's
    # per-task overhead, as in a real study (8 of 2 s measured 1.71x).
    sweep.add_argument("--bench-runs", type=_positive_int, default=24,
                       help="runs per bench sweep (default 24)")
    sweep.add_argument("--bench-duration", type=_positive_float,
                       default=4.0, help="simulated seconds per bench run "
                       "(default 4)")
    sweep.set_defaults(handler=command_sweep)

# --- end of formation sweep ----------------------------------------------


def make_parser():
    parser = argparse.ArgumentParser(
        prog="formation",
        description="Bearing-only leader-follower formations of quadrotors "
                    "and unicycles, simulated in Drake.")
    commands = parser.add_subparsers(dest="command", required=True)

    listing = commands.add_parser("list", help="list the scenarios")
    listing.set_defaults(handler=command_list)

    run = commands.add_parser("run", help="simulate a scenario; write "
                              "summary.json and plots")
    run.add_argument("scenario", nargs="?", help="scenario name or YAML "
                     "file (default: the full team)")
    run.add_argument("--duration", type=_positive_float,
                     help="simulated seconds (default: the scenario's)")
    run.add_argument("--out", default="out", help="output folder")
    run.add_argument("--seed", type=int, help="random seed for the noise")
    run.add_argument("--no-plots", action="store_true")
    run.add_argument("--animate", action="store_true",
                     help="also write animation.html (the Meshcat "
                     "recording of the run)")
    run.add_argument("--meshcat", action="store_true",
                     help="show the run live in Meshcat (prints the URL)")
    run.add_argument("--realtime", action="store_true",
                     help="with --meshcat: pace the simulation to the "
                     "wall clock")
    run.add_argument("--plant", choices=("analytic", "multibody"),
                     help="the plant of every quadrotor (default: the "
                     "scenario's; analytic)")
    run.add_argument("--quiet", action="store_true",
                     help="no progress bar and no messages")
    run.add_argument("--distance", choices=("true", "nominal", "estimated"),
                     help="distance source of every follower MPC")
    run.add_argument("--mpc-solver", help="QP or NLP solver of every MPC")
    run.add_argument("--horizon", type=_positive_int,
                     help="MPC shooting intervals N")
    run.add_argument("--mpc-period", type=_positive_float,
                     help="MPC shooting interval and update period [s]")
    run.set_defaults(handler=command_run)

    export = commands.add_parser(
        "export", help="print a scenario as a YAML scenario file")
    export.add_argument("scenario")
    export.set_defaults(handler=command_export)

    graph = commands.add_parser("graph", help="write the diagram's graph")
    graph.add_argument("scenario")
    graph.add_argument("--out", required=True, help="FILE.svg or FILE.dot")
    graph.add_argument("--depth", type=int, default=1,
                       help="how deep to expand subdiagrams (default 1: "
                       "the agents and the links between them)")
    graph.add_argument("--plant", choices=("analytic", "multibody"),
                       help="the plant of every quadrotor")
    graph.add_argument("--quiet", action="store_true")
    graph.set_defaults(handler=command_graph)

    bench = commands.add_parser(
        "bench", help="time the follower MPCs and the team simulation")
    bench.add_argument("--json", help="also write the report here")
    bench.add_argument("--steps", type=_positive_int, default=1000,
                       help="closed-loop MPC steps to time (default 1000)")
    bench.add_argument("--duration", type=_positive_float, default=50.0,
                       help="simulated seconds of the team run (default 50)")
    bench.add_argument("--scaling-duration", type=_positive_float,
                       default=2.0, help="simulated seconds of each "
                       "generated team of 1, 3, 6, 12 followers (default 2)")
    bench.add_argument("--solver-steps", type=_positive_int, default=300,
                       help="steps per QP backend, a tenth of it for the "
                       "NLPs (default 300)")
    bench.add_argument("--quick", action="store_true",
                       help="500 steps, 2-s and 1-s team runs, 0.3-s "
                       "generated teams, 100 solver steps (under a minute)")
    bench.set_defaults(handler=command_bench)

    rigidity = commands.add_parser(
        "rigidity", help="check a formation file for bearing rigidity and "
        "a unique target")
    rigidity.add_argument("file", help="YAML with dimension, positions, "
                          "edges (and headings, leaders, leader_positions)")
    rigidity.set_defaults(handler=command_rigidity)
    _add_sweep_parser(commands)
    return parser


def main(argv=None):
    parser = make_parser()
    args = parser.parse_args(argv)
    # The command owns its process: one BLAS thread for the MPCs' small
    # matrices (BEARING_FORMATION_BLAS_THREADS chooses another count).
    from bearing_formation.systems.mpc.follower import limit_blas_threads
    limit_blas_threads()
    from bearing_formation.diagrams.monitor import EulerSingularityError
    try:
        return args.handler(args)
    except UsageError as error:
        print(f"formation: error: {error}", file=sys.stderr)
        return USAGE_ERROR
    except EulerSingularityError as error:
        print(f"formation: stopped: {error}", file=sys.stderr)
        return SINGULARITY_STOP


if __name__ == "__main__":
    sys.exit(main())
