"""Artificial potential field planner (paper eq. 2-12).

Total potential over the road plane (eq. 8),

    P_T(X, Y) = P_o + P_l + P_r + P_v
    P_o = A_o exp(-(X - X_obs)^2 / (2 sx^2) - (Y - Y_obs)^2 / (2 sy^2))     obstacle (4)
    P_l = A_l exp(-(Y - Y_c)^2 / (2 sl^2))                                   lane marking (5)
    P_r = A_r (1 / (Y - Y_right)^2 + 1 / (Y - Y_left)^2)                     road edges (6)
    P_v = g_v (v_x - v_d) X                                                   velocity (7)

the force is F = -grad P_T (``jax.grad``, eq. 9-10), the heading phi = atan2(F_Y, F_X)
(eq. 11, the same angle for F_X > 0 and, with the branch of eq. 11, for F_X <= 0), and
the local path integrates eq. 12 forward along that heading at the current speed (the
reference assumes no side-slip, v_y = 0). Default scene: a straight two-lane road with
3.5 m lanes; the ego lane is centred on Y = 0, the road edges at -1.75 m and 5.25 m; one
obstacle in the ego lane ahead. We read eq. 5's lane field with Y_c at the ego lane's
centre and A_l < 0 (a valley), which brings the path back to the lane after the
obstacle; eq. 6's barrier keeps it on the road, and its asymmetry (the right edge is
nearer) makes the path pass the obstacle on the left.

Beyond the paper (docs/design.md section 5): ``for_speed`` scales the velocity field's
v_d and the obstacle field's sigma_x with the planned speed; the heading turns toward
the field's within a lateral-acceleration bound and never toward a road edge faster than
the car could stop before it (``turn``), the bound from an assumed friction or, with
``Scene.plan_road``, from the friction map ahead (``lateral_bound``); and where the field
reacts too late to pass (on ice, or an obstacle near at speed), a latest-pass rule
(``pass_heading``) turns the heading toward the passing side early enough to clear the
obstacle with most of the friction in reserve. With the default
constants the reference passes at least 0.3 m beyond the half widths of car and
obstacle at 40-120 km/h and obstacle distances 30-100 m (one stated exception at
120 km/h and 30 m) and peaks about 2.5 m left of the lane centre (the paper: 1.8 m).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis import road as road_mod
from jax4wis.params import MU_NOMINAL
from jax4wis.units import G

#: the share of the assumed friction the reference may ask as lateral acceleration
ACCEL_SHARE = 0.8

#: [s] how far ahead the road-edge bound looks for the friction it may brake the
#: lateral motion with (``turn``, ``Scene.edge_look_s``): stopping 4-5 m/s of lateral
#: speed on a 0.2 road takes 2-3 s, far longer than ``LOOK_S``; 2, 3 and 4 s tied on the
#: tuning scenes (sim/planner_rules.py)
EDGE_LOOK_S = 2.0
#: the share of the approach's lateral-acceleration bound the latest-pass rule plans with
#: (``pass_heading``, ``Scene.pass_share``); the rest is held in reserve for the steering
#: lag and the tracking error. Chosen from 0.05-0.5 on random and paper-like tuning scenes
#: (sim/planner_rules.py, docs/design.md section 5)
PASS_SHARE = 0.1


def _f(x):
    return struct.field(default=x)


@struct.dataclass
class Scene:
    obstacle_x: jax.Array = _f(60.0)   # [m] obstacle centre X
    obstacle_y: jax.Array = _f(0.0)    # [m] obstacle centre Y
    obstacle_length: jax.Array = _f(4.5)  # [m] obstacle box length (for clearance metrics)
    obstacle_width: jax.Array = _f(1.8)   # [m] obstacle box width
    lane_y: jax.Array = _f(0.0)        # [m] Y_c, centre of the ego lane
    edge_right: jax.Array = _f(-1.75)  # [m] right road edge
    edge_left: jax.Array = _f(5.25)    # [m] left road edge
    a_obs: jax.Array = _f(0.35)        # [-] A_o, obstacle peak (fields are dimensionless)
    # [m] obstacle field longitudinal spread: 2 sigma_x = the paper's 50 m safety distance.
    # 20 m gave a reference whose peak lateral acceleration (10.3 m/s^2) exceeds what a
    # dry road gives (0.85 g = 8.3); 25 m asks 7.5 (sim/mpc_weights.py prints it)
    sigma_x: jax.Array = _f(25.0)
    sigma_y: jax.Array = _f(1.2)       # [m] obstacle field lateral spread
    a_lane: jax.Array = _f(-0.25)      # [-] A_l < 0: a valley that keeps the ego lane
    sigma_lane: jax.Array = _f(2.0)    # [m] lane field spread
    a_road: jax.Array = _f(0.01)       # [m^2] A_r, road-edge barrier
    gamma_v: jax.Array = _f(0.1)       # [s/m^2] slope scale of the velocity field
    v_desired: jax.Array = _f(25.0)    # [m/s] v_d (> v_x, so the field pulls forward)
    # [m/s^2] the reference's lateral acceleration bound: its heading turns at most at
    # a_lat_max / v_x (``local_path``); ``for_speed`` sets it from the friction the
    # planner assumes
    a_lat_max: jax.Array = _f(ACCEL_SHARE * MU_NOMINAL * G)
    car_half_width: jax.Array = _f(0.925)  # [m] the car's half width, for the edge bound
    car_half_length: jax.Array = _f(2.45)  # [m] the car's half length (``pass_heading``)
    # [m] lateral clearance beyond both half widths the latest-pass rule aims for
    pass_margin: jax.Array = _f(0.3)
    # [-] share of the approach's lateral-acceleration bound that rule plans with
    # (``pass_heading``; inf switches the rule off)
    pass_share: jax.Array = _f(PASS_SHARE)
    # [s] how far ahead the road-edge bound looks for its friction (``turn``)
    edge_look_s: jax.Array = _f(EDGE_LOOK_S)
    # the friction map the planner knows (``params.RoadParams``; None: it assumes the
    # friction behind ``a_lat_max`` everywhere). With a map, the bound at a point is
    # ACCEL_SHARE g times the lowest friction the next LOOK_S seconds of road ahead
    # (``friction_ahead``), so a path is gentle before and over a low-friction patch
    plan_road: object = struct.field(default=None)


def potential(scene: Scene, x, y, vx):
    """P_T at (x, y) [m] for the ego speed vx [m/s] (eq. 8)."""
    po = scene.a_obs * jnp.exp(-(x - scene.obstacle_x) ** 2 / (2 * scene.sigma_x**2)
                               - (y - scene.obstacle_y) ** 2 / (2 * scene.sigma_y**2))
    pl = scene.a_lane * jnp.exp(-(y - scene.lane_y) ** 2 / (2 * scene.sigma_lane**2))
    pr = scene.a_road * (1.0 / (y - scene.edge_right) ** 2 + 1.0 / (y - scene.edge_left) ** 2)
    pv = scene.gamma_v * (vx - scene.v_desired) * x
    return po + pl + pr + pv


def force(scene: Scene, x, y, vx):
    """(F_X, F_Y) = -grad P_T (eq. 9-10)."""
    gx, gy = jax.grad(potential, argnums=(1, 2))(scene, x, y, vx)
    return -gx, -gy


def heading(scene: Scene, x, y, vx):
    """[rad] reference yaw angle along the force (eq. 11)."""
    fx, fy = force(scene, x, y, vx)
    return jnp.arctan2(fy, fx)


#: [s] how far ahead a planner that knows the friction map looks (``friction_ahead``)
LOOK_S = 1.0


def friction_ahead(road, x, y, vx, look_s=LOOK_S, half_track=0.9, n=9):
    """[-] the lowest friction over the next ``look_s`` seconds of road at speed vx from
    (x, y): the mean of the two wheel tracks (y +- half_track), at ``n`` points ahead."""
    xs = x + jnp.maximum(vx, 0.1) * look_s * jnp.linspace(0.0, 1.0, n)
    mu = 0.5 * (road_mod.friction(road, xs, y - half_track)
                + road_mod.friction(road, xs, y + half_track))
    return jnp.min(mu)


def lateral_bound(scene: Scene, x, y, vx, a_lat=None, look_s=LOOK_S, n=9):
    """[m/s^2] the reference's lateral-acceleration bound at (x, y): ``a_lat`` where
    given (e.g. from a friction estimate), else ``a_lat_max``, or with a known friction
    map ACCEL_SHARE g ``friction_ahead`` over the next ``look_s`` seconds (``n``
    samples; the turn-rate bound's 1 s by default, longer windows for the latest-pass
    rule and the edge bound)."""
    if a_lat is not None:
        return a_lat
    if scene.plan_road is None:
        return scene.a_lat_max
    return ACCEL_SHARE * G * friction_ahead(scene.plan_road, x, y, vx, look_s, n=n)


def _pass_side(scene: Scene):
    """+1 (left) or -1: the side with more room between obstacle and road edge (the left
    in the default layout, as the field passes), and the offset h beyond the obstacle's
    centre line that clears it by ``pass_margin``."""
    room_l = scene.edge_left - (scene.obstacle_y + 0.5 * scene.obstacle_width)
    room_r = (scene.obstacle_y - 0.5 * scene.obstacle_width) - scene.edge_right
    h = 0.5 * scene.obstacle_width + scene.car_half_width + scene.pass_margin
    return jnp.where(room_l >= room_r, 1.0, -1.0), h


def pass_heading(scene: Scene, x, y, vx, a_app):
    """[rad] the least heading toward the passing side that still clears the obstacle.

    In the passing side's coordinate y' = side (y - obstacle_y) (``_pass_side``) the
    centre must reach h = obstacle half width + car half width + ``pass_margin`` by the
    time t = d / vx its box reaches the obstacle box (d the gap in X). Planning to use
    only the share k = ``pass_share`` of the approach's lateral acceleration ``a_app``,
    the lateral speed it needs now is v = (h - y' - k a_app t^2 / 2) / t; the heading is
    asin(v / vx) toward the passing side (v / vx capped at 0.99, which keeps its gradient
    finite). While the boxes overlap in X and y' < h, the heading is at least 0: no
    lateral speed toward the obstacle. Returns (side, heading): side +1 (left) or -1,
    heading in that side's sense, -pi/2 where nothing is needed (v <= 0, the obstacle
    behind the car or already cleared, or ``pass_share`` inf: the rule off)."""
    vxs = jnp.maximum(vx, 0.1)
    side, h = _pass_side(scene)
    yo = side * (y - scene.obstacle_y)
    d = scene.obstacle_x - 0.5 * scene.obstacle_length - scene.car_half_length - x
    t = jnp.maximum(d, 0.0) / vxs
    on = jnp.isfinite(scene.pass_share)        # inf: the rule off (no inf * 0 below)
    k = jnp.where(on, scene.pass_share, 1.0)
    v = (h - yo - 0.5 * k * a_app * t * t) / jnp.maximum(t, 1e-3)
    need = on & (d > 0.0) & (yo < h) & (v > 0.0)
    beside = on & (d <= 0.0) & (d > -scene.obstacle_length - 2.0 * scene.car_half_length) & (
        yo < h)
    least = jnp.where(beside, 0.0, -0.5 * jnp.pi)
    return side, jnp.where(need, jnp.arcsin(jnp.clip(v / vxs, 0.0, 0.99)), least)


#: friction samples along the approach (``_approach_bound``): 6 m apart at 100 m, against
#: patches of 20 m and more in the sweep (each sample is evaluated at every step of every
#: MPC horizon: the planner's friction look-ups are a large part of the loop's cost)
APPROACH_SAMPLES = 17


def _approach_bound(scene: Scene, x, y, vx, a_lat):
    """[m/s^2] ``lateral_bound`` over the rest of the approach to the obstacle: with a
    known friction map, from the lowest friction from x to the obstacle under the car's
    wheel tracks now (not over the band the pass will cross)."""
    t = jnp.maximum(scene.obstacle_x - x, 0.0) / jnp.maximum(vx, 0.1)
    return lateral_bound(scene, x, y, vx, a_lat, look_s=t, n=APPROACH_SAMPLES)


def turn(scene: Scene, phi, x, y, vx, dt, a_lat=None):
    """The planner's heading after ``dt`` [s]: ``phi`` turned toward the field's heading
    at (x, y) by at most ``a / vx * dt``, a = ``lateral_bound`` (a path along it asks at
    most a of lateral acceleration at speed vx).

    Beyond the field (docs/design.md section 5), the target heading is at least
    ``pass_heading``'s toward the passing side (a field that reacts late, e.g. on ice or
    at speed with the obstacle near, still leaves the car time to pass), and never
    toward a road edge faster than the car could still stop its lateral motion before
    its side reaches the edge, with the friction of the next ``edge_look_s`` seconds."""
    target = heading(scene, x, y, vx)
    a = lateral_bound(scene, x, y, vx, a_lat)
    side, least = pass_heading(scene, x, y, vx, _approach_bound(scene, x, y, vx, a_lat))
    target = jnp.where(side > 0, jnp.maximum(target, least), jnp.minimum(target, -least))
    # (v sin phi)^2 <= 2 a_edge room (a_edge = a without a friction map)
    a_edge = jnp.minimum(a, lateral_bound(scene, x, y, vx, a_lat, scene.edge_look_s, n=17))
    vxs = jnp.maximum(vx, 0.1)
    room_l = jnp.maximum(scene.edge_left - scene.car_half_width - y, 0.0)
    room_r = jnp.maximum(y - scene.edge_right - scene.car_half_width, 0.0)
    up = jnp.arcsin(jnp.minimum(jnp.sqrt(2.0 * a_edge * room_l) / vxs, 1.0))
    lo = -jnp.arcsin(jnp.minimum(jnp.sqrt(2.0 * a_edge * room_r) / vxs, 1.0))
    target = jnp.clip(target, lo, up)
    err = jnp.arctan2(jnp.sin(target - phi), jnp.cos(target - phi))
    lim = a / jnp.maximum(vx, 0.1) * dt
    return phi + jnp.clip(err, -lim, lim)


def local_path(scene: Scene, x0, y0, vx, n: int, dt, phi0=0.0, a_lat=None):
    """Reference (phi, Y) over the next ``n`` steps of ``dt`` [s] from (x0, y0) (eq. 12),
    starting at heading ``phi0`` [rad] (the planner's heading, ``turn``); ``a_lat``
    overrides the lateral-acceleration bound (``lateral_bound``).

    Each step turns the heading toward the field's (eq. 11) within the lateral
    acceleration bound (``turn``), then moves along it at the current speed.

    Returns:
      phi: (n,) [rad] reference yaw angles over steps 1..n.
      y: (n,) [m] reference lateral positions at the end of steps 1..n.
      x: (n,) [m] their X positions.
    """
    vx = jnp.maximum(vx, 0.1)

    def body(c, _):
        x, y, phi = c
        phi = turn(scene, phi, x, y, vx, dt, a_lat)
        x, y = x + vx * jnp.cos(phi) * dt, y + vx * jnp.sin(phi) * dt
        return (x, y, phi), (phi, y, x)

    init = (jnp.asarray(x0), jnp.asarray(y0), jnp.asarray(phi0, jnp.result_type(x0, float)))
    _, (phi, y, x) = jax.lax.scan(body, init, None, length=n)
    return phi, y, x


def global_path(scene: Scene, x0, y0, vx, seconds, dt=0.01, phi0=0.0):
    """The whole reference path from the start, for plots and departure metrics."""
    n = int(round(seconds / dt))
    return local_path(scene, x0, y0, vx, n, dt, phi0)


#: [s] the obstacle field's longitudinal spread in time: sigma_x = TAU_X v (25 m at
#: 80 km/h, where 2 sigma_x is the paper's 50 m safety distance)
TAU_X = 1.125
#: v_d = (1 + LEAD) v: the paper's 25 m/s at 80 km/h; the velocity field's forward pull
#: gamma_v (v_d - v_x) then scales with the speed, so the field's path scales with it
LEAD = 0.125
def for_speed(speed, mu_plan=MU_NOMINAL, **fields) -> Scene:
    """The scene for a car planned to drive at ``speed`` [m/s] on a road whose friction
    it takes to be ``mu_plan``: sigma_x = TAU_X speed, v_d = (1 + LEAD) speed,
    a_lat_max = ACCEL_SHARE mu_plan g; ``fields`` set the rest (e.g. ``obstacle_x``, or
    ``plan_road`` for a planner that knows the friction map)."""
    speed = jnp.asarray(speed, jnp.result_type(float))
    return Scene(sigma_x=TAU_X * speed, v_desired=(1.0 + LEAD) * speed,
                 a_lat_max=ACCEL_SHARE * jnp.asarray(mu_plan, speed.dtype) * G, **fields)
