"""Closed-loop scenes: one ``Scenario`` pytree, the paper's scene, and one sampler of
random scenes over a stated ``Ranges`` (docs/design.md section 7).

A scene is a straight two-lane road of friction ``params.MU_NOMINAL`` with one
low-friction patch (full width, or split-mu: one side of the ego lane's centre line), an
obstacle in the lane ahead, the car's initial and target speed, and the APF scene
planned for them (``scene_for``). Every command that draws random scenes (``simulate --scenarios``,
``generate --source closed-loop``, reproduce's sweep, ``tune-controller``) states its
``Ranges`` as an instance below and saves it in its output's config; random scenes are
drawn on the host (NumPy, seeded by ``[seed, stream]``) as plain dicts, the form they
take in JSON, and become ``Scenario`` pytrees with ``from_spec`` / ``batch``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jax4wis import apf, units
from jax4wis.params import MU_NOMINAL, RoadParams


@struct.dataclass
class Scenario:
    road: RoadParams      # friction map
    scene: apf.Scene      # obstacle and road geometry
    speed: jax.Array      # [m/s] initial and target speed
    noise_seed: jax.Array = struct.field(default_factory=lambda: jnp.zeros((), jnp.int32))
    # multiplies the noise standard deviations of ``LoopConfig.noise_case``: with case 1,
    # gains 0, 1 and sqrt(2) give cases 0, 1 and 2 in one compiled batch
    noise_gain: jax.Array = struct.field(default_factory=lambda: jnp.ones((), jnp.float32))
    # multiplies ``LoopConfig.sideslip_gain`` (the side-slip observer's pull): 0 makes the
    # observer the paper's open-loop eq. 21-22, so both side-slip estimates run in one
    # compiled batch (reproduce's report compares them)
    sideslip_scale: jax.Array = struct.field(
        default_factory=lambda: jnp.ones((), jnp.float32))


#: the paper's scene as a spec (its Section V): 80 km/h, an obstacle 60 m ahead in the
#: lane, a full-width 0.2 patch (the paper does not say where: we lay it over the
#: avoidance, 45-85 m)
PAPER = {"mu_low": 0.2, "patch_x0_m": 45.0, "patch_x1_m": 85.0, "speed_kmh": 80.0,
         "obstacle_x_m": 60.0}


#: what the planner knows of the friction (``scene_for``): "nominal", that the road is
#: ``MU_NOMINAL`` everywhere; "oracle", the true friction map (``apf.friction_ahead``).
#: ``LoopConfig`` with the DYC's ``mu_mode="oracle"`` goes with "oracle".
PLANNER_MU = ("nominal", "oracle")


def scene_for(road: RoadParams, speed, obstacle_x, planner="nominal", dtype=None,
              mu_base=MU_NOMINAL) -> apf.Scene:
    """The APF scene of a scenario: obstacle at ``obstacle_x`` [m], planned for ``speed``
    [m/s], on the friction ``planner`` says (``PLANNER_MU``)."""
    if planner not in PLANNER_MU:
        raise ValueError(f"planner: one of {PLANNER_MU}, got {planner!r}")
    f = jnp.result_type(float) if dtype is None else dtype
    sc = apf.for_speed(jnp.asarray(speed, f), mu_base, obstacle_x=jnp.asarray(obstacle_x, f),
                       plan_road=road if planner == "oracle" else None)
    return jax.tree.map(lambda v: jnp.asarray(v, f), sc)


def paper_scenario(speed=units.kmh(PAPER["speed_kmh"]), mu_low=PAPER["mu_low"],
                   patch=(PAPER["patch_x0_m"], PAPER["patch_x1_m"]),
                   obstacle_x=PAPER["obstacle_x_m"], planner="nominal") -> Scenario:
    """The paper's scene (``PAPER``; mu ``MU_NOMINAL`` -> ``mu_low`` -> ``MU_NOMINAL``),
    with ``speed`` [m/s], patch (x0, x1) [m], obstacle centre [m] and the planner's
    friction (``PLANNER_MU``) as arguments."""
    road = RoadParams.patch(MU_NOMINAL, mu_low, *patch)
    return Scenario(road=road, scene=scene_for(road, speed, obstacle_x, planner),
                    speed=jnp.asarray(speed, jnp.result_type(float)))


@dataclasses.dataclass(frozen=True)
class Ranges:
    """Uniform ranges (lo, hi) of random scenes, drawn in this order.

    Attributes:
      mu_low: [-] friction of the full-width patch.
      patch_start: [m] X where the patch starts; patch_length: [m] its length.
      speed_kmh: [km/h] initial and target speed.
      obstacle_x: [m] X of the obstacle's centre (in the lane).
      mu_base: [-] friction outside the patch (not drawn).
      split_share: [-] the share of scenes whose patch is split-mu: it covers only the
        road left of the ego lane's centre line (Y > 0) or only the road right of it
        (Y < 0), so while the car is in its lane its left and right wheels see different
        friction (drawn after the rest, only when > 0, so scenes of ranges without it
        are unchanged).
    """

    mu_low: tuple = (0.1, 0.85)
    patch_start: tuple = (20.0, 70.0)
    patch_length: tuple = (20.0, 60.0)
    speed_kmh: tuple = (60.0, 100.0)
    obstacle_x: tuple = (50.0, 80.0)
    mu_base: float = MU_NOMINAL
    split_share: float = 0.0

    def __post_init__(self):
        for f in ("mu_low", "patch_start", "patch_length", "speed_kmh", "obstacle_x"):
            lo, hi = (float(v) for v in getattr(self, f))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"{f}: want finite (lo, hi) with lo <= hi, got "
                                 f"{getattr(self, f)!r}")
        if not (0 < self.mu_low[0] and self.mu_low[1] <= 1.5 and 0 < self.mu_base <= 1.5):
            raise ValueError("mu_low and mu_base: frictions in (0, 1.5]")
        if not (self.patch_length[0] > 0 and self.speed_kmh[0] > 0):
            raise ValueError("patch_length and speed_kmh: must be > 0")
        if not 0.0 <= self.split_share <= 1.0:
            raise ValueError(f"split_share: a share in [0, 1], got {self.split_share!r}")

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


#: the ranges each command draws from (stated here so they can be compared at a glance)
#: the sweep: speeds 40-120 km/h, obstacles 30-100 m, patches from the start to past
#: the farthest obstacle (before, over and after it), a quarter of them split-mu
SWEEP = Ranges(mu_low=(0.1, 0.85), patch_start=(0.0, 120.0), patch_length=(20.0, 60.0),
               speed_kmh=(40.0, 120.0), obstacle_x=(30.0, 100.0), split_share=0.25)
#: ``simulate --scenarios N`` draws from the sweep's ranges (its defaults are reproduce's)
SIMULATE = SWEEP
TUNE_CONTROLLER = Ranges(mu_low=(0.15, 0.6), patch_start=(15.0, 35.0),
                         patch_length=(20.0, 50.0), speed_kmh=(60.0, 90.0),
                         obstacle_x=(35.0, 50.0))
LOOP_DATA = Ranges(patch_start=(20.0, 120.0), patch_length=(20.0, 80.0),
                   obstacle_x=(40.0, 100.0))


def sample(ranges: Ranges, n: int, seed: int, stream: int) -> list[dict]:
    """``n`` random scenes as JSON-ready dicts (host side, NumPy, seeded by
    ``[seed, stream]``; scene i is the same whatever ``n``): ``mu_low``, ``patch_x0_m``,
    ``patch_x1_m``, ``speed_kmh``, ``obstacle_x_m`` and a ``noise_seed``."""
    rng = np.random.default_rng([seed, stream])
    out = []
    for _ in range(n):
        x0 = float(rng.uniform(*ranges.patch_start))
        out.append({"mu_low": float(rng.uniform(*ranges.mu_low)), "patch_x0_m": x0,
                    "patch_x1_m": x0 + float(rng.uniform(*ranges.patch_length)),
                    "speed_kmh": float(rng.uniform(*ranges.speed_kmh)),
                    "obstacle_x_m": float(rng.uniform(*ranges.obstacle_x)),
                    "noise_seed": int(rng.integers(0, 2**31 - 1))})
        if ranges.split_share > 0:
            split, left = rng.uniform() < ranges.split_share, rng.uniform() < 0.5
            if split:
                out[-1].update({"patch_y0_m": 0.0, "patch_y1_m": 1e6} if left
                               else {"patch_y0_m": -1e6, "patch_y1_m": 0.0})
    return out


def from_spec(sp: dict, noise_gain=0.0, dtype=None, mu_base=MU_NOMINAL,
              planner="nominal") -> Scenario:
    """The Scenario of one spec (a ``sample`` entry, ``PAPER``, or one a user wrote;
    ``noise_seed`` defaults to 0, the patch to the full road width unless ``patch_y0_m``
    / ``patch_y1_m`` say otherwise); ``planner``: the friction the APF reference
    assumes (``PLANNER_MU``)."""
    f = jnp.result_type(float) if dtype is None else dtype
    road = RoadParams.patch(mu_base, sp["mu_low"], sp["patch_x0_m"], sp["patch_x1_m"],
                            sp.get("patch_y0_m", -1e6), sp.get("patch_y1_m", 1e6))
    speed = units.kmh(sp["speed_kmh"])
    return Scenario(
        road=road, scene=scene_for(road, speed, sp["obstacle_x_m"], planner, f, mu_base),
        speed=jnp.asarray(speed, f),
        noise_seed=jnp.asarray(sp.get("noise_seed", 0), jnp.int32),
        noise_gain=jnp.asarray(noise_gain, f))


def stack(scens) -> Scenario:
    """Scenarios stacked along a new leading (batch) axis."""
    return jax.tree.map(lambda *v: jnp.stack(v), *scens)


def batch(specs, noise_gain=0.0, dtype=None, planner="nominal") -> Scenario:
    """A stacked Scenario batch of specs."""
    return stack([from_spec(sp, noise_gain, dtype, planner=planner) for sp in specs])
