"""The moving mesh (stzfield.moving): its band solves against dense LAPACK, its right side
against the fixed-grid layer, its Jacobian against differences of the whole right side,
its conservation identity, and its runs against the fixed grid and the homogeneous model."""

import numpy as np
import pytest

import stzfield
from stzfield import moving
from stzfield.errors import SceneError
from stzfield.layer import layer_rhs
from stzfield.linalg import gbtrf, gbtrs
from stzfield.runner import build_model


def band_storage(A, kl, ku):
    n = A.shape[0]
    AB = np.zeros((2 * kl + ku + 1, n))
    for i in range(n):
        for j in range(max(0, i - kl), min(n, i + ku + 1)):
            AB[kl + ku + i - j, j] = A[i, j]
    return AB


@pytest.mark.parametrize("seed", range(6))
def test_band_lu_is_lapacks(seed):
    """Factors, pivots and solutions of LAPACK's dgbtrf/dgbtrs (through scipy), on random
    band matrices whose small diagonals force row exchanges."""
    from scipy.linalg import lapack

    rng = np.random.default_rng(seed)
    for _ in range(30):
        n, kl, ku = int(rng.integers(1, 40)), int(rng.integers(0, 8)), int(rng.integers(0, 8))
        A = np.zeros((n, n))
        for i in range(n):
            lo, hi = max(0, i - kl), min(n, i + ku + 1)
            A[i, lo:hi] = rng.normal(size=hi - lo)
        A[np.arange(n), np.arange(n)] *= np.where(rng.random(n) < 0.5, 1e-3, 1.0)
        if np.linalg.cond(A) > 1e10:
            continue
        AB, ipiv = band_storage(A, kl, ku), np.zeros(n, np.int64)
        bad = gbtrf(kl, ku, AB, ipiv)
        lu, piv, info = lapack.dgbtrf(band_storage(A, kl, ku), kl, ku)
        assert bad == info - 1
        assert np.array_equal(ipiv, piv)
        assert np.abs(AB - lu).max() <= 1e-12 * np.abs(lu).max()
        if bad == -1:
            b = rng.normal(size=n)
            x = gbtrs(kl, ku, AB, ipiv, b.copy())
            ref, _ = lapack.dgbtrs(lu, kl, ku, b, piv)
            assert np.abs(x - ref).max() <= 1e-12 * np.abs(ref).max()
            assert np.abs(A @ x - b).max() <= 1e-4 * np.abs(b).max()


def test_band_lu_reports_a_zero_pivot():
    A = np.diag([1.0, 2.0, 0.0, 4.0])
    assert gbtrf(1, 1, band_storage(A, 1, 1), np.zeros(4, np.int64)) == 2


def scene(n=32, **over):
    sets = [f"grid.n={n}", *(f"{k}={v}" for k, v in over.items())]
    return stzfield.load_scene("shear_band_seeded", sets)


def moved_state(model, rng, mu):
    """Nodes moved by up to ±15 % of a cell, χ 0.3 … 0.7 at random (most cells flow at μ
    ≥ 0.36)."""
    n = model.n
    y = model.initial_state(scene(n))
    y[0:2 * n:2] = 0.3 + 0.4 * rng.random(n)
    y[1:2 * n - 1:2] += (rng.random(n - 1) - 0.5) * 0.3 * model.h / n
    y[2 * n - 1] = mu
    return y


def test_mesh_at_rest_is_the_fixed_grid_layer():
    n = 64
    sc = scene(n)
    model, layer = moving.MeshModel(sc, tau=0.0), build_model(sc)
    rng = np.random.default_rng(1)
    for _ in range(5):
        y = model.initial_state(sc)
        y[0:2 * n:2] *= 1.0 + 0.5 * rng.random(n)
        y[2 * n - 1] = 0.3 + 0.3 * rng.random()
        fixed = np.empty(n + 2)
        layer_rhs(0.0, np.r_[y[0:2 * n:2], y[2 * n - 1:]], *layer.args, fixed, np.empty(n))
        f = model.rhs(y)
        assert np.all(f[1:2 * n - 1:2] == 0.0)  # τ = 0: the nodes hold still
        mine = np.r_[f[0:2 * n:2], f[2 * n - 1:]]
        assert np.all(np.abs(mine - fixed) <= 1e-13 * np.abs(fixed).max())


@pytest.mark.parametrize("mu", [0.36, 0.45, 0.6])
def test_jacobian_is_the_derivative_of_the_right_side(mu):
    """Against central differences of the whole right side, column by column, on a moved
    mesh: a dependence outside the band, or a wrong analytic part, would show."""
    model = moving.MeshModel(scene(24), tau=1e-4)
    y = moved_state(model, np.random.default_rng(2), mu)
    J = model.jacobian_dense(y)
    assert np.count_nonzero(model.plastic_rate(y)) > 12
    ref = np.zeros_like(J)
    for k in range(y.size):
        d = 1e-6 * (model.h / model.n if k % 2 and k < y.size - 2 else max(abs(y[k]), 1e-3))
        up, down = y.copy(), y.copy()
        up[k] += d
        down[k] -= d
        ref[:, k] = (model.rhs(up) - model.rhs(down)) / (up[k] - down[k])
    scale = np.abs(ref).max()
    assert np.abs(J - ref).max() <= 1e-7 * scale
    nb_ = y.size - 2
    band = np.abs(np.subtract.outer(np.arange(nb_), np.arange(nb_))) <= moving.KL
    assert np.abs(ref[:nb_, :nb_][~band]).max() == 0.0


def test_step_matrix_solves_like_dense():
    model = moving.MeshModel(scene(16), tau=1e-4)
    y = moved_state(model, np.random.default_rng(3), 0.45)
    integ = moving.MovingRodas4(model, 0.0, y, 1e-3)
    m = y.size
    moving.jacobian(0.0, y, *model.args, np.empty(m), integ.Jb, integ.bord, integ.jm)
    gdt = 1e-7
    assert moving.factor(y, integ.Jb, integ.bord, integ.jm, gdt, integ.AB, integ.ipiv, integ.w,
                         integ.sc) == -1
    b = np.random.default_rng(4).normal(size=m)
    x = moving.solve(b, integ.bord, integ.jm, integ.AB, integ.ipiv, integ.w, integ.sc,
                     np.empty(m))
    M = np.eye(m) / gdt - model.jacobian_dense(y)
    ref = np.linalg.solve(M, b)
    assert np.abs(x - ref).max() <= 1e-10 * np.abs(ref).max()


def test_fluxes_and_swept_terms_conserve_chi():
    """d/dt Σ χ_i Δ_i = Σ Δ_i χ̇_i + χ_i Δ̇_i equals Σ Δ_i S_i: no flux through the walls,
    and whatever a face takes from one cell it gives the other."""
    model = moving.MeshModel(scene(32), tau=1e-4)
    for seed in range(3):
        y = moved_state(model, np.random.default_rng(10 + seed), 0.45)
        f = model.rhs(y)
        lay, n = model.layout, model.n
        S = model.r[0].copy()
        xd = np.r_[0.0, f[1:2 * n - 1:2], 0.0]
        dz, chi = lay.dz(y), lay.chi(y)
        terms = np.r_[dz * lay.chi(f), chi * np.diff(xd)]
        assert np.abs(xd).max() > 0
        assert abs(terms.sum() - (dz * S).sum()) <= 1e-14 * np.abs(terms).sum()


def test_mesh_at_rest_runs_like_the_package():
    """τ = 0: the fixed uniform grid, integrated by this module's steps (its own Jacobian,
    solves and error norm), agrees with the package's run to the tolerance."""
    sc = scene(32, **{"loading.duration": 0.005, "solver.rtol": 1e-9, "solver.atol": 1e-12})
    ref = stzfield.runner.simulate(sc, [0.005])
    out = moving.simulate(sc, tau=0.0)
    lay = out["model"].layout
    assert out["t"] == 0.005
    assert abs(lay.mu(out["y"]) - ref["mu"][0]) <= 1e-6
    assert np.abs(lay.chi(out["y"]) / ref["chi"][0] - 1.0).max() <= 1e-6
    assert np.abs(lay.nodes(out["y"]) - np.linspace(0.0, sc["loading.h"], 33)).max() <= 1e-15


def test_uniform_layer_on_a_moving_mesh_is_the_homogeneous_model():
    sets = ["grid.n=16", "initial.profile='uniform'", "loading.duration=0.005",
            "solver.rtol=1e-9", "solver.atol=1e-12"]
    sc = stzfield.load_scene("shear_band_loose_homogeneous", sets)
    one = stzfield.runner.simulate(sc.derive(["grid.n=1"]), [0.005])
    out = moving.simulate(sc)
    lay = out["model"].layout
    assert abs(lay.mu(out["y"]) - one["mu"][0]) <= 1e-8
    assert np.abs(lay.chi(out["y"]) / one["chi"][0, 0] - 1.0).max() <= 1e-8


def test_band_run_keeps_its_cells_ordered_and_gathers_them_at_the_band():
    """Through the first slip event of the seeded band at N = 24: every accepted state is
    valid (``moving.valid``), and at the event's end the narrowest cells sit in the band."""
    sc = scene(24, **{"loading.duration": 0.0047, "solver.rtol": 1e-6})
    seen = []
    out = moving.simulate(sc, on_step=lambda integ: seen.append(
        moving.valid(integ.y, integ.model.h)))
    assert all(seen) and len(seen) > 100
    lay = out["model"].layout
    dz, z = lay.dz(out["y"]), lay.z(out["y"])
    h = sc["loading.h"]
    assert dz.min() < 0.5 * h / 24 and dz.min() >= h / 24 / 32 / 2
    assert abs(z[np.argmin(dz)] - 0.5 * h) < 0.2 * h


def test_scenes_it_cannot_run_are_refused_before_compute():
    with pytest.raises(SceneError, match="effects.vibration.enabled"):
        moving.simulate(stzfield.load_scene("vibration_bottom_L0.2mm"))
    with pytest.raises(SceneError, match="loading"):
        moving.simulate(stzfield.load_scene("lab_velocity_step"))
    with pytest.raises(SceneError, match="grid.spacing"):
        moving.simulate(stzfield.load_scene("shear_band_h1mm"))


@pytest.mark.parametrize("bad", [{"tau": -1.0}, {"beta": 0.0}, {"cap": 0.5}, {"tau": float("nan")}])
def test_mesh_parameters_are_checked(bad):
    with pytest.raises(SceneError, match=next(iter(bad))):
        moving.MeshModel(scene(8), **bad)
