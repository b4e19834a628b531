"""A long team run beside a short one: memory, step-time drift, formation.

    python examples/long_run.py [--scenario team] [--duration 500]
                                [--reference 50] [--out out/long_run.json]

Each run is simulated in a fresh process (so that its peak resident memory
is its own) with the scenario's reference continuing its last segment.
Writes one JSON object: per run the peak memory [MB], the wall time, the
final bearing error of every edge and, per follower MPC, the median step
time [ms] of every `--window` seconds; and the ratio of the long run's peak
memory to the short one's. The targets of issue 16: ratio <= 1.2, no
drift of the window medians, final errors < 0.01.
"""

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import time

import numpy as np


def single(scenario, duration, window):
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.library import get_scenario
    built = build(get_scenario(scenario))
    start = time.perf_counter()
    run = built.simulate(duration)
    wall = time.perf_counter() - start
    summary = run.summary()
    windows = {}
    for name, mpc in built.mpcs.items():
        times = 1e3 * np.asarray(mpc.recorder.step_times)
        per = max(1, int(round(window / mpc.period)))
        windows[name] = [float(np.median(times[k:k + per]))
                         for k in range(0, times.size, per)]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"duration_s": duration, "wall_s": wall, "peak_rss_mb": peak_mb,
            "final_bearing_error": {e["from"]: e["bearing_error"]["final"]
                                    for e in summary["edges"]},
            "mpc_failures": {n: s["failures"]
                             for n, s in summary["mpc"].items()},
            "collisions_after_2s": [c for c in summary["collisions"]
                                    if c["first_time_s"]
                                    + c["duration_s"] > 2.0],
            "step_ms_per_window": windows, "window_s": window}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="team")
    parser.add_argument("--duration", type=float, default=500.0)
    parser.add_argument("--reference", type=float, default=50.0)
    parser.add_argument("--window", type=float, default=50.0)
    parser.add_argument("--out", default="out/long_run.json")
    parser.add_argument("--single", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    for name in ("duration", "reference", "window"):
        value = getattr(args, name)
        if not np.isfinite(value) or value <= 0:
            parser.error(f"--{name} must be positive, got {value!r}")
    if args.single is None and args.reference >= args.duration:
        parser.error(f"--reference ({args.reference:g} s) must be shorter "
                     f"than --duration ({args.duration:g} s)")
    if args.single is not None:
        print(json.dumps(single(args.scenario, args.single, args.window)))
        return 0
    runs = {}
    for duration in (args.reference, args.duration):
        output = subprocess.run(
            [sys.executable, __file__, "--scenario", args.scenario,
             "--window", str(args.window), "--single", str(duration)],
            check=True, capture_output=True, text=True).stdout
        runs[f"{duration:g}"] = json.loads(output.strip().splitlines()[-1])
    short, long = runs[f"{args.reference:g}"], runs[f"{args.duration:g}"]
    result = {"scenario": args.scenario, "runs": runs,
              "peak_memory_ratio": long["peak_rss_mb"] / short["peak_rss_mb"]}
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(json.dumps({"peak_memory_ratio": result["peak_memory_ratio"],
                      "final_bearing_error": long["final_bearing_error"],
                      "wall_s": {k: r["wall_s"] for k, r in runs.items()}},
                     indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
