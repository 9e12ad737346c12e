"""The package against the paper's two ODEs solved independently (tests/reference.py)."""

import numpy as np
import pytest
import reference

import stzfield

DURATION = 0.02


@pytest.fixture(scope="module", params=[0.0, 1e-3], ids=["unvibrated", "vibrated"])
def ref(request):
    rho = request.param
    return rho, reference.solve(DURATION, rho=rho)


def first_peak(t, mu):
    i = int(np.argmax((mu[1:-1] > mu[:-2]) & (mu[1:-1] >= mu[2:]))) + 1
    return t[i], mu[i]


@pytest.mark.parametrize("n", [1, 64])
def test_matches_independent_ode_solution(ref, n, tmp_path):
    rho, sol = ref
    scene = stzfield.make_scene(
        {"loading": {"duration": DURATION}, "grid": {"n": n},
         "effects": {"vibration": {"enabled": rho > 0, "rho": rho, "chi_tilde": 0.25}},
         "solver": {"rtol": 1e-8, "atol": 1e-11}})
    d = stzfield.read_output(stzfield.run(scene, tmp_path / "r.h5", progress=False))
    assert d["attrs"]["status"] == "complete"
    t_ref = sol.t_events[0][0]
    mu_ref = sol.sol(t_ref)[0]
    t_pk, mu_pk = first_peak(d["t"], d["mu"])
    assert t_pk == pytest.approx(t_ref, rel=1e-4)
    assert mu_pk == pytest.approx(mu_ref, rel=1e-4)
    ref_mu = sol.sol(d["t"])[0]
    assert np.max(np.abs(d["mu"] - ref_mu)) < 1e-3
    # the uniform layer stays uniform: no spurious band from round-off
    assert np.all(np.ptp(d["chi"], axis=1) == 0.0)
    np.testing.assert_allclose(d["chi"][:, 0], sol.sol(d["t"])[1], atol=1e-3)
