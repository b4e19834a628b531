import warnings

import pytest


@pytest.fixture(autouse=True)
def _quiet_normalisation_warnings():
    # The thesis' desired bearings are not unit vectors; tests that care
    # about the warning check it explicitly.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="desired bearing")
        yield
