"""Constitutive laws: every hard case of docs/model.md, against independent references."""

import math

import mpmath as mp
import numpy as np
import pytest
import reference

from stzfield import laws as L
from stzfield.terms import FRICTION_NOISE, VIBRATION, local_rate, numpy_local_rate


def flags(friction, vibration):
    return (FRICTION_NOISE if friction else 0) | (VIBRATION if vibration else 0)


def chi_rate(mu, chi, rho, inv_chi_tilde, P, friction, vibration):
    """The local χ rate with the friction-noise and vibration terms switched as given."""
    return local_rate(mu, chi, rho, inv_chi_tilde, P, flags(friction, vibration))

P = L.pack_params({k: v for k, v in reference.TABLE1.items() if k != "G"}, 40e6)
TAU = float(P[L.I_TAU])


def gpl_mp(mu, chi, rho, dps=60):
    """γ̇pl in 60-digit arithmetic from (1), (2), (A11)/(A12)."""
    with mp.workdps(dps):
        mu, chi, rho = mp.mpf(mu), mp.mpf(chi), mp.mpf(rho)
        mu0 = mp.mpf("0.3") + mp.mpf("3.7e-3") * mp.e ** (1 / chi)
        T = mp.tanh(3 * mu / chi)
        a = mu / mu0
        if rho == 0:
            m = T if a * T < 1 else 1 / a
        else:
            b = 1 + a * T + rho / 2
            m = (b - mp.sqrt(b * b - 4 * a * T)) / (2 * a)
        return float(6 / mp.mpf(TAU) * mp.e ** (-1 / chi) * (T - m))


def test_tau_value():
    assert TAU == pytest.approx(3.5e-4 * math.sqrt(1600 / 40e6))
    assert 2e-6 < TAU < 2.3e-6  # τ = a √(ρ_g/p) ≈ 2.1e-6 s at 40 MPa


@pytest.mark.parametrize("rho", [0.0, 1e-12, 1e-8, 1e-3, 1e-1])
def test_plastic_rate_against_high_precision(rho):
    """No cancellation in m: agreement to ~1e-12 where naive A11 loses digits."""
    rng = np.random.default_rng(1)
    for mu, chi in zip(rng.uniform(-2, 2, 60), rng.uniform(0.05, 1.2, 60)):
        ref = gpl_mp(mu, chi, rho)
        got = L.plastic_rate(mu, chi, rho, P)[0]
        assert got == pytest.approx(ref, rel=1e-11, abs=1e-300)


def test_naive_root_would_fail_here():
    """The regime where (A11) as printed cancels: the kernel still has full accuracy."""
    mu, chi, rho = 0.2, 0.15, 1e-13
    mu0 = 0.3 + 3.7e-3 * math.exp(1 / chi)
    T = math.tanh(3 * mu / chi)
    b = 1 + mu / mu0 * T + rho / 2
    naive_m = mu0 / (2 * mu) * (b - math.sqrt(b * b - 4 * mu / mu0 * T))
    ref = gpl_mp(mu, chi, rho)
    naive = 6 / TAU * math.exp(-1 / chi) * (T - naive_m)
    assert abs(naive / ref - 1) > 1e-4
    assert L.plastic_rate(mu, chi, rho, P)[0] == pytest.approx(ref, rel=1e-12)


def test_odd_in_mu_and_zero_at_zero():
    for chi in (0.1, 0.3, 0.9):
        for rho in (0.0, 1e-3):
            for mu in (0.05, 0.7, 3.0):
                g = L.plastic_rate(mu, chi, rho, P)[0]
                assert L.plastic_rate(-mu, chi, rho, P)[0] == -g
            assert L.plastic_rate(0.0, chi, rho, P)[0] == 0.0
            # shear work is never negative, also when unloading
            for mu in (-1.0, -0.1, 0.1, 1.0):
                assert mu * L.plastic_rate(mu, chi, rho, P)[0] >= 0


def test_jammed_below_yield_at_rho_zero():
    """ρ = 0: γ̇pl = 0 exactly when (μ/μ0) T < 1 (A12)."""
    chi = 0.18
    mu0 = 0.3 + 3.7e-3 * math.exp(1 / chi)
    assert L.plastic_rate(0.9 * mu0, chi, 0.0, P)[0] == 0.0
    assert L.plastic_rate(1.5 * mu0, chi, 0.0, P)[0] > 0.0


def test_jammed_shortcut_returns_what_the_full_evaluation_gives():
    """local_rate returns zeros at once for a jammed cell when every enabled term is in
    FLOW_ONLY; with an effect bit outside it (no term: the full path, every term evaluated)
    the result is exactly the same, on jammed cells and just past yield."""
    from stzfield.terms import FLOW_ONLY

    outside = 1 << 20
    assert not outside & FLOW_ONLY
    rng = np.random.default_rng(5)
    jammed = 0
    for chi in rng.uniform(0.05, 2.0, 300):
        mu0 = 0.3 + 3.7e-3 * math.exp(1 / chi)
        for mu in (rng.uniform(-1.5, 1.5) * mu0, 0.0, 0.999999 * mu0, 1.000001 * mu0,
                   -mu0, np.nextafter(mu0, 0.0), mu0, np.nextafter(mu0, 2 * mu0)):
            for effects in (0, FRICTION_NOISE, FRICTION_NOISE | VIBRATION):
                short = local_rate(mu, chi, 0.0, 4.0, P, effects)
                full = local_rate(mu, chi, 0.0, 4.0, P, effects | outside)
                assert short == full, (mu, chi, effects)
                jammed += short[3] == 0.0
    assert jammed > 300  # the shortcut was exercised


def _same_bits(a, b):
    """Equal to the bit (the sign of zero too; any nan against any nan)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all((a.view(np.int64) == b.view(np.int64)) | (np.isnan(a) & np.isnan(b))))


@pytest.mark.parametrize("n", [5, 200])  # below STAGED_MIN (per cell) and staged
@pytest.mark.parametrize("params", ["table1", "tiny_gap", "q0_hit"])
def test_local_rates_is_local_rate_bit_for_bit(n, params):
    """terms.local_rates (the layer's staged kernel) gives every cell exactly the bits
    local_rate gives it (signed zeros included): jammed and flowing cells, cells at the yield
    point and a few ulps off it, ρ = 0, ρ > 0 and bad ρ, μ of either sign, nan or infinite,
    the hard values of χ (0, negative, 1e-300, 50, inf, nan), every set of effects (with a
    bit outside FLOW_ONLY: no jammed shortcut); with Table 1's parameters, with χ̂A − χ̂0
    tiny (the Newton fallback of 1/χ̂), and with q0 set to one flowing cell's q (q = q0
    exactly, and q an ulp below it, where ln(q0/q) rounds to 0)."""
    from stzfield.terms import DIFFUSION, FLOW_ONLY, STAGED_MIN, local_rates

    assert (n < STAGED_MIN) == (n == 5)
    rng = np.random.default_rng(11)
    outside = 1 << 20
    assert not outside & FLOW_ONLY
    Pv = P.copy()
    if params == "tiny_gap":
        Pv = L.pack_params({**{k: v for k, v in reference.TABLE1.items() if k != "G"},
                            "chi_hatA": 0.3 + 1e-12}, 40e6)
    counts = np.zeros(2, int)  # jammed, flowing cells met
    hits = 0  # cells with q = q0, or q an ulp below q0
    for trial in range(40):
        mu = rng.uniform(-1, 1) * 10 ** rng.uniform(-3, 0.7)
        if trial % 10 == 9:
            mu = rng.choice([np.nan, np.inf, -np.inf, 0.0, -0.0])
        chi = np.abs(rng.normal(0.2, 0.2, n)) * 10 ** rng.uniform(-2, 1, n)
        hard = rng.random(n) < 0.1
        chi[hard] = rng.choice([0.0, -0.1, np.nan, np.inf, 1e-300, 50.0, 3.0], hard.sum())
        if abs(mu) > 0.31:  # cells at the yield point μ0(χ) = |μ|, and a few ulps off it
            edge = rng.random(n) < 0.3
            chi_y = 1.0 / math.log((abs(mu) - 0.3) / 3.7e-3)
            chi[edge] = chi_y * (1.0 + rng.choice([-1e-9, -1e-13, 0.0, 1e-13, 1e-9], edge.sum()))
        rho = np.where(rng.random(n) < 0.5, 0.0, 10 ** rng.uniform(-12, -1, n)) * (trial % 3 > 0)
        if trial % 7 == 6:
            rho[: n // 2] = rng.choice([-1e-3, np.inf, np.nan], n // 2)
        icht = rng.uniform(0.0, 10.0, n)
        if params == "q0_hit":  # q0 := τ|γ̇pl| of a flowing cell, and q an ulp below it
            g = [local_rate(mu, c, r, 0.0, P, 0)[3] for c, r in zip(chi, rho)]
            flowing = [x for x in g if x != 0.0 and math.isfinite(x)]
            if not flowing:
                continue
            Pv = P.copy()
            Pv[L.I_Q0] = TAU * abs(flowing[0])
            if trial % 2:
                Pv[L.I_Q0] = np.nextafter(Pv[L.I_Q0], np.inf)
        for effects in (0, FRICTION_NOISE, VIBRATION, FRICTION_NOISE | VIBRATION, DIFFUSION,
                        FRICTION_NOISE | DIFFUSION, 7, FRICTION_NOISE | outside):
            out = np.full((6, n), -7.0)
            local_rates(mu, chi, rho, icht, Pv, effects, out)
            ref = np.array([local_rate(mu, chi[i], rho[i], icht[i], Pv, effects)
                            for i in range(n)]).T
            assert _same_bits(out, ref), (trial, effects)
            counts += np.bincount((ref[3] != 0.0).astype(int), minlength=2)
            hits += np.sum(np.abs(TAU * ref[3]) == np.nextafter(Pv[L.I_Q0], 0.0)) \
                if trial % 2 else np.sum(np.abs(TAU * ref[3]) == Pv[L.I_Q0])
    assert counts.min() > 10 * n  # both kinds of cell were exercised
    assert (hits > 0) == (params == "q0_hit")


def test_inv_chi_hat_where_q_rounds_to_q0():
    """q an ulp below q0 (ln q0 - ln q rounds to 0, q0 = 20 as a scene may set it): 1/χ̂ = 0,
    the limit q → q0 (it raised ZeroDivisionError in the first guess)."""
    mat = {k: v for k, v in reference.TABLE1.items() if k != "G"}
    Pq = L.pack_params({**mat, "q0": 20.0}, 40e6)
    q = np.nextafter(20.0, 0.0)
    assert math.log(20.0) - math.log(q) == 0.0
    assert L.inv_chi_hat(q, Pq) == (0.0, 0.0)
    below = L.inv_chi_hat(20.0 * (1 - 1e-9), Pq)[0]
    assert 0.0 < below < 1e-9  # continuous: 1/χ̂ → 0 as q → q0


def test_kink_at_rho_zero_and_continuity_in_rho():
    """m has a kink at (μ/μ0)T = 1 for ρ = 0; γ̇pl is continuous there and as ρ → 0⁺."""
    chi = 0.2
    mu0 = 0.3 + 3.7e-3 * math.exp(1 / chi)
    # find μ* with (μ/μ0) T(μ) = 1 by bisection
    lo, hi = mu0, 3 * mu0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid / mu0 * math.tanh(3 * mid / chi) < 1 else (lo, mid)
    mu_star = 0.5 * (lo + hi)
    for dm in (1e-3, 1e-6, 1e-9):
        left = L.plastic_rate(mu_star - dm, chi, 0.0, P)
        right = L.plastic_rate(mu_star + dm, chi, 0.0, P)
        assert left[0] == 0.0 and left[1] == 0.0
        assert 0 < right[0] < 1e4 * dm / TAU  # continuous, finite slope
        assert np.isfinite(right[1]) and right[1] > 0
    assert np.all(np.isfinite(L.plastic_rate(mu_star, chi, 0.0, P)))
    # T - m = γ̇pl / (4ε0R0 e^{-1/χ}/τ) deviates from its ρ = 0 value by O(√ρ) at the
    # kink (there disc = 4r) and by O(ρ) away from it
    scale = 6 / TAU * math.exp(-1 / chi)
    for mu, order in ((0.5 * mu_star, 1.0), (mu_star, 0.5), (2 * mu_star, 1.0)):
        d0 = L.plastic_rate(mu, chi, 0.0, P)[0] / scale
        for rho in (1e-6, 1e-9, 1e-12, 1e-15):
            d = L.plastic_rate(mu, chi, rho, P)[0] / scale
            assert abs(d - d0) <= 2 * rho**order


def test_inv_chi_hat_inverts_c1_and_limits():
    ch0, q0 = 0.3, 2.0
    for q in (1e-300, 1e-30, 1e-8, 1e-3, 0.1, 1.0, 1.9, 2.0 - 1e-6):
        inv, dinv = L.inv_chi_hat(q, P)
        cond = 2e-16 * q0 / (q0 - q)  # ln(q0/q) is ill-conditioned as q → q0
        assert 1 / inv == pytest.approx(reference.chi_hat(q), rel=1e-11 + 10 * cond)
        assert dinv <= 0 and np.isfinite(dinv)
    assert L.inv_chi_hat(0.0, P) == (1 / ch0, 0.0)
    assert L.inv_chi_hat(q0, P) == (0.0, 0.0)
    assert L.inv_chi_hat(50.0, P) == (0.0, 0.0)
    # continuous at both ends
    assert L.inv_chi_hat(1e-300, P)[0] == pytest.approx(1 / ch0, rel=1e-3)
    assert L.inv_chi_hat(q0 * (1 - 1e-12), P)[0] < 1e-11
    # derivative with respect to ln q matches finite differences, and stays finite
    for q in (1e-6, 0.01, 0.5, 1.5):
        dq = q * 1e-6
        fd = (L.inv_chi_hat(q + dq, P)[0] - L.inv_chi_hat(q - dq, P)[0]) / (2 * dq)
        assert L.inv_chi_hat(q, P)[1] == pytest.approx(q * fd, rel=1e-5)
    for q in (1e-300, 5e-324):
        assert np.isfinite(L.inv_chi_hat(q, P)[1])


def test_inv_chi_hat_one_correction_is_newton_to_round_off():
    """The fourth-order correction from the tabulated guess is taken everywhere inside the
    table (q from 1e-300 to q0 (1 - 2e-8)) and agrees with Newton's iteration run to convergence: 1/χ̂
    to a few ulps, d ln(q0/q)/du to round-off of its own evaluation."""
    q0 = 2.0
    for q in np.geomspace(1e-300, q0 * (1 - 2e-8), 20000):
        target = math.log(q0) - math.log(q)
        u = L.first_guess(target, P)
        inv, df = L._corrected(target, u, P)
        assert math.isfinite(df), q
        w = L._solve_w(target, L._solve_w(target, math.log(u), P), P)
        u = math.exp(w)
        assert inv == pytest.approx(1 / (P[L.I_CH0] + u), rel=2e-15, abs=0)
        assert df == pytest.approx(L._log_q_ratio(u, P)[1], rel=2e-14, abs=0)
    # a guess that is not close is refused, and inv_chi_hat falls back on Newton
    target = math.log(q0) - math.log(0.1)
    assert math.isnan(L._corrected(target, L.first_guess(target, P) * (1 + 1e-3), P)[1])


@pytest.mark.parametrize("chi_hat0,chi_hatA,chi_hat1,A", [(0.3, 0.302, 0.047, 3.4),
                                                         (0.2, 0.2091, 0.31, 4.9),
                                                         (0.45, 0.64, 0.033, 3.8)])
def test_inv_chi_hat_table_adapts_to_other_parameters(chi_hat0, chi_hatA, chi_hat1, A):
    """The table splits each octave of ln(q0/q) as finely as the χ̂ parameters need (here
    α_eff's damping 3 to 15 times sharper than in Table 1, or 6 times weaker): the
    correction is taken everywhere and is Newton's root to a few ulps, within the table's
    capacity."""
    values = {k: v for k, v in reference.TABLE1.items() if k != "G"}
    values.update(chi_hat0=chi_hat0, chi_hatA=chi_hatA, chi_hat1=chi_hat1, A=A)
    Pv = L.pack_params(values, 40e6)
    segments = Pv[L.I_TAB:L.I_TAB + 2 * L.TAB_OCT:2]
    assert segments.min() >= 16 and segments.sum() <= L.TAB_SEGS
    for q in np.geomspace(1e-300, 2.0 * (1 - 2e-8), 3000):
        target = math.log(2.0) - math.log(q)
        inv, df = L._corrected(target, L.first_guess(target, Pv), Pv)
        assert math.isfinite(df), q
        u = L._root(target, math.log(L._asymptotic_guess(target, Pv)), Pv)[0]
        assert inv == pytest.approx(1 / (chi_hat0 + u), rel=2e-15, abs=0)


@pytest.mark.parametrize("gap", [1e-11, 1e-15])
def test_inv_chi_hat_where_chi_hat_a_nearly_equals_chi_hat_0(gap):
    """χ̂A - χ̂0 → 0 (a fit's profile reaches the bound χ̂0 < χ̂A): α_eff = χ̂1/u e^{-3u/δ}
    vanishes for u ≫ δ and χ̂ tends to A/ln(q0/q) (C1 without α_eff) where that exceeds
    χ̂0; the Newton iteration met a zero or infinite derivative there and divided by zero."""
    values = {k: v for k, v in reference.TABLE1.items() if k != "G"}
    values["chi_hat0"] = values["chi_hatA"] - gap
    Pg = L.pack_params(values, 40e6)
    for q in (*np.geomspace(1e-300, 1.99, 4000), 0.0048542531165335695):
        inv, dinv = L.inv_chi_hat(q, Pg)
        assert np.isfinite(inv) and np.isfinite(dinv)
        limit = values["A"] / math.log(values["q0"] / q)
        if limit > values["chi_hat0"] + 1e-3:
            assert 1 / inv == pytest.approx(limit, rel=1e-12)
        elif limit < values["chi_hat0"] - 1e-3:  # α_eff holds χ̂ within a few δ of χ̂0
            assert 1 / inv == pytest.approx(values["chi_hat0"], rel=1e-6)


@pytest.mark.parametrize("chi", [1e-3, 1e-2, 1.2e-3, 5e-4, 1e-300, 0.0, -0.01, 5.0, 50.0])
def test_small_large_and_nonpositive_chi_stay_finite(chi):
    """e^{1/χ} never overflows; χ ≤ 0 is the continuous limit χ → 0⁺."""
    for mu in (-1.0, 0.0, 0.5, 2.0):
        for rho in (0.0, 1e-3):
            r = chi_rate(mu, chi, rho, 4.0, P, True, True)
            assert np.all(np.isfinite(r)), (mu, chi, rho, r)
    if chi <= 1e-2:
        assert L.plastic_rate(1.0, chi, 0.0, P)[0] == pytest.approx(0.0, abs=1e-30)
        # vibration alone pushes χ up from 0 (χ stays positive)
        assert chi_rate(0.5, max(chi, 0.0), 1e-3, 4.0, P, True, True)[0] > 0


def test_q_beyond_q0_is_finite():
    """Large χ and μ drive q = τ|γ̇pl| past q0, where χ̂ does not exist."""
    mu, chi = 5.0, 2.0
    g = L.plastic_rate(mu, chi, 0.0, P)[0]
    assert TAU * g > 2.0
    S, dS_mu, dS_chi, *_ = chi_rate(mu, chi, 0.0, 4.0, P, True, False)
    assert S == pytest.approx(mu * g / 0.3)  # χ/χ̂ = 0: pure shear heating
    assert np.isfinite(dS_mu) and np.isfinite(dS_chi)


@pytest.mark.parametrize("friction,vibration,rho", [(True, False, 0.0), (True, True, 1e-3),
                                                     (False, True, 1e-3), (True, True, 1e-6)])
def test_chi_rate_matches_numpy_reference_and_fd_derivatives(friction, vibration, rho):
    rng = np.random.default_rng(3)
    mu, chi = rng.uniform(-1.5, 1.5, 40), rng.uniform(0.12, 0.9, 40)
    S_np, g_np = numpy_local_rate(mu, chi, rho, 4.0, P, flags(friction, vibration))
    for i in range(mu.size):
        r = chi_rate(mu[i], chi[i], rho, 4.0, P, friction, vibration)
        assert r[0] == pytest.approx(S_np[i], rel=1e-7, abs=1e-9 * abs(mu[i] * r[3]) + 1e-300)
        assert r[3] == pytest.approx(g_np[i], rel=1e-7, abs=1e-300)
        for k, (dm, dc) in enumerate([(1e-7, 0), (0, 1e-7)]):
            plus = chi_rate(mu[i] + dm, chi[i] + dc, rho, 4.0, P, friction, vibration)
            minus = chi_rate(mu[i] - dm, chi[i] - dc, rho, 4.0, P, friction, vibration)
            fd_S = (plus[0] - minus[0]) / 2e-7
            fd_g = (plus[3] - minus[3]) / 2e-7
            scale_S = abs(r[0]) * 1e-4 + abs(r[1 + k]) * 1e-4 + 1e-6
            assert r[1 + k] == pytest.approx(fd_S, abs=scale_S * 10)
            assert r[4 + k] == pytest.approx(fd_g, rel=1e-4, abs=1e-6 * abs(r[3]) + 1e-300)


def test_rho_to_zero_vibration_terms_vanish_continuously():
    """e^{-q²/ρ} is 0/0-like as ρ → 0⁺, but ρ multiplies it: the term → 0."""
    for mu, chi in ((0.01, 0.18), (0.6, 0.2), (1.5, 0.3)):
        base = chi_rate(mu, chi, 0.0, 4.0, P, True, True)[0]
        for rho in (1e-8, 1e-12, 1e-200, 5e-324):
            r = chi_rate(mu, chi, rho, 4.0, P, True, True)
            assert np.all(np.isfinite(r))
            # shear term moves by O(√ρ) through m (A11), vibration term by A0ρ/(τε1)
            shear_scale = abs(mu) * 6 / TAU * math.exp(-1 / chi) / 0.3
            tol = 10 * shear_scale * math.sqrt(rho) + 10 * 0.01 * rho / (TAU * 0.3)
            # ρ = 0 takes m = μ0/μ of (A12) in closed form, ρ > 0 the root of (A11)
            assert abs(r[0] - base) <= tol + 4e-16 * abs(base)


@pytest.mark.parametrize("rho", [5e-324, 1e-310, 1e-300, 1e-200])
def test_subnormal_rho_and_vanishing_rates_are_finite(rho):
    """Deep in an attenuated layer ρ is subnormal and γ̇pl, q tiny: everything finite."""
    for mu in (0.001, 0.01, 0.3):
        r = chi_rate(mu, 0.18, rho, 4.0, P, True, True)
        assert np.all(np.isfinite(r)), (mu, rho, r)
