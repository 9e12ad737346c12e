"""Event metrics on signals with known answers; sweeps on a 2-worker Dask cluster."""

import socket
import warnings
from pathlib import Path

import numpy as np
import pytest

import stzfield
from stzfield.diagnostics import event_summary, slip_events
from stzfield.output import read_output
from stzfield.sweep import dask_client, expand_cases, parse_vary, plan_cases, read_summary, sweep


def sawtooth(t_first, n=4, period=1.0, drop_time=0.1, v=2.0):
    """μ rises at rate 1 to a peak, falls by 0.5 in drop_time, and again; known events.

    The slip rate is v·(1 - μ̇/r) with r = 1 (so μ̇ = v - slip rate in units where G/p = r):
    stick phase: slip rate 0.5 v; slip phase: slip rate v + 0.5 v·(0.5/drop_time)."""
    knots_t, knots_mu = [0.0, t_first], [0.0, t_first]
    for k in range(n):
        tp = knots_t[-1]
        knots_t += [tp + drop_time, tp + period]
        knots_mu += [knots_mu[-1] - 0.5, knots_mu[-1] - 0.5 + (period - drop_time)]
    t = np.unique(np.r_[np.linspace(0, knots_t[-1], 4001), knots_t])
    mu = np.interp(t, knots_t, knots_mu)
    # slip rate piecewise constant per segment, slip its exact integral
    rate_stick, rate_slip = 0.5 * v, v + 0.5 * v * 0.5 / drop_time
    seg_rate = [rate_stick] + [rate_slip, rate_stick] * n
    seg = np.clip(np.searchsorted(knots_t, t, side="right") - 1, 0, len(seg_rate) - 1)
    rate = np.array(seg_rate)[seg]
    cum = np.r_[0.0, np.cumsum(np.diff(knots_t) * np.array(seg_rate))]
    slip = cum[seg] + (t - np.array(knots_t)[seg]) * rate
    return {"t": t, "mu": mu, "slip_rate": rate, "slip": slip}, knots_t, (rate_stick, rate_slip)


def test_event_metrics_exact_on_synthetic_signal():
    d, knots, (r_stick, r_slip) = sawtooth(1.5)
    ev = slip_events(d)
    assert ev["n_events"] == 4
    np.testing.assert_allclose(ev["peak_times"], knots[1::2][:4], atol=1e-12)
    np.testing.assert_allclose(ev["min_times"], knots[2::2][:4], atol=1e-12)
    np.testing.assert_allclose(ev["slip_duration"], 0.1, atol=1e-12)
    np.testing.assert_allclose(ev["stress_drop_mu"], 0.5, atol=1e-12)
    np.testing.assert_allclose(ev["peak_slip_rate"], r_slip)
    np.testing.assert_allclose(ev["slip_distance"], r_slip * 0.1, rtol=1e-12)
    np.testing.assert_allclose(ev["creep_distance"], r_stick * 0.9, rtol=1e-12)
    assert ev["first_event_time"] == pytest.approx(1.5) and not ev["steady_sliding"]
    base, *_ = sawtooth(2.25)
    assert slip_events(d, baseline=base)["clock_advance"] == pytest.approx(0.75)
    s = event_summary(slip_events(d, baseline=base))
    assert s["slip_duration"] == pytest.approx(0.1) and s["n_events"] == 4


def test_steady_sliding_and_small_wiggles():
    t = np.linspace(0, 1, 2001)
    mu = 0.5 * (1 - np.exp(-t / 0.05)) + 1e-9 * np.sin(400 * t)
    d = {"t": t, "mu": mu, "slip_rate": np.ones_like(t), "slip": t}
    ev = slip_events(d)
    assert ev["steady_sliding"] and ev["n_events"] == 0 and np.isnan(ev["first_event_time"])


def test_vary_parsing_and_case_expansion():
    assert parse_vary("effects.vibration.rho=0,5e-4,1e-3") == ("effects.vibration.rho", [0, 5e-4, 1e-3])
    grid = expand_cases({"a.x": [1, 2], "b.y": [3, 4, 5]})
    assert len(grid) == 6 and grid[0] == [("a.x", 1), ("b.y", 3)]
    assert expand_cases({"a.x": [1, 2], "b.y": [3, 4]}, zip_values=True) == [
        [("a.x", 1), ("b.y", 3)], [("a.x", 2), ("b.y", 4)]]
    with pytest.raises(stzfield.SceneError, match="zip"):
        expand_cases({"a.x": [1, 2], "b.y": [3]}, zip_values=True)
    # list-valued keys: the values as one TOML array
    key, values = parse_vary("loading.points=[[[0.01, 1.0]], [[0.02, 1.0], [0.03, 0.0]]]")
    assert key == "loading.points" and values == [[[0.01, 1.0]], [[0.02, 1.0], [0.03, 0.0]]]
    assert parse_vary("solver.rtol=[1e-6, 1e-8]") == ("solver.rtol", [1e-6, 1e-8])
    with pytest.raises(stzfield.SceneError, match="one TOML array"):
        parse_vary("loading.points=[[0.01, 1.0]")
    with pytest.raises(stzfield.SceneError, match="empty value"):  # a typo, not two values
        parse_vary("loading.v=0.1,,0.2")
    assert parse_vary("loading.v=0.1,0.2,") == ("loading.v", [0.1, 0.2])
    with pytest.raises(stzfield.SceneError, match="names its case files itself"):
        plan_cases(stzfield.make_scene({}), {"output.path": ["a.h5", "b.h5"]}, Path("x"))


def test_a_sweep_over_a_list_valued_key_plans_its_cases(tmp_path):
    from stzfield.sweep import plan_cases

    scene = stzfield.make_scene({"loading": {"schedule": "steps", "points": [[0.01, 1.0]]}})
    key, values = parse_vary("loading.points=[[[0.005, 1.0]], [[0.01, 2.0]]]")
    rows = plan_cases(scene, {key: values}, tmp_path)
    assert [r["scene"]["loading.points"] for r in rows] == [[[0.005, 1.0]], [[0.01, 2.0]]]
    assert rows[0]["case"] != rows[1]["case"]


def test_sweep_on_two_dask_workers(tmp_path):
    scene = stzfield.make_scene({"loading": {"duration": 0.008}, "grid": {"n": 2},
                                 "effects": {"vibration": {"enabled": True}}}, name="base")
    bad = {"effects.vibration.rho": [0.0, 5e-4], "solver.rtol": [1e-7, 2.0]}
    with pytest.raises(stzfield.SceneError, match=r"sweep case .*solver\.rtol = 2\.0.*solver\.rtol"):
        sweep(scene, bad, tmp_path, n_workers=2, progress=False)  # refused before any compute
    assert not any(tmp_path.iterdir())
    vary = {"effects.vibration.rho": [0.0, 5e-4, 1e-3], "solver.rtol": [1e-7]}
    summary = sweep(scene, vary, tmp_path, n_workers=2, progress=False)
    rows = read_summary(summary)
    assert len(rows) == 3
    good = [r for r in rows if r["solver.rtol"] == 1e-7]
    assert all(r["status"] == "complete" for r in good)
    base = [r for r in good if r["effects.vibration.rho"] == 0][0]
    assert base["clock_advance"] == 0.0 and base["n_events"] >= 1
    assert all(r["clock_advance"] > 0 for r in good if r["effects.vibration.rho"] > 0)
    # a case equals the same scene run alone, bitwise
    case = [r for r in good if r["effects.vibration.rho"] == 5e-4][0]
    alone = stzfield.make_scene(scene.to_dict(), [("effects.vibration.rho", 5e-4),
                                                  ("solver.rtol", 1e-7)])
    a = read_output(stzfield.run(alone, tmp_path / "alone.h5", progress=False))
    b = read_output(case["path"])
    for k in ("t", "mu", "chi", "slip"):
        np.testing.assert_array_equal(a[k], b[k])
    # re-running skips finished cases and gives the same table
    rows2 = read_summary(sweep(scene, vary, tmp_path, n_workers=2, progress=False))
    assert all(r["skipped"] for r in rows2 if r["status"] == "complete")
    assert [r["first_event_time"] for r in rows2] == pytest.approx(
        [r["first_event_time"] for r in rows], nan_ok=True)


def test_a_second_sweep_at_the_same_time_starts_its_cluster_without_a_warning():
    """Dask's scheduler serves HTTP on 8787 by default, dashboard or not, and warns on
    stderr when another cluster (another sweep) holds that port."""
    holder = socket.socket()
    try:
        holder.bind(("", 8787))
        holder.listen()
    except OSError:  # held already, by another cluster: the case under test as well
        pass
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            client, cluster = dask_client(None, 1)
            host, port = cluster.scheduler.http_server.address, cluster.scheduler.http_server.port
            client.close()
            cluster.close()
    finally:
        holder.close()
    assert not [w for w in caught if "in use" in str(w.message)], [str(w.message) for w in caught]
    assert port not in (0, 8787) and host == "127.0.0.1"


@pytest.mark.parametrize("rho", [0.0, 1e-3])
@pytest.mark.parametrize("v", [1e-4, 1e-2, 1.0])
def test_steady_states_solve_the_independent_equations(v, rho):
    """Each χ^ss of steady.steady_states makes the reference's μ̇ and χ̇ vanish."""
    import reference

    from stzfield.steady import steady_states

    p, h = 10e6, 1e-3
    material = {f"material.{k}": val for k, val in reference.TABLE1.items()}
    model = stzfield.build_model(stzfield.make_scene(None, [
        *material.items(), ("loading.p", p), ("loading.h", h),
        ("effects.vibration.enabled", True), ("effects.vibration.chi_tilde", 0.25)]))
    states = steady_states(model, v, rho=rho)
    assert states
    for chi, mu in states:
        dmu, dchi, gpl = reference.rates(mu, chi, v, p, h, rho=rho, chi_tilde=0.25)
        assert gpl == pytest.approx(v / h, rel=1e-9)
        scale = mu * gpl / 0.3  # size of the shear-heating term of eq. (5)
        assert abs(dchi) < 1e-8 * scale


def test_sweep_on_an_existing_scheduler(tmp_path):
    """--scheduler ADDRESS: the sweep runs unchanged on a cluster it did not start."""
    from dask.distributed import LocalCluster

    scene = stzfield.make_scene({"loading": {"duration": 0.005}}, name="s")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        rows = read_summary(sweep(scene, {"initial.chi": [0.18, 0.2]}, tmp_path,
                                  scheduler=cluster.scheduler_address, progress=False))
        assert cluster.scheduler_info["workers"]  # still up: the sweep did not close it
    assert [r["status"] for r in rows] == ["complete", "complete"]


def test_summaries_read_by_pandas_with_units(tmp_path):
    scene = stzfield.make_scene({"loading": {"duration": 0.006}}, name="p")
    df = read_summary(sweep(scene, {"initial.chi": [0.18, 0.2]}, tmp_path, n_workers=1,
                            progress=False), as_pandas=True)
    assert list(df["status"]) == ["complete", "complete"]
    assert df.attrs["units"]["first_event_time"] == "s"
    assert df.attrs["units"]["peak_slip_rate"] == "m/s"
    assert df["first_event_time"].between(0, 0.006).all()
