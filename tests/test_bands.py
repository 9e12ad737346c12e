"""Shear bands: linear stability, diffusion, profiles, localization diagnostics."""

from pathlib import Path

import numpy as np
import pytest

import stzfield
from stzfield.diagnostics import localization
from stzfield.terms import FRICTION_NOISE, local_rate
from stzfield.profiles import initial_chi
from stzfield.runner import build_model
from stzfield.scene import SceneError
from stzfield.integrators.base import integrate
from stzfield.integrators.rodas4 import Rodas4
from stzfield.steady import steady_states

N, H = 32, 1e-3
SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def steady_model(v, ell):
    scene = stzfield.make_scene({"grid": {"n": N}, "loading": {"v": v},
                                 "effects": {"diffusion": {"enabled": True, "length": ell}}})
    m = build_model(scene)
    (chi, mu), = steady_states(m, v)
    return m, np.r_[np.full(N, chi), mu, 0.0], chi, mu


def mode(n):
    z = (np.arange(N) + 0.5) * H / N
    return np.cos(n * np.pi * z / H)


def predicted_rate(m, chi, mu, n):
    """∂S/∂χ at fixed μ minus D times the discrete no-flux Laplacian eigenvalue."""
    S, _, dS_dchi, g, *_ = local_rate(mu, chi, 0.0, 4.0, m.P, FRICTION_NOISE)
    D = m.ell2 * abs(g)
    return dS_dchi - D * 4 / (H / N) ** 2 * np.sin(n * np.pi / (2 * N)) ** 2


# (v, ℓ): v = 0.01 m/s is a stable steady state, v = 0.1 m/s an unstable one
# (∂S/∂χ > 0); ℓ = 7.8 mm makes mode 1 unstable and mode 2 stable there.
CASES = [(0.01, 0.0), (0.01, 5e-3), (0.1, 7.8e-3)]


@pytest.mark.parametrize("v,ell", CASES)
@pytest.mark.parametrize("n", [1, 2])
def test_jacobian_eigenmodes_match_linearisation(v, ell, n):
    m, y, chi, mu = steady_model(v, ell)
    lam = predicted_rate(m, chi, mu, n)
    J = m.jacobian_dense(y)
    e = np.r_[mode(n), 0.0, 0.0]
    np.testing.assert_allclose(J @ e, lam * e, atol=1e-8 * abs(lam) + 1e-6)
    eps = 1e-7
    fd = (m.rhs(y + eps * e) - m.rhs(y - eps * e)) / (2 * eps)
    np.testing.assert_allclose(fd[:N], lam * e[:N], atol=2e-4 * abs(lam))


@pytest.mark.parametrize("v,ell", CASES)
@pytest.mark.parametrize("n", [1, 2])
def test_cosine_perturbation_grows_or_decays_at_predicted_rate(v, ell, n):
    m, y, chi, mu = steady_model(v, ell)
    lam = predicted_rate(m, chi, mu, n)
    eps = 1e-8
    y0 = y + eps * np.r_[mode(n), 0.0, 0.0]
    T = 2.0 / abs(lam)
    integ = integrate(Rodas4(m, 0.0, y0, T, rtol=1e-10, atol=1e-16))
    amp = (integ.y[:N] - chi) @ mode(n) / (mode(n) @ mode(n))
    rate = np.log(amp / eps) / T
    assert rate == pytest.approx(lam, rel=2e-2)
    assert np.sign(rate) == np.sign(lam)


def test_grow_and_decay_cases_are_both_present():
    rates = [predicted_rate(*steady_model(v, ell)[::2][:1], *steady_model(v, ell)[2:], n)
             for v, ell in CASES for n in (1, 2)]
    assert min(rates) < 0 < max(rates)


@pytest.mark.parametrize("n", [1, 3])
def test_constant_diffusion_decays_cosine_mode_at_D_k2(n):
    """μ = v = 0: no plastic rate, no local source; only constant D acts."""
    D0, nn = 1e-6, 128
    scene = stzfield.make_scene({"grid": {"n": nn}, "loading": {"v": 0.0}, "initial": {"mu": 0.0},
                                 "effects": {"diffusion": {"enabled": True, "length": 0.0, "D0": D0}}})
    m = build_model(scene)
    z = (np.arange(nn) + 0.5) * H / nn
    c = np.cos(n * np.pi * z / H)
    y0 = np.r_[0.2 + 1e-3 * c, 0.0, 0.0]
    k2 = (n * np.pi / H) ** 2
    T = 1.0 / (D0 * k2)
    integ = integrate(Rodas4(m, 0.0, y0, T, rtol=1e-9, atol=1e-14))
    amp = (integ.y[:nn] - 0.2) @ c / (c @ c)
    assert -np.log(amp / 1e-3) / T == pytest.approx(D0 * k2, rel=1e-2)
    assert integ.y[:nn].sum() == pytest.approx(y0[:nn].sum(), rel=1e-13)


def test_diffusion_conserves_total_chi_in_a_run_without_shear():
    scene = stzfield.make_scene({"grid": {"n": 64}, "loading": {"v": 0.0, "duration": 1e-3},
                                 "initial": {"mu": 0.0, "profile": "step", "amplitude": 0.05},
                                 "effects": {"diffusion": {"enabled": True, "D0": 1e-4}}})
    m = build_model(scene)
    y0 = np.r_[initial_chi(scene), 0.0, 0.0]
    integ = integrate(Rodas4(m, 0.0, y0, 1e-3, rtol=1e-8, atol=1e-12))
    assert np.ptp(integ.y[:64]) < 0.5 * np.ptp(y0[:64])
    assert integ.y[:64].sum() == pytest.approx(y0[:64].sum(), rel=1e-13)


def test_uniform_layer_with_diffusion_is_the_homogeneous_model(tmp_path):
    common = {"loading": {"duration": 0.008}, "solver": {"rtol": 1e-7}}
    one = stzfield.read_output(stzfield.run(stzfield.make_scene({**common, "grid": {"n": 1}}),
                                            tmp_path / "1.h5", progress=False))
    many = stzfield.read_output(stzfield.run(stzfield.make_scene(
        {**common, "grid": {"n": 48}, "effects": {"diffusion": {"enabled": True, "D0": 1e-6}}}),
        tmp_path / "48.h5", progress=False))
    # equal up to round-off in the layer mean, amplified in the slip event (rtol = 1e-7)
    np.testing.assert_allclose(many["mu"], one["mu"], rtol=0, atol=1e-7)
    assert np.all(np.ptp(many["chi"], axis=1) == 0)


def test_seeded_band_forms_and_is_reproducible(tmp_path):
    scene = stzfield.make_scene({
        "loading": {"duration": 0.006}, "grid": {"n": 64},
        "initial": {"profile": "gaussian", "amplitude": 0.002, "width": 1e-4},
        "effects": {"diffusion": {"enabled": True, "length": 3e-5}}})
    a = stzfield.read_output(stzfield.run(scene, tmp_path / "a.h5", progress=False))
    b = stzfield.read_output(stzfield.run(scene, tmp_path / "b.h5", progress=False))
    np.testing.assert_array_equal(a["chi"], b["chi"])
    j = np.argmax(a["slip_rate"])
    assert a["localization_index"][j] < 0.3
    assert a["band_center"][j] == pytest.approx(5e-4, abs=2 * H / 64)
    # outside the band the layer stays jammed at its initial χ with zero plastic rate
    far = np.abs(a["z"] - 5e-4) > 4e-4
    assert np.all(a["gamma_pl"][j, far] == 0.0)


def test_noise_profile_is_seeded_and_grid_independent():
    def chi(n, seed):
        return initial_chi(stzfield.make_scene({"grid": {"n": n}, "initial": {
            "profile": "noise", "amplitude": 0.01, "correlation_length": 1e-4, "seed": seed}}))

    a, b, c = chi(64, 1), chi(64, 1), chi(64, 2)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    fine = chi(256, 1)
    # same continuous field sampled on both grids (cell centres of 64 are averages of 4)
    np.testing.assert_allclose(fine.reshape(64, 4).mean(axis=1), a, atol=2e-4)
    assert np.std(chi(4096, 1) - 0.18) == pytest.approx(0.01, rel=2e-2)


def test_profiles_shapes_and_errors(tmp_path):
    def chi(**init):
        return initial_chi(stzfield.make_scene({"grid": {"n": 10}, "initial": init}))

    g = chi(profile="gaussian", amplitude=0.01, center=5e-4, width=1e-4)
    assert g.argmax() in (4, 5) and g.min() == pytest.approx(0.18, abs=1e-4)
    s = chi(profile="step", amplitude=0.02, center=5e-4)
    np.testing.assert_allclose(s, [0.18] * 5 + [0.2] * 5, rtol=1e-15)
    table = tmp_path / "t.txt"
    table.write_text("0 0.1\n1e-3 0.3\n")
    np.testing.assert_allclose(chi(profile="table", table=str(table)),
                               0.1 + 0.2 * (np.arange(10) + 0.5) / 10)
    table.write_text("1e-3 0.1\n0 0.3\n")
    with pytest.raises(SceneError, match="initial.table.*increasing"):
        chi(profile="table", table=str(table))
    with pytest.raises(SceneError, match="initial.table"):
        chi(profile="table", table=str(tmp_path / "missing.txt"))
    with pytest.raises(SceneError, match="χ.*<= 0"):
        chi(profile="gaussian", amplitude=-0.5)


def test_localization_diagnostics_on_known_profiles():
    h, n = 1.0, 100
    assert localization(np.ones(n), h)[2:] == pytest.approx((0.9, 1.0))
    assert np.all(np.isnan(localization(np.zeros(n), h)))
    band = np.zeros(n)
    band[40:60] = 1.0  # a top-hat band of width 0.2 centred at 0.5
    c, w, li, p2m = localization(band, h)
    assert c == pytest.approx(0.5, abs=1e-12)
    assert w == pytest.approx(0.2, abs=1.01 / n)
    assert li == pytest.approx(0.9 * 0.2)
    assert p2m == pytest.approx(5.0)
    z = (np.arange(n) + 0.5) / n
    gauss = np.exp(-((z - 0.3) ** 2) / (2 * 0.05**2))
    c, w, li, _ = localization(-gauss, h)  # sign does not matter
    assert c == pytest.approx(0.3, abs=1e-3)
    assert w == pytest.approx(2 * np.sqrt(2 * np.log(2)) * 0.05, rel=1e-2)
    assert li == pytest.approx(2 * 1.6449 * 0.05, rel=2e-2)  # 90 % of a Gaussian: ±1.645σ


@pytest.mark.parametrize("graded", [False, True])
def test_localization_series_is_localization_row_by_row(graded):
    """The writer's vectorised diagnostics equal ``localization`` of each row to round-off,
    on profiles that reach either wall, ties, a one-cell band, jammed rows and a band
    wider than half the layer; on uniform and on graded cells; and bit for bit the same
    whatever rows are computed together."""
    from stzfield.diagnostics import NAMES, localization_series

    rng = np.random.default_rng(3)
    h, n = 0.01, 48
    dz = h * np.linspace(1, 3, n) / np.linspace(1, 3, n).sum() if graded else None
    z = (np.arange(n) + 0.5) / n
    rows = [np.zeros(n), np.ones(n), np.exp(-((z - 0.5) / 0.1) ** 2), np.exp(-z / 0.05),
            np.exp(-(1 - z) / 0.05), np.where(np.arange(n) == 17, 2.0, 0.0),
            np.where(np.abs(z - 0.5) < 0.3, 1.0, 0.0), -np.abs(rng.normal(size=n)),
            np.round(rng.random(n), 1), np.r_[np.zeros(n - 1), 1e-300]]
    G = np.array(rows + [rng.random(n) * (rng.random(n) < 0.3) for _ in range(40)])
    got = localization_series(G, h, dz)
    want = np.array([localization(g, h, dz) for g in G])
    for k, name in enumerate(NAMES):
        assert np.array_equal(np.isnan(got[name]), np.isnan(want[:, k])), name
        ok = ~np.isnan(want[:, k])
        assert got[name][ok] == pytest.approx(want[ok, k], rel=1e-13, abs=0), name
    # bit for bit the same in any batch of rows (the writer's flushes split a run anywhere,
    # and a resumed run must store what the uninterrupted one does)
    parts = [localization_series(G[a:b], h, dz) for a, b in ((0, 1), (1, 13), (13, len(G)))]
    for name in NAMES:
        assert np.array_equal(np.concatenate([q[name] for q in parts]), got[name],
                              equal_nan=True), name


def test_grid_convergence_on_coarse_levels(tmp_path):
    """Seeded band (scenarios/shear_band_seeded.toml) at N = 32, 64, 128: successive
    differences of the first-peak time and stress and of the band width during the event
    shrink at least fourfold per refinement (observed order >= 2)."""
    import pde
    from pde.trackers.interrupts import FixedInterrupts

    from stzfield.diagnostics import localization

    q = []
    for n in (32, 64, 128):
        scene = stzfield.load_scene(SCENARIOS / "shear_band_seeded.toml", [
            ("grid.n", n), ("loading.duration", 0.0045), ("solver.rtol", 1e-8),
            ("solver.atol", 1e-11)])
        m = build_model(scene)
        width = []
        tracker = pde.trackers.CallbackTracker(
            lambda s, t: width.append(localization(
                m.plastic_rate(np.r_[s[0].data, s[1].data[0], 0.0]), m.h)[1]),
            interrupts=FixedInterrupts([4.43e-3]))
        d = stzfield.read_output(stzfield.run(scene, tmp_path / f"{n}.h5", progress=False,
                                              trackers=[tracker]))
        i = int(np.argmax(d["mu"]))
        q.append((d["t"][i], d["mu"][i], width[0]))
    q = np.array(q)
    d1, d2 = np.abs(q[1] - q[0]), np.abs(q[2] - q[1])
    assert np.all(d1 > 4 * d2), (d1, d2)


def test_seeded_band_is_the_same_whichever_solver(tmp_path):
    """docs/model.md (hard cases): a seeded scene gives the same band however it is solved."""
    out = {}
    for method in ("rodas4", "radau", "bdf"):
        scene = stzfield.make_scene({
            "loading": {"duration": 0.006}, "grid": {"n": 64},
            "initial": {"profile": "gaussian", "amplitude": 0.002, "width": 1e-4},
            "effects": {"diffusion": {"enabled": True, "length": 3e-5}},
            "solver": {"method": method, "rtol": 1e-8, "atol": 1e-11}})
        out[method] = stzfield.read_output(stzfield.run(scene, tmp_path / f"{method}.h5",
                                                        progress=False))
    ref = out["rodas4"]
    for method in ("radau", "bdf"):
        d = out[method]
        for k in (-1, int(np.argmax(d["slip_rate"]))):
            assert d["band_center"][k] == pytest.approx(5e-4, abs=1e-9)
        assert d["band_width"][-1] == pytest.approx(ref["band_width"][-1], rel=1e-3)
        j, jr = np.argmax(d["slip_rate"]), np.argmax(ref["slip_rate"])
        assert d["t"][j] == pytest.approx(ref["t"][jr], rel=1e-5)
        assert d["localization_index"][j] == pytest.approx(ref["localization_index"][jr], rel=0.03)
        np.testing.assert_allclose(d["chi"][-1], ref["chi"][-1], rtol=1e-5)
