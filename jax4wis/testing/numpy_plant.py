"""Independent NumPy implementation of the 4WISD truth plant.

A second implementation of the equations documented in ``jax4wis.vehicle``,
``jax4wis.tire`` and ``jax4wis.road``, written from their docstrings without
importing those modules (only :mod:`jax4wis.params` is read, to turn a
parameter pytree into plain NumPy values). It serves two purposes:

* a correctness reference for the JAX plant in tests;
* the "per-step NumPy" baseline of the benchmarks (:func:`rollout` is a plain
  Python loop over time, vectorised over the batch only).

Where the JAX plant writes the body equations out term by term and solves them
by an unrolled Cholesky, this module builds the mass matrix from the kinetic
energy, M = dT^2/dw^2 as a sum of outer products of velocity Jacobians, takes the
velocity-dependent terms from the generic form of Kirchhoff's and Lagrange's
equations (d(M w)/dt = M dw/dt + dM/dt w), the generalised suspension forces by
virtual work from what each corner's suspension carries, and solves with
``np.linalg.solve`` (LAPACK LU). The tire's peak inputs come from bisection (the JAX
tire uses Newton's method), the heave of a car with a wheel off the road from
iterating on the set of wheels in contact (the JAX plant takes the largest root over
subsets of wheels), and the unsprung masses' load transfer from per-axle moment
balances.

Layouts (wheel order FL, FR, RL, RR everywhere):

* state ``x``: (B, 32), columns x, y, psi, vx, vy, r, roll, pitch, roll_rate,
  pitch_rate, omega[4], kappa[4], alpha[4], delta[4], torque[4], unsprung_ax,
  unsprung_ay (the fields of ``jax4wis.vehicle.VehicleState`` in order; see
  :func:`state_to_flat`);
* command ``u``: (B, 8), columns steer[4] [rad], torque[4] [N m].

The computation dtype follows the state: float32 and float64 both work.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jax4wis.params import RoadParams, VehicleParams

N_STATE = 32
N_CMD = 8

# state columns
X, Y, PSI, VX, VY, R, ROLL, PITCH, ROLL_RATE, PITCH_RATE = range(10)
OMEGA = slice(10, 14)
KAPPA = slice(14, 18)
ALPHA = slice(18, 22)
DELTA = slice(22, 26)
TORQUE = slice(26, 30)
UNSPRUNG_AX, UNSPRUNG_AY = 30, 31
# command columns
CMD_STEER = slice(0, 4)
CMD_TORQUE = slice(4, 8)

_STATE_FIELDS = ("x", "y", "psi", "vx", "vy", "r", "roll", "pitch", "roll_rate", "pitch_rate",
                 "omega", "kappa", "alpha", "delta", "torque", "unsprung_ax", "unsprung_ay")
_WHEEL_FIELDS = ("omega", "kappa", "alpha", "delta", "torque")  # (4,) each
# VehicleState field name -> its columns of the flat state
STATE_COLUMNS = {}
_col = 0
for _name in _STATE_FIELDS:
    _n = 4 if _name in _WHEEL_FIELDS else 1
    STATE_COLUMNS[_name] = slice(_col, _col + _n)
    _col += _n
assert _col == N_STATE
del _col, _name, _n

V_DRAG = 0.1    # [m/s] drag is 1/2 rho CdA vx sqrt(vx^2 + V_DRAG^2), a smooth vx |vx|
EPS_D = 1e-3    # [N] added to C D in B = K / (C D + EPS_D): finite B at zero load
EPS_S = 1e-6    # [-] combined normalised slip sqrt(s_x^2 + s_y^2 + EPS_S^2): finite F / s at 0

_VEHICLE_FIELDS = ("mass", "iz", "iw", "track", "lf", "lr", "r_unloaded", "r_eff", "h_cg",
                   "m_unsprung", "ixx_s", "iyy_s", "ride_freq", "ride_damping", "k_arb_f",
                   "k_arb_r", "f_rr", "cd_area", "rho_air", "g", "steer_max", "steer_rate_max",
                   "tau_steer", "torque_max", "tau_motor", "omega_rr", "tau_unsprung")
_TIRE_FIELDS = ("ky_a", "ky_b", "c_y", "e_y", "kx", "c_x", "e_x", "fz0", "pdy2", "pdx2",
                "sigma_y", "sigma_x", "v_low")
_ROAD_FIELDS = ("mu_base", "patch_mu", "patch_x0", "patch_x1", "patch_y0", "patch_y1", "edge")


@dataclasses.dataclass(frozen=True)
class NumpyParams:
    """Plant, tire and road parameters as NumPy values of one dtype.

    Scalars are 0-d arrays, per-wheel quantities (4,) arrays in wheel order and
    road patches (K,) arrays. Build with :meth:`from_params`. Besides the raw
    fields of ``VehicleParams``, ``TireParams`` and ``RoadParams`` (same names,
    SI units) it holds derived quantities, computed here from the raw fields:

    Attributes:
      vehicle: dict name -> () raw ``VehicleParams`` fields.
      tire: dict name -> () raw ``TireParams`` fields.
      road: dict name -> () or (K,) raw ``RoadParams`` fields.
      wheel_x: (4,) [m] wheel x positions from O (lf front, -lr rear).
      wheel_y: (4,) [m] wheel y positions from O (+t/2 left, -t/2 right).
      m_s: () [kg] sprung mass (mass - 4 m_unsprung).
      m_u: () [kg] total unsprung mass (4 m_unsprung).
      h: () [m] sprung CG height above the ground-level roll/pitch axes.
      fz_static: (4,) [N] static wheel loads (m g lr / 2L front, m g lf / 2L rear).
      k_spring: (4,) [N/m] corner spring rates, corner sprung mass x (2 pi f)^2.
      c_damp: (4,) [N s/m] corner damper rates, 2 zeta (2 pi f) x corner sprung mass.
      k_bar: (4,) [N m/rad] anti-roll-bar rate of each wheel's axle.
      side: (4,) [-] +1 on the left wheels, -1 on the right.
      x_peak_x, x_peak_y: () [-] Magic Formula input B s at the peak of the longitudinal
        and lateral pure-slip curves (see :func:`peak_input`).
    """

    vehicle: dict
    tire: dict
    road: dict
    wheel_x: np.ndarray
    wheel_y: np.ndarray
    m_s: np.ndarray
    m_u: np.ndarray
    h: np.ndarray
    fz_static: np.ndarray
    k_spring: np.ndarray
    c_damp: np.ndarray
    k_bar: np.ndarray
    side: np.ndarray
    x_peak_x: np.ndarray
    x_peak_y: np.ndarray

    @property
    def dtype(self):
        """The NumPy dtype of every value."""
        return self.m_s.dtype

    @staticmethod
    def from_params(vehicle_params: VehicleParams, road_params: RoadParams = RoadParams(),
                    dtype=np.float64) -> "NumpyParams":
        """Read parameter pytrees into NumPy.

        Args:
          vehicle_params: vehicle (and tire) parameters; every field must be a scalar
            (no parameter batches).
          road_params: friction map.
          dtype: NumPy float dtype of every value. Derived quantities are computed in
            float64 from the raw fields, then cast.
        """
        def scalar(obj, name, prefix):
            v = np.asarray(getattr(obj, name), np.float64)
            if v.ndim != 0:
                raise ValueError(f"{prefix}{name}: NumpyParams needs scalars, got shape {v.shape}")
            return v

        veh = {n: scalar(vehicle_params, n, "") for n in _VEHICLE_FIELDS}
        tire = {n: scalar(vehicle_params.tire, n, "tire.") for n in _TIRE_FIELDS}
        road = {n: np.asarray(getattr(road_params, n), np.float64) for n in _ROAD_FIELDS}
        for n in ("mu_base", "edge"):
            if road[n].ndim != 0:
                raise ValueError(f"road.{n}: NumpyParams needs a scalar, got shape {road[n].shape}")
        for n in _ROAD_FIELDS[1:6]:
            if road[n].ndim != 1:
                raise ValueError(f"road.{n}: expected (K,) patches, got shape {road[n].shape}")

        lf, lr, t = veh["lf"], veh["lr"], veh["track"]
        wheelbase = lf + lr
        m_u = 4.0 * veh["m_unsprung"]
        m_s = veh["mass"] - m_u
        # CG height of the whole car is the mass-weighted mean of the sprung CG (h)
        # and the four wheel centres (height r_unloaded).
        h = (veh["mass"] * veh["h_cg"] - m_u * veh["r_unloaded"]) / m_s
        front, rear = np.array([1.0, 1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0, 1.0])
        wheel_x = lf * front - lr * rear
        side = np.array([1.0, -1.0, 1.0, -1.0])
        wheel_y = 0.5 * t * side
        # static axle loads from the moment balance about each axle, half per wheel
        weight = veh["mass"] * veh["g"]
        fz_static = 0.5 * weight * (lr * front + lf * rear) / wheelbase
        m_corner = 0.5 * m_s * (lr * front + lf * rear) / wheelbase
        om_ride = 2.0 * np.pi * veh["ride_freq"]
        k_spring = m_corner * om_ride**2
        c_damp = 2.0 * veh["ride_damping"] * om_ride * m_corner
        k_bar = veh["k_arb_f"] * front + veh["k_arb_r"] * rear

        out = NumpyParams(vehicle=veh, tire=tire, road=road, wheel_x=wheel_x, wheel_y=wheel_y,
                          m_s=m_s, m_u=m_u, h=h, fz_static=fz_static, k_spring=k_spring,
                          c_damp=c_damp, k_bar=k_bar, side=side,
                          x_peak_x=peak_input(tire["c_x"], tire["e_x"]),
                          x_peak_y=peak_input(tire["c_y"], tire["e_y"]))
        return out.astype(dtype)

    def astype(self, dtype) -> "NumpyParams":
        """The same parameters with every value cast to ``dtype``."""
        dtype = np.dtype(dtype)
        cast = lambda v: np.asarray(v, dtype)  # noqa: E731
        changes = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            changes[f.name] = {k: cast(a) for k, a in v.items()} if isinstance(v, dict) else cast(v)
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------------
# conversions to and from jax4wis.vehicle.VehicleState


def state_to_flat(state) -> np.ndarray:
    """A ``VehicleState`` (leaves (...) and (..., 4)) as a (..., 32) NumPy array."""
    cols = [np.asarray(getattr(state, name)) for name in _STATE_FIELDS]
    cols = [c if name in _WHEEL_FIELDS else c[..., None] for name, c in zip(_STATE_FIELDS, cols)]
    return np.concatenate(cols, axis=-1)


def flat_to_state(x):
    """A (..., 32) array as a ``jax4wis.vehicle.VehicleState`` of NumPy leaves."""
    from jax4wis.vehicle import VehicleState  # the only use of jax4wis.vehicle

    x = np.asarray(x)
    if x.shape[-1] != N_STATE:
        raise ValueError(f"expected a (..., {N_STATE}) state, got shape {x.shape}")
    fields = {name: x[..., cols] for name, cols in STATE_COLUMNS.items()}
    fields.update({name: fields[name][..., 0] for name in _STATE_FIELDS
                   if name not in _WHEEL_FIELDS})
    return VehicleState(**fields)


# ---------------------------------------------------------------------------
# physics


def friction(P: NumpyParams, gx, gy):
    """Road friction at global points.

    Args:
      P: parameters (road part used).
      gx, gy: (...) [m] global X, Y of the points.
    Returns:
      (...) [-] mu = mu_base + sum_k (patch_mu_k - mu_base) w_k, w_k the product of
      the smooth steps 0.5 (1 + tanh(2 d / edge)) at the four patch borders, d [m]
      the signed distance into the patch (``edge`` is the transition length).
    """
    rd = P.road

    def step(d):
        return 0.5 + 0.5 * np.tanh(2.0 * d / rd["edge"])

    gx, gy = gx[..., None], gy[..., None]
    w = (step(gx - rd["patch_x0"]) * step(rd["patch_x1"] - gx)
         * step(gy - rd["patch_y0"]) * step(rd["patch_y1"] - gy))
    return rd["mu_base"] + (w * (rd["patch_mu"] - rd["mu_base"])).sum(axis=-1)


def _magic_formula(b, c, d, e, s):
    """Pure-slip Magic Formula D sin(C atan(B s - E (B s - atan(B s))))."""
    phi = b * s
    phi = phi - e * (phi - np.arctan(phi))
    return d * np.sin(c * np.arctan(phi))


def peak_input(c, e):
    """The Magic Formula's input X = B s at its peak, by bisection (float64).

    D sin(C atan(phi)) peaks where C atan(phi) = pi/2, phi = X - E (X - atan X), i.e.
    phi(X) = tan(pi / (2 C)) (needs 1 < C < 2); phi is increasing for E < 1, and
    phi(X) >= min(1, 1 - E) X - |E| pi/2, which brackets the root.
    """
    c, e = float(c), float(e)
    target = np.tan(np.pi / (2.0 * c))
    phi = lambda x: x - e * (x - np.arctan(x))  # noqa: E731
    lo, hi = 0.0, (target + abs(e) * np.pi / 2) / min(1.0, 1.0 - e) + 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if phi(mid) < target else (lo, mid)
    return np.asarray(0.5 * (lo + hi))


def tire_forces(P: NumpyParams, alpha, kappa, fz, mu):
    """Combined-slip Magic Formula forces in the wheel frame.

    Each slip is normalised by the slip at which its own pure-slip curve peaks
    (kappa_pk = X_x / B_x, alpha_pk = X_y / B_y, see :func:`peak_input`), and both
    pure-slip curves are read at the combined normalised slip s = |(s_x, s_y)|, the
    resultant pointing along (s_x, s_y): F_x = F_x0(s kappa_pk) s_x / s,
    F_y = F_y0(s alpha_pk) s_y / s. One slip zero gives the pure-slip curve.

    Args:
      P: parameters (tire part used).
      alpha: (...) [-] lagged lateral slip (F_y = +K_y alpha for small slip).
      kappa: (...) [-] lagged longitudinal slip (positive under drive).
      fz: (...) [N] vertical load, already clipped at 0.
      mu: (...) [-] road friction (scales the peak D only).
    Returns:
      fx, fy: (...) [N] longitudinal and lateral force.
    """
    tp = P.tire
    dfz = (fz - tp["fz0"]) / tp["fz0"]
    # lateral
    k_y = tp["ky_a"] * np.sin(2.0 * np.arctan(fz / tp["ky_b"]))
    d_y = mu * fz * (1.0 + tp["pdy2"] * dfz)
    b_y = k_y / (tp["c_y"] * d_y + EPS_D)
    # longitudinal
    k_x = tp["kx"] * fz
    d_x = mu * fz * (1.0 + tp["pdx2"] * dfz)
    b_x = k_x / (tp["c_x"] * d_x + EPS_D)
    # normalised slips, alpha / alpha_pk and kappa / kappa_pk, and their magnitude
    s_y = alpha * b_y / P.x_peak_y
    s_x = kappa * b_x / P.x_peak_x
    s = np.sqrt(s_x * s_x + s_y * s_y + EPS_S * EPS_S)
    # pure-slip curves at slip s alpha_pk, s kappa_pk: B times that is X s
    fy0 = _magic_formula(P.x_peak_y, tp["c_y"], d_y, tp["e_y"], s)
    fx0 = _magic_formula(P.x_peak_x, tp["c_x"], d_x, tp["e_x"], s)
    return fx0 * s_x / s, fy0 * s_y / s


def lift_off(P: NumpyParams, loads):
    """Tire loads when wheels whose suspension load is negative leave the road.

    The body is lifted by a quasi-static heave h >= 0 (every spring in contact unloads
    by k_i h) until the wheels left on the road carry the weight:
    sum_i max(loads_i - k_i h, 0) = m g. Found by iterating on the set of wheels in
    contact: h from that set's balance, then the set of wheels still pressed down at
    that h, until the set stops changing (at most four rounds: each removes a wheel).

    Args:
      P: parameters.
      loads: (B, 4) [N] corner loads, summing to m g.
    Returns:
      (B, 4) [N] loads >= 0 summing to m g.
    """
    weight = P.vehicle["mass"] * P.vehicle["g"]
    k = P.k_spring
    contact = loads > 0.0
    h = np.zeros(loads.shape[0], loads.dtype)
    for _ in range(5):
        h = np.maximum(((loads * contact).sum(axis=1) - weight) / (k * contact).sum(axis=1),
                       0.0)
        contact = loads - k * h[:, None] > 0.0
    return np.maximum(loads - k * h[:, None], 0.0)


def unsprung_transfer(P: NumpyParams, ax, ay):
    """Load transfer of the unsprung masses (at the wheel-centre height R).

    Moment balance of each axle's unsprung masses (2 m_unsprung) about the ground line
    under the axle, and of all four about a lateral ground line: the outer wheel of an
    axle gains 2 m_unsprung R a_y / t, the rear axle gains m_u R a_x / L, shared by its
    two wheels.

    Args:
      P: parameters.
      ax, ay: (B,) [m/s^2] acceleration the transfer follows (the states unsprung_ax,
        unsprung_ay: that of O, yaw frame, lagged by tau_unsprung).
    Returns:
      (B, 4) [N] change of each wheel's load.
    """
    v = P.vehicle
    axle_mass = 2.0 * v["m_unsprung"]
    rear = (P.wheel_x < 0.0).astype(ax.dtype)
    lateral = -P.side * axle_mass * v["r_unloaded"] * ay[:, None] / v["track"]
    longitudinal = (2.0 * rear - 1.0) * 0.5 * P.m_u * v["r_unloaded"] * ax[:, None] / (
        v["lf"] + v["lr"])
    return lateral + longitudinal


def _body_matrices(P: NumpyParams, w, phi, th):
    """Mass matrix and velocity-dependent terms of the body.

    T(w; phi, theta) = 1/2 w^T M w with w = (vx, vy, r, p, q), from
    T = 1/2 m_u (vx^2 + vy^2) + 1/2 m_s (a^2 + b^2) + 1/2 Iz r^2 + 1/2 Ixx p^2 + 1/2 Iyy q^2,
    a = J_a . w, J_a = (1, 0, h phi, 0, h), and b = J_b . w, J_b = (0, 1, h theta, -h, 0).

    Args:
      P: parameters.
      w: (B, 5) body velocities [m/s, m/s, rad/s, rad/s, rad/s].
      phi, th: (B,) [rad] roll and pitch.
    Returns:
      mass: (B, 5, 5) M(phi, theta) [kg, kg m, kg m^2 blocks].
      mdot_w: (B, 5) dM/dt w = (p dM/dphi + q dM/dtheta) w.
      dT_dphi, dT_dth: (B,) partial derivatives of T at fixed w.
    """
    v = P.vehicle
    B, dt = w.shape[0], w.dtype
    h, m_s = P.h, P.m_s
    one, zero = np.ones(B, dt), np.zeros(B, dt)
    e_r = np.zeros((B, 5), dt)
    e_r[:, 2] = 1.0
    # velocity Jacobians of the sprung CG (yaw-frame components a, b)
    j_a = np.stack([one, zero, h * phi, zero, h * one], axis=-1)
    j_b = np.stack([zero, one, h * th, -h * one, zero], axis=-1)
    outer = lambda s, t: s[:, :, None] * t[:, None, :]  # noqa: E731
    diag = np.diag(np.array([P.m_u, P.m_u, v["iz"], v["ixx_s"], v["iyy_s"]], dt))
    mass = diag + m_s * (outer(j_a, j_a) + outer(j_b, j_b))
    # dJ_a/dphi = dJ_b/dtheta = h e_r, all other partials zero
    dm_dphi = m_s * h * (outer(e_r, j_a) + outer(j_a, e_r))
    dm_dth = m_s * h * (outer(e_r, j_b) + outer(j_b, e_r))
    p, q = w[:, 3], w[:, 4]
    mdot = p[:, None, None] * dm_dphi + q[:, None, None] * dm_dth
    mdot_w = np.einsum("bij,bj->bi", mdot, w)
    dT_dphi = 0.5 * np.einsum("bi,bij,bj->b", w, dm_dphi, w)
    dT_dth = 0.5 * np.einsum("bi,bij,bj->b", w, dm_dth, w)
    return mass, mdot_w, dT_dphi, dT_dth


def derivative(P: NumpyParams, x, u):
    """Plant state derivative and outputs.

    Args:
      P: parameters (cast to the state's dtype if they differ).
      x: (B, 32) state (column layout in the module docstring).
      u: (B, 8) command: steer[4] [rad], torque[4] [N m].
    Returns:
      xdot: (B, 32) time derivative of ``x`` (units of the column per second).
      outputs: dict of
        fx, fy: (B, 4) [N] tire forces, wheel frame;
        fz: (B, 4) [N] wheel loads, clipped at 0;
        mu: (B, 4) [-] road friction under each tire;
        ax, ay: (B,) [m/s^2] total external force over the mass, body axes;
        yaw_moment: (B,) [N m] yaw moment of the tire forces about O.
    """
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != N_STATE:
        raise ValueError(f"x: expected (B, {N_STATE}), got shape {x.shape}")
    u = np.asarray(u, x.dtype)
    if u.shape != (x.shape[0], N_CMD):
        raise ValueError(f"u: expected ({x.shape[0]}, {N_CMD}), got shape {u.shape}")
    if P.dtype != x.dtype:
        P = P.astype(x.dtype)
    v = P.vehicle
    xw, yw = P.wheel_x, P.wheel_y

    psi, vx, vy, r = x[:, PSI], x[:, VX], x[:, VY], x[:, R]
    phi, th, p, q = x[:, ROLL], x[:, PITCH], x[:, ROLL_RATE], x[:, PITCH_RATE]
    omega, kappa, alpha = x[:, OMEGA], x[:, KAPPA], x[:, ALPHA]
    delta, torque = x[:, DELTA], x[:, TORQUE]
    c_d, s_d = np.cos(delta), np.sin(delta)

    # contact-point velocity: body axes (V + r e_z x rho_i), then rotated into the wheel frame
    vb_x = vx[:, None] - r[:, None] * yw
    vb_y = vy[:, None] + r[:, None] * xw
    v_cx = c_d * vb_x + s_d * vb_y
    v_cy = c_d * vb_y - s_d * vb_x

    # friction at the contact patches (global positions)
    c_p, s_p = np.cos(psi)[:, None], np.sin(psi)[:, None]
    mu = friction(P, x[:, X, None] + c_p * xw - s_p * yw, x[:, Y, None] + s_p * xw + c_p * yw)

    # suspension: corner extension z_i = y_i phi - x_i theta and its rate; the corner
    # loads of springs, dampers and bars (they sum to m g: the elastic centre is under
    # the CG)
    z = phi[:, None] * yw - th[:, None] * xw
    z_dot = p[:, None] * yw - q[:, None] * xw
    bar = P.side * P.k_bar * phi[:, None] / v["track"]
    corner = P.fz_static - P.k_spring * z - P.c_damp * z_dot - bar

    # body: d(M w)/dt = Q + (Kirchhoff gyroscopic terms | dT/dphi, dT/dtheta), the
    # gravity part of Q from V_g = m_s g h (cos phi cos theta - 1)
    w = np.stack([vx, vy, r, p, q], axis=-1)
    mass, mdot_w, dT_dphi, dT_dth = _body_matrices(P, w, phi, th)
    mom = np.einsum("bij,bj->bi", mass, w)          # (P_x, P_y, H, p_phi, p_theta)
    p_x, p_y = mom[:, 0], mom[:, 1]
    mgh = P.m_s * v["g"] * P.h
    drag = 0.5 * v["rho_air"] * v["cd_area"] * vx * np.sqrt(vx * vx + V_DRAG * V_DRAG)

    # loads: the unsprung masses' transfer follows the lagged acceleration (a state),
    # then the wheels with a negative load leave the road
    transfer = unsprung_transfer(P, x[:, UNSPRUNG_AX], x[:, UNSPRUNG_AY])
    fz = lift_off(P, corner + transfer)

    # tire forces, wheel frame then body axes
    fx, fy = tire_forces(P, alpha, kappa, fz, mu)
    fx_b = c_d * fx - s_d * fy
    fy_b = s_d * fx + c_d * fy
    force_x = fx_b.sum(axis=1) - drag
    force_y = fy_b.sum(axis=1)
    yaw_moment = (xw * fy_b - yw * fx_b).sum(axis=1)

    # generalised suspension forces by virtual work: the suspension pushes the body at
    # corner i with its static load plus S_i = fz_i - transfer_i - static_i (what the
    # tire carries less the unsprung masses' own transfer), so Q_phi = sum S_i dz_i/dphi
    # = sum S_i y_i and Q_theta = sum S_i dz_i/dtheta = -sum S_i x_i (the static loads
    # give none); plus gravity
    s_i = fz - transfer - P.fz_static
    q_phi = (s_i * yw).sum(axis=1) + mgh * np.sin(phi) * np.cos(th)
    q_th = -(s_i * xw).sum(axis=1) + mgh * np.cos(phi) * np.sin(th)
    rhs = np.stack([
        force_x + r * p_y,                            # dP/dt + r e_z x P = F
        force_y - r * p_x,
        yaw_moment - (vx * p_y - vy * p_x),           # dH/dt + V x P = M_z
        q_phi + dT_dphi,                              # Lagrange, roll
        q_th + dT_dth,                                # Lagrange, pitch
    ], axis=-1) - mdot_w
    w_dot = np.linalg.solve(mass, rhs[:, :, None])[:, :, 0]
    # the lagged acceleration of O in the yaw frame: d(vx, vy)/dt + r e_z x (vx, vy)
    tau_u = v["tau_unsprung"]
    unsprung_dot = np.stack([w_dot[:, 0] - r * vy - x[:, UNSPRUNG_AX],
                             w_dot[:, 1] + r * vx - x[:, UNSPRUNG_AY]], axis=-1) / tau_u

    # wheel spin, lagged slips, actuators
    r_e = v["r_eff"]
    m_roll_res = v["f_rr"] * fz * r_e * np.tanh(omega / v["omega_rr"])
    omega_dot = (torque - r_e * fx - m_roll_res) / v["iw"]
    tp = P.tire
    v_eff = np.sqrt(v_cx * v_cx + tp["v_low"] * tp["v_low"])
    alpha_dot = (-v_cy - v_eff * alpha) / tp["sigma_y"]
    kappa_dot = (omega * r_e - v_cx - v_eff * kappa) / tp["sigma_x"]
    steer_target = np.clip(u[:, CMD_STEER], -v["steer_max"], v["steer_max"])
    delta_dot = np.clip((steer_target - delta) / v["tau_steer"],
                        -v["steer_rate_max"], v["steer_rate_max"])
    torque_target = np.clip(u[:, CMD_TORQUE], -v["torque_max"], v["torque_max"])
    torque_dot = (torque_target - torque) / v["tau_motor"]

    xdot = np.empty_like(x)
    xdot[:, X] = vx * np.cos(psi) - vy * np.sin(psi)
    xdot[:, Y] = vx * np.sin(psi) + vy * np.cos(psi)
    xdot[:, PSI] = r
    xdot[:, [VX, VY, R, ROLL_RATE, PITCH_RATE]] = w_dot
    xdot[:, ROLL] = p
    xdot[:, PITCH] = q
    xdot[:, OMEGA] = omega_dot
    xdot[:, KAPPA] = kappa_dot
    xdot[:, ALPHA] = alpha_dot
    xdot[:, DELTA] = delta_dot
    xdot[:, TORQUE] = torque_dot
    xdot[:, [UNSPRUNG_AX, UNSPRUNG_AY]] = unsprung_dot
    outputs = dict(fx=fx, fy=fy, fz=fz, mu=mu, ax=force_x / v["mass"], ay=force_y / v["mass"],
                   yaw_moment=yaw_moment)
    return xdot, outputs


def rk4_step(P: NumpyParams, x, u, dt):
    """One classical RK4 step with the command held.

    Args:
      P: parameters.
      x: (B, 32) state.
      u: (B, 8) command.
      dt: [s] step.
    Returns:
      (B, 32) state at t + dt.
    """
    f = lambda s: derivative(P, s, u)[0]  # noqa: E731
    k1 = f(x)
    k2 = f(x + (0.5 * dt) * k1)
    k3 = f(x + (0.5 * dt) * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def rollout(P: NumpyParams, x0, cmds, dt, n_sub):
    """Open-loop rollout, zero-order hold of each command over ``n_sub`` RK4 steps.

    Args:
      P: parameters.
      x0: (B, 32) initial state; its dtype is the computation dtype.
      cmds: (T, B, 8) commands, one per control step.
      dt: [s] plant (RK4) step.
      n_sub: plant steps per control step.
    Returns:
      (T, B, 32) states after each control step.
    """
    x = np.array(x0)
    cmds = np.asarray(cmds, x.dtype)
    if cmds.ndim != 3 or cmds.shape[1:] != (x.shape[0], N_CMD):
        raise ValueError(f"cmds: expected (T, {x.shape[0]}, {N_CMD}), got shape {cmds.shape}")
    P = P.astype(x.dtype) if P.dtype != x.dtype else P
    dt = x.dtype.type(dt)
    out = np.empty((cmds.shape[0],) + x.shape, x.dtype)
    for k in range(cmds.shape[0]):
        for _ in range(n_sub):
            x = rk4_step(P, x, cmds[k], dt)
        out[k] = x
    return out
