"""Linear stability of steady sliding (stzfield.stability) against independent references:
finite-difference Jacobians of the right side, the spatial-mode formula, simulations of
small perturbations (growth rates to 2 %), and the simulated stick-slip boundary."""

import math
import subprocess
import sys

import numpy as np
import pytest

import stzfield
from stzfield.scene import SceneError
from stzfield.stability import (Analysis, check_map, classify_run, pencil_rates,
                                simulated_rate, stability_map)

HOMOGENEOUS = "paper_fig4_unvibrated"


def fd_jacobian(model, y, eps=1e-7):
    """Central finite differences of the right side in χ_i and μ (the slip dropped)."""
    n = y.size - 1
    J = np.empty((n, n))
    for k in range(n):
        dy = eps * max(abs(y[k]), 1e-3)
        yp, ym = y.copy(), y.copy()
        yp[k] += dy
        ym[k] -= dy
        J[:, k] = (model.rhs(yp)[:n] - model.rhs(ym)[:n]) / (2 * dy)
    return J


@pytest.mark.parametrize("v,k", [(0.03, 1e11), (0.12, 5e10), (0.3, 5e10), (1.0, 1.09e11)])
def test_homogeneous_eigenvalues_match_a_finite_difference_jacobian(v, k):
    an = Analysis(stzfield.load_scene(HOMOGENEOUS))
    (b,) = an.branches(v=v, k=k)
    m = an.model
    J = fd_jacobian(m, m.layout.pack(np.array([b.chi]), b.mu))
    assert abs(m.rhs(m.layout.pack(np.array([b.chi]), b.mu))[:2]).max() < 1e-6 * abs(b.eig).max()
    ref = np.sort_complex(np.linalg.eigvals(J))
    assert np.allclose(np.sort_complex(b.eig), ref, rtol=1e-5, atol=1e-6 * abs(ref).max())


def test_the_critical_stiffness_is_where_the_fd_jacobian_turns_unstable():
    an = Analysis(stzfield.load_scene(HOMOGENEOUS))
    v = 0.15
    (b,) = an.branches(v=v)
    assert 0 < b.k_c < math.inf
    for factor, stable in ((0.98, False), (1.02, True)):
        (bb,) = an.branches(v=v, k=b.k_c * factor)
        m = an.model
        lam = np.linalg.eigvals(fd_jacobian(m, m.layout.pack(np.array([bb.chi]), bb.mu)))
        assert (lam.real.max() < 0) == stable, (factor, lam)


@pytest.mark.parametrize("v", [0.1, 3.0])
def test_spatial_modes_follow_the_diffusion_formula(v):
    """λ_1 = S_χ - D (2N/h)² sin²(π/2N), D = D0 + ℓ² v/h, on a uniform grid; and a refined
    grid approaches the continuum S_χ - D (π/h)² like a fine uniform one."""
    sc = stzfield.load_scene("shear_band_seeded", ["grid.n=32", "effects.diffusion.D0=1e-6"])
    (b,) = Analysis(sc).branches(v=v)
    h, n = sc["loading.h"], 32
    D = 1e-6 + sc["effects.diffusion.length"] ** 2 * v / h
    S = b.partials["S_chi"]
    assert b.banding == pytest.approx(S - D * (2 * n / h) ** 2 * math.sin(math.pi / (2 * n)) ** 2,
                                      rel=1e-10, abs=1e-9 * abs(S))
    fine = Analysis(sc.derive(["grid.n=24", 'grid.spacing="refined"', "grid.refine_from=0.004",
                               "grid.refine_to=0.006", "grid.refine_factor=4"])).branches(v=v)[0]
    cont = S - D * (math.pi / h) ** 2
    assert abs(fine.banding - cont) <= 1e-3 * abs(S)


@pytest.mark.parametrize("scene,v,k,rho", [
    (HOMOGENEOUS, 0.03, 1e11, None),       # stable, real
    (HOMOGENEOUS, 0.112, 1.92e11, None),   # stable, a slow spiral
    (HOMOGENEOUS, 0.3, 5e10, None),        # unstable spiral (Hopf side)
    (HOMOGENEOUS, 0.112, 5e10, None),      # unstable node
    ("paper_fig4_vibrated", 0.1, None, 1e-3),  # vibrated, stable spiral
])
def test_linear_growth_rate_matches_a_simulated_perturbation(tmp_path, scene, v, k, rho):
    lam, measured = simulated_rate(stzfield.load_scene(scene), tmp_path / "r.h5", v=v, k=k,
                                   rho=rho)
    assert abs(measured.real - lam.real) <= 0.02 * abs(lam.real)
    assert abs(measured - lam) <= 0.02 * abs(lam)


@pytest.mark.parametrize("v", [0.5, 3.0])
def test_banding_growth_rate_matches_a_simulated_layer(tmp_path, v):
    """On a layer: at 3 m/s the uniform state is stable to homogeneous perturbations but
    a cosine mode grows (banding); at 0.5 m/s everything decays."""
    sc = stzfield.load_scene("shear_band_seeded", ["grid.n=32"])
    b = Analysis(sc).branches(v=v)[0]
    assert b.kind == ("banding" if v == 3.0 else "stable")
    lam, measured = simulated_rate(sc, tmp_path / "r.h5", v=v)
    assert abs(measured - lam) <= 0.02 * abs(lam)


def test_the_simulated_stick_slip_boundary_agrees_with_linear_theory(tmp_path):
    sc = stzfield.load_scene(HOMOGENEOUS)
    smap = stability_map(sc, [0.06, 0.1, 0.3, 1.0], [4e10, 1.5e11, 4e11])
    kinds = set(smap.kind.ravel())
    assert {"stable", "stick-slip"} <= kinds
    chk = check_map(smap, tmp_path / "check", progress=False)
    assert len(chk.decided) >= 10
    assert not chk.disagreements
    sims = {r["sim_kind"] for r in chk.rows}
    assert "steady" in sims and sims & {"stick-slip", "slow slip"}
    # each unstable point's run left the linear regime: the check can tell the two apart
    for r in chk.decided:
        assert (r["amplification"] > 100) == (r["rate"] > 0)


def test_classification_of_synthetic_runs():
    t = np.linspace(0, 1e-2, 2001)
    base = {"chi": None, "slip_rate": None, "localization_index": np.full(t.size, 0.9)}

    def run(e_mu, slip_rate):
        return {**base, "t": t, "mu": 0.5 * (1 + e_mu), "chi": np.full((t.size, 1), 0.2),
                "slip_rate": slip_rate}

    decay = run(1e-6 * np.exp(-1e3 * t) * np.cos(3e3 * t), np.full(t.size, 0.1))
    assert classify_run(decay, 0.2, 0.5, 0.1)["sim_kind"] == "steady"
    grow = run(1e-6 * np.exp(1e3 * t) * np.cos(3e3 * t), np.full(t.size, 0.1))
    r = classify_run(grow, 0.2, 0.5, 0.1)
    assert r["sim_kind"] == "slow slip" and r["sim_rate"] == pytest.approx(1e3, rel=0.05)
    big = run(np.where(t > 5e-3, 0.3 * np.sin(5e3 * t), 1e-6), np.where(t > 5e-3, 5.0, 0.1))
    assert classify_run(big, 0.2, 0.5, 0.1)["sim_kind"] == "stick-slip"


def test_matrix_pencil_recovers_exponents_of_a_known_signal():
    t = np.linspace(0, 2e-3, 1500)
    lam = np.array([-300 + 2e4j, -300 - 2e4j, -5e3])
    X = np.column_stack([(np.exp(np.outer(t, lam)) @ np.array([1, 1, 0.5])).real,
                         (np.exp(np.outer(t, lam)) @ np.array([0.3j, -0.3j, 1])).real])
    got = pencil_rates(t, X)
    assert got[0].real == pytest.approx(-300, rel=1e-6)
    assert abs(abs(got[0].imag) - 2e4) < 1e-3


def test_bad_stability_input_is_refused(tmp_path):
    with pytest.raises(SceneError, match="effects.vibration.rho.*vibration is off"):
        Analysis(stzfield.load_scene(HOMOGENEOUS)).branches(rho=1e-3)
    with pytest.raises(SceneError, match="loading.v.*> 0"):
        Analysis(stzfield.load_scene(HOMOGENEOUS)).branches(v=-1.0)
    sc = stzfield.load_scene("vibration_bottom_L0.2mm")
    with pytest.raises(SceneError, match="effects.vibration.profile.*uniform"):
        Analysis(sc)
    out = tmp_path / "map"
    for args in (["--v", "0:1:3"], ["--v", "nan"], ["--rho", "-1"], ["--k", "1e11", "--p", "4e7"]):
        p = subprocess.run([sys.executable, "-m", "stzfield", "stability", HOMOGENEOUS, *args,
                            "-o", str(out)], capture_output=True, text=True)
        assert p.returncode == 2, args
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
        assert not out.exists()
