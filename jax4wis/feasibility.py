"""Controller-free feasibility label of an obstacle-avoidance scene (host side, NumPy).

Model: the car is a point mass starting at X = 0, Y = 0 (the ego lane's centre) at a
constant forward speed v, with lateral acceleration |a_y| <= a_max = mu_ahead g. It passes
the obstacle if its centre reaches the lateral offset

    h = obstacle_y + (CAR_WIDTH + obstacle_width) / 2 + margin

by T = d / v, d = obstacle_x - (CAR_LENGTH + obstacle_length) / 2 (when the car box reaches
the obstacle box in X), while never going beyond y_room = edge_left - CAR_WIDTH / 2: at
every instant it must still be able to stop its lateral motion before its side crosses
the left road edge. The largest offset reachable at T (bang-bang: full acceleration for
tau, then full deceleration, which stops exactly at y_room at 2 tau), tau = sqrt(y_room /
a_max):

    y_reach(T) = a T^2 / 2                                    T <= tau
               = y_room - a (2 tau - T)^2 / 2                 tau < T < 2 tau
                 (= a tau^2/2 + a tau (T - tau) - a (T - tau)^2/2)
               = y_room                                       T >= 2 tau

Feasible iff d > 0, h <= y_room and y_reach(T) >= h. y_reach grows with a_max, so the
smallest a_max that passes has the closed form (0 for h <= 0)

    a_required = 2 h / T^2                                    h <= y_room / 2
               = (2 sqrt(y_room) - sqrt(2 (y_room - h)))^2 / T^2   y_room/2 < h <= y_room

and is inf where h > y_room or d <= 0. A second, independent label: ``can_stop`` iff
v^2 / (2 mu_ahead g) <= d (a straight-line stop before the obstacle box).

Stated simplification, the friction ahead: the car sweeps the lateral band
[min(0, h) - CAR_WIDTH/2, max(0, h) + CAR_WIDTH/2]; at each X in [0, max(d, 0)] (every
0.25 m or closer, end points included) mu_band(X) is the band average of
``road.friction`` (trapezoid rule over 101 samples, which resolves the 0.2 m patch
edges), and mu_ahead = min over X of mu_band. A full-width patch before the obstacle
gives its own mu; a split-mu patch covering part of the band, the width-weighted
average of both sides. The same mu_ahead is used for ``can_stop``.
"""

from __future__ import annotations

import math

import numpy as np

from jax4wis import apf, road as road_mod, units
from jax4wis.metrics import CAR_LENGTH, CAR_WIDTH
from jax4wis.params import RoadParams

MARGIN = 0.3     # [m] lateral clearance added to the box-to-box offset
DX_MAX = 0.25    # [m] largest spacing of the X samples of mu_ahead
N_BAND = 101     # Y samples across the swept band
X_CHUNK = 256    # X samples per friction evaluation


def _scalar(x):
    return float(np.asarray(x, np.float64))


def reach(t, a_max, y_room) -> float:
    """[m] largest lateral offset reachable at time t [s] from rest at Y = 0 with
    |a| <= a_max [m/s^2], never beyond y_room [m] (nor unable to stop before it)."""
    t, a, room = _scalar(t), _scalar(a_max), _scalar(y_room)
    if t <= 0 or a <= 0 or room <= 0:
        return 0.0
    tau = math.sqrt(room / a)
    if t <= tau:
        return 0.5 * a * t * t
    if t < 2 * tau:
        return room - 0.5 * a * (2 * tau - t) ** 2
    return room


def required_acceleration(h, t, y_room) -> float:
    """[m/s^2] smallest a_max with reach(t, a_max, y_room) >= h (inf if none)."""
    h, t, room = _scalar(h), _scalar(t), _scalar(y_room)
    if h <= 0:
        return 0.0
    if h > room or t <= 0:
        return math.inf
    if 2 * h <= room:
        return 2 * h / t**2
    return (2 * math.sqrt(room) - math.sqrt(2 * (room - h))) ** 2 / t**2


def mu_ahead(road: RoadParams, scene: apf.Scene, h, d) -> float:
    """[-] min over X in [0, max(d, 0)] [m] of the friction averaged over the band the car
    sweeps to reach the offset h [m] (module docstring). ``scene`` is not read (the band
    starts at the car's start, Y = 0); it is there for a stable signature."""
    h, d = _scalar(h), max(_scalar(d), 0.0)
    xs = np.linspace(0.0, d, max(int(math.ceil(d / DX_MAX)), 1) + 1)
    ys = np.linspace(min(0.0, h) - 0.5 * CAR_WIDTH, max(0.0, h) + 0.5 * CAR_WIDTH, N_BAND)
    # fixed-size chunks (the last padded with X = d): one array shape for every scene,
    # so the eager jax ops are not recompiled per distance
    n = -(-len(xs) // X_CHUNK) * X_CHUNK
    xs = np.concatenate([xs, np.full(n - len(xs), d)]).reshape(-1, X_CHUNK)
    mu = np.concatenate([np.asarray(road_mod.friction(road, x[:, None], ys[None, :]),
                                    np.float64) for x in xs])
    w = np.full(N_BAND, 1.0)
    w[[0, -1]] = 0.5
    return float(np.min(mu @ w / w.sum()))


def label(speed, scene: apf.Scene, road: RoadParams, margin=MARGIN, g=units.G) -> dict:
    """Feasibility of one scene at ``speed`` [m/s] (unbatched ``scene`` and ``road``)."""
    v, margin, g = _scalar(speed), _scalar(margin), _scalar(g)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"speed: must be a finite number of m/s > 0, got {v}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin: must be a finite number of m >= 0, got {margin}")
    if not (math.isfinite(g) and g > 0):
        raise ValueError(f"g: must be a finite number of m/s^2 > 0, got {g}")
    h = _scalar(scene.obstacle_y) + 0.5 * (CAR_WIDTH + _scalar(scene.obstacle_width)) + margin
    d = _scalar(scene.obstacle_x) - 0.5 * (CAR_LENGTH + _scalar(scene.obstacle_length))
    y_room = _scalar(scene.edge_left) - 0.5 * CAR_WIDTH
    t = d / v
    mu = mu_ahead(road, scene, h, d)
    a_max = mu * g
    a_req = required_acceleration(h, t, y_room) if d > 0 else math.inf
    feasible = d > 0 and h <= y_room and reach(t, a_max, y_room) >= h
    return {"feasible": bool(feasible), "can_stop": bool(v * v / (2 * a_max) <= d),
            "mu_ahead": mu, "a_max_mps2": a_max, "a_required_mps2": a_req,
            "offset_m": h, "distance_m": d, "time_s": t, "y_room_m": y_room}


def label_batch(scenarios) -> list[dict]:
    """``label`` of each item with ``.speed``, ``.scene``, ``.road`` (e.g. unbatched
    ``scenarios.Scenario``)."""
    return [label(s.speed, s.scene, s.road) for s in scenarios]
