"""Training data from the closed loop itself, in the ``datagen`` format.

The open-loop data of ``datagen.generate`` (random manoeuvres, 40-120 km/h) is not what an
estimator meets inside the loop: the MPC and the DYC steer and drive the car in their own
way (four-wheel steering, differential torques). The paper trained on data "driving on a
1.8 km road at 80 km/h" with 0.85 and 0.2 friction sections, i.e. near its test
condition. This module runs the closed loop with oracle forces over random paper-like
scenes and records the same groups as ``datagen`` (sensors, inputs, forces, truth) at the
control rate, so ``training.train`` and ``lstm`` take it unchanged.

Each scenario draws its scene over ``scenarios.LOOP_DATA`` (low-patch friction 0.1-0.85,
full width, patch start 20-120 m and length 20-80 m, speed 60-100 km/h, obstacle centre
40-100 m) and MPC weights Q in 1-50 and R in 1-1000 (log-uniform, between the tuned
and the paper's; the toe term at its default), run at the default MPC configuration
(0.05 s prediction step) with the APF planned for the nominal road, so the data includes
both smooth and aggressive steering, and runs that lose the car; ``like="study"`` runs
the loop as ``reproduce`` does instead (the paper's weights, the planner on the true
friction map), data drawn like the use. Controllers cycle over
``controllers`` chunk by chunk. Row k is the reading at the start of control step k+1,
i.e. after step k, with the command of step k in ``inputs`` (``datagen``'s convention).
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import closed_loop, datagen, dyc, hostcpu, mpc, scenarios, sensors, vehicle
from jax4wis.params import VehicleParams

RATE_HZ = 100.0  # the loop's control rate


#: the random streams of the scenes (``scenarios.sample``) and of the MPC weights
SCENE_STREAM, WEIGHT_STREAM = 5, 6


def sample(n: int, seed: int):
    """(scene specs, MPC weight specs) of ``n`` random runs (host side, seeded; run i is
    the same whatever ``n``): the scenes over ``scenarios.LOOP_DATA``, the weights Q
    (``q_phi`` = ``q_y``) in 1-50 and R in 1-1000, log-uniform."""
    specs = scenarios.sample(scenarios.LOOP_DATA, n, seed, SCENE_STREAM)
    rng = np.random.default_rng([seed, WEIGHT_STREAM])
    weights = []
    for _ in range(n):
        q = float(np.exp(rng.uniform(0.0, np.log(50.0))))
        weights.append({"q": q, "r": float(np.exp(rng.uniform(0.0, np.log(1000.0))))})
    return specs, weights


_FNS = {}


def _batch_fn(controller, n_steps):
    key = (controller, n_steps)
    if key in _FNS:
        return _FNS[key]
    params = VehicleParams()
    cfg = closed_loop.LoopConfig(controller=controller, estimator="oracle",
                                 dyc=dyc.DYCConfig(mu_mode="oracle"))
    zero4 = jnp.zeros(4)

    def one(scen, w):
        def body(c, _):
            c, log = closed_loop.step(params, w, scen, c, cfg)
            s1 = c.plant
            out1 = vehicle.outputs(params, scen.road, s1, vehicle.Command(zero4, zero4))
            row = {"sensors": sensors.to_array(sensors.measure(s1, out1)),
                   "inputs": jnp.concatenate([log.steer_cmd, log.torque_cmd]),
                   "forces": jnp.concatenate([out1.fx, out1.fy]),
                   "truth": jnp.concatenate([out1.fz, out1.mu, s1.delta, s1.torque])}
            return c, row
        _, rows = jax.lax.scan(body, closed_loop.init(params, scen, cfg), None,
                               length=n_steps)
        return rows
    _FNS[key] = hostcpu.jit(jax.vmap(one))
    return _FNS[key]


def _table(scen, w, controllers):
    to = lambda a: np.asarray(a).round(6).tolist()  # noqa: E731
    return {"controller": controllers, "speed_mps": to(scen.speed),
            "patch_mu": to(scen.road.patch_mu[:, 0]), "patch_x0_m": to(scen.road.patch_x0[:, 0]),
            "patch_x1_m": to(scen.road.patch_x1[:, 0]), "obstacle_x_m": to(scen.scene.obstacle_x),
            "q": to(w.q_y), "r": to(w.r)}


#: how the loop that makes the data is set up (``generate``'s ``like``): "random", random
#: MPC weights and the APF planned for the nominal road (the module docstring); "study",
#: the loop as ``reproduce`` runs it, the paper's weights (``mpc.MPCWeights()``) and the
#: planner on the true friction map, so the data are drawn like the use
LIKE = ("random", "study")


def generate(out_dir, n_scenarios, seconds, seed, controllers=closed_loop.CONTROLLERS,
             chunk=64, progress=True, like="random"):
    """Write a closed-loop data set into ``out_dir`` (existing and empty, or holding an
    interrupted run of the same generation, which goes on from the next shard); see the
    module docstring. Non-finite scenarios are dropped and listed. ``like``: the loop's
    set-up (``LIKE``). Returns the metadata dict."""
    from tqdm import tqdm

    if n_scenarios < 1:
        raise ValueError(f"scenarios: must be >= 1, got {n_scenarios}")
    if like not in LIKE:
        raise ValueError(f"like: one of {LIKE}, got {like!r}")
    bad = [c for c in controllers if c not in closed_loop.CONTROLLERS]
    if bad or not controllers:
        raise ValueError(f"controllers: from {closed_loop.CONTROLLERS}, got {controllers}")
    n_steps = int(round(seconds * RATE_HZ))
    if n_steps < 1:
        raise ValueError(f"seconds: {seconds} s gives no sample at {RATE_HZ:g} Hz")
    chunk = max(1, min(chunk, n_scenarios))
    prog = datagen.ShardProgress(out_dir, {
        "source": "closed-loop", "scenarios": int(n_scenarios), "seconds": float(seconds),
        "seed": int(seed), "controllers": list(controllers), "chunk": chunk,
        "ranges": scenarios.LOOP_DATA.to_json(), **({"like": like} if like != "random" else {})})
    specs, wspecs = sample(n_scenarios, seed)
    bar = tqdm(total=n_scenarios, initial=min(prog.chunks_done * chunk, n_scenarios),
               desc="generate (closed loop)", unit="scen", disable=not progress)
    for ci, c0 in enumerate(range(0, n_scenarios, chunk)):
        if ci < prog.chunks_done:
            continue
        controller = controllers[ci % len(controllers)]
        idx = np.arange(c0, c0 + chunk)
        # a short last chunk is padded with runs from the start (one compiled shape)
        scen = scenarios.batch([specs[i] for i in idx % n_scenarios],
                               planner="oracle" if like == "study" else "nominal")
        w = jax.tree.map(lambda *v: jnp.asarray(v, jnp.float32), *[
            mpc.MPCWeights() if like == "study" else mpc.MPCWeights(
                q_phi=wspecs[i]["q"], q_y=wspecs[i]["q"], r=wspecs[i]["r"])
            for i in idx % n_scenarios])
        logs = _batch_fn(controller, n_steps)(scen, w)
        logs = {k: np.asarray(v, np.float32) for k, v in logs.items()}
        real = idx < n_scenarios
        ok = datagen.finite_rows(logs) & real
        dropped = [{"index": int(i), "seed": int(seed), "controller": controller}
                   for i in idx[real & ~ok]]
        pick = lambda t: jax.tree.map(lambda a: np.asarray(a)[ok], t)  # noqa: E731
        t = _table(pick(scen), pick(w), [controller] * int(ok.sum()))
        t["index"] = idx[ok].tolist()
        n = datagen.write_shard(out_dir, prog.shards, logs, ok)
        prog.add(t, dropped, n)
        bar.update(int(real.sum()))
    bar.close()
    shards, dropped, table, n_written = prog.shards, prog.dropped, prog.table, prog.n_written
    meta = {
        "schema_version": sensors.SCHEMA_VERSION, "source": "closed-loop",
        "controllers": list(controllers), "estimator": "oracle",
        **({"like": like} if like != "random" else {}),
        "seed": int(seed), "seconds": float(seconds), "rate_hz": RATE_HZ,
        "plant_dt_s": closed_loop.LoopConfig().plant.dt, "samples_per_scenario": n_steps,
        "scenarios_requested": int(n_scenarios), "scenarios_written": n_written,
        "scenarios_dropped_nonfinite": len(dropped), "dropped": dropped,
        "channels": {g: list(c) for g, c in sensors.GROUPS.items()},
        "ranges": scenarios.LOOP_DATA.to_json(),
        "shards": shards, "params": datagen._params_json(VehicleParams()), "scenarios": table,
    }
    with open(os.path.join(out_dir, "metadata.json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    prog.finish()
    return meta
