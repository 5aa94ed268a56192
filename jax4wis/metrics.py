"""Closed-loop metrics from a stacked Log (NumPy, host side; docs/design.md section 7).

Key names carry their units. Geometry simplifications (stated here, once): the car is a
4.9 m x 1.85 m box around O and the obstacle an axis-aligned box; their clearance
ignores the car's yaw (below 10 deg in these runs, so the box corners move < 0.4 m).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import apf
from jax4wis.params import WHEELS

CAR_LENGTH = 4.9  # [m] D-class sedan
CAR_WIDTH = 1.85  # [m]


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _hull_area(pts):
    """Area of the convex hull of (N, 2) points (Andrew's monotone chain).

    Points strictly inside the polygon of the extreme points in eight directions cannot
    be hull vertices and are dropped first (Akl-Toussaint), so the Python chain runs over
    a few dozen points instead of a whole run's thousand."""
    pts = np.unique(np.asarray(pts, np.float64), axis=0)
    if len(pts) < 3:
        return 0.0
    x, y = pts[:, 0], pts[:, 1]
    # extreme points in counter-clockwise order of their directions
    ext = [np.argmax(x), np.argmax(x + y), np.argmax(y), np.argmax(y - x),
           np.argmin(x), np.argmin(x + y), np.argmin(y), np.argmax(x - y)]
    ring = [i for k, i in enumerate(ext) if i != ext[k - 1]]
    if len(ring) >= 3:
        poly = pts[ring]
        edge = np.roll(poly, -1, axis=0) - poly
        rel = pts[:, None, :] - poly[None, :, :]
        inside = np.all(edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0] > 0,
                        axis=1)
        pts = pts[~inside]
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def half(points):
        out = []
        for p in points:
            while len(out) >= 2 and _cross(out[-1] - out[-2], p - out[-2]) <= 0:
                out.pop()
            out.append(p)
        return out

    hull = np.array(half(pts)[:-1] + half(pts[::-1])[:-1])
    x, y = hull[:, 0], hull[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def box_clearance(x, y, ox, oy, o_len, o_wid):
    """(T,) [m] distance between the car box and the obstacle box (< 0: overlap)."""
    dx = np.abs(x - ox) - 0.5 * (CAR_LENGTH + o_len)
    dy = np.abs(y - oy) - 0.5 * (CAR_WIDTH + o_wid)
    outside = np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0))
    return np.where((dx > 0) | (dy > 0), outside, np.maximum(dx, dy))


def reference_path(scene: apf.Scene, speed, seconds, dt=0.01):
    """(x_ref, y_ref) of the APF path from the start, long enough for the run."""
    n = int(round(seconds * 1.2 / dt))
    _, y, x = _path(scene, jnp.asarray(speed, jnp.result_type(float)), n, dt)
    return np.asarray(x, np.float64), np.asarray(y, np.float64)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _path(scene, speed, n, dt):
    # compiled once per scene structure and length: a bare lax.scan traces and compiles
    # its body on every call (half a second each, for every run of a sweep)
    return apf.local_path(scene, 0.0, 0.0, speed, n, dt)


def compute(log, scene: apf.Scene, speed, params, dt, seconds):
    """Metrics of one closed-loop run (``log`` fields as NumPy arrays, time first)."""
    g = {k: np.asarray(v, np.float64) for k, v in log._asdict().items()}
    x_ref, y_ref = reference_path(scene, speed, seconds, dt)
    dev = g["y"] - np.interp(g["x"], x_ref, y_ref)
    peak = float(np.max(np.abs(y_ref)))
    clear = box_clearance(g["x"], g["y"], float(scene.obstacle_x), float(scene.obstacle_y),
                          float(scene.obstacle_length), float(scene.obstacle_width))
    xw, yw = np.asarray(params.wheel_x), np.asarray(params.wheel_y)
    wheel_y = g["y"][:, None] + xw * np.sin(g["psi"])[:, None] + yw * np.cos(g["psi"])[:, None]
    left = bool(np.any(wheel_y < float(scene.edge_right)) or np.any(wheel_y > float(scene.edge_left)))
    beta = g["beta"]
    beta_dot = np.gradient(beta, dt)
    # eq. 57 over the steps before a run was frozen off the road (after it, the held
    # state's forces say nothing about the estimator)
    live = g["off_road"] == 0 if "off_road" in g else np.ones(len(g["x"]), bool)
    rmse = lambda a, b: np.sqrt(np.mean((a[live] - b[live]) ** 2, axis=0))  # noqa: E731
    rx, ry = rmse(g["fx"], g["fx_hat"]), rmse(g["fy"], g["fy_hat"])
    steer_rate = np.diff(g["delta"], axis=0) / dt
    return {
        "max_departure_m": float(np.max(np.abs(dev))),
        "departure_ratio": float(np.max(np.abs(dev)) / peak) if peak > 0 else float("nan"),
        "reference_peak_offset_m": peak,
        "min_obstacle_clearance_m": float(np.min(clear)),
        "collision": bool(np.min(clear) < 0.0),
        "left_road": left,
        "phase_area_rad2_s": float(_hull_area(np.stack([beta, beta_dot], 1))),
        "max_abs_beta_deg": float(np.rad2deg(np.max(np.abs(beta)))),
        # the log's beta is after each step, beta_hat the estimate the step used (of the
        # state before it, whose side-slip is the previous beta; 0 at the start)
        "max_beta_error_deg": float(np.rad2deg(np.max(np.abs(
            (g["beta_hat"] - np.concatenate([[0.0], beta[:-1]]))[live])))),
        "rmse_fx_N": {w: float(v) for w, v in zip(WHEELS, rx)},
        "rmse_fy_N": {w: float(v) for w, v in zip(WHEELS, ry)},
        "rmse_steps": int(np.sum(live)),
        "qp_not_converged_steps": int(np.sum((g["qp_status"] != 1) & live)),
        "frozen_off_road_steps": int(np.sum(~live)),
        "slack_active_steps": int(np.sum(g["soft_active"] > 0)),
        "qp_mean_iterations": float(np.mean(g["qp_iterations"])),
        "steer_effort_rms_deg_s": float(np.rad2deg(np.sqrt(np.mean(steer_rate**2)))),
        "torque_effort_rms_Nm": float(np.sqrt(np.mean(g["torque"] ** 2))),
        "final_speed_kmh": float(g["vx"][-1] * 3.6),
        # toe (left minus right steer) of the axle with more of it, at the last step
        "final_toe_deg": float(np.rad2deg(np.max(np.abs(g["delta"][-1, 0::2]
                                                        - g["delta"][-1, 1::2])))),
    }


def finite(log) -> bool:
    """Whether every field of a run's log is finite (a run that went non-finite has no
    metrics: ``compute`` of it would be NaN)."""
    return all(np.all(np.isfinite(np.asarray(v, np.float64))) for v in log)


def summarize(ms) -> dict:
    """Per-scene metrics of several runs, summarised by one rule for every caller (the
    study's sweep, the held-out and option scripts, ``jax4wis simulate``).

    ``ms``: ``compute``'s dicts, None for a run whose log went non-finite. Every rate is
    over all runs, and a non-finite run counts as having left the road (the car was lost,
    as when it spins off); ``nonfinite_runs`` says how many. Medians are over the finite
    runs (None if there are none): max departure, its 90th percentile, max side-slip
    error, and per run the mean and worst-wheel Fy RMSE and worst-wheel Fx RMSE.
    """
    ms = list(ms)
    ok = [m for m in ms if m is not None]
    n = len(ms)

    def rate(f):   # over all runs; f(None) is a non-finite run's value
        return float(np.mean([bool(f(m)) for m in ms])) if n else None

    def med(f, q=50):
        return float(np.percentile([f(m) for m in ok], q)) if ok else None
    return {"runs": n, "nonfinite_runs": n - len(ok),
            "collision_rate": rate(lambda m: m is not None and m["collision"]),
            "left_road_rate": rate(lambda m: m is None or m["left_road"]),
            "on_road_no_collision_rate": rate(
                lambda m: m is not None and not (m["collision"] or m["left_road"])),
            "median_max_departure_m": med(lambda m: m["max_departure_m"]),
            "p90_max_departure_m": med(lambda m: m["max_departure_m"], 90),
            "median_max_beta_error_deg": med(lambda m: m["max_beta_error_deg"]),
            "median_mean_fy_rmse_N": med(lambda m: np.mean(list(m["rmse_fy_N"].values()))),
            "median_worst_fy_rmse_N": med(lambda m: max(m["rmse_fy_N"].values())),
            "median_worst_fx_rmse_N": med(lambda m: max(m["rmse_fx_N"].values()))}
