"""The figures of ``reproduce``, ``simulate`` and ``open-loop`` from synthetic NumPy runs
(no closed loop, no JAX compile): every listed file a PNG, missing data skipped, and the
helpers behind the captions (RMSE before a stop, Wilson intervals)."""

import math
import types

import numpy as np
import pytest

from jax4wis import apf, closed_loop
from jax4wis.apps import plots
from jax4wis.params import WHEELS, RoadParams

T = 400   # 4 s at 0.01 s
WHEEL_FIELDS = {"delta", "torque", "steer_cmd", "torque_cmd", "fx", "fy", "fx_hat", "fy_hat",
                "mu"}
PNG = b"\x89PNG\r\n\x1a\n"


def _road():
    a = lambda v: np.array([v], np.float64)  # noqa: E731
    return RoadParams(mu_base=0.85, patch_mu=a(0.2), patch_x0=a(45.0), patch_x1=a(85.0),
                      patch_y0=a(-1e6), patch_y1=a(1e6))


SCEN = types.SimpleNamespace(scene=apf.Scene(), road=_road(), speed=80 / 3.6)
X_REF = np.linspace(0.0, 120.0, 300)
REF = (X_REF, 2.5 * np.exp(-(((X_REF - 60.0) / 20.0) ** 2)))


def _log(seed=0, stop=None, noise=0.0):
    """A plausible run: a lane change around the obstacle; ``stop``: off the road (frozen)
    from that step, the car first beyond the left edge."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, T + 1) * 0.01
    x = 22.2 * t
    y = 2.6 * np.exp(-(((x - 60.0) / 20.0) ** 2)) + 0.05 * seed
    if stop is not None:
        y[stop // 2:] += 4.5 * (np.arange(T - stop // 2) / (stop - stop // 2)) ** 2
    f = {k: np.zeros((T, 4)) if k in WHEEL_FIELDS else np.zeros(T)
         for k in closed_loop.Log._fields}
    psi = np.gradient(y, x)
    r = np.gradient(psi, 0.01)
    f.update(x=x, y=y, psi=psi, vx=np.full(T, 22.2), vy=0.3 * r, r=r,
             r_meas=r + noise * rng.standard_normal(T), beta=0.3 * r / 22.2,
             beta_hat=0.3 * r / 22.2, r_des=0.9 * r, mz=100 * r, y_ref=y, phi_ref=psi,
             qp_status=np.ones(T, np.int32), qp_iterations=rng.integers(0, 600, T),
             soft_active=np.zeros(T, bool), mu_hat=np.full(T, 0.85),
             meas_skipped=np.zeros(T, np.int32), off_road=np.zeros(T, bool))
    w = np.sin(np.outer(t, [1.0, 1.1, 1.2, 1.3]))
    f.update(delta=0.02 * w, steer_cmd=0.02 * w, torque=200 * w, torque_cmd=200 * w,
             fx=300 * w, fy=3000 * w, mu=np.full((T, 4), 0.85),
             fx_hat=300 * w + 50 * rng.standard_normal((T, 4)),
             fy_hat=3000 * w + (200 + 1000 * noise) * rng.standard_normal((T, 4)))
    if stop is not None:
        f["off_road"][stop:] = True
        for k in ("x", "y", "psi", "vx", "vy", "r", "beta", "delta", "torque", "fx", "fy"):
            f[k][stop:] = f[k][stop - 1]
    return closed_loop.Log(**f)


def _traj():
    tr = {f"{c}/{e}": _log(i) for i, (c, e) in enumerate(
        (c, e) for c in ("fws", "4wis", "4wisd-dyc")
        for e in ("none", "ekf", "ekf-mf", "lstm", "oracle"))}
    tr["4wisd-dyc/ekf"] = _log(3, stop=T // 2)       # leaves the road halfway
    for e in ("ekf", "ekf-mf", "lstm"):
        tr[f"4wisd-dyc/{e}/noise1"] = _log(4, noise=0.05)
        tr[f"4wisd-dyc/{e}/noise2"] = _log(5, noise=0.07)
    return tr


def _metrics(left=False, dep=0.2):
    rm = {w: 100.0 for w in WHEELS}
    return {"left_road": left, "collision": False, "max_departure_m": dep,
            "frozen_off_road_steps": 200 if left else 0, "rmse_fx_N": rm, "rmse_fy_N": rm}


def _res():
    rng = np.random.default_rng(1)
    runs = []
    for i in range(12):
        m = None if i == 5 else {**_metrics(left=i % 4 == 0, dep=float(rng.uniform(0.05, 2))),
                                 "collision": i % 3 == 0}
        runs.append({"scenario": {"mu_low": 0.1 + 0.06 * i, "speed_kmh": 40 + 7 * i},
                     "feasibility": {"feasible": i != 7}, "metrics": m})
    rel = {"relative_error_fx": {w: 0.3 for w in WHEELS},
           "relative_error_fy": {w: 0.8 for w in WHEELS}}
    return {"config": {"planner": "oracle", "seconds": 4.0,
                       "sweep_ranges": {"speed_kmh": [40.0, 120.0]}},
            "paper_scene": {"4wisd-dyc/ekf": _metrics(left=True), "4wisd-dyc/lstm": _metrics()},
            "noise_cases": {e: {c: {"metrics": _metrics(), **rel} for c in ("case1", "case2")}
                            for e in ("ekf", "ekf-mf", "lstm")},
            "sweep": {k: {"runs": runs, "summary": {}}
                      for k in ("4wisd-dyc/ekf", "4wisd-dyc/lstm", "fws/oracle")}}


def _check_pngs(figs, out):
    for f in figs:
        p = out / f["file"]
        assert p.stat().st_size > 1000 and p.read_bytes()[:8] == PNG, f
        assert f["title"] and f["paper"] in ("",) + tuple(f"Fig. {n}" for n in range(8, 18))
    assert len({f["file"] for f in figs}) == len(figs)


def test_reproduce_figures_cover_the_paper(tmp_path):
    figs = plots.reproduce_figures(_traj(), _res(), str(tmp_path), SCEN, REF)
    _check_pngs(figs, tmp_path)
    assert {f"Fig. {n}" for n in range(8, 18)} <= {f["paper"] for f in figs}
    names = [f["file"] for f in figs]
    assert {"fig08_ekf_forces.png", "fig08b_ekf_mf_forces.png", "fig09_lstm_forces.png",
            "fig10_steer_phase.png", "fig11_torques.png", "fig12_paths.png",
            "fig13_yaw_rate_noise.png", "fig14_ekf_forces_noise.png",
            "fig14b_ekf_mf_forces_noise.png", "fig15_lstm_forces_noise.png",
            "fig16_noise_relative_error.png", "fig17_noise_paths.png", "yaw_rate.png",
            "sweep_rates.png", "sweep_rates_speed.png", "sweep_departure.png"} <= set(names)
    assert names.index("fig08_ekf_forces.png") < names.index("fig17_noise_paths.png") < \
        names.index("sweep_rates.png")


def test_reproduce_figures_with_only_the_oracle(tmp_path):
    figs = plots.reproduce_figures({"4wisd-dyc/oracle": _log()}, {"config": {}}, str(tmp_path),
                                   SCEN, REF)
    _check_pngs(figs, tmp_path)
    assert {f["file"] for f in figs} == {"fig10_steer_phase.png", "fig11_torques.png",
                                         "fig12_paths.png", "yaw_rate.png"}
    assert plots.reproduce_figures({}, {}, str(tmp_path), SCEN, REF) == []


def test_rmse_before_stop_excludes_frozen_steps():
    true = np.arange(10.0)[:, None] * np.ones((1, 2))
    hat = true + np.array([1.0, 2.0])
    hat[6:] += 100.0                       # the frozen stretch, far off
    off = np.arange(10) >= 6
    np.testing.assert_allclose(plots.rmse_before_stop(true, hat, off), [1.0, 2.0])
    err = np.array([3.0, -4.0, 0.0])
    np.testing.assert_allclose(plots.rmse_before_stop(np.zeros((4, 1)), np.r_[err, 9.0][:, None],
                                                      np.arange(4) == 3),
                               [math.sqrt(25.0 / 3.0)])
    assert plots.stop_index(off) == 6 and plots.stop_index(np.zeros(3, bool)) is None


def test_wilson_interval_closed_forms():
    z = 1.96
    lo, hi = plots.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z * z / (10 + z * z)) and hi == pytest.approx(
        0.2775, abs=1e-4)
    lo, hi = plots.wilson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1.0 - z * z / (10 + z * z))
    lo, hi = plots.wilson(5, 10)
    assert 0.5 - lo == pytest.approx(hi - 0.5)
    assert all(math.isnan(v) for v in plots.wilson(0, 0))


def test_bin_counts_close_the_last_bin():
    runs = [{"scenario": {"mu_low": m}, "metrics": {"collision": c, "left_road": lr}}
            for m, c, lr in ((0.1, True, False), (0.3, False, True), (0.85, False, False))]
    c = plots.bin_counts(runs, "mu_low", ((0.1, 0.25), (0.25, 0.85)))
    assert c == [{"n": 1, "collision": 1, "left_road": 0, "ok": 0},
                 {"n": 2, "collision": 0, "left_road": 1, "ok": 1}]


def test_simulate_and_open_loop_figures(tmp_path):
    g = {k: np.asarray(v) for k, v in _log(3, stop=T // 2)._asdict().items()}
    g["t_s"] = np.arange(1, T + 1) * 0.01
    plots.closed_loop(g, SCEN.scene, SCEN.road, *REF, str(tmp_path), title="4wisd-dyc, ekf",
                      qp_maxiter=300)
    plots.forces(g, str(tmp_path), "ekf")
    t = g["t_s"]
    a = {"t_s": t, "steer_cmd_rad": g["steer_cmd"], "state_delta": g["delta"],
         "state_r": g["r"], "state_roll": 0 * t, "state_pitch": 0 * t, "state_x": g["x"],
         "state_y": g["y"], "out_ax": 0 * t, "out_ay": g["r"] * 22.0, "out_fz": 4000 + g["fx"],
         "out_fx": g["fx"], "out_fy": g["fy"]}
    (tmp_path / "ol").mkdir()
    plots.open_loop(a, RoadParams(mu_base=0.85), str(tmp_path / "ol"), title="step steer")
    for name in ("path.png", "controls.png", "phase.png", "forces.png", "ol/overview.png",
                 "ol/wheels.png", "ol/path.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
