"""The discretised layer: compiled vs numpy path, analytic vs numerical Jacobian, O(N) solve."""

import numpy as np
import pytest

import stzfield
from pde.backends import get_backend
from stzfield.linalg import BorderedSystem
from stzfield.pde import GougePDE
from stzfield.runner import build_model


REFINED = {"spacing": "refined", "refine_from": 3e-4, "refine_to": 6e-4, "refine_factor": 5.0}
GRIDS = {"uniform": {}, "refined": REFINED}


def model_for(n=7, grid="uniform", **effects):
    scene = stzfield.make_scene({"grid": {"n": n, **GRIDS[grid]}, "effects": effects})
    return build_model(scene)


EFFECTS = {
    "none": {"friction_noise": {"enabled": False}},
    "friction": {},
    "vibration": {"vibration": {"enabled": True, "rho": 1e-3}},
    "diffusion_rate": {"diffusion": {"enabled": True, "length": 1e-4}},
    "diffusion_const": {"diffusion": {"enabled": True, "length": 0.0, "D0": 1e-6},
                        "vibration": {"enabled": True, "rho": 2e-4}},
}


def state(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.r_[0.2 + 0.08 * rng.random(n), 0.9, 0.0]


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("which", EFFECTS)
def test_compiled_path_matches_numpy_evolution_rate(which, grid):
    """py-pde's numba backend (layer_rhs) equals the numpy reference evolution_rate."""
    m = model_for(grid=grid, **EFFECTS[which])
    y = state(m.n)
    eq = GougePDE(m)
    st = eq.make_state(y[: m.n], y[m.n])
    ref = eq.evolution_rate(st)
    rhs = eq.make_evolution_rate(st, get_backend("numba"))
    got = rhs(st.data, 0.0)
    np.testing.assert_allclose(got[0], ref[0].data, rtol=1e-7, atol=1e-8 * np.abs(ref[0].data).max())
    np.testing.assert_allclose(got[1], ref[1].data, rtol=1e-9)
    f = m.rhs(y)
    np.testing.assert_allclose(f[: m.n], got[0], rtol=1e-14, atol=1e-14 * np.abs(got[0]).max())
    assert f[m.n + 1] == pytest.approx(m.h * (m.plastic_rate(y) @ m.layout.dz) / m.h, rel=1e-14)


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("which", EFFECTS)
def test_analytic_jacobian_matches_finite_differences(which, grid):
    m = model_for(grid=grid, **EFFECTS[which])
    y = state(m.n, 1)
    assert_jacobian_matches_fd(m, y)


def assert_jacobian_matches_fd(m, y, t=0.0):
    """The analytic Jacobian at (t, y) against central differences, row-scaled, to 1e-5."""
    J = m.jacobian_dense(y, t)
    Jfd = np.empty_like(J)
    for j in range(y.size):
        dy = 1e-7 * max(abs(y[j]), 1e-3)
        yp, ym = y.copy(), y.copy()
        yp[j] += dy
        ym[j] -= dy
        Jfd[:, j] = (m.rhs(yp, t=t) - m.rhs(ym, t=t)) / (2 * dy)
    scale = np.abs(Jfd).max(axis=1, keepdims=True) + 1e-30
    assert np.max(np.abs(J - Jfd) / scale) < 1e-5
    return J


def test_diffusion_conserves_total_chi_and_decays_cosine_mode():
    """Local source off (μ = 0 ⇒ γ̇pl = 0, no vibration): only constant-D diffusion acts."""
    n, h, D0 = 32, 1e-3, 1e-6
    m = model_for(n, friction_noise={"enabled": False},
                  diffusion={"enabled": True, "length": 0.0, "D0": D0})
    z = (np.arange(n) + 0.5) * h / n
    y = np.r_[0.2 + 1e-3 * np.cos(np.pi * z / h), 0.0, 0.0]
    f = m.rhs(y)
    assert abs(f[:n].sum()) < 1e-14 * np.abs(f[:n]).max()
    # discrete eigenvalue of the no-flux Laplacian for mode 1, and its continuum limit
    lam = -4 * D0 / (h / n) ** 2 * np.sin(np.pi / (2 * n)) ** 2
    np.testing.assert_allclose(f[:n], lam * (y[:n] - 0.2), rtol=1e-9, atol=1e-20)
    assert lam == pytest.approx(-D0 * (np.pi / h) ** 2, rel=1e-2)


def test_refined_diffusion_conserves_total_chi_and_converges_at_second_order():
    """On the graded grid Σ χ̇_i Δz_i = 0 to round-off and the discrete operator applied to
    cos(πz/h) tends to its continuum value -D0 (π/h)² cos(πz/h) at second order."""
    h, D0 = 1e-3, 1e-6
    errors = []
    for n in (64, 128, 256, 512):
        m = model_for(n, "refined", friction_noise={"enabled": False},
                      diffusion={"enabled": True, "length": 0.0, "D0": D0})
        lay = m.layout
        edges = lay.edges
        # cell averages of 0.2 + ε cos(πz/h) and of its exact second derivative
        avg = np.diff(np.sin(np.pi * edges / h)) * h / np.pi / lay.dz
        y = np.r_[0.2 + 1e-3 * avg, 0.0, 0.0]
        f = m.rhs(y)[:n]
        assert abs(f @ lay.dz) < 1e-13 * np.abs(f).max() * h
        errors.append(np.max(np.abs(f + D0 * (np.pi / h) ** 2 * 1e-3 * avg)))
        ratio = lay.dz.max() / lay.dz.min()
        assert ratio == pytest.approx(5.0, rel=0.05)
    orders = np.log2(np.array(errors[:-1]) / errors[1:])
    assert np.all(orders[1:] > 1.9), orders  # 64 → 128: the ramps are not yet resolved


def test_refined_grids_are_nested_and_graded():
    from stzfield.layout import refined_edges

    for n in range(2, 33):  # nested to the bit at every N, also where a ramp is sharp
        for args in ((1e-3, 3e-4, 7e-4, 8.0, 3e-5), (1e-3, 0.0, 2e-4, 5.0, 0.0)):
            np.testing.assert_array_equal(refined_edges(2 * n, *args)[::2],
                                          refined_edges(n, *args))
    e1 = refined_edges(200, 0.01, 0.004, 0.006, 16.0)
    e2 = refined_edges(400, 0.01, 0.004, 0.006, 16.0)
    np.testing.assert_array_equal(e2[::2], e1)
    assert e1[0] == 0.0 and e1[-1] == 0.01 and np.all(np.diff(e1) > 0)
    dz = np.diff(e2)
    assert dz.max() / dz.min() == pytest.approx(16.0, rel=0.05)
    assert np.max(dz[1:] / dz[:-1]) < 1.12  # smooth grading
    z = 0.5 * (e2[1:] + e2[:-1])
    assert dz[np.argmin(abs(z - 0.005))] == pytest.approx(dz.min(), rel=1e-3)


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("n", [1, 2, 9, 64])
def test_bordered_solve_matches_dense(n, grid):
    if n == 1 and grid == "refined":
        pytest.skip("a refined grid has at least 2 cells")
    m = model_for(n, grid, vibration={"enabled": True, "rho": 1e-3}, diffusion={"enabled": True})
    y = state(n, 2)
    J = m.jacobian_dense(y)
    f = np.empty_like(y)
    Jp, j_mu = m.jacobian(y, f)
    c = Jp[4]
    lin = BorderedSystem(n)
    for gdt in (1e-9, 1e-6, 1e-3):
        assert lin.factor(y, Jp, j_mu, gdt, m.h / m.G_p) == -1
        M = np.eye(n + 2) / gdt - J
        r = np.random.default_rng(n).normal(size=n + 2)
        x = lin.solve(r, c, np.empty(n + 2))
        np.testing.assert_allclose(M @ x, r, rtol=1e-9, atol=1e-9 * np.abs(r).max())


@pytest.mark.parametrize("grid", GRIDS)
def test_uniform_state_solve_is_exactly_uniform(grid):
    m = model_for(16, grid, diffusion={"enabled": True})
    y = np.r_[np.full(16, 0.21), 1.0, 0.0]
    f = np.empty_like(y)
    Jp, j_mu = m.jacobian(y, f)
    c = Jp[4]
    lin = BorderedSystem(16)
    lin.factor(y, Jp, j_mu, 1e-7, m.h / m.G_p)
    x = lin.solve(f, c, np.empty_like(y))
    assert np.ptp(x[:16]) == 0.0
    J = m.jacobian_dense(y)
    np.testing.assert_allclose((np.eye(18) / 1e-7 - J) @ x, f, rtol=1e-9, atol=1e-9 * np.abs(f).max())


def test_every_cached_kernel_module_is_in_the_cache_key():
    """numba does not notice a change in a module a cached kernel calls: every module with
    cached kernels must be hashed into the cache directory (stzfield._cache)."""
    from pathlib import Path

    from stzfield._cache import kernel_modules

    package = Path(stzfield.__file__).parent
    with_kernels = {p for p in package.rglob("*.py") if "@nb.njit(cache=True" in p.read_text()}
    assert with_kernels <= set(kernel_modules())


@pytest.mark.parametrize("n", [1, 7, 256, 4096])
@pytest.mark.parametrize("h", [1e-3, 0.0123, 1.0])
def test_uniform_cells_are_py_pde_cells_to_the_bit(n, h):
    import pde

    from stzfield.layout import Layout

    lay, grid = Layout(n, h), pde.CartesianGrid([[0.0, h]], n, periodic=False)
    np.testing.assert_array_equal(lay.z, grid.axes_coords[0])
    assert np.all(lay.dz == grid.discretization[0])
    assert lay.grid.shape == grid.shape


def test_a_run_without_trackers_does_not_import_py_pde(tmp_path):
    import subprocess
    import sys

    code = ("import sys, stzfield; stzfield.run(stzfield.make_scene({'grid': {'n': 4}, "
            "'loading': {'duration': 1e-3}}), sys.argv[1], progress=False); "
            "print('pde' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "r.h5")],
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_a_normal_stress_ramp_in_the_kernels():
    """On a ramp of p the kernels evaluate τ(p(t)) and kh/p(t) at the time they are called:
    the compiled right side equals the numpy path, the μ row is (kh/p)(v/h - ⟨γ̇pl⟩) - μṗ/p
    at that t, the analytic Jacobian matches finite differences and the bordered solve
    (whose slip row has no ṗ/p) matches the dense one."""
    from stzfield.laws import I_TAU, inertial_time

    scene = stzfield.make_scene({"grid": {"n": 6}, "effects": {"diffusion": {"enabled": True}},
                                 "loading": {"p_schedule": "ramp", "p_points": [[0.01, 60e6]]}})
    m = build_model(scene)
    y, t = state(m.n, 3), 0.004
    p = 40e6 + 20e6 * t / 0.01
    f = m.rhs(y, t=t)
    assert m.P[I_TAU] == pytest.approx(inertial_time(scene["material.a"], scene["material.rho_g"], p), rel=1e-14)
    gpl = m.plastic_rate(y, t=t)
    mu = y[m.n]
    assert f[m.n] == pytest.approx(109e6 / p * (0.1 / 1e-3 - m.mean(gpl)) - mu * 2e9 / p,
                                   rel=1e-12)
    eq = GougePDE(m)
    st = eq.make_state(y[: m.n], mu)
    ref = eq.evolution_rate(st, t)
    np.testing.assert_allclose(f[m.n], ref[1].data[0], rtol=1e-12)
    np.testing.assert_allclose(f[: m.n], ref[0].data, rtol=1e-7, atol=1e-8 * np.abs(f[: m.n]).max())
    J = assert_jacobian_matches_fd(m, y, t)
    Jp, j_mu = m.jacobian(y, np.empty_like(y), t)
    lin = BorderedSystem(m.n)
    assert lin.factor(y, Jp, j_mu, 1e-6, m.h / m.G_p, m.pdot) == -1
    r = np.random.default_rng(0).normal(size=m.n + 2)
    x = lin.solve(r, Jp[4], np.empty(m.n + 2))
    np.testing.assert_allclose((np.eye(m.n + 2) / 1e-6 - J) @ x, r, rtol=1e-9,
                               atol=1e-9 * np.abs(r).max())
