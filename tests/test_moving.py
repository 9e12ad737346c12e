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


VIBRATIONS = {  # scene keys of each kind of vibration profile (a table: written by the test)
    "none": [],
    "uniform": ["effects.vibration.enabled=true", "effects.vibration.rho=2e-3"],
    "bottom": ["effects.vibration.enabled=true", "effects.vibration.rho=2e-3",
               "effects.vibration.profile=bottom", "effects.vibration.length=2e-3"],
    "both": ["effects.vibration.enabled=true", "effects.vibration.rho=2e-3",
             "effects.vibration.profile=both", "effects.vibration.length=3e-3"],
    "table": ["effects.vibration.enabled=true", "effects.vibration.rho=2e-3",
              "effects.vibration.profile=table"],
}


def vibrated(kind, tmp_path, n, *sets):
    over = list(VIBRATIONS[kind])
    if kind == "table":
        table = tmp_path / "f.txt"
        table.write_text("0 1.0\n0.004 0.3\n0.007 0.6\n0.01 0.05\n")
        over.append(f"effects.vibration.profile_table={str(table)!r}")
    return scene(n).derive([*over, *sets])


@pytest.mark.parametrize("kind", VIBRATIONS)
def test_mesh_at_rest_is_the_fixed_grid_layer(kind, tmp_path):
    """τ = 0 on the uniform grid: the fixed grid's right side, vibration profiles included
    (ρ at the cells' centres)."""
    n = 64
    sc = vibrated(kind, tmp_path, n)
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


@pytest.mark.parametrize("mu, kind", [(0.36, "none"), (0.45, "none"), (0.6, "none"),
                                      (0.36, "bottom"), (0.45, "both"), (0.45, "table"),
                                      (0.6, "uniform")])
def test_jacobian_is_the_derivative_of_the_right_side(mu, kind, tmp_path):
    """Against central differences of the whole right side, column by column, on a moved
    mesh: a dependence outside the band, or a wrong analytic part, would show (with a depth
    profile of vibration, the nodes move ρ(c_i) and so S_i and γ̇pl_i)."""
    model = moving.MeshModel(vibrated(kind, tmp_path, 24), tau=1e-4)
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
    """Through the first slip event of the seeded band at N = 24: every accepted state has
    its nodes in order and χ > 0, the smallest cell reported is the smallest met, and at the
    event's end the narrowest cells sit in the band."""
    sc = scene(24, **{"loading.duration": 0.0047, "solver.rtol": 1e-6})
    seen, widths = [], []

    def on_step(integ):
        x = integ.model.layout.nodes(integ.y)
        seen.append(np.all(np.diff(x) > 0) and np.all(integ.model.layout.chi(integ.y) > 0))
        widths.append(np.diff(x).min())

    out = moving.simulate(sc, on_step=on_step)
    assert all(seen) and len(seen) > 100
    assert out["smallest_cell"] == min(min(widths), sc["loading.h"] / 24)
    lay = out["model"].layout
    dz, z = lay.dz(out["y"]), lay.z(out["y"])
    h = sc["loading.h"]
    assert dz.min() < 0.5 * h / 24 and dz.min() >= h / 24 / 32 / 2
    assert abs(z[np.argmin(dz)] - 0.5 * h) < 0.2 * h


def test_scenes_it_cannot_run_are_refused_before_compute():
    with pytest.raises(SceneError, match="loading"):
        moving.simulate(stzfield.load_scene("lab_velocity_step"))
    with pytest.raises(SceneError, match="grid.spacing"):
        moving.simulate(stzfield.load_scene("shear_band_h1mm"))


@pytest.mark.parametrize("bad", [{"tau": -1.0}, {"beta": 0.0}, {"cap": 0.5}, {"tau": float("nan")},
                                 {"tau": "1e-3"}, {"beta": None}, {"cap": True}])
def test_mesh_parameters_are_checked(bad):
    with pytest.raises(SceneError, match=next(iter(bad))):
        moving.MeshModel(scene(16), **bad)


def numpy_transport(y, g, model):
    """The module docstring's flux, swept and mesh terms, written again in numpy."""
    n, h = model.n, model.h
    tau, beta, cap = model.mp[:3]
    C = model.C
    chi = y[0:2 * n:2]
    X = np.r_[0.0, y[1:2 * n - 1:2], h]
    dz, c = np.diff(X), 0.5 * (X[1:] + X[:-1])
    lo, hi = np.maximum(np.arange(n) - 1, 0), np.minimum(np.arange(n) + 1, n - 1)
    M0 = np.minimum(1.0 + h * np.abs(chi[hi] - chi[lo]) / (c[hi] - c[lo]) / beta, cap)
    M = 0.25 * (M0[lo] + 2.0 * M0 + M0[hi])
    xd = np.zeros(n + 1)
    xd[1:n] = n * n / (np.pi ** 2 * tau) * (M[1:] * dz[1:] - M[:-1] * dz[:-1]) \
        / (0.5 * (M[1:] + M[:-1]))
    slope = np.zeros(n)
    for i in range(1, n - 1):
        a = (chi[i] - chi[i - 1]) / (c[i] - c[i - 1])
        b = (chi[i + 1] - chi[i]) / (c[i + 1] - c[i])
        slope[i] = 0.0 if a * b <= 0 else (a if abs(a) < abs(b) else b)
    F, hat = np.zeros(n + 1), np.zeros(n + 1)
    D0, ell2 = C[3], C[4]
    for j in range(1, n):
        F[j] = (D0 + 0.5 * ell2 * (abs(g[j - 1]) + abs(g[j]))) * (chi[j] - chi[j - 1]) / (c[j] - c[j - 1])
        up = j if xd[j] > 0 else j - 1
        hat[j] = chi[up] + (X[j] - c[up]) * slope[up]
    out = np.empty(2 * n - 1)
    out[0:2 * n:2] = (F[1:] - F[:-1] + xd[1:] * (hat[1:] - chi) - xd[:-1] * (hat[:-1] - chi)) / dz
    out[1:2 * n - 1:2] = xd[1:n]
    return out


def test_transport_is_the_documented_scheme():
    """Against an independent numpy transcription on moved meshes with χ in steps and
    ramps, so that nodes move both ways and the limiter takes both slopes and zero."""
    model = moving.MeshModel(scene(20), tau=1e-4)
    rng = np.random.default_rng(7)
    for _ in range(4):
        y = moved_state(model, rng, 0.45)
        n = model.n
        y[0:2 * n:2] = np.where(np.arange(n) % 7 < 3, 0.3, 0.9) + 0.05 * rng.random(n)
        g = model.plastic_rate(y)
        mine = np.empty(2 * n - 1)
        moving.transport(y, g, n, model.C, model.mp, model.ws, mine)
        ref = numpy_transport(y, g, model)
        xd = ref[1:2 * n - 1:2]
        assert (xd > 0).any() and (xd < 0).any()
        assert np.abs(mine - ref).max() <= 1e-12 * np.abs(ref).max()


def test_compiled_step_is_the_package_controller():
    """``moving.step`` takes the steps that ``moving.attempt`` under the package's
    ``StepSizeController`` takes (Rodas4.step's loop written again here): the same times,
    states and counters."""
    from stzfield.integrators.base import StepSizeController

    sc = scene(16, **{"loading.duration": 0.0046, "solver.rtol": 1e-5})
    model = moving.MeshModel(sc)
    a = moving.MovingRodas4(model, 0.0, model.initial_state(sc), 0.0046, 1e-5, 1e-9)
    b = moving.MovingRodas4(moving.MeshModel(sc), 0.0, model.initial_state(sc), 0.0046, 1e-5,
                            1e-9)
    control, t, h, y = StepSizeController(order=4), 0.0, b.next_step, b.y.copy()
    steps = rejected = 0
    while a.t < a.t_bound:
        a.step()
        rej = False
        while True:
            last = t + h >= b.t_bound or b.t_bound - (t + h) < 1e-3 * h
            if last:
                h = b.t_bound - t
            y_new = np.empty_like(y)
            e = moving.attempt(t, y, h, *b.model.args, b.rtol, b.atol, b.Jb, b.bord, b.jm, b.fy,
                               b.AB, b.ipiv, b.w, b.sc, b.k, b.kd, b.f0, b.fu, b.ft, y_new,
                               b.t_bound if last else t + h, not last)
            if e < 0 or not np.isfinite(e):
                rejected += 1
                h, rej = control.after_failure(h), True
                continue
            if e <= 1.0:
                break
            rejected += 1
            h, rej = control.after_rejection(h, e), True
        t, y = (b.t_bound if last else t + h), y_new
        h = control.after_accept(h, e, rej)
        steps += 1
        assert a.t == t and np.array_equal(a.y, y) and a.next_step == h
    assert a.stats["steps"] == steps > 50 and a.stats["rejected"] == rejected


def test_every_extremum_of_mu_is_reported_in_turn():
    """Maxima and minima alternate, also where one falls on a step's boundary (loose
    tolerance: long steps), and those inside a step are the roots of its μ cubic."""
    from stzfield.sampling import critical_points

    sc = scene(24, **{"loading.duration": 0.005, "solver.rtol": 1e-3})
    inside = []

    def on_step(integ):
        c0, c1, c2, c3 = integ.mu_cubic()
        nc, r1, r2 = critical_points(c1, 2.0 * c2, 3.0 * c3)
        inside.extend(integ.t_old + r * (integ.t - integ.t_old) for r in (r1, r2)[:nc])

    out = moving.simulate(sc, on_step=on_step)
    kind = out["extrema_kind"]
    assert kind.size >= 6 and kind[0] == 1.0 and np.all(kind[1:] != kind[:-1])
    assert set(inside) <= set(out["extrema_t"].tolist()) and len(inside) < kind.size


def test_a_bad_state_is_a_solver_error():
    from stzfield.errors import SolverError

    model = moving.MeshModel(scene(16))
    integ = moving.MovingRodas4(model, 0.0, model.initial_state(scene(16)), 1e-3)
    crossed = integ.y.copy()
    crossed[1], crossed[3] = crossed[3], crossed[1]
    for y in (np.full_like(integ.y, -1.0), crossed):
        with pytest.raises(SolverError, match="moving mesh produced"):
            integ.check(y, 0.0)


def test_states_at_requested_times_and_their_kymographs(tmp_path):
    """``times``: t = 0 is the initial state, a time on a step's end that step's state, the
    last the final state, the others the continuous extension; the plots are PNG files."""
    sc = scene(16, **{"loading.duration": 0.0046, "solver.rtol": 1e-5})
    ends = []
    first = moving.simulate(sc, on_step=lambda integ: ends.append((integ.t, integ.y.copy())))
    t_mid, y_mid = ends[len(ends) // 2]
    res = moving.simulate(sc, times=[0.0, 0.001, t_mid, 0.0046])
    model = res["model"]
    assert np.array_equal(res["states"][0], model.initial_state(sc))
    assert np.array_equal(res["states"][2], y_mid)
    assert np.array_equal(res["states"][3], first["y"])
    for field in ("chi", "gamma_pl"):
        path = moving.plot_kymograph(res, tmp_path / f"{field}.png", field)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="field"):
        moving.plot_kymograph(res, tmp_path / "x.png", "mu")
    with pytest.raises(SceneError, match="times"):
        moving.simulate(sc, times=[0.002, 0.001])
