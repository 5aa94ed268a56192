"""Vehicle, tire and plant parameters as validated pytrees.

Table I of Lim et al. (D-class sedan) plus the extras the truth plant needs
(docs/design.md section 3). Values absent from Table I are documented D-class-sedan
values; the reason for each is in the comment beside it.

Every numeric field is a pytree leaf (so it can be vmapped or differentiated);
static integration settings live in the frozen :class:`PlantConfig`.

Validation happens at construction on concrete values: a non-positive mass,
inertia, length or time constant, a friction coefficient <= 0, or fields of
disagreeing shapes raise ``ValueError`` naming the field. Traced values (inside
``jit``/``vmap``/``grad``) are not checked, since they carry no value.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jax4wis import units

WHEELS = ("FL", "FR", "RL", "RR")  # order of every (4,) array in the package

_state = threading.local()


@contextlib.contextmanager
def no_validation():
    """Build parameter pytrees whose leaves are not values (e.g. vmap in_axes)."""
    prev = getattr(_state, "off", False)
    _state.off = True
    try:
        yield
    finally:
        _state.off = prev


def _concrete(x):
    """The value of ``x`` as a NumPy array, or None if it is not a concrete number."""
    if isinstance(x, jax.core.Tracer) or x is None:
        return None
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return None  # sharded over other hosts (jax.distributed): checked where made
    if isinstance(x, (bool, int, float, np.ndarray, np.generic, jax.Array)):
        try:
            return np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            return None
    return None


def _validate(obj, positive=(), nonnegative=(), prefix=""):
    """Check signs and shapes of the concrete leaves of a params dataclass."""
    if getattr(_state, "off", False):
        return
    shapes = {}
    for f in dataclasses.fields(obj):
        if not f.metadata.get("pytree_node", True):
            continue
        v = _concrete(getattr(obj, f.name))
        if v is None:
            continue
        name = prefix + f.name
        if v.ndim > 1:
            raise ValueError(f"{name}: expected a scalar or a 1-D batch, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: must be finite, got {v}")
        if f.name in positive and not np.all(v > 0):
            raise ValueError(f"{name}: must be > 0, got {v}")
        if f.name in nonnegative and not np.all(v >= 0):
            raise ValueError(f"{name}: must be >= 0, got {v}")
        if v.ndim == 1:
            shapes[name] = v.shape
    if len(set(shapes.values())) > 1:
        raise ValueError(f"batched fields disagree in shape: {shapes}")


def _f(x):
    return struct.field(default=x)


def _empty():
    return struct.field(default_factory=lambda: np.zeros((0,), np.float32))


@struct.dataclass
class TireParams:
    """Magic Formula tire (Pacejka 2002 form, no camber, no shifts).

    Pure slip:  F0 = D sin(C atan(B s - E (B s - atan(B s)))),  B = K / (C D).
    Lateral:    K_y = ky_a sin(2 atan(Fz / ky_b)),  D_y = mu Fz (1 + pdy2 dfz).
    Longitud.:  K_x = kx Fz,                        D_x = mu Fz (1 + pdx2 dfz).
    dfz = (Fz - fz0) / fz0. Combined slip by normalised slips (``tire.py``): each
    slip in units of the slip where its own pure-slip curve peaks, both curves read
    at the combined normalised slip, so the resultant stays inside the ellipse of the
    two peaks D_x, D_y; it needs no parameters of its own, and 1 < C < 2 so that each
    curve has a peak. Road friction scales D only (as the MF's lambda_mu), so the
    cornering stiffness is a property of the carcass, independent of mu.

    ky_a, ky_b were fitted so that one tire has, at the static loads of the
    Table I car (5065 N front, 3201 N rear), cornering stiffnesses of Table I's
    Cf = 46235 N/rad and Cr = 31442 N/rad (per tire): two equations, two unknowns.
    With fz0 <= m g / 4 and pdy2 < 0 the sum of the four peak forces never
    exceeds mu m g (Jensen) on a uniform road (the plant's loads sum to m g, a
    lifted wheel's included), so the car's lateral grip is bounded by mu g. The load
    sensitivity lets one lightly loaded tire's peak exceed mu Fz: by 1.6 % at the
    static rear load, 3 % at 2500 N, 6.7 % at 640 N (pdy2 = -0.08).
    """

    ky_a: jax.Array = _f(71730.0)     # [N/rad] cornering-stiffness scale
    ky_b: jax.Array = _f(13870.0)     # [N] load at which K_y would peak
    c_y: jax.Array = _f(1.3)          # [-] lateral shape factor
    e_y: jax.Array = _f(-0.5)         # [-] lateral curvature factor (< 1)
    kx: jax.Array = _f(18.0)          # [1] longitudinal slip stiffness / Fz
    c_x: jax.Array = _f(1.6)          # [-] longitudinal shape factor
    e_x: jax.Array = _f(0.2)          # [-] longitudinal curvature factor (< 1)
    fz0: jax.Array = _f(4000.0)       # [N] nominal load of the load-sensitivity terms
    pdy2: jax.Array = _f(-0.08)       # [-] lateral friction load sensitivity
    pdx2: jax.Array = _f(-0.06)       # [-] longitudinal friction load sensitivity
    sigma_y: jax.Array = _f(0.4)      # [m] lateral relaxation length
    sigma_x: jax.Array = _f(0.15)     # [m] longitudinal relaxation length
    v_low: jax.Array = _f(1.0)        # [m/s] slip speeds blend to sqrt(v^2 + v_low^2)

    def __post_init__(self):
        _validate(
            self,
            positive=("ky_a", "ky_b", "c_y", "kx", "c_x", "fz0", "sigma_y", "sigma_x", "v_low"),
            prefix="tire.",
        )
        if getattr(_state, "off", False):
            return
        for name in ("e_y", "e_x"):
            v = _concrete(getattr(self, name))
            if v is not None and not np.all(v < 1):
                raise ValueError(f"tire.{name}: Magic Formula curvature must be < 1, got {v}")
        for name in ("c_y", "c_x"):
            v = _concrete(getattr(self, name))
            if v is not None and not np.all((v > 1) & (v < 2)):
                raise ValueError(f"tire.{name}: Magic Formula shape factor must be in (1, 2) "
                                 f"(a curve with a peak), got {v}")


@struct.dataclass
class VehicleParams:
    """The 4WISD car: Table I plus documented D-class extras.

    Roll and pitch axes lie at ground level (roll-centre height zero), so the sprung
    mass's load transfer (m_s h_s a) passes through the springs, anti-roll bars and
    dampers and follows the body's roll and pitch motion; the unsprung masses', at
    the wheel-centre height r_unloaded, goes straight to the road (together
    m h_cg a). Corner springs are set by one ride frequency and damping ratio for
    both axles, which puts the elastic centre under the sprung CG: pitch does not
    load the springs in heave, and the plant needs no heave degree of freedom (wheel
    loads always sum to m g; when a wheel leaves the road the body's quasi-static
    heave keeps them so).
    """

    # --- Table I (D-class sedan) ---
    mass: jax.Array = _f(1685.2)      # [kg] total vehicle mass
    iz: jax.Array = _f(2315.3)        # [kg m^2] yaw moment of inertia
    iw: jax.Array = _f(1.5)           # [kg m^2] wheel spin inertia (incl. motor rotor)
    track: jax.Array = _f(1.795)      # [m] track width t_w
    lf: jax.Array = _f(1.110)         # [m] CG to front axle
    lr: jax.Array = _f(1.756)         # [m] CG to rear axle
    cf: jax.Array = _f(46235.0)       # [N/rad] front cornering stiffness, per tire (control models)
    cr: jax.Array = _f(31442.0)       # [N/rad] rear cornering stiffness, per tire (control models)
    r_unloaded: jax.Array = _f(0.325)  # [m] unloaded wheel radius R_r (wheel-centre height)
    r_eff: jax.Array = _f(0.334)      # [m] effective rolling radius R_e (printed > R_r; kept as printed)
    # --- extras (documented D-class values) ---
    h_cg: jax.Array = _f(0.55)        # [m] CG height of the whole car
    m_unsprung: jax.Array = _f(40.0)  # [kg] unsprung mass per corner (wheel, in-wheel motor, upright)
    ixx_s: jax.Array = _f(540.0)      # [kg m^2] sprung-mass roll inertia about its CG
    iyy_s: jax.Array = _f(2400.0)     # [kg m^2] sprung-mass pitch inertia about its CG
    ride_freq: jax.Array = _f(1.3)    # [Hz] corner ride frequency, both axles
    ride_damping: jax.Array = _f(0.3)  # [-] corner damping ratio
    # [N m/rad] front anti-roll bar; with the springs, roll stiffness 70.2 kN m/rad front
    # and 39.7 rear, roll gradient m_s h_s / (K_phi - m_s g h_s) = 4.85 deg/g
    k_arb_f: jax.Array = _f(20000.0)
    k_arb_r: jax.Array = _f(8000.0)   # [N m/rad] rear anti-roll bar
    f_rr: jax.Array = _f(0.012)       # [-] rolling-resistance coefficient
    cd_area: jax.Array = _f(0.66)     # [m^2] drag coefficient x frontal area (0.29 x 2.28)
    rho_air: jax.Array = _f(1.206)    # [kg/m^3] air density
    g: jax.Array = _f(units.G)        # [m/s^2] gravity
    # --- actuators ---
    steer_max: jax.Array = _f(units.deg(30.0))        # [rad] road-wheel steer limit (MPC uses 21 deg)
    steer_rate_max: jax.Array = _f(units.deg(180.0))  # [rad/s] steer-by-wire rate limit
    tau_steer: jax.Array = _f(0.05)   # [s] steer actuator time constant
    torque_max: jax.Array = _f(1000.0)  # [N m] in-wheel motor torque limit, drive and regen
    tau_motor: jax.Array = _f(0.02)   # [s] motor torque time constant
    omega_rr: jax.Array = _f(1.0)     # [rad/s] rolling resistance fades in over this wheel speed
    # [s] the unsprung masses' load transfer follows the car's acceleration with this lag:
    # about the wheel-hop mode's (40 kg on ~250 kN/m of tire, 13 Hz, damped: 2 zeta / omega)
    tau_unsprung: jax.Array = _f(0.01)
    tire: TireParams = struct.field(default_factory=TireParams)

    def __post_init__(self):
        _validate(
            self,
            positive=("mass", "iz", "iw", "track", "lf", "lr", "cf", "cr", "r_unloaded", "r_eff",
                      "h_cg", "ixx_s", "iyy_s", "ride_freq", "g", "steer_max", "steer_rate_max",
                      "tau_steer", "torque_max", "tau_motor", "omega_rr", "rho_air",
                      "tau_unsprung"),
            nonnegative=("m_unsprung", "ride_damping", "k_arb_f", "k_arb_r", "f_rr", "cd_area"),
        )
        m, mu = _concrete(self.mass), _concrete(self.m_unsprung)
        if m is not None and mu is not None and not getattr(_state, "off", False):
            if not np.all(4 * mu < m):
                raise ValueError(f"m_unsprung: 4 x {mu} kg must be below mass {m} kg")
            h, r = _concrete(self.h_cg), _concrete(self.r_unloaded)
            if h is not None and r is not None and not np.all(m * h - 4 * mu * r > 0):
                raise ValueError(f"h_cg: {h} m leaves the sprung mass no height above the "
                                 "ground (h_cg must exceed the unsprung share of r_unloaded)")

    # ---- derived quantities (pure, traceable) ----
    @property
    def wheelbase(self):
        return self.lf + self.lr

    @property
    def understeer_gradient(self):
        """[s^2/m] K of the linear bicycle model, r / delta = vx / (L + K vx^2) (paper eq. 42,
        per-tire Table I stiffness)."""
        return self.mass * (self.lr * self.cr - self.lf * self.cf) / (
            2.0 * self.cf * self.cr * self.wheelbase)

    @property
    def m_sprung(self):
        return self.mass - 4.0 * self.m_unsprung

    @property
    def h_s(self):
        """[m] sprung CG height above the (ground-level) roll/pitch axes."""
        return (self.mass * self.h_cg - 4.0 * self.m_unsprung * self.r_unloaded) / self.m_sprung

    @property
    def wheel_x(self):
        """(4,) [m] wheel x positions, WHEELS order."""
        return jnp.stack([self.lf, self.lf, -self.lr, -self.lr], axis=-1)

    @property
    def wheel_y(self):
        """(4,) [m] wheel y positions, WHEELS order."""
        half = 0.5 * self.track
        return jnp.stack([half, -half, half, -half], axis=-1)

    @property
    def fz_static(self):
        """(4,) [N] static wheel loads."""
        w = self.mass * self.g / (2.0 * self.wheelbase)
        return jnp.stack([w * self.lr, w * self.lr, w * self.lf, w * self.lf], axis=-1)

    @property
    def spring_rate(self):
        """(4,) [N/m] corner spring rates from the ride frequency and corner sprung mass."""
        om2 = (2.0 * math.pi * self.ride_freq) ** 2
        ms_f = self.m_sprung * self.lr / (2.0 * self.wheelbase)
        ms_r = self.m_sprung * self.lf / (2.0 * self.wheelbase)
        return jnp.stack([ms_f, ms_f, ms_r, ms_r], axis=-1) * om2

    @property
    def damper_rate(self):
        """(4,) [N s/m] corner damper rates."""
        om = 2.0 * math.pi * self.ride_freq
        ms_f = self.m_sprung * self.lr / (2.0 * self.wheelbase)
        ms_r = self.m_sprung * self.lf / (2.0 * self.wheelbase)
        return 2.0 * self.ride_damping * om * jnp.stack([ms_f, ms_f, ms_r, ms_r], axis=-1)


MU_NOMINAL = 0.85  # [-] the dry road of the paper's scene, outside its low-friction patch


@struct.dataclass
class RoadParams:
    """Flat road with friction mu(X, Y): a base value and K rectangular patches.

    mu(X, Y) = mu_base + sum_k (patch_mu_k - mu_base) w_k(X, Y), w_k a product of
    smooth steps 0.5 (1 + tanh(2 d / edge)) at the patch borders (edge [m] is the
    transition length), so mu is differentiable in X, Y and in every field.
    Patches must not overlap. Full-width patches use y bounds of +-1e6 m (not inf,
    which would give NaN gradients with respect to the edge length).
    """

    mu_base: jax.Array = _f(0.85)                        # [-] friction outside the patches
    patch_mu: jax.Array = _empty()  # (K,) [-] patch friction
    patch_x0: jax.Array = _empty()  # (K,) [m] patch start in X
    patch_x1: jax.Array = _empty()  # (K,) [m] patch end in X
    patch_y0: jax.Array = _empty()  # (K,) [m] patch right border in Y
    patch_y1: jax.Array = _empty()  # (K,) [m] patch left border in Y
    edge: jax.Array = _f(0.2)                            # [m] transition length at patch borders

    def __post_init__(self):
        if getattr(_state, "off", False):
            return
        vals = {f.name: _concrete(getattr(self, f.name)) for f in dataclasses.fields(self)}
        for name in ("mu_base", "patch_mu"):
            v = vals[name]
            if v is not None and not np.all((v > 0) & (v <= 1.5)):
                raise ValueError(f"{name}: friction must be in (0, 1.5], got {v}")
        if vals["edge"] is not None and not np.all(vals["edge"] > 0):
            raise ValueError(f"edge: must be > 0, got {vals['edge']}")
        k_shapes = {n: vals[n].shape[-1:] for n in ("patch_mu", "patch_x0", "patch_x1",
                                                     "patch_y0", "patch_y1")
                    if vals[n] is not None and vals[n].ndim >= 1}
        if len(set(k_shapes.values())) > 1:
            raise ValueError(f"patch fields disagree in length: {k_shapes}")
        for a, b in (("patch_x0", "patch_x1"), ("patch_y0", "patch_y1")):
            if vals[a] is not None and vals[b] is not None and vals[a].shape == vals[b].shape:
                if not np.all(vals[b] > vals[a]):
                    raise ValueError(f"{b}: must be > {a}")

    @staticmethod
    def uniform(mu):
        """Whole road at one friction value."""
        return RoadParams(mu_base=jnp.asarray(mu, jnp.result_type(float)))

    @staticmethod
    def patch(mu_base, mu_patch, x0, x1, y0=-1e6, y1=1e6, edge=0.2):
        """One friction patch between X = x0 and x1 (full road width by default)."""
        a = lambda v: jnp.atleast_1d(jnp.asarray(v, jnp.result_type(float)))  # noqa: E731
        return RoadParams(mu_base=a(mu_base)[0], patch_mu=a(mu_patch),
                          patch_x0=a(x0), patch_x1=a(x1), patch_y0=a(y0), patch_y1=a(y1),
                          edge=a(edge)[0])


PLANT_RATE_HZ = 1000  # [Hz] the truth plant's RK4 rate


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    """Static integration settings (hashable: a jit static argument).

    Attributes:
      dt: [s] plant (RK4) step, 1 kHz by default.
      n_sub: plant steps per control step (10 -> 100 Hz control).
    """

    dt: float = 1e-3
    n_sub: int = 10

    def __post_init__(self):
        if not (isinstance(self.dt, (int, float)) and self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt: must be a positive number of seconds, got {self.dt!r}")
        if not (isinstance(self.n_sub, int) and self.n_sub >= 1):
            raise ValueError(f"n_sub: must be an integer >= 1, got {self.n_sub!r}")

    @property
    def control_dt(self):
        return self.dt * self.n_sub

    @classmethod
    def at_rate(cls, rate_hz) -> "PlantConfig":
        """Plant at 1 kHz, holding commands (and logging) at ``rate_hz``, a divisor of
        1000."""
        n_sub = PLANT_RATE_HZ / rate_hz if rate_hz > 0 else 0
        if rate_hz <= 0 or abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(f"rate must divide the plant's {PLANT_RATE_HZ} Hz, got {rate_hz} Hz")
        return cls(dt=1.0 / PLANT_RATE_HZ, n_sub=int(round(n_sub)))


def axes_like(tree, default=None, **fields):
    """A vmap ``in_axes`` pytree shaped like ``tree``: ``default`` everywhere,
    the given value at each named field (e.g. ``axes_like(params, mass=0)``)."""
    with no_validation():
        axes = jax.tree.map(lambda _: default, tree)
        return axes.replace(**fields) if fields else axes
