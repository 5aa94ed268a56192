"""APF reference path (eq. 2-12)."""

import jax
import numpy as np

from jax4wis import apf, units

SCENE = apf.Scene()
V80 = units.kmh(80.0)


def _path():
    phi, y, x = apf.global_path(SCENE, 0.0, 0.0, V80, 10.0)
    return np.asarray(phi), np.asarray(y), np.asarray(x)


def test_path_clears_the_obstacle_and_returns_to_the_lane():
    phi, y, x = _path()
    at_obstacle = np.interp(float(SCENE.obstacle_x), x, y)
    car_width = 1.8  # [m] D-class sedan
    # beside the obstacle the reference leaves room for both half-widths
    assert at_obstacle - float(SCENE.obstacle_y) > 0.5 * (float(SCENE.obstacle_width) + car_width)
    assert 1.5 < y.max() < 2.5                      # about the paper's 1.8 m peak offset
    assert np.all(y > float(SCENE.edge_right)) and np.all(y < float(SCENE.edge_left))
    back = np.interp(float(SCENE.obstacle_x) + 60.0, x, y)
    assert abs(back) < 0.2                           # back in the lane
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
    phi_l, y_l, _ = apf.local_path(SCENE, x_g[k], y_g[k], V80, 16, 0.01)
    np.testing.assert_allclose(np.asarray(y_l), y_g[k + 1:k + 17], atol=1e-4)
    np.testing.assert_allclose(np.asarray(phi_l), phi_g[k + 1:k + 17], atol=1e-5)
