"""Importing, building and plotting change nothing global: BLAS thread
pools, the matplotlib backend, warning filters, the working directory."""

import importlib.metadata
import os
import subprocess
import sys
import textwrap

import pytest

CHECK = textwrap.dedent("""
    import os, pkgutil, sys, warnings, importlib
    from threadpoolctl import threadpool_info, threadpool_limits
    import numpy, scipy.linalg  # the BLAS libraries, loaded first

    # The user's own choice, which our code must leave alone.
    threadpool_limits(3, user_api="blas")
    def blas():
        return {lib["filepath"]: lib["num_threads"]
                for lib in threadpool_info() if lib["user_api"] == "blas"}
    before = blas()
    # Third-party imports may add warning filters of their own (Drake does):
    # load them first, so that what follows judges our code only.
    import pydrake.all, numba, matplotlib.figure, osqp, yaml  # noqa: F401
    filters, cwd = list(warnings.filters), os.getcwd()

    import bearing_formation
    for root in ("bearing_formation.systems", "bearing_formation.diagrams"):
        package = importlib.import_module(root)
        for info in pkgutil.walk_packages(package.__path__, root + "."):
            importlib.import_module(info.name)

    from bearing_formation.systems.mpc.quadrotor_follower import (
        QuadrotorFollowerMpc)
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerMpc)
    QuadrotorFollowerMpc(horizon=10)
    UnicycleFollowerMpc(horizon=10)
    built = bearing_formation.diagrams.build.build(
        bearing_formation.load_scenario("uav-ugv"))
    run = built.simulate(0.05)
    run.plot(sys.argv[1])
    formation = bearing_formation.diagrams.build.build(
        bearing_formation.load_scenario("bearing-leaderless"))
    formation.simulate(0.5).plot(sys.argv[1])

    after = blas()
    assert before and all(n == 3 for n in before.values()), before
    assert {k: after[k] for k in before} == before, (before, after)
    assert "matplotlib.pyplot" not in sys.modules
    import matplotlib
    assert matplotlib.get_backend().lower() == "svg", matplotlib.get_backend()
    assert warnings.filters == filters
    assert os.getcwd() == cwd
    print("ok", sorted(os.listdir(sys.argv[1])))
""")


def test_importing_building_and_plotting_leave_the_process_alone(tmp_path):
    env = dict(os.environ, MPLBACKEND="svg")
    result = subprocess.run(
        [sys.executable, "-c", CHECK, str(tmp_path)], env=env,
        capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok ")
    # The figures were written all the same.
    assert {"trajectories.png", "errors.png", "mpc_inputs.png"} <= set(
        os.listdir(tmp_path))


def test_the_command_line_opts_in_to_one_blas_thread(tmp_path):
    code = textwrap.dedent("""
        import sys
        from threadpoolctl import threadpool_info, threadpool_limits
        import numpy, scipy.linalg
        threadpool_limits(3, user_api="blas")
        from bearing_formation.diagrams.cli import main
        assert main(["run", "ugv-tracking", "--duration", "0.01", "--out",
                     sys.argv[1], "--quiet", "--no-plots"]) == 0
        print(sorted({lib["num_threads"] for lib in threadpool_info()
                      if lib["user_api"] == "blas"}))
    """)
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip() == "[1]"


def _installed(distribution):
    try:
        importlib.metadata.distribution(distribution)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


@pytest.mark.skipif(not _installed("diagrams"),
                    reason="the PyPI package `diagrams` is not installed "
                           "(.ci/run installs it)")
def test_the_pypi_diagrams_package_and_ours_coexist(tmp_path):
    # PyPI's `diagrams` (diagram as code) owns the top-level name
    # `diagrams`; ours lives under bearing_formation. Checked outside the
    # repository, whose folder diagrams/ Python would find first.
    code = ("import diagrams, bearing_formation.diagrams.cli as ours; "
            "assert hasattr(diagrams, 'Diagram'), diagrams.__file__; "
            "assert ours.__file__ != diagrams.__file__; print('ok')")
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path,
                            capture_output=True, text=True, timeout=600)
    assert result.stdout.strip() == "ok", result.stderr
    result = subprocess.run(
        [os.path.join(os.path.dirname(sys.executable), "formation"), "run",
         "ugv-tracking", "--duration", "0.5", "--out", str(tmp_path),
         "--quiet", "--no-plots"], capture_output=True, text=True,
        timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "summary.json").exists()


def test_importing_the_root_loads_neither_drake_nor_our_systems():
    code = ("import sys, bearing_formation; "
            "assert 'pydrake' not in sys.modules; "
            "assert 'bearing_formation.systems' not in sys.modules; "
            "assert callable(bearing_formation.add_scenario); "
            "assert 'pydrake' in sys.modules; print('ok')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True,
                            text=True, timeout=600, cwd=os.path.dirname(
                                os.path.abspath(__file__)))
    assert result.stdout.strip() == "ok", result.stderr
