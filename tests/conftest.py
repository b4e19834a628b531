import warnings

import pytest


@pytest.fixture(autouse=True)
def _quiet_normalisation_warnings():
    # The thesis' desired bearings are not unit vectors; tests that care
    # about the warning check it explicitly.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*desired bearing")
        yield


def pytest_configure(config):
    # The test process opts in, as the `formation` command does: one BLAS
    # thread for the MPCs' small matrices (the library itself leaves the
    # process's thread pools alone).
    from bearing_formation.systems.mpc.follower import limit_blas_threads
    limit_blas_threads()
