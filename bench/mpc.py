"""MPC QP and closed-loop throughput.

1. The same fixed set of MPC QPs (random states near the paper scenario, paper and
   tuned weights; u and du bounds as rows) solved batched by ``jax4wis.qp.solve_batch``
   (the constrained problems compacted), by ``jit(vmap(jax4wis.qp.solve))`` (its ADMM
   default and jaxopt's BoxOSQP) and by OSQP (C) one QP at a time. Accuracy is the
   first-move error (over the QPs each reports solved) against OSQP run to 1e-10 with
   polishing.
2. Closed-loop throughput (simulated scenario-seconds per wall-second) of
   ``closed_loop.simulate`` vmapped over scenarios, at several batch sizes.

    python bench/mpc.py                      # writes bench/results/mpc.json
    python bench/mpc.py --qps 256 --batches 1 64 --loop-seconds 1
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import scipy.sparse as sp

import _results  # noqa: E402  (bench/ is on sys.path when run as a script)
from jax4wis import apf, closed_loop, mpc, qp, scenarios, units
from jax4wis.params import VehicleParams


def make_qps(n, seed=0):
    """(P, q, A, l, u, x_scale) batches of ``n`` MPC QPs, half with each weight set."""
    p = VehicleParams()
    cfg = mpc.MPCConfig()
    rng = np.random.default_rng(seed)
    x0 = np.stack([22.2 + rng.normal(size=n), 0.3 * rng.normal(size=n), 0.1 * rng.normal(size=n),
                   0.1 * rng.normal(size=n), 2.0 * rng.normal(size=n)], 1).astype(np.float32)
    u0 = rng.uniform(-0.3, 0.3, (n, 4)).astype(np.float32)
    fx = (100 * rng.normal(size=(n, 4))).astype(np.float32)
    xs = rng.uniform(20.0, 80.0, n).astype(np.float32)
    ys = rng.normal(size=n).astype(np.float32)
    tuned = np.arange(n) % 2 == 1
    w = mpc.MPCWeights(q_phi=jnp.where(tuned, mpc.TUNED.q_phi, 1.0),
                       q_y=jnp.where(tuned, mpc.TUNED.q_y, 1.0),
                       r=jnp.where(tuned, mpc.TUNED.r, 1000.0))

    def one(x0, u0, fx, xstart, ystart, w):
        phi, y, _ = apf.local_path(apf.Scene(), xstart, ystart, x0[0], cfg.n_pred, cfg.dt)
        ref = jnp.stack([phi, y], 1).reshape(-1)
        a, b, f0 = mpc.linearize(p, x0, u0, fx)
        f_mat, h_mat, e_vec = mpc.condense(*mpc.augment(*mpc.discretize(a, b, f0, x0, u0,
                                                                          cfg.dt)),
                                           cfg.n_pred, cfg.n_ctrl)
        return mpc.build_qp(cfg, w, f_mat, h_mat, e_vec, jnp.concatenate([x0, u0]), ref, u0)[:6]

    return jax.jit(jax.vmap(one))(x0, u0, fx, xs, ys, w)


def _osqp_solve(pm, q, a, lo, hi, eps, polish):
    m = osqp.OSQP()
    m.setup(sp.csc_matrix(np.triu(pm)), q, sp.csc_matrix(a), np.maximum(lo, -1e30),
            np.minimum(hi, 1e30), eps_abs=eps, eps_rel=eps, polishing=polish, verbose=False,
            max_iter=200000)
    return m.solve()


def bench_qp(n, repeats):
    qps = make_qps(n)
    pm, q, a, lo, hi, xs = [np.asarray(v, np.float64) for v in qps]
    ref = np.stack([_osqp_solve(pm[i], q[i], a[i], lo[i], hi[i], 1e-10, True).x[:4]
                    for i in range(n)])
    mcfg = mpc.MPCConfig()  # the settings the closed loop solves with
    # the hard rows depend only on the MPC configuration: one matrix for the batch, as
    # in the closed loop (checked, not assumed)
    assert np.all(a == a[:1])
    shared = list(qps[:2]) + [qps[2][0]] + list(qps[3:])
    axes = (0, 0, None, 0, 0, 0)
    admm = dict(settings=mcfg.qp)
    variants = [("ADMM + polish, compacted batch (jax4wis.qp.solve_batch)",
                 jax.jit(lambda *a: qp.solve_batch(*a[:5], x_scale=a[5], **admm))),
                ("ADMM + polish, vmap(jax4wis.qp.solve)",
                 jax.jit(jax.vmap(lambda *a: qp.solve(*a[:5], x_scale=a[5], **admm),
                                  in_axes=axes))),
                ("jaxopt BoxOSQP (batched, equilibrated)",
                 jax.jit(jax.vmap(lambda *a: qp.solve(*a[:5], x_scale=a[5], settings=qp.QPSettings(
                     method="boxosqp", tol=1e-5, maxiter=500)), in_axes=axes)))]
    rows = []
    for name, solve in variants:
        t0 = time.perf_counter()
        res = jax.block_until_ready(solve(*shared))
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(solve(*shared))
            times.append(time.perf_counter() - t0)
        err_jax = np.rad2deg(np.max(np.abs(np.asarray(res.z[:, :4], np.float64) - ref), axis=1))
        ok = np.asarray(res.status) == qp.SOLVED
        rows.append({"solver": name, "qps": n, "us_per_qp": 1e6 * min(times) / n,
                     "compile_s": round(first - min(times), 2), "solved": int(ok.sum()),
                     "unconstrained_exact": int(np.sum(np.asarray(res.unconstrained))),
                     "first_move_err_deg_max": float(err_jax[ok].max()),
                     "first_move_err_deg_median": float(np.median(err_jax[ok])),
                     "iterations_max": int(np.max(np.asarray(res.iterations)))})
    for eps in (1e-3, 1e-5):
        t0 = time.perf_counter()
        sols = [_osqp_solve(pm[i], q[i], a[i], lo[i], hi[i], eps, False) for i in range(n)]
        wall = time.perf_counter() - t0
        err = np.rad2deg(np.max(np.abs(np.stack([s.x[:4] for s in sols]) - ref), axis=1))
        rows.append({"solver": f"OSQP C {osqp.__version__} one at a time (setup+solve), "
                               f"eps {eps:g}", "qps": n, "us_per_qp": 1e6 * wall / n,
                     "compile_s": 0.0,
                     "solved": int(sum(s.info.status == "solved" for s in sols)),
                     "unconstrained_exact": None,
                     "first_move_err_deg_max": float(err.max()),
                     "first_move_err_deg_median": float(np.median(err)),
                     "iterations_max": None})
    return rows


def bench_loop(batches, seconds):
    p = VehicleParams()
    cfg = closed_loop.LoopConfig()
    n = int(round(seconds / cfg.plant.control_dt))
    rows = []
    for b in batches:
        rng = np.random.default_rng(b)
        mus = rng.uniform(0.2, 0.85, b)
        scen = jax.tree.map(lambda *v: jnp.stack(v), *[
            scenarios.paper_scenario(speed=units.kmh(80.0), mu_low=float(m)) for m in mus])
        run = jax.jit(jax.vmap(lambda sc: closed_loop.simulate(p, mpc.TUNED, sc, n, cfg)[1].y))
        t0 = time.perf_counter()
        jax.block_until_ready(run(scen))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(run(scen))
        wall = time.perf_counter() - t0
        rows.append({"batch": b, "simulated_s_each": seconds, "wall_s": round(wall, 3),
                     "compile_s": round(first - wall, 2),
                     "scenario_seconds_per_wall_second": b * seconds / wall})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--qps", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--loop-seconds", type=float, default=3.0,
                    help="simulated seconds per closed-loop run (default 3: the approach and "
                    "the avoidance, which starts near X = 30 m)")
    ap.add_argument("--out", default=os.path.join(_results.RESULTS, "mpc.json"))
    a = ap.parse_args(argv)
    qrows = bench_qp(a.qps, a.repeats)
    print(f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} cpus, jax {jax.__version__}")
    print(f"{'QP solver':62} {'us/QP':>9} {'solved':>7} {'err max deg':>12} {'err med deg':>12}")
    for r in qrows:
        print(f"{r['solver']:62} {r['us_per_qp']:9.1f} {r['solved']:7d} "
              f"{r['first_move_err_deg_max']:12.2e} {r['first_move_err_deg_median']:12.2e}")
    lrows = bench_loop(a.batches, a.loop_seconds)
    print(f"{'batch':>6} {'compile s':>10} {'wall s':>8} {'scenario-s / wall-s':>20}")
    for r in lrows:
        print(f"{r['batch']:6d} {r['compile_s']:10.2f} {r['wall_s']:8.3f} "
              f"{r['scenario_seconds_per_wall_second']:20.2f}")
    result = {"benchmark": "mpc",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "device": jax.devices()[0].device_kind, "jax": jax.__version__,
                          "osqp": osqp.__version__},
              "config": {"qps": a.qps, "repeats": a.repeats, "dtype": "float32 (ours), "
                         "float64 (OSQP)", "loop_batches": a.batches,
                         "loop_seconds": a.loop_seconds, "loop_weights": "tuned",
                         "loop_controller": "4wisd-dyc, oracle"},
              "qp": qrows, "closed_loop": lrows}
    _results.write(result, a.out)


if __name__ == "__main__":
    main()
