"""Controller-free feasibility label (jax4wis.feasibility), against references built here:
an optimal-control LP for the reachable offset, hand arithmetic for the paper's scene, and
the patch geometry for split-mu friction."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import linprog

from jax4wis import apf, feasibility, scenarios, units
from jax4wis.params import RoadParams

G = 9.81
ROOM = 5.25 - 0.5 * 1.85          # [m] default left edge less half the car's width
H_PAPER = 0.0 + 0.5 * (1.85 + 1.8) + 0.3   # [m] = 2.125
D_PAPER = 60.0 - 0.5 * (4.9 + 4.5)         # [m] = 55.3
V_PAPER = 80.0 / 3.6                       # [m/s]


def lp_reach(t, a_max, y_room, n_t=100):
    """max y(t) of y'' = a_k (piecewise constant, |a_k| <= a_max, from rest at 0), with
    y <= y_room at every step up to 2 t + 2 tau (long enough for any overshoot)."""
    dt = t / n_t
    m = int(math.ceil((2 * t + 2 * math.sqrt(y_room / a_max)) / dt))
    k, j = np.arange(1, m + 1)[:, None], np.arange(m)[None, :]
    y_of_a = np.where(j < k, dt * dt * (k - j - 0.5), 0.0)   # y_k = sum_j y_of_a[k-1, j] a_j
    res = linprog(-y_of_a[n_t - 1], A_ub=y_of_a, b_ub=np.full(m, y_room),
                  bounds=[(-a_max, a_max)] * m, method="highs")
    assert res.status == 0, res.message
    return -res.fun, dt


def bang_bang(t, a, y_room):
    """y(t) of: accelerate until t1 = tau, then decelerate to rest at 2 tau (written out)."""
    tau = math.sqrt(y_room / a)
    t1, t2 = min(t, tau), min(max(t - tau, 0.0), tau)
    return 0.5 * a * t1**2 + a * t1 * t2 - 0.5 * a * t2**2


@pytest.mark.parametrize("t, a_max, y_room", [
    (0.5, 8.34, ROOM),   # T <= tau = 0.72 s
    (1.0, 8.34, ROOM),   # tau < T < 2 tau
    (2.0, 8.34, ROOM),   # T >= 2 tau
    (0.6, 2.0, 3.0),     # tau = 1.22 s
    (1.8, 2.0, 3.0),
    (3.0, 2.0, 3.0),
])
def test_reach_matches_optimal_control_lp(t, a_max, y_room):
    ref, dt = lp_reach(t, a_max, y_room)
    got = feasibility.reach(t, a_max, y_room)
    assert got == pytest.approx(ref, abs=a_max * dt**2)
    assert got == pytest.approx(bang_bang(t, a_max, y_room), rel=1e-12)


def test_reach_edge_cases():
    assert feasibility.reach(0.0, 8.0, ROOM) == 0.0
    assert feasibility.reach(-1.0, 8.0, ROOM) == 0.0
    assert feasibility.reach(100.0, 8.0, ROOM) == ROOM


@pytest.mark.parametrize("obstacle_y", [0.0, 0.5])   # h = 2.125 <= room/2; 2.625 > room/2
def test_required_acceleration_inverts_reach_and_flips_label(obstacle_y):
    scene = apf.Scene(obstacle_x=60.0, obstacle_y=obstacle_y)
    h = obstacle_y + 0.5 * (1.85 + 1.8) + 0.3
    t = D_PAPER / V_PAPER
    a_req = feasibility.required_acceleration(h, t, ROOM)
    assert (h <= ROOM / 2) == (obstacle_y == 0.0)
    assert feasibility.reach(t, a_req, ROOM) == pytest.approx(h, rel=1e-9)
    # smallest: slightly less falls short
    assert feasibility.reach(t, a_req * (1 - 1e-6), ROOM) < h
    for factor, want in ((1 + 1e-5, True), (1 - 1e-5, False)):
        lab = feasibility.label(V_PAPER, scene, RoadParams.uniform(a_req * factor / G))
        assert lab["a_required_mps2"] == pytest.approx(a_req, rel=1e-12)
        assert lab["feasible"] is want


def test_required_acceleration_limits():
    assert feasibility.required_acceleration(0.0, 1.0, ROOM) == 0.0
    assert feasibility.required_acceleration(ROOM + 0.01, 1.0, ROOM) == math.inf
    assert feasibility.required_acceleration(ROOM, 2.0, ROOM) == pytest.approx(ROOM)  # 4 room/T^2


def test_paper_scene():
    t = D_PAPER / V_PAPER
    dry = feasibility.label(units.kmh(80.0), apf.Scene(), RoadParams.uniform(0.85))
    assert dry["offset_m"] == pytest.approx(2.125, abs=1e-12)
    assert dry["distance_m"] == pytest.approx(55.3, abs=1e-12)
    assert dry["time_s"] == pytest.approx(t, rel=1e-12)
    assert dry["y_room_m"] == pytest.approx(4.325, abs=1e-12)
    assert dry["mu_ahead"] == pytest.approx(0.85, abs=1e-6)
    assert dry["a_required_mps2"] == pytest.approx(2 * 2.125 / t**2, rel=1e-12)  # h <= room/2
    assert dry["feasible"] and dry["can_stop"]      # v^2 / (2 0.85 g) = 29.6 m < 55.3 m

    patch = RoadParams.patch(0.85, 0.2, 45.0, 85.0)  # starts before d = 55.3 m
    wet = feasibility.label(V_PAPER, apf.Scene(), patch)
    assert wet["mu_ahead"] == pytest.approx(0.2, abs=1e-3)
    a = wet["a_max_mps2"]
    assert a == pytest.approx(0.2 * G, rel=1e-3)
    tau = math.sqrt(ROOM / a)
    assert tau < t < 2 * tau                        # middle branch: 1.48 < 2.49 < 2.97 s
    assert wet["feasible"] is (bang_bang(t, a, ROOM) >= H_PAPER)   # 4.10 m >= 2.125 m
    assert wet["feasible"]
    assert not wet["can_stop"]                      # 125.8 m > 55.3 m


def test_feasible_monotone_over_speed_and_distance():
    speeds = units.kmh(np.linspace(40.0, 120.0, 9))
    dists = np.linspace(30.0, 100.0, 8)
    for mu in (0.85, 0.5, 0.3, 0.15):
        road = RoadParams.uniform(mu)
        lab = [[feasibility.label(v, apf.Scene(obstacle_x=x), road) for x in dists]
               for v in speeds]
        ok = np.array([[r["feasible"] for r in row] for row in lab])
        a_req = np.array([[r["a_required_mps2"] for r in row] for row in lab])
        assert np.all(ok[1:] <= ok[:-1])        # faster: never more feasible
        assert np.all(ok[:, :-1] <= ok[:, 1:])  # closer: never more feasible
        assert np.all(np.diff(a_req, axis=0) > 0) and np.all(np.diff(a_req, axis=1) < 0)
        assert np.array_equal(ok, a_req <= mu * G)
    # 120 km/h, obstacle at 30 m: d = 25.3 m, T = 0.759 s, a_req = 2 h / T^2 = 7.38 m/s^2,
    # below 0.85 g = 8.34: feasible on the dry road (a point mass), not at mu 0.5
    t = 25.3 / units.kmh(120.0)
    fast = feasibility.label(units.kmh(120.0), apf.Scene(obstacle_x=30.0),
                             RoadParams.uniform(0.85))
    assert fast["a_required_mps2"] == pytest.approx(2 * H_PAPER / t**2, rel=1e-12)
    assert fast["feasible"]
    assert not feasibility.label(units.kmh(120.0), apf.Scene(obstacle_x=30.0),
                                 RoadParams.uniform(0.5))["feasible"]
    assert not feasibility.label(units.kmh(120.0), apf.Scene(obstacle_x=25.0),
                                 RoadParams.uniform(0.85))["feasible"]   # a_req 11.5 m/s^2
    assert feasibility.label(units.kmh(40.0), apf.Scene(obstacle_x=100.0),
                             RoadParams.uniform(0.85))["feasible"]


def test_split_mu_band_mean():
    road = RoadParams.patch(0.85, 0.1, -50.0, 200.0, 1.75, 5.25)   # left lane, whole run
    mu = feasibility.mu_ahead(road, apf.Scene(), H_PAPER, D_PAPER)
    lo, hi = -0.5 * 1.85, H_PAPER + 0.5 * 1.85                      # band -0.925 .. 3.05 m
    frac = (hi - 1.75) / (hi - lo)                                  # 0.327 in the patch
    assert 0.1 < mu < 0.85
    assert mu == pytest.approx(0.85 + (0.1 - 0.85) * frac, abs=0.01)


def test_obstacle_behind_is_infeasible():
    lab = feasibility.label(20.0, apf.Scene(obstacle_x=3.0), RoadParams.uniform(0.85))
    assert lab["distance_m"] < 0 and not lab["feasible"] and not lab["can_stop"]
    assert lab["a_required_mps2"] == math.inf


def test_label_batch():
    scens = [scenarios.paper_scenario(),
             scenarios.paper_scenario(speed=units.kmh(120.0), obstacle_x=25.0)]
    out = feasibility.label_batch(scens)
    assert [r["feasible"] for r in out] == [True, False]
    assert out[0] == feasibility.label(scens[0].speed, scens[0].scene, scens[0].road)


@pytest.mark.parametrize("speed", [0.0, -5.0, math.nan, math.inf])
def test_bad_speed(speed):
    with pytest.raises(ValueError, match="speed"):
        feasibility.label(speed, apf.Scene(), RoadParams())


def test_bad_margin():
    with pytest.raises(ValueError, match="margin"):
        feasibility.label(V_PAPER, apf.Scene(), RoadParams(), margin=-0.1)


def test_split_mu_scenes_are_sampled_on_one_side_of_the_lane_centre():
    from jax4wis import road as road_mod
    from jax4wis import scenarios

    specs = scenarios.sample(dataclasses.replace(scenarios.SWEEP, split_share=1.0), 40, 0, 3)
    sides = set()
    for sp in specs:
        assert (sp["patch_y0_m"], sp["patch_y1_m"]) in ((0.0, 1e6), (-1e6, 0.0))
        sc = scenarios.from_spec(sp)
        xm = 0.5 * (sp["patch_x0_m"] + sp["patch_x1_m"])
        left, right = (float(road_mod.friction(sc.road, xm, yy)) for yy in (1.0, -1.0))
        on_left = sp["patch_y0_m"] == 0.0
        sides.add(on_left)
        np.testing.assert_allclose(left if on_left else right, sp["mu_low"], rtol=1e-5)
        np.testing.assert_allclose(right if on_left else left, 0.85, rtol=1e-5)
    assert sides == {True, False}
    # without split_share the draws are those of ranges without it (no extra draws)
    plain = scenarios.sample(dataclasses.replace(scenarios.SWEEP, split_share=0.0), 5, 0, 3)
    assert all("patch_y0_m" not in sp for sp in plain)
