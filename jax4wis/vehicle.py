"""The 4WISD truth plant: f(params, road, state, command) -> d state / dt.

Stands in for CarSim (docs/design.md section 3). Degrees of freedom:

* planar motion of the car: X, Y, yaw psi; body-frame velocities vx, vy, yaw rate r;
* roll phi and pitch theta of the sprung mass about ground-level axes, on corner
  springs, dampers and anti-roll bars (so roll rate, pitch rate, roll angle exist
  for the IMU, and the wheel loads follow from the body motion);
* four wheel spins omega_i driven by the in-wheel motor torques;
* lagged tire slips alpha_i, kappa_i (relaxation lengths, see ``tire.py``);
* actuator states: steer angles delta_i (first-order lag, rate and angle limits)
  and motor torques T_i (first-order lag, torque limit);
* the acceleration the unsprung masses' load transfer follows (first-order lag
  ``tau_unsprung`` of the acceleration of O; see "Wheel loads").

Body equations. With w = (vx, vy, r, p, q) (p = d phi/dt, q = d theta/dt), the
sprung CG sits at (h theta, -h phi, h) from the reference point O on the ground
under the static CG (small-angle kinematics, h = ``params.h_s``). Its velocity
in the yaw frame is (a, b) with

    a = vx + h (q + r phi),     b = vy + h (r theta - p),

and the kinetic energy is
    T = 1/2 m_u (vx^2 + vy^2) + 1/2 m_s (a^2 + b^2) + 1/2 Iz r^2 + 1/2 Ixx p^2 + 1/2 Iyy q^2.
The planar part obeys Kirchhoff's equations in the yaw frame (d P/dt + r x P = F,
dH/dt + V x P = Mz, P = dT/dV, H = dT/dr) and roll and pitch obey Lagrange's,
with potential V = 1/2 sum k_i z_i^2 + 1/2 (k_arbf + k_arbr) phi^2
+ m_s g h (cos phi cos theta - 1), z_i = y_i phi - x_i theta. Written out this
is M(phi, theta) dw/dt = g(w, phi, theta, F), a 5x5 SPD system solved by an
unrolled Cholesky. Without tires and dampers it conserves T + V exactly (a test
checks this), so the coupling terms are consistent rather than copied.

Forces: the tire forces (wheel frame) are rotated by delta_i into body axes; the
yaw moment of wheel i is ``x_i Fy_b - y_i Fx_b`` (docs/design.md section 1); drag acts
along x at O. Sums are taken in left/right pairs so a mirror-symmetric state gives
exactly zero lateral force, yaw moment and roll moment.

Wheel loads. The suspension's corner loads static - k_i z_i - c_i dz_i/dt -+ k_arb phi / t_w
sum to m g; the unsprung masses, which ride on the road at the wheel-centre height R
rather than on the springs, add their own transfer (``unsprung_transfer``: 2 m_unsprung
R a_y / t per axle, 4 m_unsprung R a_x / L between the axles), so that the whole car's
transfer is m h_cg a (m h_cg = m_s h + 4 m_unsprung R). The acceleration that transfer
follows is a state, the acceleration of O lagged by ``tau_unsprung`` (10 ms, about the
wheel-hop mode's response through the tires' vertical compliance): taken
instantaneously it would close an algebraic loop (loads -> tire forces ->
acceleration -> loads) that costs a second tire evaluation per stage to solve. In
steady and quasi-steady states it is the acceleration itself. A wheel whose load would
be negative leaves the road (``lift_off``): the body rises by the quasi-static heave
at which the wheels left on the road carry m g, so the tire loads, >= 0, always sum
to m g, and the roll and pitch equations take the generalised forces of what each
corner's suspension then carries, Fz_i - (unsprung transfer)_i - static_i.
IMU accelerations are the total external force over the mass.
Wheel spin: Iw d omega_i/dt = T_i - R_e Fx_i - f_rr Fz_i R_e tanh(omega_i / omega_rr).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis import road as road_lib
from jax4wis import tire as tire_lib
from jax4wis.params import RoadParams, VehicleParams

_V_DRAG = 0.1  # [m/s] drag uses vx * sqrt(vx^2 + _V_DRAG^2), a smooth vx |vx|


@struct.dataclass
class VehicleState:
    x: jax.Array           # [m] global X of O (ground point under the static CG)
    y: jax.Array           # [m] global Y of O
    psi: jax.Array         # [rad] yaw angle
    vx: jax.Array          # [m/s] longitudinal velocity of O, body axes
    vy: jax.Array          # [m/s] lateral velocity of O, body axes
    r: jax.Array           # [rad/s] yaw rate
    roll: jax.Array        # [rad] roll angle phi (positive: right side down)
    pitch: jax.Array       # [rad] pitch angle theta (positive: nose down)
    roll_rate: jax.Array   # [rad/s] d phi / dt
    pitch_rate: jax.Array  # [rad/s] d theta / dt
    omega: jax.Array       # (4,) [rad/s] wheel spin speeds, WHEELS order
    kappa: jax.Array       # (4,) [-] lagged longitudinal slip
    alpha: jax.Array       # (4,) [-] lagged lateral slip (paper sign)
    delta: jax.Array       # (4,) [rad] actual road-wheel steer angles
    torque: jax.Array      # (4,) [N m] actual motor torques
    unsprung_ax: jax.Array  # [m/s^2] acceleration of O along x (yaw frame), lagged by
    unsprung_ay: jax.Array  # [m/s^2] ... and along y: what the unsprung transfer follows


class Command(NamedTuple):
    steer: jax.Array   # (4,) [rad] commanded road-wheel steer angles, WHEELS order
    torque: jax.Array  # (4,) [N m] commanded in-wheel motor torques


class Outputs(NamedTuple):
    fx: jax.Array       # (4,) [N] longitudinal tire force, wheel frame
    fy: jax.Array       # (4,) [N] lateral tire force, wheel frame
    fz: jax.Array       # (4,) [N] vertical wheel load (>= 0)
    mu: jax.Array       # (4,) [-] road friction under each tire
    ax: jax.Array       # [m/s^2] longitudinal acceleration (specific force), body axes
    ay: jax.Array       # [m/s^2] lateral acceleration (specific force), body axes
    yaw_moment: jax.Array  # [N m] yaw moment of all tire forces about O


def initial_state(params: VehicleParams, speed, x=0.0, y=0.0, psi=0.0) -> VehicleState:
    """Straight running at ``speed`` [m/s]: wheels rolling, body level, actuators at rest."""
    speed = jnp.asarray(speed, dtype=jnp.result_type(float))
    z = jnp.zeros_like(speed)
    z4 = jnp.zeros(speed.shape + (4,), speed.dtype)
    return VehicleState(
        x=z + x, y=z + y, psi=z + psi, vx=speed, vy=z, r=z, roll=z, pitch=z,
        roll_rate=z, pitch_rate=z, omega=z4 + (speed / params.r_eff)[..., None],
        kappa=z4, alpha=z4, delta=z4, torque=z4, unsprung_ax=z, unsprung_ay=z)


def _pairs(v):
    """Front pair sum, rear pair sum, front L-R difference, rear L-R difference."""
    return v[..., 0] + v[..., 1], v[..., 2] + v[..., 3], v[..., 0] - v[..., 1], v[..., 2] - v[..., 3]


def wheel_loads(params: VehicleParams, s: VehicleState):
    """(4,) [N] corner loads of the suspension: static load minus spring, damper and bar
    forces, before any wheel lifts (they sum to m g and may be negative)."""
    xw, yw = params.wheel_x, params.wheel_y
    z = yw * s.roll[..., None] - xw * s.pitch[..., None]
    zd = yw * s.roll_rate[..., None] - xw * s.pitch_rate[..., None]
    k_bar = jnp.stack([params.k_arb_f, params.k_arb_f, params.k_arb_r, params.k_arb_r], -1)
    side = jnp.asarray([1.0, -1.0, 1.0, -1.0], z.dtype)
    dfz = -(params.spring_rate * z + params.damper_rate * zd) - side * k_bar * (
        s.roll[..., None] / params.track)
    return params.fz_static + dfz


def lift_off(params: VehicleParams, loads):
    """(4,) [N] tire loads >= 0 that sum to m g: the wheels whose ``loads`` would be
    negative leave the road.

    ``loads`` must sum to m g (as ``wheel_loads`` do, plus any transfer that sums to
    zero). The body rises by the quasi-static heave h >= 0 (no heave inertia) at which
    the wheels still on the road carry the weight: every corner spring unloads by k_i h
    and sum_i max(loads_i - k_i h, 0) = m g. The left side is convex and decreasing in
    h, the maximum of the lines sum_{i in S} (loads_i - k_i h) - m g over the sets S of
    wheels on the road, so its root is the largest of their roots,
    (sum_S loads_i - m g) / sum_S k_i = -(sum of the loads of the wheels off) / sum_S k_i;
    with every wheel down it is 0 and the loads are unchanged.
    """
    k = params.spring_rate
    a = [loads[..., i] for i in range(4)]
    kw = [k[..., i] for i in range(4)]
    k_all = kw[0] + kw[1] + kw[2] + kw[3]
    h = jnp.zeros_like(a[0])
    for i in range(4):
        h = jnp.maximum(h, -a[i] * (1.0 / (k_all - kw[i])))  # wheel i off
        h = jnp.maximum(h, (a[i] - params.mass * params.g) * (1.0 / kw[i]))  # only i on
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):  # wheels i and j off
        h = jnp.maximum(h, -(a[i] + a[j]) * (1.0 / (k_all - kw[i] - kw[j])))
    return jnp.maximum(loads - k * h[..., None], 0.0)


def unsprung_transfer(params: VehicleParams, ax, ay):
    """(4,) [N] load transfer of the unsprung masses, which ride on the road at the
    wheel-centre height R (``r_unloaded``) rather than on the springs.

    Each axle's 2 m_unsprung accelerating at (ax, ay) [m/s^2] (those of O) moves
    2 m_unsprung R ay / t from its inner to its outer wheel, and the four together move
    4 m_unsprung R ax / L between the axles, half per wheel; with the sprung mass's
    m_s h_s through the springs this makes the whole car's m h_cg.
    """
    c = 2.0 * params.m_unsprung * params.r_unloaded
    lat = c * ay / params.track
    lon = c * ax / params.wheelbase
    return jnp.stack([-lon - lat, -lon + lat, lon - lat, lon + lat], axis=-1)


def _materialize(x):
    """Identity that XLA:CPU computes once and stores.

    XLA:CPU fuses an elementwise producer into each of its consumers, recomputing
    it there; for the trig and tire values, which feed dozens of consumers, that
    multiplied the sines per RK4 step (docs/performance.md). A reduction is never fused
    into its consumers, so summing over a size-2 axis materialises the value.
    (``lax.optimization_barrier`` is removed by XLA:CPU before fusion.)
    """
    return jnp.sum(jnp.stack([x, jnp.zeros_like(x)], axis=-1), axis=-1)


def _solve_spd(m, g):
    """Solve M w = g for a symmetric positive-definite M given as nested lists.

    Unrolled Cholesky so that under vmap it is elementwise work XLA can fuse
    (a batched LAPACK call per RK4 stage would not be).
    """
    n = len(g)
    ell = [[None] * n for _ in range(n)]
    for j in range(n):
        acc = m[j][j]
        for k in range(j):
            acc = acc - ell[j][k] * ell[j][k]
        ell[j][j] = jnp.sqrt(acc)
        inv = 1.0 / ell[j][j]
        for i in range(j + 1, n):
            acc = m[i][j]
            for k in range(j):
                acc = acc - ell[i][k] * ell[j][k]
            ell[i][j] = acc * inv
    y = [None] * n
    for i in range(n):
        acc = g[i]
        for k in range(i):
            acc = acc - ell[i][k] * y[k]
        y[i] = acc / ell[i][i]
    w = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - ell[k][i] * w[k]
        w[i] = acc / ell[i][i]
    return w


def evaluate(params: VehicleParams, road: RoadParams, s: VehicleState, cmd: Command):
    """State derivative and outputs at one instant. Returns (VehicleState rates, Outputs)."""
    p, tp = params, params.tire
    xw, yw = p.wheel_x, p.wheel_y
    cd, sd = _materialize(jnp.cos(s.delta)), _materialize(jnp.sin(s.delta))
    # contact-point velocities: body axes, then wheel frame
    vbx = s.vx[..., None] - s.r[..., None] * yw
    vby = s.vy[..., None] + s.r[..., None] * xw
    v_cx = cd * vbx + sd * vby
    v_cy = -sd * vbx + cd * vby
    # friction under each contact patch
    cpsi, spsi = _materialize(jnp.cos(s.psi)), _materialize(jnp.sin(s.psi))
    mu = road_lib.friction(road, s.x[..., None] + xw * cpsi[..., None] - yw * spsi[..., None],
                           s.y[..., None] + xw * spsi[..., None] + yw * cpsi[..., None])
    # loads: suspension plus the unsprung masses' transfer, wheels off the road
    transfer = unsprung_transfer(p, s.unsprung_ax, s.unsprung_ay)
    fz = _materialize(lift_off(p, wheel_loads(p, s) + transfer))
    fx, fy = tire_lib.forces(tp, s.alpha, s.kappa, fz, mu)
    fx, fy = _materialize(fx), _materialize(fy)
    fxb = cd * fx - sd * fy
    fyb = sd * fx + cd * fy
    fx_f, fx_r, fx_fd, fx_rd = _pairs(fxb)
    fy_f, fy_r, _, _ = _pairs(fyb)
    drag = 0.5 * p.rho_air * p.cd_area * s.vx * jnp.sqrt(s.vx * s.vx + _V_DRAG**2)
    f_x = (fx_f + fx_r) - drag
    f_y = fy_f + fy_r
    m_z = p.lf * fy_f - p.lr * fy_r - 0.5 * p.track * (fx_fd + fx_rd)
    # generalised forces of the suspension on roll and pitch: what each corner's
    # suspension carries beyond its static load (the tire load less the unsprung
    # masses' own transfer; all of it for a wheel off the road)
    q_f, q_r, q_fd, q_rd = _pairs(fz - transfer - p.fz_static)
    m_roll = 0.5 * p.track * (q_fd + q_rd)
    m_pitch = -(p.lf * q_f - p.lr * q_r)

    # body: M(phi, theta) dw/dt = g
    u, v, r, pr, qr = s.vx, s.vy, s.r, s.roll_rate, s.pitch_rate
    phi, th = s.roll, s.pitch
    h, ms, mu_ = p.h_s, p.m_sprung, 4.0 * p.m_unsprung
    a = u + h * (qr + r * phi)
    b = v + h * (r * th - pr)
    pu = mu_ * u + ms * a
    pv = mu_ * v + ms * b
    gms = ms * p.g * h
    g = [
        f_x + r * pv - ms * h * r * pr,
        f_y - r * pu - ms * h * r * qr,
        m_z - (u * pv - v * pu) - ms * h * (h * r * pr * phi + a * pr + h * r * qr * th + b * qr),
        ms * h * r * a + ms * h * h * r * qr + m_roll + gms * jnp.sin(phi) * jnp.cos(th),
        ms * h * r * b - ms * h * h * r * pr + m_pitch + gms * jnp.cos(phi) * jnp.sin(th),
    ]
    msh, msh2 = ms * h, ms * h * h
    zero = jnp.zeros_like(u)
    m = p.mass + zero
    mat = [
        [m, zero, msh * phi, zero, msh + zero],
        [zero, m, msh * th, -msh + zero, zero],
        [msh * phi, msh * th, p.iz + msh2 * (phi * phi + th * th), -msh2 * th, msh2 * phi],
        [zero, -msh + zero, -msh2 * th, p.ixx_s + msh2 + zero, zero],
        [msh + zero, zero, msh2 * phi, zero, p.iyy_s + msh2 + zero],
    ]
    du, dv, dr, dp, dq = _solve_spd(mat, g)

    # wheels, slips, actuators
    m_rr = p.f_rr * fz * p.r_eff * jnp.tanh(s.omega / p.omega_rr)
    domega = (s.torque - p.r_eff * fx - m_rr) / p.iw
    dalpha, dkappa = tire_lib.slip_rates(tp, s.alpha, s.kappa, v_cx, v_cy, s.omega * p.r_eff)
    smax, rmax, tmax = p.steer_max, p.steer_rate_max, p.torque_max
    target = jnp.clip(cmd.steer, -smax, smax)
    ddelta = jnp.clip((target - s.delta) / p.tau_steer, -rmax, rmax)
    dtorque = (jnp.clip(cmd.torque, -tmax, tmax) - s.torque) / p.tau_motor

    rates = VehicleState(
        x=u * cpsi - v * spsi, y=u * spsi + v * cpsi,
        psi=r, vx=du, vy=dv, r=dr, roll=pr, pitch=qr, roll_rate=dp, pitch_rate=dq,
        omega=domega, kappa=dkappa, alpha=dalpha, delta=ddelta, torque=dtorque,
        unsprung_ax=(du - r * v - s.unsprung_ax) / p.tau_unsprung,
        unsprung_ay=(dv + r * u - s.unsprung_ay) / p.tau_unsprung)
    out = Outputs(fx=fx, fy=fy, fz=fz, mu=mu, ax=f_x / p.mass, ay=f_y / p.mass, yaw_moment=m_z)
    return rates, out


def derivative(params: VehicleParams, road: RoadParams, s: VehicleState, cmd: Command):
    """d state / dt (a VehicleState of rates)."""
    return evaluate(params, road, s, cmd)[0]


def outputs(params: VehicleParams, road: RoadParams, s: VehicleState, cmd: Command) -> Outputs:
    """Tire forces, loads, friction and accelerations at a state."""
    return evaluate(params, road, s, cmd)[1]


def energy(params: VehicleParams, s: VehicleState):
    """[J] kinetic energy of body and wheels plus suspension and gravity potential.

    The tire's relaxation store (energy in the lagged slips) is not included.
    """
    p = params
    h, ms, mu_ = p.h_s, p.m_sprung, 4.0 * p.m_unsprung
    a = s.vx + h * (s.pitch_rate + s.r * s.roll)
    b = s.vy + h * (s.r * s.pitch - s.roll_rate)
    kin = (0.5 * mu_ * (s.vx**2 + s.vy**2) + 0.5 * ms * (a * a + b * b) + 0.5 * p.iz * s.r**2
           + 0.5 * p.ixx_s * s.roll_rate**2 + 0.5 * p.iyy_s * s.pitch_rate**2
           + 0.5 * p.iw * jnp.sum(s.omega**2, axis=-1))
    z = p.wheel_y * s.roll[..., None] - p.wheel_x * s.pitch[..., None]
    pot = (0.5 * jnp.sum(p.spring_rate * z * z, axis=-1)
           + 0.5 * (p.k_arb_f + p.k_arb_r) * s.roll**2
           + ms * p.g * h * (jnp.cos(s.roll) * jnp.cos(s.pitch) - 1.0))
    return kin + pot
