"""GP-EI Bayesian optimisation: simple regret and time per iteration against peers.

Same functions, seeds, budgets and initial-design size for every optimiser:

* ``jax4wis``: ``jax4wis.bayesopt.Optimizer`` (ask/tell, float64 GP-EI in JAX).
* ``optuna-gp``: ``optuna.samplers.GPSampler(deterministic_objective=True)`` (torch).
* ``skopt-gp``: ``skopt.gp_minimize(acq_func="EI")`` (scikit-learn GP).
* ``bayes_opt``: ``bayes_opt.BayesianOptimization`` with its EI (continuous only).

Peers are optional (a separate environment; rows say "not installed"). Simple regret
after k evaluations is ``min(f_1..f_k) - f*``; time per iteration is the optimiser's
own wall time per GP-phase proposal (objective time excluded; ours after compilation,
whose time is reported apart from a warm-up run on another seed). Seeds run one at a
time, every optimiser in turn, so that a shared machine's drifting load falls on all
of them alike.

    python bench/bayesopt.py                       # writes bench/results/bayesopt.json
    python bench/bayesopt.py --seeds 3 --functions branin --peers optuna-gp
    python bench/bayesopt.py --peers --set local_steps=15 gp.n_screen=4 --out /tmp/b.json
    # ours again on branin, the peers only on camel6; branin's stored peer rows are kept
    python bench/bayesopt.py --functions branin camel6 --peer-functions camel6 \
        --append --keep-peers
    # ours against each peer with a bootstrap interval per cell, from a results file
    python bench/bayesopt.py --compare bench/results/bayesopt.json
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import json
import math
import os
import platform
import time

import numpy as np

import _results  # noqa: E402  (bench/ is on sys.path when run as a script)
from jax4wis import bayesopt as bo
from jax4wis.bayesopt.propose import bucket


# ---------------------------------------------------------------- test functions
def branin(p):
    x1, x2 = p["x1"], p["x2"]
    b, c, t = 5.1 / (4 * math.pi ** 2), 5 / math.pi, 1 / (8 * math.pi)
    return (x2 - b * x1 ** 2 + c * x1 - 6) ** 2 + 10 * (1 - t) * math.cos(x1) + 10


_H6_A = np.array([[10, 3, 17, 3.5, 1.7, 8], [0.05, 10, 17, 0.1, 8, 14],
                  [3, 3.5, 1.7, 10, 17, 8], [17, 8, 0.05, 10, 0.1, 14]])
_H6_P = 1e-4 * np.array([[1312, 1696, 5569, 124, 8283, 5886],
                         [2329, 4135, 8307, 3736, 1004, 9991],
                         [2348, 1451, 3522, 2883, 3047, 6650],
                         [4047, 8828, 8732, 5743, 1091, 381]])
_HARTMANN_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])  # the same for Hartmann3 and 6


def _hartmann(p, a, pp):
    x = np.array([p[f"x{i}"] for i in range(a.shape[1])])
    return float(-np.sum(_HARTMANN_ALPHA * np.exp(-np.sum(a * (x - pp) ** 2, axis=1))))


def hartmann6(p):
    return _hartmann(p, _H6_A, _H6_P)


_H3_A = np.array([[3.0, 10, 30], [0.1, 10, 35], [3.0, 10, 30], [0.1, 10, 35]])
_H3_P = 1e-4 * np.array([[3689, 1170, 2673], [4699, 4387, 7470], [1091, 8732, 5547],
                         [381, 5743, 8828]])


def hartmann3(p):
    return _hartmann(p, _H3_A, _H3_P)


def rosenbrock4(p):
    x = np.array([p[f"x{i}"] for i in range(4)])
    return float(np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2))


def camel6(p):
    """Six-hump camel: six local minima, two of them global."""
    x1, x2 = p["x1"], p["x2"]
    return (4 - 2.1 * x1 ** 2 + x1 ** 4 / 3) * x1 ** 2 + x1 * x2 + (-4 + 4 * x2 ** 2) * x2 ** 2


_SHEKEL_BETA = 0.1 * np.array([1, 2, 2, 4, 4, 6, 3, 7, 5, 5.0])
_SHEKEL_C = np.array([[4, 1, 8, 6, 3, 2, 5, 8, 6, 7], [4, 1, 8, 6, 7, 9, 3, 1, 2, 3.6],
                      [4, 1, 8, 6, 3, 2, 5, 8, 6, 7], [4, 1, 8, 6, 7, 9, 3, 1, 2, 3.6]])


def shekel10(p):
    """Shekel (m = 10) in 4-D: ten narrow wells, the deepest near (4, 4, 4, 4)."""
    x = np.array([p[f"x{i}"] for i in range(4)])
    return float(-np.sum(1.0 / (np.sum((x[:, None] - _SHEKEL_C) ** 2, axis=0) + _SHEKEL_BETA)))


def goldstein_price(p):
    """Goldstein-Price: values from 3 to 1e6 on [-2, 2]^2, minimum 3 at (0, -1)."""
    x1, x2 = p["x1"], p["x2"]
    a = 1 + (x1 + x2 + 1) ** 2 * (19 - 14 * x1 + 3 * x1 ** 2 - 14 * x2 + 6 * x1 * x2
                                  + 3 * x2 ** 2)
    b = 30 + (2 * x1 - 3 * x2) ** 2 * (18 - 32 * x1 + 12 * x1 ** 2 + 48 * x2
                                       - 36 * x1 * x2 + 27 * x2 ** 2)
    return a * b


def styblinski_tang4(p):
    """Styblinski-Tang in 4-D: separable, 2^4 local minima, the global one in a corner
    region (x_i = -2.9035 on [-5, 5])."""
    x = np.array([p[f"x{i}"] for i in range(4)])
    return float(0.5 * np.sum(x ** 4 - 16 * x ** 2 + 5 * x))


def levy5(p):
    """Levy in 5-D on [-10, 10]^5: a rugged sine-modulated bowl, minimum 0 at x_i = 1."""
    w = 1 + (np.array([p[f"x{i}"] for i in range(5)]) - 1) / 4
    return float(np.sin(np.pi * w[0]) ** 2
                 + np.sum((w[:-1] - 1) ** 2 * (1 + 10 * np.sin(np.pi * w[:-1] + 1) ** 2))
                 + (w[-1] - 1) ** 2 * (1 + np.sin(2 * np.pi * w[-1]) ** 2))


def _styblinski_tang_min(d):
    """f* in closed form: x* is the smallest root of g'(x) = 4x^3 - 32x + 5."""
    x = float(np.min(np.roots([4.0, 0.0, -32.0, 5.0]).real))
    return 0.5 * d * (x ** 4 - 16 * x ** 2 + 5 * x)


#: which functions chose what (bench/README.md): the first four chose the length-scale
#: prior's centre and its scale above the median; camel6 and shekel10 were added to check
#: that choice, after which shekel10 chose the scale below the median (camel6 was also
#: checked under it). goldstein_price and styblinski_tang4 were added before that, and
#: no choice was made on them. The start selection (BOConfig.start_selection, roulette
#: against top) was chosen on those eight; levy5 was added to check that choice, with
#: ours only, before Optuna ran on it. f*: camel6 and shekel10 by Nelder-Mead from the
#: known minimisers (scipy, 1e-12); Hartmann3 and 6 from the literature; the others in
#: closed form.
FUNCTIONS = {
    "branin": (bo.Space((bo.Real("x1", -5.0, 10.0), bo.Real("x2", 0.0, 15.0))), branin,
               0.397887357729739),
    "hartmann6": (bo.Space(tuple(bo.Real(f"x{i}", 0.0, 1.0) for i in range(6))),
                  hartmann6, -3.32236801141551),
    "hartmann3": (bo.Space(tuple(bo.Real(f"x{i}", 0.0, 1.0) for i in range(3))),
                  hartmann3, -3.86278214782076),
    "rosenbrock4": (bo.Space(tuple(bo.Real(f"x{i}", -5.0, 10.0) for i in range(4))),
                    rosenbrock4, 0.0),
    "camel6": (bo.Space((bo.Real("x1", -3.0, 3.0), bo.Real("x2", -2.0, 2.0))), camel6,
               -1.0316284534898774),
    "shekel10": (bo.Space(tuple(bo.Real(f"x{i}", 0.0, 10.0) for i in range(4))), shekel10,
                 -10.53644315348353),
    "goldstein_price": (bo.Space((bo.Real("x1", -2.0, 2.0), bo.Real("x2", -2.0, 2.0))),
                        goldstein_price, 3.0),
    "styblinski_tang4": (bo.Space(tuple(bo.Real(f"x{i}", -5.0, 5.0) for i in range(4))),
                         styblinski_tang4, _styblinski_tang_min(4)),
    "levy5": (bo.Space(tuple(bo.Real(f"x{i}", -10.0, 10.0) for i in range(5))), levy5, 0.0),
}


# ---------------------------------------------------------------- runners
def run_jax4wis(space, f, budget, seed, n_initial, buckets=None, config=bo.BOConfig()):
    opt = bo.Optimizer(space, seed, n_initial=n_initial, config=config)
    values, times = [], []
    for _ in range(budget):
        t0 = time.perf_counter()
        p = opt.ask()
        dt = time.perf_counter() - t0
        if opt._pending[2] == "gp":
            times.append(dt)
            if buckets is not None:  # (padding bucket, time): compile = first of each
                n_ok = sum(t.status == "ok" for t in opt.trials)
                buckets.append((bucket(n_ok), dt))
        v = f(p)
        opt.tell(p, v)
        values.append(v)
    return values, times


def run_optuna(space, f, budget, seed, n_initial):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.GPSampler(seed=seed, n_startup_trials=n_initial,
                                        deterministic_objective=True)
    study = optuna.create_study(sampler=sampler)
    values, times = [], []
    for k in range(budget):
        t0 = time.perf_counter()
        trial = study.ask()
        p = {d.name: (trial.suggest_int(d.name, d.lo, d.hi, log=d.log)
                      if isinstance(d, bo.Integer) else
                      trial.suggest_float(d.name, d.lo, d.hi, log=d.log))
             for d in space.dims}
        dt = time.perf_counter() - t0  # GPSampler works in ask / suggest
        v = f(p)
        study.tell(trial, v)
        values.append(v)
        if k >= n_initial:
            times.append(dt)
    return values, times


def run_skopt(space, f, budget, seed, n_initial):
    import skopt

    dims = [skopt.space.Integer(d.lo, d.hi, prior="log-uniform" if d.log else "uniform",
                                name=d.name) if isinstance(d, bo.Integer) else
            skopt.space.Real(d.lo, d.hi, prior="log-uniform" if d.log else "uniform",
                             name=d.name) for d in space.dims]
    values, stamps = [], []

    def obj(x):
        stamps.append(time.perf_counter())
        v = f({d.name: (int(xi) if isinstance(d, bo.Integer) else float(xi))
               for d, xi in zip(space.dims, x)})
        values.append(v)
        return v

    skopt.gp_minimize(obj, dims, n_calls=budget, n_initial_points=n_initial,
                      acq_func="EI", random_state=seed)
    # time between objective calls = the optimiser's proposal time
    times = list(np.diff(stamps)[n_initial - 1:])
    return values, times


def run_bayes_opt(space, f, budget, seed, n_initial):
    from bayes_opt import BayesianOptimization, acquisition

    if any(isinstance(d, bo.Integer) or d.log for d in space.dims):
        raise NotImplementedError("continuous linear spaces only in this bench")
    values, stamps = [], []

    def obj(**p):
        stamps.append(time.perf_counter())
        v = f(p)
        values.append(v)
        return -v  # bayes_opt maximises

    opt = BayesianOptimization(obj, {d.name: (d.lo, d.hi) for d in space.dims},
                               acquisition_function=acquisition.ExpectedImprovement(0.0),
                               random_state=seed, verbose=0)
    opt.maximize(init_points=n_initial, n_iter=budget - n_initial)
    return values, list(np.diff(stamps)[n_initial - 1:])


PEERS = {"optuna-gp": ("optuna", run_optuna), "skopt-gp": ("scikit-optimize", run_skopt),
         "bayes_opt": ("bayesian-optimization", run_bayes_opt)}


def _version(dist):
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _summary(runs, f_min, checkpoints):
    out = {}
    for k in checkpoints:
        r = np.array([min(v[:k]) - f_min for v, _ in runs if len(v) >= k])
        if r.size:
            q1, med, q3 = np.percentile(r, [25, 50, 75])
            out[str(k)] = {"median": float(med), "q25": float(q1), "q75": float(q3),
                           "per_seed": r.tolist()}
    t = np.concatenate([np.asarray(ts, float) for _, ts in runs])
    out["s_per_iter_median"] = float(np.median(t)) if t.size else None
    out["s_per_iter_mean"] = float(np.mean(t)) if t.size else None
    return out


def compare(rows, n_boot=20_000, seed=0):
    """Ours against each peer, function by function and checkpoint by checkpoint, from
    the rows' per-seed regrets: the seeds on which ours ended lower / higher (the same
    seeds for both), the difference of the medians (ours minus the peer's) and a
    bootstrap 95 % interval for it (each optimiser's seeds resampled on their own), and
    a verdict: "lower" or "higher" when the interval excludes 0, else "tie". Returns
    a list of dicts (one per function, peer and checkpoint)."""
    rng = np.random.default_rng(seed)
    by = {(r["function"], r["optimizer"]): r for r in rows if "status" not in r}
    out = []
    for (fname, name), peer in by.items():
        ours = by.get((fname, "jax4wis"))
        if name == "jax4wis" or ours is None:
            continue
        for k in ("25", "50", "100"):
            if k not in ours or k not in peer:
                continue
            a, b = np.array(ours[k]["per_seed"]), np.array(peer[k]["per_seed"])
            ia = rng.integers(0, a.size, (n_boot, a.size))
            ib = rng.integers(0, b.size, (n_boot, b.size))
            d = np.median(a[ia], axis=1) - np.median(b[ib], axis=1)
            lo, hi = np.percentile(d, [2.5, 97.5])
            same = a.size == b.size
            out.append({"function": fname, "peer": name, "evaluations": int(k),
                        "median_ours": float(np.median(a)), "median_peer": float(np.median(b)),
                        "ours_lower_seeds": int(np.sum(a < b)) if same else None,
                        "ours_higher_seeds": int(np.sum(a > b)) if same else None,
                        "n_seeds": int(a.size),
                        "median_diff": float(np.median(a) - np.median(b)),
                        "median_diff_ci95": [float(lo), float(hi)],
                        "verdict": "lower" if hi < 0 else "higher" if lo > 0 else "tie"})
    return out


def _print_compare(cmp):
    if not cmp:
        return
    print(f"{'function':16} {'peer':10} {'@':>4} {'ours':>9} {'peer':>9} "
          f"{'lower/higher':>12} {'median diff [95% CI]':>36}  verdict")
    for c in cmp:
        lh = ("-" if c["ours_lower_seeds"] is None
              else f"{c['ours_lower_seeds']}/{c['ours_higher_seeds']}")
        lo, hi = c["median_diff_ci95"]
        print(f"{c['function']:16} {c['peer']:10} {c['evaluations']:4d} "
              f"{c['median_ours']:9.3g} {c['median_peer']:9.3g} {lh:>12} "
              f"{c['median_diff']:+11.3g} [{lo:+10.3g}, {hi:+10.3g}]  {c['verdict']}")


def parse_overrides(items):
    """BOConfig from NAME=VALUE strings (``gp.NAME`` for the GP's settings); values are
    Python literals, e.g. ``local_steps=20 gp.n_screen=4 gp.gtol=1e-3``."""
    import ast

    top, sub = {}, {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"--set wants NAME=VALUE, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        (sub if name.startswith("gp.") else top)[name.removeprefix("gp.")] = value
    fields = {f.name for f in dataclasses.fields(bo.BOConfig)}
    gp_fields = {f.name for f in dataclasses.fields(bo.GPConfig)}
    bad = sorted(set(top) - fields) + sorted(f"gp.{k}" for k in set(sub) - gp_fields)
    if bad:
        raise SystemExit(f"--set: unknown settings {bad}; BOConfig has {sorted(fields)}, "
                         f"GPConfig (gp.*) has {sorted(gp_fields)}")
    return bo.BOConfig(**top, gp=bo.GPConfig(**sub))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--functions", nargs="+", default=list(FUNCTIONS), choices=FUNCTIONS)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--n-initial", type=int, default=10)
    ap.add_argument("--peers", nargs="*", default=list(PEERS), choices=PEERS)
    ap.add_argument("--peer-functions", nargs="*", default=None,
                    help="functions the peers run on (default: all of --functions); "
                    "skopt-gp and bayes_opt run only on the first of them")
    ap.add_argument("--out", default=os.path.join(_results.RESULTS, "bayesopt.json"))
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="jax4wis settings other than the defaults, e.g. local_steps=20 "
                    "gp.n_screen=4 (BOConfig fields; gp.* for GPConfig)")
    ap.add_argument("--append", action="store_true",
                    help="keep rows of other functions already in --out (run the "
                    "functions one call at a time)")
    ap.add_argument("--keep-peers", action="store_true",
                    help="with --append: also keep the rows of functions run now whose "
                    "optimiser does not run on them now (e.g. a peer not in --peers, or "
                    "the function not in --peer-functions), so that ours can be rerun "
                    "against a peer run kept from before (the JSON's 'runs' and each "
                    "row's 'from_run' say which run made which rows)")
    ap.add_argument("--compare", metavar="JSON",
                    help="run nothing: print, from a results file, ours against each "
                    "peer per function and checkpoint (seeds lower / higher, the "
                    "difference of the medians with a bootstrap 95%% interval, and "
                    "whether that interval excludes 0)")
    a = ap.parse_args(argv)
    if a.compare:
        with open(a.compare) as fh:
            _print_compare(compare(json.load(fh)["rows"]))
        return
    if a.keep_peers and not a.append:
        raise SystemExit("--keep-peers needs --append")
    config = parse_overrides(a.set)
    import jax

    checkpoints = [k for k in (25, 50, 100) if k <= a.budget]
    seeds = list(range(a.seeds))
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    rows = []
    peer_fns = ((a.peer_functions if a.peer_functions is not None else a.functions)
                if a.peers else [])
    for fname in a.functions:
        space, f, f_min = FUNCTIONS[fname]
        # warm-up on another seed: compiles every padding bucket the runs will use
        t0 = time.perf_counter()
        warm = []
        run_jax4wis(space, f, a.budget, 10_000, a.n_initial, warm, config)
        warm_total = time.perf_counter() - t0
        # compile time: first ask of each padding bucket minus that bucket's median
        compile_s = 0.0
        for bk in sorted({b for b, _ in warm}):
            ts = [t for b, t in warm if b == bk]
            compile_s += ts[0] - (float(np.median(ts[1:])) if len(ts) > 1 else 0.0)
        runners = {"jax4wis": lambda s: run_jax4wis(space, f, a.budget, s, a.n_initial,
                                                    config=config)}
        fn_rows = {"jax4wis": {"function": fname, "optimizer": "jax4wis", "seeds": seeds,
                               "version": _version("jax4wis"),
                               "compile_s": round(compile_s, 2),
                               "warmup_run_s": round(warm_total, 2)}}
        for peer in a.peers:
            dist, runner = PEERS[peer]
            if fname not in peer_fns or (peer != "optuna-gp" and fname != peer_fns[0]):
                continue
            fn_rows[peer] = {"function": fname, "optimizer": peer, "version": _version(dist)}
            if fn_rows[peer]["version"] is None:
                fn_rows[peer]["status"] = "not installed"
            else:
                runners[peer] = functools.partial(
                    lambda s, runner: runner(space, f, a.budget, s, a.n_initial),
                    runner=runner)
        # seed by seed, every optimiser in turn: a shared machine's load drifts, and
        # this way each optimiser's times sample the same stretches of it
        runs = {name: [] for name in runners}
        for s in seeds:
            for name in list(runners):
                try:
                    runs[name].append(runners[name](s))
                except Exception as e:  # noqa: BLE001 (a broken peer is a row, not a crash)
                    if name == "jax4wis":
                        raise
                    fn_rows[name]["status"] = f"error: {type(e).__name__}: {e}"
                    del runners[name]
        for name, row in fn_rows.items():
            if "status" not in row:
                row.update({"seeds": seeds, **_summary(runs[name], f_min, checkpoints),
                            "best_values": [float(min(v)) for v, _ in runs[name]]})
            rows.append(row)
            _print_row(row, checkpoints)
    machine = {"finished_utc": time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime()),
               "platform": platform.platform(), "cpu_count": os.cpu_count(),
               "device": jax.devices()[0].device_kind, "python": platform.python_version(),
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               **{k: _version(k) for k in ("jax", "numpy", "optuna", "torch", "scipy",
                                            "scikit-optimize", "scikit-learn",
                                            "bayesian-optimization")}}
    config_dict = dataclasses.asdict(config)
    result = {"benchmark": "bayesopt", "machine": machine,
              "config": {"functions": a.functions, "peers": a.peers, "peer_functions": peer_fns,
                         "seeds": seeds, "budget": a.budget, "n_initial": a.n_initial,
                         "checkpoints": checkpoints,
                         "jax4wis_config": config_dict,
                         "jax4wis_overrides": a.set,
                         "optuna": "GPSampler(deterministic_objective=True)",
                         "skopt": "gp_minimize(acq_func='EI')",
                         "bayes_opt": "ExpectedImprovement(xi=0)"},
              "total_s": round(time.perf_counter() - t_start, 1), "rows": rows}
    if a.append and os.path.exists(a.out):
        with open(a.out) as fh:
            old = json.load(fh)
        # a row is replaced only by a new row of the same function and optimiser
        new = {(r["function"], r["optimizer"]) for r in rows}
        kept = [r for r in old["rows"] if r["function"] not in a.functions
                or (a.keep_peers and (r["function"], r["optimizer"]) not in new)]
        runs = old.get("runs", [old["machine"] | {"total_s": old["total_s"]}])
        for r in kept:  # rows without a run index were made by the file's last run
            r.setdefault("from_run", len(runs) - 1)
        runs.append(machine | {"functions": a.functions, "peers": a.peers,
                               "peer_functions": peer_fns,
                               "overrides": a.set, "jax4wis_config": config_dict,
                               "total_s": result["total_s"]})
        for r in rows:
            r["from_run"] = len(runs) - 1
        result["rows"] = kept + rows
        result["config"]["functions"] = sorted({r["function"] for r in result["rows"]})
        result["runs"] = runs
    result["comparison"] = compare(result["rows"])
    _print_compare(result["comparison"])
    _results.write(result, a.out)


def _print_row(r, checkpoints):
    if "status" in r:
        print(f"{r['function']:12} {r['optimizer']:10} {r['status']}", flush=True)
        return
    cells = " ".join(f"{r[str(k)]['median']:9.2e} [{r[str(k)]['q25']:.1e},{r[str(k)]['q75']:.1e}]"
                     for k in checkpoints if str(k) in r)
    t = r["s_per_iter_median"]
    extra = f" compile {r['compile_s']:.1f} s" if "compile_s" in r else ""
    print(f"{r['function']:12} {r['optimizer']:10} regret@{checkpoints}: {cells} "
          f"| {t:.4f} s/iter{extra}", flush=True)


if __name__ == "__main__":
    main()
