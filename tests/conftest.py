import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    """Floating-point warnings are errors in the tests (as in py-pde's test suite).

    Underflow to zero is exempt: e^{-1/χ} and e^{-q²/ρ} underflow by design, and
    scipy's step-size floor at t = 0 underflows too.
    """
    old = np.seterr(all="raise", under="ignore")
    yield
    np.seterr(**old)
