"""Fitted GP length scales along GP-EI runs, for two length-scale prior widths.

Prints, per seed, the best regret after ``--evaluations`` and the length scales fitted
behind the proposals at 10-30 points (``gp.constrain`` of each trial's ``gp_raw``), so
that a search that got stuck can be set beside what its model believed. The numbers
in bench/README.md (Hartmann3, seeds 0-19, widths 1.3 and 0.5) come from

    python bench/bayesopt_lengthscales.py --function hartmann3 --seeds 20
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import bayesopt as bench  # noqa: E402  (bench/ is on sys.path when run as a script)
from jax4wis import bayesopt as bo
from jax4wis.bayesopt import gp

AT = (10, 15, 20, 25, 30)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--function", default="hartmann3", choices=bench.FUNCTIONS)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--evaluations", type=int, default=60)
    ap.add_argument("--widths", type=float, nargs="+", default=[1.3, 0.5],
                    help="length-scale prior sd (the prior's centre is the default's)")
    ap.add_argument("--stuck", type=float, default=5e-3,
                    help="regret above which a run is marked STUCK (Hartmann3's local "
                    "minimum is 7.9e-3 above the global one)")
    a = ap.parse_args(argv)
    space, f, f_min = bench.FUNCTIONS[a.function]
    centre = bo.GPConfig().lengthscale_prior[0]
    for sd in a.widths:
        cfg = bo.BOConfig(gp=bo.GPConfig(lengthscale_prior=(centre, sd)))
        for seed in range(a.seeds):
            opt = bo.Optimizer(space, seed, n_initial=10, config=cfg)
            best, ls = np.inf, {}
            for t in range(a.evaluations):
                p = opt.ask()
                v = f(p)
                tr = opt.tell(p, v)
                best = min(best, v)
                if tr.gp_raw is not None and t in AT:
                    with jax.enable_x64(True):
                        g = gp.constrain(np.asarray(tr.gp_raw), cfg.gp)
                    ls[t] = np.round(np.asarray(g.lengthscale), 3).tolist()
            reg = best - f_min
            print(f"sd {sd} seed {seed:2d} regret@{a.evaluations} {reg:.1e} "
                  f"{'STUCK' if reg > a.stuck else '     '} "
                  + " ".join(f"{t}:{ls[t]}" for t in AT if t in ls), flush=True)


if __name__ == "__main__":
    main()
