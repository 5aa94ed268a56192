"""Open-loop manoeuvres: per-wheel steer and torque command sequences.

Each manoeuvre shapes a front road-wheel steer profile delta_F(t) (both front
wheels); the rear wheels steer ``rear_ratio * delta_F`` (0 for a front-steered
test, non-zero for 4WS excitation). Torques are a feed-forward that holds the
initial speed on a straight road (rolling resistance and drag) plus an optional
random multi-sine per wheel of amplitude ``torque_amp``.

With tau = t - t0 and A the amplitude, P the period:

* ``step``: A for tau >= 0 (the steer actuator's lag and rate limit shape the edge).
* ``ramp``: A min(tau / P, 1) for tau >= 0.
* ``sine-dwell``: FMVSS 126 shape: A sin(2 pi tau / P) until 3/4 of a period,
  a 0.5 s dwell at -A, then the last quarter period, then 0 (P = 1/0.7 s in the standard).
* ``single-lane-change``: one period A sin(2 pi tau / P).
* ``double-lane-change``: one period, a hold of P/2 at 0, one period of opposite sign.
* ``multisine``: random-phase sum of 6 sines log-spaced between min(1/P, 2 Hz) and
  2 Hz, scaled to peak A after t0; each wheel gets its own phases (independent left
  and right steer), the rear wheels' multisines scaled by ``rear_ratio``.

Manoeuvre kinds are integers (index in ``NAMES``) so one compiled program can run a
batch that mixes them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis.params import VehicleParams

NAMES = ("step", "ramp", "sine-dwell", "single-lane-change", "double-lane-change", "multisine")
_N_SINES = 6
_F_MAX = 2.0  # [Hz] highest multisine frequency
_DWELL = 0.5  # [s] sine-with-dwell hold time (FMVSS 126)

#: default (amplitude [deg], period [s]) per manoeuvre for the CLI
DEFAULTS = {"step": (1.0, 1.0), "ramp": (4.0, 8.0), "sine-dwell": (2.0, 1 / 0.7),
            "single-lane-change": (1.5, 2.5), "double-lane-change": (1.5, 2.5),
            "multisine": (1.5, 4.0)}


@struct.dataclass
class Manoeuvre:
    kind: jax.Array        # [-] int index into NAMES
    amplitude: jax.Array   # [rad] front road-wheel steer amplitude A
    t0: jax.Array          # [s] start time
    period: jax.Array      # [s] P (meaning per kind, see module docstring)
    rear_ratio: jax.Array  # [-] rear steer / front steer
    torque_amp: jax.Array  # [N m] per-wheel random multisine torque amplitude


def kind_index(name: str) -> int:
    if name not in NAMES:
        raise ValueError(f"unknown manoeuvre {name!r}; valid: {', '.join(NAMES)}")
    return NAMES.index(name)


def _sin(tau, period):
    return jnp.sin(2.0 * jnp.pi * tau / period)


def _multisine(key, t, f_min, n_out, on=None):
    """(T, n_out) random-phase multisines with peak 1 over the samples where ``on``."""
    f_min = jnp.minimum(f_min, _F_MAX)
    freqs = jnp.geomspace(1.0, _F_MAX / f_min, _N_SINES) * f_min
    phases = jax.random.uniform(key, (n_out, _N_SINES), maxval=2.0 * jnp.pi)
    sig = jnp.sum(jnp.sin(2.0 * jnp.pi * freqs * t[:, None, None] + phases), axis=-1)
    live = jnp.ones_like(t, bool) if on is None else on
    peak = jnp.max(jnp.where(live[:, None], jnp.abs(sig), 0.0), axis=0)
    return sig / jnp.maximum(peak, 1e-6)


def front_steer(m: Manoeuvre, t, key):
    """(T,) [rad] front steer profile for the deterministic kinds, (T, 4) for multisine."""
    tau = t - m.t0
    on = tau >= 0.0
    a, per = m.amplitude, m.period
    step = jnp.where(on, a, 0.0)
    ramp = jnp.where(on, a * jnp.clip(tau / per, 0.0, 1.0), 0.0)
    t1 = 0.75 * per
    dwell = jnp.select(
        [tau < 0.0, tau < t1, tau < t1 + _DWELL, tau < per + _DWELL],
        [0.0, a * _sin(tau, per), -a, a * _sin(tau - _DWELL, per)], 0.0)
    slc = jnp.where(on & (tau < per), a * _sin(tau, per), 0.0)
    hold = 0.5 * per
    dlc = jnp.select(
        [tau < 0.0, tau < per, tau < per + hold, tau < 2.0 * per + hold],
        [0.0, a * _sin(tau, per), 0.0, -a * _sin(tau - per - hold, per)], 0.0)
    profiles = jnp.stack([step, ramp, dwell, slc, dlc], axis=0)  # (5, T)
    base = profiles[jnp.minimum(m.kind, 4)]
    ms = a * _multisine(key, t, 1.0 / per, 4, on) * on[:, None]
    return base, ms


def commands(params: VehicleParams, m: Manoeuvre, t, speed, key):
    """Steer and torque commands over the sample times ``t``.

    Args:
      params: vehicle (for the speed-holding feed-forward torque).
      m: manoeuvre (batch with vmap).
      t: (T,) [s] sample times.
      speed: [m/s] initial speed the feed-forward torque holds.
      key: PRNG key for the random multisines.
    Returns:
      steer: (T, 4) [rad], torque: (T, 4) [N m], WHEELS order.
    """
    k_steer, k_torque = jax.random.split(key)
    base, ms = front_steer(m, t, k_steer)
    ratio = jnp.stack([1.0, 1.0, m.rear_ratio, m.rear_ratio])
    steer_det = base[:, None] * ratio
    steer = jnp.where(m.kind == NAMES.index("multisine"), ms * ratio, steer_det)
    drag = 0.5 * params.rho_air * params.cd_area * speed * speed
    t_ff = (params.f_rr * params.fz_static + 0.25 * drag) * params.r_eff
    t_ms = m.torque_amp * _multisine(k_torque, t, 0.2, 4)
    return steer, t_ff + t_ms


def make(name: str, amplitude, t0=1.0, period=None, rear_ratio=0.0, torque_amp=0.0) -> Manoeuvre:
    """A manoeuvre by name; ``period`` defaults to the kind's ``DEFAULTS`` entry."""
    idx = kind_index(name)
    if period is None:
        period = DEFAULTS[name][1]
    f = lambda v: jnp.asarray(v, jnp.result_type(float))  # noqa: E731
    return Manoeuvre(kind=jnp.asarray(idx, jnp.int32), amplitude=f(amplitude), t0=f(t0),
                     period=f(period), rear_ratio=f(rear_ratio), torque_amp=f(torque_amp))
