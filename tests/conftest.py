import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    """Floating-point warnings are errors in the tests (as in py-pde's test suite)."""
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)
