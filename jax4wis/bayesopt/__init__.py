"""Bayesian optimisation with a Gaussian process and expected improvement (GP-EI).

The paper tunes its LSTM's eight hyperparameters (Table II) by GP-EI (Section II-B).
Modules:

    space        Real / Integer / Space: x <-> unit cube
    qmc          scrambled Halton points (initial design, candidates)
    gp           Matern-5/2 ARD GP, MAP hyperparameters, posterior (float64)
    acquisition  EI and numerically stable ln EI
    propose      one proposal: fit + candidates + mixed local search (jitted, pure)
    optimizer    Optimizer (ask/tell), minimize (resumable JSON-lines log)
    plot         Fig. 7-style figure of a run

float64 is used inside (``jax.enable_x64(True)`` as a context around each proposal);
the global configuration is never changed.

Example::

    from jax4wis import bayesopt as bo
    space = bo.Space((bo.Real("x", -5.0, 10.0), bo.Integer("n", 1, 8)))
    res = bo.minimize(lambda p: (p["x"] - 1) ** 2 + p["n"], space, budget=30, seed=0)
"""

from jax4wis.bayesopt.gp import GPConfig
from jax4wis.bayesopt.optimizer import (Optimizer, Result, Trial, append_log, load_log,
                                        log_config, minimize, open_run, resume)
from jax4wis.bayesopt.plot import plot_trials
from jax4wis.bayesopt.propose import BOConfig
from jax4wis.bayesopt.space import Integer, Real, Space

__all__ = ["BOConfig", "GPConfig", "Integer", "Optimizer", "Real", "Result", "Space",
           "Trial", "append_log", "load_log", "log_config", "minimize", "open_run",
           "plot_trials", "resume"]
