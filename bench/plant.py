"""Truth-plant throughput: vehicle-steps per second (one vehicle-step = one 1 kHz RK4
step of one car), JAX (jit + vmap + scan, float32) at several batch sizes, beside
the independent per-step NumPy implementation in ``jax4wis.testing.numpy_plant``
(a Python loop over time, vectorised over the batch).

    python bench/plant.py                # batches 1, 256, 4096; writes bench/results/plant.json
    python bench/plant.py --batches 1 64 --seconds 0.5

Compile time is measured apart (first call minus a steady call); steady time is the
best of ``--repeats`` calls after ``block_until_ready``.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import _results  # noqa: E402  (bench/ is on sys.path when run as a script)
from jax4wis import integrators, rollout, units, vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams
from jax4wis.testing import numpy_plant


def _scenario(batch, n_ctrl, dtype=np.float32):
    """Speeds 40-120 km/h, sine steer of varied phase and 4WS ratio, constant torque."""
    rng = np.random.default_rng(0)
    speed = units.kmh(rng.uniform(40, 120, batch)).astype(dtype)
    t = np.arange(n_ctrl) * 0.01
    phase = rng.uniform(0, 2 * np.pi, batch)
    ratio = np.array([1.0, 1.0, -0.3, -0.3])
    steer = (units.deg(1.5) * np.sin(2 * np.pi * 0.5 * t[:, None] + phase)[..., None]
             * ratio).astype(dtype)                                    # (T, B, 4)
    torque = np.full((n_ctrl, batch, 4), 80.0, dtype)
    return speed, steer, torque


def bench_jax(params, road, batch, n_ctrl, cfg, repeats):
    speed, steer, torque = _scenario(batch, n_ctrl)
    s0 = jax.vmap(lambda v: vehicle.initial_state(params, v))(jnp.asarray(speed))
    cmds = vehicle.Command(jnp.asarray(steer), jnp.asarray(torque))

    @jax.jit
    def run(s0, cmds):
        sim = lambda s, c: rollout.simulate(params, road, s, c, cfg,  # noqa: E731
                                            log_fn=lambda p, r, x, u: x.r)
        return jax.vmap(sim, in_axes=(0, 1))(s0, cmds)

    t0 = time.perf_counter()
    jax.block_until_ready(run(s0, cmds))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(s0, cmds))
        times.append(time.perf_counter() - t0)
    steady = min(times)
    steps = batch * n_ctrl * cfg.n_sub
    return {"impl": "jax", "batch": batch, "plant_steps": n_ctrl * cfg.n_sub,
            "compile_s": round(first - steady, 3), "steady_s": round(steady, 4),
            "vehicle_steps_per_s": steps / steady}


def bench_numpy(params, road, batch, n_ctrl, cfg):
    speed, steer, torque = _scenario(batch, n_ctrl)
    s0 = jax.vmap(lambda v: vehicle.initial_state(params, v))(jnp.asarray(speed))
    x0 = numpy_plant.state_to_flat(s0).astype(np.float32)
    cmds = np.concatenate([steer, torque], axis=-1)
    P = numpy_plant.NumpyParams.from_params(params, road, dtype=np.float32)
    t0 = time.perf_counter()
    numpy_plant.rollout(P, x0, cmds, cfg.dt, cfg.n_sub)
    wall = time.perf_counter() - t0
    steps = batch * n_ctrl * cfg.n_sub
    return {"impl": "numpy", "batch": batch, "plant_steps": n_ctrl * cfg.n_sub,
            "compile_s": 0.0, "steady_s": round(wall, 4), "vehicle_steps_per_s": steps / wall}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 256, 4096])
    ap.add_argument("--seconds", type=float, default=0.2,
                    help="simulated seconds per timed JAX call (default 0.2 = 200 plant steps)")
    ap.add_argument("--numpy-seconds", type=float, default=0.05,
                    help="simulated seconds for the (slow) NumPy runs (default 0.05)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rk4-unroll", action="store_true",
                    help="time the RK4 step with its four stages written out "
                         "(integrators.rk4(unroll=True)) instead of the default stage loop")
    ap.add_argument("--out", default=os.path.join(_results.RESULTS, "plant.json"))
    a = ap.parse_args(argv)
    if a.rk4_unroll:
        rollout.rk4 = functools.partial(integrators.rk4, unroll=True)
    params = VehicleParams()
    road = RoadParams.patch(0.85, 0.2, 40.0, 120.0)
    cfg = PlantConfig()
    n_ctrl = max(1, int(round(a.seconds / cfg.control_dt)))
    n_np = max(1, int(round(a.numpy_seconds / cfg.control_dt)))
    rows = []
    for b in a.batches:
        rows.append(bench_jax(params, road, b, n_ctrl, cfg, a.repeats))
        rows.append(bench_numpy(params, road, b, n_np, cfg))
    np1 = next(r["vehicle_steps_per_s"] for r in rows if r["impl"] == "numpy")
    for r in rows:
        same = next(x["vehicle_steps_per_s"] for x in rows
                    if x["impl"] == "numpy" and x["batch"] == r["batch"])
        r["x_numpy_same_batch"] = r["vehicle_steps_per_s"] / same
        r["x_numpy_batch_%d" % a.batches[0]] = r["vehicle_steps_per_s"] / np1
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{os.cpu_count()} cpus, jax {jax.__version__}, float32, dt {cfg.dt * 1e3:g} ms")
    print(f"{'impl':6} {'batch':>6} {'compile s':>10} {'steady s':>9} {'veh-steps/s':>12} "
          f"{'x numpy same B':>15} {'x numpy B=' + str(a.batches[0]):>13}")
    for r in rows:
        print(f"{r['impl']:6} {r['batch']:6d} {r['compile_s']:10.2f} {r['steady_s']:9.4f} "
              f"{r['vehicle_steps_per_s']:12.4g} {r['x_numpy_same_batch']:15.1f} "
              f"{r['x_numpy_batch_%d' % a.batches[0]]:13.1f}")
    result = {
        "benchmark": "plant", "unit": "vehicle-steps/s (one 1 kHz RK4 step of one car)",
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "backend": jax.default_backend(),
                    "device": jax.devices()[0].device_kind, "jax": jax.__version__,
                    "numpy": np.__version__, "python": platform.python_version()},
        "config": {"dtype": "float32", "dt_s": cfg.dt, "n_sub": cfg.n_sub,
                   "jax_plant_steps": n_ctrl * cfg.n_sub, "numpy_plant_steps": n_np * cfg.n_sub,
                   "repeats": a.repeats, "road": "mu 0.85 with a 0.2 patch 40-120 m",
                   "rk4": "stages written out" if a.rk4_unroll else "stage loop",
                   "batches": a.batches},
        "rows": rows,
    }
    _results.write(result, a.out)


if __name__ == "__main__":
    main()
