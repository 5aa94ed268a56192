"""MPC QP solvers on QPs recorded from the closed loop, and closed-loop throughput.

1. QPs recorded from the closed loop (``record_loop_qps``: 4wisd-dyc, oracle estimator,
   the default MPC and weights, scenes drawn from ``scenarios.SWEEP``), one per control
   step, solved by our ADMM in float32 (the loop's dtype) batched
   (``jax4wis.qp.solve_batch``, constrained problems compacted, and
   ``vmap(jax4wis.qp.solve)``, the loop's default path), and by peers: jaxopt's BoxOSQP
   (batched, float32), DAQP (exact active set, C, float64, one QP at a time), qpax
   (interior point in JAX, batched with vmap, float32) and OSQP (C, float64, one at a
   time). The QP has soft output rows (``qp.Soft``: a quadratic penalty on the
   violation) that only our solver takes as such: the peers solve the equivalent
   problem with one explicit slack per soft row (``slack_form``). Accuracy is the
   first-move error against OSQP on the slack form at 1e-10 with polishing, in float64,
   over the constrained QPs (the unconstrained minimiser is the exact solution of the
   others, which are counted apart), checked against DAQP. Our polishing is also
   counted: how many constrained QPs it certifies, in float32 and in float64.
2. Closed-loop throughput (simulated scenario-seconds per wall-second) of
   ``closed_loop.simulate`` vmapped over scenarios, with the loop's QP path
   (``vmap(qp.solve)``) and with ``MPC_QP.replace(compact=True)`` (``solve_batch``).

    python bench/mpc.py                      # writes bench/results/mpc.json
    python bench/mpc.py --scenarios 4 --record-seconds 2 --batches 1 16 --loop-seconds 0.5

The peers come from the ``bench-mpc`` extra (``pip install -e .[bench-mpc]``); a peer that
is not installed is left out of the table, with the reason in the JSON.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from ctypes import c_int

import jax
import jax.numpy as jnp
import numpy as np
import osqp

import _results  # noqa: E402  (bench/ is on sys.path when run as a script)
from jax4wis import apf, closed_loop, dyc, mpc, qp, scenarios
from jax4wis.params import VehicleParams
from jax4wis.testing import qp_reference

#: the loop the QPs are recorded from and the throughput is measured on
LOOP = closed_loop.LoopConfig(stop_off_road=True, dyc=dyc.DYCConfig(mu_mode="oracle"))
FIRST_MOVE_TOL_DEG = 1e-3
_KEYS = ("P", "q", "lo", "hi", "xs", "S", "ls", "us", "w1", "w2")


def _version(name):
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def _peer(name):
    try:
        return __import__(name), None
    except ImportError as e:  # an optional peer: reported, not required
        return None, f"{type(e).__name__}: {e}"


def record_loop_qps(n_scen, seconds, seed=0, stream=0, weights=None, cfg=LOOP):
    """The QP of every control step of ``n_scen`` closed-loop runs of ``seconds``.

    The loop is stepped with ``closed_loop.step`` in a ``lax.scan`` that also rebuilds
    each step's QP with ``mpc.qp_data`` from the carry the step starts from (state,
    planner heading, previous steer; the oracle estimator's forces and lateral speed
    are the plant's), so the QPs are exactly those the loop solved. Steps of a run
    frozen off the road (``stop_off_road``: no QP work) are dropped. Returns a dict of
    float32 NumPy arrays: the QP batch (``P``, ``q``, ``lo``, ``hi``, ``xs``, the soft
    rows ``S``, ``ls``, ``us``, ``w1``, ``w2``, the shared hard-row matrix ``A``), and the
    loop's own QP status, scenario index and step of each QP.
    """
    p = VehicleParams()
    w = mpc.MPCWeights() if weights is None else weights
    mcfg = cfg.mpc_config
    assert cfg.estimator == "oracle"  # x0's lateral speed below is the plant's
    scen = scenarios.batch(scenarios.sample(scenarios.SWEEP, n_scen, seed, stream),
                           dtype=jnp.float32)
    n = int(round(seconds / cfg.plant.control_dt))

    def run(sc):
        def body(c, _):
            s = c.plant
            phi_r, y_r, _ = apf.local_path(sc.scene, s.x, s.y, s.vx, mcfg.n_pred,
                                           mcfg.dt_pred, c.phi_plan)
            ref = jnp.stack([phi_r, y_r], axis=1).reshape(-1)
            x0 = jnp.stack([s.vx, s.vy, s.r, s.psi, s.y])
            c_next, log = closed_loop.step(p, w, sc, c, cfg)
            data = mpc.qp_data(mcfg, w, p, x0, c.u_prev, log.fx_hat, ref)
            # the step's own reference, as logged: checks that the rebuilt QP is its QP
            ref_gap = jnp.maximum(jnp.abs(log.y_ref - y_r[0]), jnp.abs(log.phi_ref - phi_r[0]))
            return c_next, (data, ~c.off_road, log.qp_status, ref_gap)
        return jax.lax.scan(body, closed_loop.init(p, sc, cfg), None, length=n)[1]

    (pm, q, a, lo, hi, xs, soft), live, status, gap = jax.tree.map(
        np.asarray, jax.jit(jax.vmap(run))(scen))
    assert np.all(gap == 0), f"rebuilt reference differs from the loop's by {gap.max()}"
    assert np.all(a == a[:1, :1])  # the hard rows depend only on the configuration
    keep = live.reshape(-1)
    flat = lambda v: v.reshape((-1,) + v.shape[2:])[keep]  # noqa: E731
    out = {k: flat(v) for k, v in zip(_KEYS, (pm, q, lo, hi, xs, *soft))}
    out["A"] = a[0, 0]
    out["loop_status"] = flat(status)
    out["scenario"] = flat(np.broadcast_to(np.arange(n_scen)[:, None], live.shape))
    out["step"] = flat(np.broadcast_to(np.arange(n)[None, :], live.shape))
    return out


def subset(qps, idx):
    return {k: (v if k == "A" else v[idx]) for k, v in qps.items()}


def slack_form(qps, i):
    """QP ``i`` with one explicit slack s >= 0 per soft row, float64
    (``jax4wis.testing.qp_reference.slack_form``): (H, f, G, gl, gu, n_z) with the bound
    s >= 0 as the last k rows of G."""
    g = {k: np.asarray(v[i] if k != "A" else v, np.float64) for k, v in qps.items()
         if k in _KEYS + ("A",)}
    form = qp_reference.slack_form(g["P"], g["q"], g["A"], g["lo"], g["hi"], g["S"],
                                   g["ls"], g["us"], g["w1"], g["w2"])
    return (*form, g["q"].shape[0])


def reference(qps):
    """First moves (N, 4) of OSQP at 1e-10 with polishing on the slack form (float64),
    and OSQP's status of each."""
    ref, ok = [], []
    for i in range(qps["q"].shape[0]):
        r = qp_reference.osqp_solve(*slack_form(qps, i)[:5], 1e-10, True)
        ref.append(r.x[:4])
        ok.append(r.info.status == "solved")
    return np.stack(ref), np.asarray(ok)


def _args(qps, dtype):
    """Our solvers' arguments: (P, q, A (shared), lo, hi, xs) and the soft rows."""
    c = lambda k: jnp.asarray(qps[k], dtype)  # noqa: E731
    return ([c("P"), c("q"), c("A"), c("lo"), c("hi"), c("xs")],
            qp.Soft(c("S"), c("ls"), c("us"), c("w1"), c("w2")))


_AXES = (0, 0, None, 0, 0, 0, 0)


def polish_counts(qps, settings, dtype):
    """(unconstrained exact, polished, SOLVED, first moves) of ``vmap(qp.solve_info)``
    in ``dtype`` (float64: call under ``jax.enable_x64``)."""
    args, soft = _args(qps, dtype)
    f = jax.jit(jax.vmap(lambda pm, q, a, lo, hi, xs, s: qp.solve_info(
        pm, q, a, lo, hi, x_scale=xs, soft=s, settings=settings), in_axes=_AXES))
    res, polished = f(*args, soft)
    return (np.asarray(res.unconstrained), np.asarray(polished),
            np.asarray(res.status) == qp.SOLVED, np.asarray(res.z[:, :4], np.float64))


def _timed(fn, repeats):
    """(result of the last call, best wall time of ``repeats`` calls, compile estimate)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, best, max(first - best, 0.0)


def _row(name, qset, n, wall, compile_s, ok, err, constrained, note=""):
    """One table row; ``err`` (first-move error, deg) over the constrained QPs."""
    ok_c, err_c = ok[constrained], err[constrained]
    good = err_c[ok_c]
    return {"solver": name, "set": qset, "qps": int(n), "constrained": int(constrained.sum()),
            "us_per_qp": 1e6 * wall / n, "compile_s": round(compile_s, 2),
            "failed": int((~ok).sum()), "failed_constrained": int((~ok_c).sum()),
            "solved_over_1e-3_deg": int(np.sum(good > FIRST_MOVE_TOL_DEG)),
            "first_move_err_deg_max": float(good.max()) if good.size else None,
            "first_move_err_deg_median": float(np.median(good)) if good.size else None,
            # over every constrained QP, reported solved or not (a peer's own flag may be
            # stricter than its answer: qpax's absolute tolerance in float32)
            "first_move_err_deg_max_any": float(err_c.max()) if err_c.size else None,
            "note": note}


def _err(z4, ref):
    return np.rad2deg(np.max(np.abs(np.asarray(z4, np.float64) - ref), axis=1))


def bench_ours(qps, ref, constrained, qset, repeats, settings=mpc.MPC_QP):
    args, soft = _args(qps, jnp.float32)
    n = qps["q"].shape[0]
    runs = [("ours: ADMM + polish, compacted batch (qp.solve_batch), float32",
             jax.jit(lambda pm, q, a, lo, hi, xs, s: qp.solve_batch(
                 pm, q, a, lo, hi, x_scale=xs, soft=s, settings=settings))),
            ("ours: ADMM + polish, vmap(qp.solve) (uncompacted), float32",
             jax.jit(jax.vmap(lambda pm, q, a, lo, hi, xs, s: qp.solve(
                 pm, q, a, lo, hi, x_scale=xs, soft=s, settings=settings), in_axes=_AXES)))]
    rows = []
    for name, fn in runs:
        res, wall, comp = _timed(lambda: fn(*args, soft), repeats)
        ok = np.asarray(res.status) == qp.SOLVED
        rows.append(_row(name, qset, n, wall, comp, ok, _err(res.z[:, :4], ref), constrained,
                         f"iterations max {int(np.max(np.asarray(res.iterations)))}"))
    return rows


def bench_boxosqp(qps, ref, constrained, qset, repeats, tol=1e-5, maxiter=500):
    """jaxopt BoxOSQP through ``qp.solve(method="boxosqp")`` on the slack form, float32."""
    forms = [slack_form(qps, i) for i in range(qps["q"].shape[0])]
    h, f, gm, gl, gu = [jnp.asarray(np.stack([fm[j] for fm in forms]), jnp.float32)
                        for j in range(5)]
    nz = forms[0][5]
    k = h.shape[1] - nz
    xs = jnp.concatenate([jnp.asarray(qps["xs"], jnp.float32),
                          jnp.ones((h.shape[0], k), jnp.float32)], axis=1)
    st = qp.QPSettings(method="boxosqp", tol=tol, maxiter=maxiter)
    fn = jax.jit(jax.vmap(lambda *a: qp.solve(*a[:5], x_scale=a[5], settings=st),
                          in_axes=(0, 0, None, 0, 0, 0)))
    res, wall, comp = _timed(lambda: fn(h, f, gm[0], gl, gu, xs), repeats)
    ok = np.asarray(res.status) == qp.SOLVED
    return _row(f"jaxopt BoxOSQP (batched, cg, tol {tol:g}, maxiter {maxiter}), slack form, "
                "float32", qset, h.shape[0], wall, comp, ok, _err(res.z[:, :4], ref),
                constrained)


def bench_osqp(qps, ref, constrained, qset, eps):
    n = qps["q"].shape[0]
    forms = [slack_form(qps, i)[:5] for i in range(n)]
    t0 = time.perf_counter()
    sols = [qp_reference.osqp_solve(*fm, eps, False) for fm in forms]
    wall = time.perf_counter() - t0
    ok = np.asarray([s.info.status == "solved" for s in sols])
    return _row(f"OSQP C {osqp.__version__} one at a time (setup + solve), eps {eps:g}, slack "
                "form, float64", qset, n, wall, 0.0, ok,
                _err(np.stack([s.x[:4] for s in sols]), ref), constrained)


def bench_daqp(daqp, qps, ref, constrained, qset):
    """DAQP (C) one QP at a time on the slack form, float64. Time: the calls from Python
    (wall), and DAQP's own setup + solve times in the note."""
    n = qps["q"].shape[0]
    forms = []
    for i in range(n):
        h, f, gm, gl, gu, nz = slack_form(qps, i)
        k = h.shape[0] - nz
        # DAQP: the first entries of the bounds beyond A's rows bound x itself: z free,
        # s >= 0 (its last k rows), then the general rows (|b| >= 1e30 is no bound)
        bu = np.concatenate([np.full(nz + k, 1e30), np.minimum(gu[:-k], 1e30)])
        bl = np.concatenate([np.full(nz, -1e30), np.zeros(k), np.maximum(gl[:-k], -1e30)])
        forms.append((np.ascontiguousarray(h), f, np.ascontiguousarray(gm[:-k]), bu, bl,
                      np.zeros(bu.shape[0], dtype=c_int)))
    t0 = time.perf_counter()
    sols = [daqp.solve(*fm) for fm in forms]
    wall = time.perf_counter() - t0
    ok = np.asarray([s[2] == 1 for s in sols])
    inner = sum(s[3]["setup_time"] + s[3]["solve_time"] for s in sols)
    return _row(f"DAQP {_version('daqp')} (C, exact active set) one at a time, slack form, "
                "float64", qset, n, wall,
                0.0, ok, _err(np.stack([s[0][:4] for s in sols]), ref), constrained,
                f"DAQP's own setup + solve time {1e6 * inner / n:.1f} us/QP; iterations max "
                f"{max(s[3]['iterations'] for s in sols)}"), np.stack([s[0][:4] for s in sols])


def bench_qpax(qpax, qps, ref, constrained, qset, repeats, dtype=jnp.float32):
    """qpax (primal-dual interior point, JAX) batched with vmap on the slack form, as
    G x <= h (each two-sided row as two), no equality rows."""
    forms = [slack_form(qps, i) for i in range(qps["q"].shape[0])]
    gs, hs = [], []
    for h, f, gm, gl, gu, nz in forms:
        up, lo = np.isfinite(gu), np.isfinite(gl)
        gs.append(np.vstack([gm[up], -gm[lo]]))
        hs.append(np.concatenate([gu[up], -gl[lo]]))
    c = lambda v: jnp.asarray(np.stack(v), dtype)  # noqa: E731
    hh, ff, gg, hv = c([fm[0] for fm in forms]), c([fm[1] for fm in forms]), c(gs), c(hs)
    nx = hh.shape[1]
    ae, be = jnp.zeros((0, nx), dtype), jnp.zeros((0,), dtype)
    # G per QP: the soft rows' S differ from QP to QP
    fn = jax.jit(jax.vmap(lambda h, f, g, hv: qpax.solve_qp(h, f, ae, be, g, hv)))
    out, wall, comp = _timed(lambda: fn(hh, ff, gg, hv), repeats)
    x, conv, iters = out[0], np.asarray(out[4]), np.asarray(out[5])
    ok = (conv == 1) & np.all(np.isfinite(np.asarray(x)), axis=1)
    return _row(f"qpax {_version('qpax')} (interior point, JAX) vmap, slack form, "
                f"{np.dtype(dtype).name}", qset, hh.shape[0], wall, comp, ok,
                _err(x[:, :4], ref), constrained,
                f"default tolerance (1e-5 on the KKT residual, absolute) and max_iter 30; "
                f"iterations max {int(iters.max())}")


def bench_qp(n_scen, seconds, repeats, seed=0, all_cap=4096, osqp_eps=(1e-3, 1e-5),
             boxosqp=True):
    t0 = time.perf_counter()
    qps = record_loop_qps(n_scen, seconds, seed)
    record_s = time.perf_counter() - t0
    n = qps["q"].shape[0]
    t0 = time.perf_counter()
    ref, ref_ok = reference(qps)
    ref_s = time.perf_counter() - t0
    info = {"scenarios": n_scen, "seconds_each": seconds, "qps": int(n),
            "record_s": round(record_s, 1), "reference_s": round(ref_s, 1),
            "reference_not_solved": int((~ref_ok).sum()),
            "loop_qps_not_solved": int(np.sum(qps["loop_status"] != qp.SOLVED))}

    # polishing, float32 (the loop's dtype) and float64; the unconstrained minimiser is
    # exact for the rest (SOLVED with no iterations) and counted apart
    polish = {}
    unc = None
    for name, dt in (("float32", jnp.float32), ("float64", jnp.float64)):
        with jax.enable_x64(dt == jnp.float64):
            u_, pol, ok, z4 = polish_counts(qps, mpc.MPC_QP, dt)
        unc = u_ if unc is None else unc
        c = ~u_
        err = _err(z4, ref)
        polish[name] = {"constrained": int(c.sum()), "unconstrained_exact": int(u_.sum()),
                        "polished": int(pol[c].sum()), "solved": int(ok.sum()),
                        "solved_constrained": int(ok[c].sum()),
                        "solved_over_1e-3_deg": int(np.sum(ok & c & (err > FIRST_MOVE_TOL_DEG))),
                        "first_move_err_deg_max": float(err[ok & c].max()) if (ok & c).any()
                        else None}
    constrained = ~unc
    info["constrained"] = int(constrained.sum())

    # "all": the loop's mix (at most all_cap of them, drawn at random: the peers that run
    # one QP at a time are slow); "constrained": every constrained QP
    mix = np.arange(n) if n <= all_cap else np.sort(
        np.random.default_rng(seed).choice(n, all_cap, replace=False))
    info["all_set"] = int(mix.size)
    sets = [("all", mix), ("constrained", np.flatnonzero(constrained))]
    rows, notes = [], {}
    daqp, notes["daqp"] = _peer("daqp")
    qpax, notes["qpax"] = _peer("qpax")
    for qset, idx in sets:
        if idx.size == 0:
            continue
        sq, sr, sc = subset(qps, idx), ref[idx], constrained[idx]
        rows += bench_ours(sq, sr, sc, qset, repeats)
        if boxosqp:
            rows.append(bench_boxosqp(sq, sr, sc, qset, 1 if qset == "all" else repeats))
        if daqp is not None:
            row, z_daqp = bench_daqp(daqp, sq, sr, sc, qset)
            rows.append(row)
            if qset == "all":  # the reference checked against an exact active-set solve
                info["reference_vs_daqp_deg_max"] = float(_err(z_daqp, sr).max())
        if qpax is not None:
            for dt in (jnp.float32, jnp.float64):
                with jax.enable_x64(dt == jnp.float64):
                    rows.append(bench_qpax(qpax, sq, sr, sc, qset,
                                           1 if qset == "all" else repeats, dt))
        for eps in osqp_eps:
            rows.append(bench_osqp(sq, sr, sc, qset, eps))
    return info, polish, rows, {k: v for k, v in notes.items() if v}


def bench_loop(batches, seconds, repeats, seed=1):
    """Scenario-seconds per wall-second of the loop (``LOOP``, default weights, scenes of
    ``scenarios.SWEEP``) with its QP path and with ``compact=True``, timed alternately."""
    p = VehicleParams()
    w = mpc.MPCWeights()
    n = int(round(seconds / LOOP.plant.control_dt))
    paths = {"vmap(qp.solve)": LOOP,
             "compact (solve_batch)": closed_loop.LoopConfig(
                 stop_off_road=True, dyc=LOOP.dyc,
                 mpc=mpc.MPCConfig(qp=mpc.MPC_QP.replace(compact=True)))}
    rows = []
    for b in batches:
        scen = scenarios.batch(scenarios.sample(scenarios.SWEEP, b, seed, 0), dtype=jnp.float32)
        runs, best, comp, out = {}, {}, {}, {}
        for name, cfg in paths.items():
            runs[name] = jax.jit(jax.vmap(
                lambda sc, cfg=cfg: closed_loop.simulate(p, w, sc, n, cfg)[1]))
            t0 = time.perf_counter()
            jax.block_until_ready(runs[name](scen))
            comp[name] = time.perf_counter() - t0
            best[name] = np.inf
        for _ in range(repeats):  # alternately, so that both see the same machine load
            for name in paths:
                t0 = time.perf_counter()
                out[name] = jax.block_until_ready(runs[name](scen))
                best[name] = min(best[name], time.perf_counter() - t0)
        for name in paths:
            log = out[name]
            live = ~np.asarray(log.off_road)
            rows.append({"batch": b, "qp_path": name, "simulated_s_each": seconds,
                         "wall_s": round(best[name], 3),
                         "compile_s": round(comp[name] - best[name], 2),
                         "scenario_seconds_per_wall_second": b * seconds / best[name],
                         "qps_not_solved": int(np.sum((np.asarray(log.qp_status) != qp.SOLVED)
                                                      & live)),
                         "qp_iterations_max": int(np.max(np.asarray(log.qp_iterations))),
                         "left_road": int(np.sum(np.asarray(log.off_road)[:, -1]))})
    return rows


def _print_qp(info, polish, rows):
    print(f"{info['qps']} loop QPs ({info['scenarios']} scenarios x {info['seconds_each']} s), "
          f"{info['constrained']} constrained; reference (OSQP 1e-10) not solved: "
          f"{info['reference_not_solved']}; vs DAQP max "
          f"{info.get('reference_vs_daqp_deg_max', float('nan')):.1e} deg")
    for k, v in polish.items():
        print(f"polishing, {k}: {v}")
    print(f"{'QP solver':86} {'set':>11} {'us/QP':>9} {'failed':>6} {'>1e-3':>5} "
          f"{'err max deg':>11} {'err med deg':>11}")
    for r in rows:
        fm = lambda v: f"{v:11.2e}" if v is not None else f"{'-':>11}"  # noqa: E731
        print(f"{r['solver']:86} {r['set']:>11} {r['us_per_qp']:9.1f} {r['failed']:6d} "
              f"{r['solved_over_1e-3_deg']:5d} {fm(r['first_move_err_deg_max'])} "
              f"{fm(r['first_move_err_deg_median'])}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=32,
                    help="closed-loop runs the QPs are recorded from (default 32)")
    ap.add_argument("--record-seconds", type=float, default=6.0,
                    help="simulated seconds of each recorded run (default 6: the avoidance "
                    "of obstacles up to 100 m away)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the recorded scenes")
    ap.add_argument("--all-cap", type=int, default=4096,
                    help="QPs of the 'all' set (drawn from the recorded ones; default 4096)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-boxosqp", action="store_true", help="leave jaxopt's BoxOSQP out")
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 256, 1024],
                    help="closed-loop batch sizes (none: skip the throughput part)")
    ap.add_argument("--loop-seconds", type=float, default=2.0,
                    help="simulated seconds per closed-loop throughput run (default 2)")
    ap.add_argument("--loop-repeats", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(_results.RESULTS, "mpc.json"))
    a = ap.parse_args(argv)
    print(f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} cpus, jax {jax.__version__}")
    info, polish, qrows, missing = bench_qp(a.scenarios, a.record_seconds, a.repeats, a.seed,
                                            a.all_cap, boxosqp=not a.no_boxosqp)
    _print_qp(info, polish, qrows)
    for k, v in missing.items():
        print(f"{k}: not run ({v})")
    lrows = bench_loop(a.batches, a.loop_seconds, a.loop_repeats) if a.batches else []
    print(f"{'batch':>6} {'QP path':>22} {'compile s':>10} {'wall s':>8} "
          f"{'scenario-s / wall-s':>20} {'QPs not solved':>15}")
    for r in lrows:
        print(f"{r['batch']:6d} {r['qp_path']:>22} {r['compile_s']:10.2f} {r['wall_s']:8.3f} "
              f"{r['scenario_seconds_per_wall_second']:20.2f} {r['qps_not_solved']:15d}")
    versions = {"jax": jax.__version__, "osqp": osqp.__version__,
                **{k: _version(k) for k in ("daqp", "qpax", "jaxopt")}}
    result = {"benchmark": "mpc",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "device": jax.devices()[0].device_kind, **versions},
              "config": {"record_scenarios": a.scenarios, "record_seconds": a.record_seconds,
                         "seed": a.seed, "all_cap": a.all_cap, "repeats": a.repeats,
                         "qp_settings": repr(mpc.MPC_QP),
                         "dtype": "float32 (ours, BoxOSQP), float64 (OSQP, DAQP), both "
                         "(qpax)",
                         "loop_batches": a.batches, "loop_seconds": a.loop_seconds,
                         "loop_weights": "mpc.MPCWeights() (paper Q = 1, R = 1000, toe)",
                         "loop_controller": "4wisd-dyc, oracle estimator, stop_off_road, "
                         "DYC mu oracle", "scenes": "scenarios.SWEEP"},
              "recorded": info, "polish": polish, "qp": qrows, "peers_missing": missing,
              "closed_loop": lrows}
    _results.write(result, a.out)


if __name__ == "__main__":
    main()
