"""APF reference path (eq. 2-12) with the planner's lateral-acceleration bound."""

import jax
import numpy as np
import pytest

from jax4wis import apf, metrics, units

SCENE = apf.Scene()
V80 = units.kmh(80.0)
#: [m] lateral offset beside the obstacle that clears it by 0.3 m: both half widths + 0.3
PASS_OFFSET = 0.5 * (metrics.CAR_WIDTH + 1.8) + 0.3


def _path(scene=SCENE, v=V80, seconds=10.0):
    phi, y, x = apf.global_path(scene, 0.0, 0.0, v, seconds)
    return np.asarray(phi, np.float64), np.asarray(y, np.float64), np.asarray(x, np.float64)


def test_path_clears_the_obstacle_and_returns_to_the_lane():
    phi, y, x = _path()
    # beside the obstacle box (car and obstacle overlap in X) the reference is at least
    # both half widths plus 0.3 m to the side
    beside = np.abs(x - float(SCENE.obstacle_x)) <= 0.5 * (metrics.CAR_LENGTH + 4.5)
    assert np.min(y[beside]) > PASS_OFFSET
    assert 2.0 < y.max() < 3.0                      # the paper's peak offset is 1.8 m
    half = float(SCENE.car_half_width)
    assert np.all(y - half > float(SCENE.edge_right)) and np.all(y + half < float(SCENE.edge_left))
    back = np.interp(float(SCENE.obstacle_x) + 60.0, x, y)
    assert abs(back) < 0.3                           # back in the lane
    assert x[-1] > 200.0                             # it keeps moving forward at ~80 km/h


def test_force_is_minus_the_gradient_and_heading_follows_it():
    with jax.enable_x64(True):
        x, y, h = 45.0, 0.7, 1e-6
        p = lambda a, b: apf.potential(SCENE, a, b, V80)  # noqa: E731
        fd = (-(p(x + h, y) - p(x - h, y)) / (2 * h), -(p(x, y + h) - p(x, y - h)) / (2 * h))
        fx, fy = apf.force(SCENE, x, y, V80)
        np.testing.assert_allclose([float(fx), float(fy)], [float(v) for v in fd], rtol=1e-6)
        np.testing.assert_allclose(float(apf.heading(SCENE, x, y, V80)),
                                   np.arctan2(float(fy), float(fx)), rtol=1e-12)


def test_local_path_is_the_global_path_from_the_same_point():
    phi_g, y_g, x_g = _path()
    k = 300
    phi_l, y_l, _ = apf.local_path(SCENE, x_g[k], y_g[k], V80, 16, 0.01, phi_g[k])
    np.testing.assert_allclose(np.asarray(y_l), y_g[k + 1:k + 17], atol=1e-4)
    np.testing.assert_allclose(np.asarray(phi_l), phi_g[k + 1:k + 17], atol=1e-5)


def test_turn_is_the_field_heading_within_the_rate_bound():
    """One planner step: toward the field's heading, by at most a_lat_max / v dt."""
    x, y, dt = 40.0, 0.3, 0.01
    target = float(apf.heading(SCENE, x, y, V80))
    lim = float(SCENE.a_lat_max) / V80 * dt
    for phi in (target - 0.2, target - 0.5 * lim, target + 0.3):
        new = float(apf.turn(SCENE, phi, x, y, V80, dt))
        want = phi + np.clip(target - phi, -lim, lim)
        np.testing.assert_allclose(new, want, rtol=1e-6, atol=1e-9)


# (speed [km/h], obstacle [m]) at near and far obstacles over 40-120 km/h
GRID = [(40, 30), (40, 100), (80, 30), (80, 60), (80, 100), (120, 35), (120, 100)]


@pytest.mark.parametrize("kmh,obstacle", GRID)
def test_reference_at_speeds_and_distances(kmh, obstacle):
    """The reference planned for the scene's speed runs forward, clears the obstacle box
    by 0.3 m beyond both half widths, stays on the road, and asks at most the planner's
    lateral acceleration (0.8 of the nominal friction) at every speed and distance."""
    v = units.kmh(kmh)
    scene = apf.for_speed(v, 0.85, obstacle_x=float(obstacle))
    phi, y, x = _path(scene, v, (obstacle + 80.0) / v)
    assert np.all(np.abs(phi) < np.deg2rad(30.0)) and np.all(np.diff(x) > 0)
    beside = np.abs(x - obstacle) <= 0.5 * (metrics.CAR_LENGTH + 4.5)
    assert np.min(y[beside]) > PASS_OFFSET, np.min(y[beside])
    half = float(scene.car_half_width)
    assert np.all(y + half < float(scene.edge_left)) and np.all(y - half > float(scene.edge_right))
    # lateral acceleration of the path: v dphi/dt, from the car's heading 0 at the start
    ay = v * np.diff(np.concatenate([[0.0], phi])) / 0.01
    assert np.max(np.abs(ay)) <= 0.8 * 0.85 * 9.81 * (1 + 1e-4)
    np.testing.assert_allclose(float(scene.v_desired), 1.125 * v, rtol=1e-6)


def test_reference_at_120_kmh_and_30_m_is_the_stated_exception():
    """At 120 km/h with the obstacle 30 m ahead, 0.8 of the friction clears the box but
    not by the 0.3 m margin (docs/design.md section 5): the passing offset needs about
    0.9 of it there (a point mass at full friction needs 0.88, ``feasibility``)."""
    v = units.kmh(120.0)
    scene = apf.for_speed(v, 0.85, obstacle_x=30.0)
    _, y, x = _path(scene, v, 110.0 / v)
    beside = np.abs(x - 30.0) <= 0.5 * (metrics.CAR_LENGTH + 4.5)
    assert 0.5 * (metrics.CAR_WIDTH + 1.8) < np.min(y[beside]) < PASS_OFFSET


def test_low_friction_reference_is_gentler_and_still_clears():
    v = V80
    dry = apf.for_speed(v, 0.85, obstacle_x=80.0)
    wet = apf.for_speed(v, 0.2, obstacle_x=80.0)
    phi_d, y_d, x_d = _path(dry, v, 8.0)
    phi_w, y_w, x_w = _path(wet, v, 8.0)
    ay = lambda phi: np.max(np.abs(v * np.diff(np.concatenate([[0.0], phi])) / 0.01))  # noqa: E731
    assert ay(phi_w) <= 0.8 * 0.2 * 9.81 * (1 + 1e-4) < ay(phi_d)
    beside = np.abs(x_w - 80.0) <= 0.5 * (metrics.CAR_LENGTH + 4.5)
    assert np.min(y_w[beside]) > PASS_OFFSET


def test_planner_that_knows_the_friction_map_looks_one_second_ahead():
    """With ``plan_road`` the bound is 0.8 g times the lowest friction of the next 1 s of
    road: a 0.2 patch 20 m ahead at 80 km/h (22.2 m in 1 s) sets it, one 40 m ahead not."""
    from jax4wis.params import RoadParams

    road = RoadParams.patch(0.85, 0.2, 100.0, 150.0)
    scene = apf.for_speed(V80, 0.85, obstacle_x=1e4, plan_road=road)
    near = float(apf.lateral_bound(scene, 80.0, 0.0, V80))
    far = float(apf.lateral_bound(scene, 60.0, 0.0, V80))
    np.testing.assert_allclose(near, 0.8 * 0.2 * 9.81, rtol=1e-4)
    np.testing.assert_allclose(far, 0.8 * 0.85 * 9.81, rtol=1e-4)
    # split-mu under one wheel track only: the mean of the two tracks
    split = RoadParams.patch(0.85, 0.25, 100.0, 150.0, 0.0, 1e6)
    s2 = apf.for_speed(V80, 0.85, obstacle_x=1e4, plan_road=split)
    np.testing.assert_allclose(float(apf.lateral_bound(s2, 120.0, 0.0, V80)),
                               0.8 * 9.81 * 0.5 * (0.85 + 0.25), rtol=1e-4)


def test_turn_never_heads_for_a_road_edge_faster_than_it_can_stop():
    """0.3 m from where the car's side meets the left edge, with a field pulling further
    left, the heading settles at asin(sqrt(2 a 0.3) / v): the lateral speed v sin(phi) it
    can still stop within the 0.3 m at the bound a."""
    scene = apf.Scene(obstacle_x=1e4, lane_y=7.0, a_lane=-5.0)   # a valley beyond the edge
    y = float(scene.edge_left) - float(scene.car_half_width) - 0.3
    a = float(scene.a_lat_max)
    cap = np.arcsin(np.sqrt(2 * a * 0.3) / V80)
    assert float(apf.heading(scene, 50.0, y, V80)) > cap   # the field alone asks more
    phi = 0.0
    for _ in range(300):   # turning at the rate bound, then held at the edge bound
        phi = float(apf.turn(scene, phi, 50.0, y, V80, 0.01))
    np.testing.assert_allclose(phi, cap, rtol=1e-5)


def test_pass_heading_is_its_closed_form():
    """The least heading of the latest-pass rule against v = (h - y' - k a t^2 / 2) / t,
    t = d / v_x, written from its definition (h: both half widths + margin beside the
    obstacle's centre line; d: the X gap between the boxes), on the left in the default
    layout and mirrored to the right for an obstacle in the left lane."""
    a, v = 6.0, V80
    h = 0.5 * 1.8 + 0.925 + 0.3

    def want(x, yo, ox):
        t = (ox - 0.5 * 4.5 - 0.5 * metrics.CAR_LENGTH - x) / v
        return np.arcsin((h - yo - 0.5 * apf.PASS_SHARE * a * t * t) / t / v)

    side, least = apf.pass_heading(SCENE, 40.0, 0.5, v, a)
    assert float(side) == 1.0
    np.testing.assert_allclose(float(least), want(40.0, 0.5, 60.0), rtol=1e-5)
    # nothing needed: far enough ahead, already at the offset, or the obstacle behind
    for x, y in ((-60.0, 0.0), (40.0, h + 0.01), (75.0, 0.0)):
        assert float(apf.pass_heading(SCENE, x, y, v, a)[1]) == pytest.approx(-np.pi / 2)
    # beside the box (overlapping it in X) short of the offset: no speed toward it
    assert float(apf.pass_heading(SCENE, 60.0, 0.5, v, a)[1]) == 0.0
    # the rule off
    assert float(apf.pass_heading(SCENE.replace(pass_share=np.inf), 40.0, 0.5, v, a)[1]) \
        == pytest.approx(-np.pi / 2)
    left = apf.Scene(obstacle_y=3.5)                  # more room on the right of it
    side, least = apf.pass_heading(left, 40.0, 3.3, v, a)
    assert float(side) == -1.0
    np.testing.assert_allclose(float(least), want(40.0, -(3.3 - 3.5), 60.0), rtol=1e-5)


def test_turn_passes_on_the_right_where_the_rule_says_so():
    """An obstacle left of the car with more room on its right, and a lane field pulling
    left (toward Y = 3.5): the rule asks for a right turn the field does not, and one
    planner step turns right at the rate bound a / v dt."""
    scene = apf.Scene(obstacle_y=2.0, obstacle_x=40.0, lane_y=3.5, a_lane=-1.0)
    a, x, y = float(scene.a_lat_max), 15.0, 0.5
    side, least = apf.pass_heading(scene, x, y, V80, a)
    assert float(side) == -1.0 and float(least) > 0.0
    assert float(apf.heading(scene, x, y, V80)) > 0.0      # the field turns left
    lim = a / V80 * 0.01
    np.testing.assert_allclose(float(apf.turn(scene, 0.0, x, y, V80, 0.01)), -lim, rtol=1e-5)


# (speed [km/h], patch mu, patch from, to [m], obstacle [m]): ice over the approach, where
# the obstacle field turns too late for the bound the ice leaves
ICE = [(50, 0.1, 30.0, 90.0, 60.0), (67, 0.11, 59.0, 103.0, 73.0), (68, 0.14, 17.0, 70.0, 42.0)]


@pytest.mark.parametrize("kmh,mu,x0,x1,obstacle", ICE)
def test_reference_passes_an_obstacle_on_ice_the_field_alone_would_hit(kmh, mu, x0, x1,
                                                                       obstacle):
    """A planner that knows the friction map: with the latest-pass rule the reference
    clears the box by 0.3 m beyond both half widths on scenes the point-mass label
    calls feasible; the field alone (the rule switched off) passes closer than that."""
    from jax4wis import feasibility
    from jax4wis.params import RoadParams

    v = units.kmh(kmh)
    road = RoadParams.patch(0.85, mu, x0, x1)
    scene = apf.for_speed(v, 0.85, obstacle_x=obstacle, plan_road=road)
    assert feasibility.label(v, scene, road)["feasible"]
    seconds = (obstacle + 40.0) / v

    def clearance(scene):
        _, y, x = _path(scene, v, seconds)
        beside = np.abs(x - obstacle) <= 0.5 * (metrics.CAR_LENGTH + 4.5)
        return np.min(y[beside])

    assert clearance(scene) > PASS_OFFSET
    assert clearance(scene.replace(pass_share=np.inf)) < PASS_OFFSET   # the rule off


def test_edge_bound_brakes_with_the_friction_of_the_next_two_seconds():
    """A 0.2 patch 1.5 s ahead (beyond the 1 s the turn-rate bound looks, within the 2 s
    of the edge bound): the turn rate keeps the dry bound, but the heading toward the
    edge settles at the lateral speed the patch can still stop within the room left."""
    from jax4wis.params import RoadParams

    x = 50.0
    road = RoadParams.patch(0.85, 0.2, x + 1.5 * V80, x + 200.0)
    scene = apf.Scene(obstacle_x=1e4, lane_y=7.0, a_lane=-5.0, plan_road=road)
    y = float(scene.edge_left) - float(scene.car_half_width) - 0.3
    np.testing.assert_allclose(float(apf.lateral_bound(scene, x, y, V80)),
                               0.8 * 0.85 * 9.81, rtol=1e-4)
    cap = np.arcsin(np.sqrt(2 * 0.8 * 0.2 * 9.81 * 0.3) / V80)
    step = jax.jit(lambda phi: apf.turn(scene, phi, x, y, V80, 0.01))
    # the first step turns at the dry rate bound, not the patch's
    np.testing.assert_allclose(float(step(0.0)), 0.8 * 0.85 * 9.81 / V80 * 0.01, rtol=1e-4)
    phi = 0.0
    for _ in range(300):
        phi = step(phi)
    np.testing.assert_allclose(float(phi), cap, rtol=1e-4)
