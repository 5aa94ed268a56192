"""``jax4wis tune``: GP-EI Bayesian optimisation of the LSTM's eight hyperparameters
(Section II-B, Table II) with ``jax4wis.bayesopt``; each trial is a ``training.train`` run
and its objective the best validation RMSE [N] (mean over the eight force channels).

Spaces: ``paper`` (Table II's ranges; sequence length there is in samples at the paper's
1 kHz and is converted to the data's rate, the same duration), ``quick`` (the default,
CPU-sized: a few epochs, short sequences) and ``budget`` (``reproduce``'s stage: 2-4
epochs, few iterations each). A run folder holds::

    trials.jsonl       the optimiser's log (written before the next trial starts)
    trials/NNN/        each trial's training run (resumable, like ``jax4wis train``)
    best_config.json   the best trial's hyperparameters and TrainConfig
    best/              the best trial's estimator (``lstm.save`` format)
    bo_progress.png    objective per iteration, best marked (the paper's Fig. 7)

Running the same command again resumes: the log gives the same next proposal, and the
trial that was cut short resumes from its checkpoint. A trial that fails (non-finite
loss, out of memory, bad data) is recorded as failed with its reason; the search goes on.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

from jax4wis import bayesopt as bo
from jax4wis import datagen, rundir, training


def _table_ii(epochs, drop_period, batch, seq) -> bo.Space:
    """Table II's eight hyperparameters with the given (lo, hi) ranges of the four that
    set a training's length and shapes; the other four at Table II's ranges."""
    return bo.Space((
        bo.Integer("max_epochs", *epochs),
        bo.Integer("validation_frequency", 3, 10),
        bo.Real("gradient_threshold", 0.5, 1.5),
        bo.Real("initial_learning_rate", 0.001, 0.01, log=True),
        bo.Integer("drop_period", *drop_period),
        bo.Real("drop_factor", 0.2, 0.4),
        bo.Integer("mini_batch_size", *batch),
        bo.Integer("sequence_length", *seq),
    ))


def quick_space() -> bo.Space:
    """CPU-sized ranges for the same eight hyperparameters (epochs and drop period in
    epochs, validation frequency in iterations, sequence length in samples at the data's
    rate)."""
    return _table_ii((2, 8), (1, 4), (8, 32), (100, 300))


def budget_space() -> bo.Space:
    """The main job's ranges (``jax4wis reproduce``): trainings short enough that a GP-EI
    stage of a few trials fits its minutes on a 2-core CPU (2-4 epochs; mini-batches and
    sequences from the default up, which make few iterations per epoch). The trials rank
    the other six hyperparameters at that length; reproduce then trains its seeds with
    them at its own number of epochs (``scaled_to``)."""
    return _table_ii((2, 4), (1, 2), (16, 48), (100, 400))


def scaled_to(cfg: training.TrainConfig, epochs: int) -> training.TrainConfig:
    """``cfg`` trained for ``epochs`` epochs instead, its learning-rate schedule stretched
    with it (the drop period scaled by the same factor, at least 1 epoch): the tuned
    configuration of a shortened trial at a full training's length."""
    period = max(1, int(round(cfg.drop_period * epochs / cfg.max_epochs)))
    return dataclasses.replace(cfg, max_epochs=int(epochs), drop_period=period)


def paper_lstm_space() -> bo.Space:
    """The paper's eight LSTM hyperparameters and ranges (Table II).

    max_epochs [-], validation_frequency [iterations], gradient_threshold [-] (gradient
    clipping norm), initial_learning_rate [-] (log), drop_period [epochs], drop_factor
    [-], mini_batch_size [sequences], sequence_length [samples at the paper's 1 kHz;
    ``train_config`` converts it to the data's rate, the same duration].
    """
    return _table_ii((500, 700), (100, 200), (32, 128), (5000, 10000))


def without(space: bo.Space, *names) -> bo.Space:
    """``space`` less the dimensions ``names`` (they then keep the base configuration's
    values: a hyperparameter fixed by the user instead of tuned)."""
    missing = [n for n in names if n not in space.names]
    if missing:
        raise ValueError(f"not in the space: {missing}; it has {', '.join(space.names)}")
    return bo.Space(tuple(d for d in space.dims if d.name not in names))


SPACES = {"quick": quick_space, "budget": budget_space, "paper": paper_lstm_space}


def train_config(params: dict, space: str, rate_hz: float, seed: int = 0,
                 base: training.TrainConfig | None = None) -> training.TrainConfig:
    """The TrainConfig of one trial's hyperparameters."""
    base = base or training.TrainConfig()
    kinds = {"max_epochs": int, "validation_frequency": int, "gradient_threshold": float,
             "initial_learning_rate": float, "drop_period": int, "drop_factor": float,
             "mini_batch_size": int, "sequence_length": int}
    bad = [k for k in params if k not in kinds]
    if bad:
        raise ValueError(f"unknown hyperparameters {bad}; known: {', '.join(kinds)}")
    over = {k: kinds[k](v) for k, v in params.items()}
    if space == "paper" and "sequence_length" in over:
        over["sequence_length"] = max(1, int(round(over["sequence_length"] * rate_hz / 1000)))
    return dataclasses.replace(base, seed=seed, lstm=dataclasses.replace(
        base.lstm, rate_hz=rate_hz), **over)


def tune(data_dir, out_dir, trials: int, space: str = "quick", seed: int = 0,
         progress: bool = True, base: training.TrainConfig | None = None,
         n_initial: int | None = None) -> dict:
    """Run (or resume) a tuning run; returns a summary dict. ``space``: a name from
    ``SPACES`` or a ``bayesopt.Space`` over (a subset of) the eight names; names it
    leaves out keep ``base``'s values. ``n_initial``: quasi-random trials before GP-EI
    proposes (default ``bayesopt.BOConfig``'s)."""
    if isinstance(space, bo.Space):
        dims, space_name = space, "custom"
    elif space in SPACES:
        dims, space_name = SPACES[space](), space
    else:
        raise ValueError(f"space: one of {sorted(SPACES)} or a bayesopt.Space, got {space!r}")
    meta = datagen.check_data_set(data_dir)  # a damaged data set fails here, not per trial
    rate = float(meta["rate_hz"])
    os.makedirs(os.path.join(out_dir, "trials"), exist_ok=True)
    log_path = os.path.join(out_dir, "trials.jsonl")
    ident = {"data": training._data_identity(meta), "space": space_name, "seed": seed}
    rundir.check_identity(os.path.join(out_dir, "tune_data.json"), ident,
                          "data set, space or seed", "use another --out")
    counter = {"i": 0}
    if os.path.exists(log_path):
        # the trials logged so far (the header aside); minimize's resume warns of a
        # torn last line, once
        counter["i"] = max(len(rundir.read_jsonl(log_path)) - 1, 0)

    def objective(params):
        i = counter["i"]
        counter["i"] += 1
        cfg = train_config(params, space_name, rate, seed, base)
        s = training.train(data_dir, os.path.join(out_dir, "trials", f"{i:03d}"), cfg,
                           resume=True, progress=False)
        return float(s["best_val_rmse_N"])

    res = bo.minimize(objective, dims, trials, seed=seed, log_path=log_path,
                      progress=progress, n_initial=n_initial, abort_on=(datagen.DataError,))
    ok = [t for t in res.trials if t.status == "ok"]
    summary = {"trials": len(res.trials), "failed": len(res.trials) - len(ok),
               "space": space_name, "seed": seed, "best_value_val_rmse_N": res.best_value,
               "best_params": res.best_params,
               "failures": [{"index": t.index, "reason": t.reason}
                            for t in res.trials if t.status != "ok"]}
    if ok:
        best = min(ok, key=lambda t: t.value)
        summary["best_trial"] = best.index
        cfg = train_config(best.params, space_name, rate, seed, base)
        rundir.write_json(os.path.join(out_dir, "best_config.json"),
                          {"params": best.params, "val_rmse_N": best.value,
                           "train_config": cfg.to_json()})
        src = os.path.join(out_dir, "trials", f"{best.index:03d}", "best")
        dst = os.path.join(out_dir, "best")
        if os.path.isdir(src):
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(src, dst)
        bo.plot_trials(res.trials, os.path.join(out_dir, "bo_progress.png"),
                       title=f"GP-EI tuning of the LSTM ({space_name} space)",
                       ylabel="best validation RMSE [N]")
    rundir.write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary
