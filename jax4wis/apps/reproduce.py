"""``jax4wis reproduce``: the paper's study end to end, plus a Monte Carlo sweep.

Steps (each a batched, compiled run):

1. the LSTM: the shipped weights (``pretrained``), or closed-loop training data from the
   loop as these runs set it up (``loopdata``, ``training_data``), a GP-EI tuning of the
   eight hyperparameters over shortened trainings (``bo_trials``) and ``lstm_seeds``
   trainings (``training.train``) with the configuration found;
2. the paper's scene (docs/design.md section 7: 80 km/h, 10 s, mu 0.85 -> 0.2 -> 0.85, obstacle
   avoided by the APF) for 4wisd-dyc with every estimator, and for fws and 4wis with
   oracle forces (``all_pairs``: with every estimator);
3. the sensor-noise cases 1 and 2 (Tables V and VI) for the EKFs and the LSTM, 4wisd-dyc;
4. a sweep of random scenes (``scenarios.SWEEP``: speed 40-120 km/h, obstacle 30-100 m,
   a low-mu patch 0.1-0.85 before, over or after it, a quarter split-mu, noise seed) per
   estimator with 4wisd-dyc, and with 4wis and fws for oracle forces; each scene carries
   a controller-free feasibility label (``feasibility.label``) and rates are reported
   over the feasible scenes and over all.

For each estimator, steps 2 (4wisd-dyc), 3 and 4 are one batch of one compiled program
(noise enters through ``Scenario.noise_gain``); the batch is sharded across all JAX
devices (``jax.sharding``), so the same command uses every GPU of a machine, and under
``jax.distributed`` (``jax4wis reproduce --coordinator``) those of several hosts.

Settings every run shares, and why: a run stops (its state frozen) once the car is
beyond a road edge (``LoopConfig.stop_off_road``): its outcome is decided, and a lost car
would otherwise hold its whole batch in the QP's vmapped loop; so departures of runs
that left the road are measured up to that moment, and so are the force RMSEs. The
paper's MPC weights (Q = 1, R = 1000) with a 0.05 s prediction step and the toe term
(``mpc.MPCConfig``, ``mpc.MPCWeights``); the APF reference planned for the scene's speed
and its true friction map (``scenarios.scene_for``, ``PLANNER``); the DYC's friction
bound uses the true mu (``mu_mode="oracle"``); the EKF with the printed covariances, and
beside it its peer ``ekf-mf`` (the same filter with the plant's Magic Formula tire at the
DYC's friction, ``ekf.EKFConfig.magic``: so the peer, unlike the other estimators, also
knows the true friction; ``sim/estimator_options.py`` runs it with the estimated one);
side-slip for the LSTM and ``none`` from the observer (``LoopConfig.sideslip``); the
LSTM's batch also runs the paper scene with the paper's eq. 21-22 side-slip, clean and
case 1 (``integration_scene``), for the report's comparison.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import (closed_loop, dyc, feasibility, hostcpu, metrics, mpc, scenarios, sharding,
                     units)
from jax4wis.apps.report import clean, report
from jax4wis.params import WHEELS, VehicleParams

ESTIMATORS = ("none", "ekf", "ekf-mf", "lstm", "oracle")
#: the estimators that get sensor noise (the paper's two, and the EKF's peer)
NOISY = ("ekf", "ekf-mf", "lstm")
#: the paper's numbers we set ours beside (Section V)
PAPER = {
    "table_iii_rmse_N": {
        "ekf": {"fx": [198.7, 205.7, 182.5, 184.1], "fy": [997.8, 717.7, 728.8, 519.3]},
        "lstm": {"fx": [128.3, 210.8, 158.9, 196.9], "fy": [295.1, 287.5, 250.5, 137.7]}},
    "max_departure_m": {"ekf": 1.28, "lstm": 0.32},
    "departure_ratio": {"ekf": 0.71, "lstm": 0.18},
    "reference_peak_offset_m": 1.8,
}


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Attributes:
      seconds: [s] length of every closed-loop run (paper: 10).
      sweep: random scenarios per estimator (>= 256 for the study; tests use fewer).
      data_scenarios, data_seconds: closed-loop training runs for the LSTM.
      epochs: each seed's training epochs (untuned, the other hyperparameters are
        ``training.TrainConfig``'s; tuned in a shortened-trial space, the configuration
        found with its schedule stretched to them; unused in the "paper" space).
      bo_trials, bo_space: > 0 tunes the LSTM's eight hyperparameters (Table II) by GP-EI
        first (``jax4wis.apps.tune_lstm``; ``BO_INITIAL`` quasi-random trials, then
        GP-EI proposals) and trains the seeds with the configuration it found; its trials
        are drawn like the paper's Fig. 7 (``FIG7``). Space "budget" (the default) or
        "quick": shortened trainings, the seeds then trained for ``epochs`` with the
        schedule stretched (``tune_lstm.scaled_to``); "paper" (``full``): Table II's
        ranges, the best trial is the first seed. 0: no tuning, ``epochs`` and
        ``TrainConfig``'s defaults.
      pretrained: use the shipped LSTM instead of training one (no data, no tuning).
      lstm_seeds: LSTMs trained (training seeds ``seed`` + 0, 1, ...; one data set, one
        configuration): each runs the LSTM stage, the report gives their median and range
        and the figures show the median one (``median_index``); one with ``pretrained``.
      inputs: the trained LSTMs' input set (``lstm.INPUT_SETS``): "imu", the paper's five
        signals, or "extended", the loop's own signals too.
      training_data: how the loop that makes the training data is set up
        (``loopdata.LIKE``): "study" (the default), the loop as these runs set it up,
        data drawn like the use as the paper's were; or "random" MPC weights and a
        nominal-road planner (more varied driving, worse estimates in this loop:
        docs/estimators.md).
      sequence_seconds: [s] fixes the LSTMs' training chunk length (``TrainConfig.
        sequence_length`` at the loop data's rate) and leaves it out of the GP-EI space;
        None (the default): the tuning chooses it (1-4 s in the "budget" space), or
        ``TrainConfig``'s 2 s without tuning. Table II's 6.5 s was measured worse on
        held-out scenes with this data (docs/estimators.md, sequence length).
      train_noise: Table VI noise case (0, 1 or 2) added to the LSTMs' training inputs
        (``training.TrainConfig.input_noise_case``): 0, the paper's clean training (the
        default); 1 trades some accuracy on clean sensors for much less error on noisy
        ones (docs/estimators.md, held-out scenes).
      controllers, estimators: which paper-scene runs to make (4wisd-dyc and the EKF and
        LSTM are needed for the noise cases and the report).
      all_pairs: fws and 4wis on the paper scene with every estimator, not only with
        oracle forces (each pair its own compiled loop: about half a minute each on 2 CPU
        cores, for one run).
      seed: root of every random draw (scenarios, noise, data, training).
    """

    seconds: float = 10.0
    sweep: int = 256
    data_scenarios: int = 96
    data_seconds: float = 10.0
    epochs: int = 40
    bo_trials: int = 8
    bo_space: str = "budget"
    pretrained: bool = False
    lstm_seeds: int = 3
    inputs: str = "imu"
    training_data: str = "study"
    sequence_seconds: float | None = None
    train_noise: int = 0
    controllers: tuple = closed_loop.CONTROLLERS
    estimators: tuple = ESTIMATORS
    all_pairs: bool = False
    seed: int = 0

    def __post_init__(self):
        if not self.seconds >= 0.05:
            raise ValueError(f"seconds: at least 0.05, got {self.seconds}")
        if self.sweep < 0 or self.data_scenarios < 1 or self.epochs < 1 or self.lstm_seeds < 1:
            raise ValueError("sweep >= 0, data_scenarios >= 1, epochs >= 1 and lstm_seeds >= 1 "
                             "required")
        from jax4wis import lstm
        from jax4wis import loopdata
        if self.sequence_seconds is not None and not (
                loopdata.RATE_HZ * self.sequence_seconds >= 1
                and self.sequence_seconds <= self.data_seconds):
            raise ValueError(f"sequence_seconds: from {1 / loopdata.RATE_HZ:g} s (one sample) "
                             f"to data_seconds ({self.data_seconds:g} s), got "
                             f"{self.sequence_seconds!r}")
        if self.train_noise not in (0, 1, 2) or isinstance(self.train_noise, bool):
            raise ValueError(f"train_noise: 0, 1 or 2, got {self.train_noise!r}")
        if self.training_data not in loopdata.LIKE:
            raise ValueError(f"training_data: one of {loopdata.LIKE}, got {self.training_data!r}")
        from jax4wis.apps import tune_lstm
        if self.bo_space not in tune_lstm.SPACES:
            raise ValueError(f"bo_space: one of {sorted(tune_lstm.SPACES)}, got {self.bo_space!r}")
        if self.inputs not in lstm.INPUT_SETS:
            raise ValueError(f"inputs: one of {sorted(lstm.INPUT_SETS)}, got {self.inputs!r}")
        bad = [c for c in self.controllers if c not in closed_loop.CONTROLLERS]
        bad += [e for e in self.estimators if e not in ESTIMATORS]
        if bad or "4wisd-dyc" not in self.controllers:
            raise ValueError(f"controllers from {closed_loop.CONTROLLERS} including 4wisd-dyc, "
                             f"estimators from {ESTIMATORS}; got {bad or self.controllers}")

    @classmethod
    def full(cls, **kw):
        """Paper-scale: 1024 closed-loop training runs, 100 GP-EI trials over Table II's
        ranges (each trial a 500-700-epoch training run: days on a CPU), 1024 sweep
        scenarios."""
        return cls(**{"sweep": 1024, "data_scenarios": 1024, "bo_trials": 100,
                      "bo_space": "paper", **kw})


def _f(v):
    return jnp.asarray(v, jnp.float32)


#: what the APF planner knows of the friction: the true map, as the DYC's bound does
#: (``mu_mode="oracle"``)
PLANNER = "oracle"


def paper_scene(seed=0, noise_gain=1.0):
    return scenarios.paper_scenario(planner=PLANNER).replace(
        noise_seed=jnp.asarray(seed, jnp.int32), noise_gain=_f(noise_gain))


#: the random stream of the sweep's scenes (``scenarios.sample``)
SWEEP_STREAM = 7


def sweep_specs(n, seed):
    """Per-scenario settings of the Monte Carlo sweep (host-side, seeded)."""
    return scenarios.sample(scenarios.SWEEP, n, seed, SWEEP_STREAM)


def integration_scene(seed=0, noise_gain=0.0):
    """The paper scene with the side-slip observer's gain at 0 (``Scenario.sideslip_scale``):
    side-slip from eq. 21-22 integrated open loop, as the paper estimates it."""
    return paper_scene(seed, noise_gain).replace(sideslip_scale=_f(0.0))


def _scenario(sp, noise_gain=0.0):
    return scenarios.from_spec(sp, noise_gain, jnp.float32, planner=PLANNER)


_RUNNERS = {}


def loop_config(controller, estimator, noisy) -> closed_loop.LoopConfig:
    """The loop settings of every reproduce run (module docstring)."""
    return closed_loop.LoopConfig(controller=controller, estimator=estimator,
                                  noise_case=1 if noisy else 0, stop_off_road=True,
                                  dyc=dyc.DYCConfig(mu_mode="oracle"))


#: the MPC weights every run uses (the paper's, ``mpc.MPCWeights()``)
WEIGHTS = mpc.MPCWeights()
#: [s] the control period every run uses
CONTROL_DT = loop_config("4wisd-dyc", "oracle", False).plant.control_dt


#: control steps per compiled call of a stage's loop (1 s at 100 Hz): progress between
#: calls, at the price of a host round trip each
CHUNK_STEPS = 100


def runner(controller, estimator, n_steps, noisy):
    """A cached pair of jitted, vmapped functions and the steps per call: ``start``
    (Scenario batch, LSTM estimator or None) -> Carry batch, and ``advance`` (Scenario
    batch, Carry batch, estimator) -> (Carry, Log of the next steps). The estimator is an
    argument, so new weights of one shape reuse them."""
    cfg = loop_config(controller, estimator, noisy)
    chunk = max(1, min(CHUNK_STEPS, n_steps))
    key = (cfg, chunk)
    if key not in _RUNNERS:
        params = VehicleParams()
        # over several devices, every output sharded over the batch as the scenarios are:
        # left to the compiler, ``start``'s carry came out placed unlike ``advance``'s, and
        # the second piece compiled the whole loop again (30 s per stage on 2 CPU cores)
        out = sharding.batch_sharding()
        start = hostcpu.jit(jax.vmap(lambda sc, est: closed_loop.init(params, sc, cfg, est),
                                 in_axes=(0, None)), out_shardings=out)
        advance = hostcpu.jit(jax.vmap(lambda sc, c, est: closed_loop.run(
            params, WEIGHTS, sc, c, chunk, cfg, est), in_axes=(0, 0, None)),
            out_shardings=out)
        _RUNNERS[key] = (start, advance, chunk)
    return _RUNNERS[key]


def run_batch(controller, estimator, scens, n_steps, noisy=False, lstm_est=None,
              progress=False):
    """Run a list of Scenarios as one sharded batch; returns the Log as NumPy, (B, T, ...).
    ``progress``: a bar in simulated scenario-seconds (with their rate per second)."""
    from tqdm import tqdm

    batch, _ = sharding.shard_batch(scenarios.stack(scens), len(scens))
    est = sharding.replicate(lstm_est) if estimator == "lstm" else None
    start, advance, chunk = runner(controller, estimator, n_steps, noisy)
    c, pieces, done = start(batch, est), [], 0
    with tqdm(total=round(len(scens) * n_steps * CONTROL_DT, 3), unit="scenario-s",
              desc=f"{controller} {estimator}", disable=not progress, leave=False,
              bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} "
                         "{unit} [{elapsed}<{remaining}, {rate_fmt}]") as bar:
        while done < n_steps:   # the last piece may run past n_steps: cut below
            c, lg = advance(batch, c, est)
            pieces.append(sharding.to_host(lg))
            step = min(chunk, n_steps - done)
            done += chunk
            bar.update(round(len(scens) * step * CONTROL_DT, 3))
    return jax.tree.map(lambda *v: np.concatenate(v, axis=1)[:len(scens), :n_steps], *pieces)


def _take(log, i):
    return jax.tree.map(lambda v: v[i], log)


def _metrics(log, scen, seconds):
    if not metrics.finite(log):
        return None
    return metrics.compute(log, scen.scene, float(scen.speed), VehicleParams(), CONTROL_DT,
                           seconds)


def relative_error(rmse_p, rmse_n):
    """Eq. 58: |RMSE_p - RMSE_n| / RMSE_n, per channel."""
    return {w: abs(rmse_p[w] - rmse_n[w]) / rmse_n[w] for w in rmse_n}


#: the main job's GP-EI stage: quasi-random trials before GP-EI proposes (of ``bo_trials``)
BO_INITIAL = 4
#: the Fig. 7 analogue reproduce writes beside its other figures
FIG7 = "fig07_lstm_tuning.png"


def _lstm(cfg: ReproduceConfig, out_dir, progress, log):
    """The LSTM stage: [estimators], info. Data, then (``bo_trials`` > 0) GP-EI over the
    eight hyperparameters, then ``lstm_seeds`` trainings with the configuration found
    (at ``epochs``, ``tune_lstm.scaled_to``; in the "paper" space the trials are full
    trainings and the best one, seed ``seed``'s, is reused) or, without tuning, with
    ``TrainConfig``'s defaults and ``epochs``."""
    from jax4wis import loopdata, lstm, training

    if cfg.pretrained:
        est, _ = lstm.load(lstm.DEFAULT_WEIGHTS)
        return [est], {"source": "shipped", "path": "jax4wis/weights/lstm", "seeds": [None]}
    data = os.path.join(out_dir, "lstm-data")
    os.makedirs(data, exist_ok=True)
    if not os.path.isfile(os.path.join(data, "metadata.json")):
        for f in os.listdir(data):
            os.remove(os.path.join(data, f))
        log(f"closed-loop training data: {cfg.data_scenarios} runs x {cfg.data_seconds:g} s"
            + (", the study's loop" if cfg.training_data == "study" else ", random MPC weights"))
        loopdata.generate(data, cfg.data_scenarios, cfg.data_seconds, cfg.seed,
                          controllers=("4wisd-dyc",), chunk=min(64, cfg.data_scenarios),
                          progress=progress, like=cfg.training_data)
    info, tuned = {}, None
    untuned = training.TrainConfig(max_epochs=cfg.epochs, lstm=lstm.LSTMConfig(
        input_channels=lstm.INPUT_SETS[cfg.inputs], rate_hz=loopdata.RATE_HZ),
        input_noise_case=cfg.train_noise)
    fixed_seq = cfg.sequence_seconds is not None   # fixed by the user, not tuned
    if fixed_seq:
        untuned = dataclasses.replace(untuned, sequence_length=sequence_samples(cfg))
    if cfg.bo_trials > 0:
        from jax4wis.apps import tune_lstm

        tune_dir = os.path.join(out_dir, "lstm-tune")
        log(f"tuning the LSTM: {cfg.bo_trials} GP-EI trials ({min(BO_INITIAL, cfg.bo_trials)} "
            f"quasi-random first), {cfg.bo_space} space"
            + ("" if not fixed_seq else
               f", sequence length fixed at {cfg.sequence_seconds:g} s"))
        t0 = time.perf_counter()
        # hyperparameters the space leaves out keep the untuned run's values
        space = (cfg.bo_space if not fixed_seq else
                 tune_lstm.without(tune_lstm.SPACES[cfg.bo_space](), "sequence_length"))
        s = tune_lstm.tune(data, tune_dir, cfg.bo_trials, space=space, seed=cfg.seed,
                           progress=progress, base=untuned,
                           n_initial=min(BO_INITIAL, cfg.bo_trials))
        if s.get("best_trial") is None:
            raise RuntimeError("every tuning trial failed; see lstm-tune/summary.json")
        with open(os.path.join(tune_dir, "best_config.json")) as f:
            found = training.TrainConfig.from_json(json.load(f)["train_config"])
        # the paper-scale space's trials are full trainings, the best one the first seed;
        # the others' are shortened: the seeds train for ``epochs`` with its schedule
        full = cfg.bo_space == "paper"
        base = found if full else tune_lstm.scaled_to(found, cfg.epochs)
        log(f"tuning: best validation RMSE {s['best_value_val_rmse_N']:.1f} N (trial "
            f"{s['best_trial'] + 1} of {s['trials']}, {s['failed']} failed) in "
            f"{time.perf_counter() - t0:.0f} s")
        tuned = os.path.join(tune_dir, "best") if full else None
        shutil.copyfile(os.path.join(tune_dir, "bo_progress.png"), os.path.join(out_dir, FIG7))
        info["tuning"] = {"trials": s["trials"], "failed_trials": s["failed"],
                          "trial_epochs": found.max_epochs,
                          "initial_trials": min(BO_INITIAL, cfg.bo_trials),
                          "space": cfg.bo_space + (", sequence length fixed" if fixed_seq
                                                   else ""),
                          "best_trial": s["best_trial"],
                          "best_params": s["best_params"],
                          "best_val_rmse_N": s["best_value_val_rmse_N"],
                          "path": "lstm-tune (in the output folder)", "figure": FIG7}
    else:
        base = untuned
    ests, runs = [], []
    for k in range(cfg.lstm_seeds):
        tcfg = dataclasses.replace(base, seed=cfg.seed + k)
        if k == 0 and tuned is not None:   # the best trial: this seed, this configuration
            ests.append(lstm.load(tuned)[0])
            runs.append({"path": "lstm-tune/best (in the output folder)",
                         "best_val_rmse_N": info["tuning"]["best_val_rmse_N"]})
            continue
        log(f"training LSTM {k + 1} of {cfg.lstm_seeds} (seed {tcfg.seed}): "
            f"{tcfg.max_epochs} epochs" + (", the tuned configuration" if cfg.bo_trials else ""))
        run = os.path.join(out_dir, "lstm-run" if k == 0 else f"lstm-run-{k}")
        summary = training.train(data, run, tcfg, resume=True, progress=progress)
        ests.append(lstm.load(os.path.join(run, "best"))[0])
        runs.append({"path": f"{os.path.basename(run)} (in the output folder)",
                     "best_val_rmse_N": summary["best_val_rmse_N"],
                     "best_iteration": summary["best_iteration"]})
    return ests, {"source": "tuned" if cfg.bo_trials else "trained", "inputs": cfg.inputs,
                  "training_data": cfg.training_data,
                  **({"train_noise_case": cfg.train_noise} if cfg.train_noise else {}),
                  "seeds": [cfg.seed + k for k in range(cfg.lstm_seeds)],
                  "train_config": {**base.to_json(), "seed": "seed + k"}, "runs": runs, **info}


def sequence_samples(cfg: ReproduceConfig) -> int:
    """``cfg.sequence_seconds`` in samples of the loop data (``loopdata.RATE_HZ``)."""
    from jax4wis import loopdata

    return max(1, int(round(cfg.sequence_seconds * loopdata.RATE_HZ)))


def median_index(ms):
    """Index of the run with the median paper-scene departure (a failed or non-finite
    run counts as the worst; the lower middle of an even count)."""
    key = [np.inf if m is None else m["max_departure_m"] + 1e3 * (m["left_road"] or m["collision"])
           for m in ms]
    return int(np.argsort(key, kind="stable")[(len(ms) - 1) // 2])


def run(out_dir, cfg: ReproduceConfig = ReproduceConfig(), progress=True, log=print):
    """The whole study into ``out_dir`` (created). Returns the results dict.

    Under ``jax.distributed`` every process calls it with the same ``cfg``: the batches
    are sharded over every host's devices and the results gathered on all of them; only
    process 0 writes ``out_dir`` (and logs); the others make their LSTM stage in a
    temporary folder, deleted after, and use process 0's weights."""
    if jax.process_index() != 0:
        with tempfile.TemporaryDirectory(prefix="jax4wis-reproduce-") as scratch:
            return _run(scratch, cfg, False, lambda m: None, write=False)
    return _run(out_dir, cfg, progress, log, write=True)


def _run(out_dir, cfg, progress, log, write):
    from jax4wis.apps import plots

    os.makedirs(out_dir, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}
    n = int(round(cfg.seconds / CONTROL_DT))
    lstm_ests, lstm_info = [None], None
    if "lstm" in cfg.estimators:
        t0 = time.perf_counter()
        lstm_ests, lstm_info = _lstm(cfg, out_dir, progress, log)
        lstm_ests = [sharding.sync_from_first_process(e) for e in lstm_ests]
        timings["lstm_s"] = time.perf_counter() - t0
    specs = sweep_specs(cfg.sweep, cfg.seed)
    paper = {}        # (controller, estimator) -> metrics
    traj = {}         # name -> Log of one run, for figures and re-derivation
    noise = {}        # estimator -> {case: metrics}
    sweep = {}        # estimator -> [metrics]
    seeds = []        # per LSTM: {"paper": metrics, "noise": {case: metrics}, "sweep": [...]}
    # 4wisd-dyc first: the LSTM the other controllers get is the median one it found
    pairs = [(est, ctrl) for est in cfg.estimators
             for ctrl in sorted(cfg.controllers, key=lambda c: c != "4wisd-dyc")
             if cfg.all_pairs or ctrl == "4wisd-dyc" or est == "oracle"]
    stage, n_stages = 0, len(pairs)
    log(f"closed loop, {n_stages} stages (controller/estimator): "
        + ", ".join(f"{c}/{e}" for e, c in pairs)
        + (f"; the LSTM stage once per network ({len(lstm_ests)})" if len(lstm_ests) > 1
           else ""))
    rep = 0           # which LSTM the figures and the main tables show
    for est, ctrl in pairs:
        t0 = time.perf_counter()
        if ctrl != "4wisd-dyc":
            scens = [paper_scene(cfg.seed, 0.0)]
            if est == "oracle":   # the controllers compared over the sweep
                scens += [_scenario(sp) for sp in specs]
            lg = run_batch(ctrl, est, scens, n, False, lstm_ests[rep], progress)
            g = _take(lg, 0)
            paper[ctrl, est] = _metrics(g, paper_scene(), cfg.seconds)
            traj[f"{ctrl}/{est}"] = g
            if est == "oracle":
                sweep[f"{ctrl}/{est}"] = [_metrics(_take(lg, 1 + i), scens[1 + i],
                                                   cfg.seconds) for i in range(len(specs))]
        else:
            noisy = est in NOISY
            gains = [0.0, 1.0, float(np.sqrt(2.0))] if noisy else [0.0]
            scens = [paper_scene(cfg.seed, gn) for gn in gains]
            scens += [_scenario(sp, 1.0 if noisy else 0.0) for sp in specs]
            k_int = len(scens)   # the LSTM's paper scene with the paper's side-slip too
            if est == "lstm":
                scens += [integration_scene(cfg.seed, gn) for gn in (0.0, 1.0)]
            outs = []
            for e in (lstm_ests if est == "lstm" else [None]):  # one compiled loop for all
                lg = run_batch(ctrl, est, scens, n, noisy, e, progress)
                outs.append((lg, {
                    "paper": _metrics(_take(lg, 0), paper_scene(), cfg.seconds),
                    "noise": {case: _metrics(_take(lg, case), paper_scene(), cfg.seconds)
                              for case in ((1, 2) if noisy else ())},
                    "sweep": [_metrics(_take(lg, len(gains) + i), scens[len(gains) + i],
                                       cfg.seconds) for i in range(len(specs))],
                    **({"integrate": {f"case{c}": _metrics(_take(lg, k_int + c), paper_scene(),
                                                           cfg.seconds) for c in (0, 1)}}
                       if est == "lstm" else {})}))
            if est == "lstm":
                seeds = [o for _, o in outs]
                rep = median_index([o["paper"] for o in seeds])
            lg, o = outs[rep if est == "lstm" else 0]
            paper[ctrl, est] = o["paper"]
            traj[f"{ctrl}/{est}"] = _take(lg, 0)
            if noisy:
                noise[est] = o["noise"]
                for case in (1, 2):
                    traj[f"{ctrl}/{est}/noise{case}"] = _take(lg, case)
            sweep[f"{ctrl}/{est}"] = o["sweep"]
        dt_stage = timings[f"{ctrl}/{est}_s"] = time.perf_counter() - t0
        stage += 1
        runs = len(scens) * (len(lstm_ests) if est == "lstm" and ctrl == "4wisd-dyc" else 1)
        log(f"[{stage}/{n_stages}] {ctrl}/{est}: {runs} run(s) x {cfg.seconds:g} s "
            f"in {dt_stage:.1f} s ({runs * cfg.seconds / dt_stage:.0f} "
            "scenario-s/s, compiling included)")
        # each stage's program runs once: free it (and its machine code; fifteen kept
        # compiled closed loops outgrew the kernel's 65530 memory maps per process,
        # and LLVM failed with "Cannot allocate memory")
        _RUNNERS.clear()
        jax.clear_caches()
    if lstm_info is not None and len(seeds) > 1:
        lstm_info = {**lstm_info, "representative": rep}
    t0 = time.perf_counter()
    results = _results(cfg, paper, noise, sweep, specs, lstm_info, seeds)
    log(f"results: {len(specs)} sweep scenes labelled feasible or not "
        f"({time.perf_counter() - t0:.0f} s)")
    if not write:
        return results
    # files: results.json (deterministic), timings.json, trajectories.npz, figures, report.md
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(results, f, indent=1, sort_keys=True)
    np.savez_compressed(os.path.join(out_dir, "trajectories.npz"), **{
        f"{name}:{field}": np.asarray(v) for name, g in traj.items()
        for field, v in g._asdict().items()})
    t0 = time.perf_counter()
    log("figures ...")
    figures = list(plots.reproduce_figures(traj, results, out_dir) or ())
    tuning = (lstm_info or {}).get("tuning")
    if tuning:
        figures.insert(0, {"file": FIG7, "paper": "Fig. 7",
                           "title": f"GP-EI tuning of the LSTM: best validation RMSE per trial "
                                    f"({tuning['trials']} trials, {tuning['space']} space)"})
    log(f"figures: {len(figures)} in {time.perf_counter() - t0:.0f} s")
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(report(results, figures))
    timings["total_s"] = time.perf_counter() - t_start
    with open(os.path.join(out_dir, "timings.json"), "w") as f:
        json.dump({**{k: round(v, 2) for k, v in timings.items()},
                   "devices": [str(d) for d in jax.devices()],
                   "processes": jax.process_count()}, f, indent=1)
    return results


def sweep_labels(specs):
    """The controller-free feasibility label of every sweep scene (``feasibility``)."""
    return [feasibility.label(units.kmh(sp["speed_kmh"]), sc.scene, sc.road)
            for sp, sc in zip(specs, (scenarios.from_spec(s, planner=PLANNER) for s in specs))]


#: friction bins of the sweep summary
MU_BINS = ((0.1, 0.25), (0.25, 0.4), (0.4, 0.6), (0.6, 0.85))


def _summary(ms, specs, labels):
    feas = [m for m, lb in zip(ms, labels) if lb["feasible"]]
    by_mu = []
    for lo, hi in MU_BINS:
        sel = [m for m, sp in zip(ms, specs) if lo <= sp["mu_low"] < hi or
               (hi == MU_BINS[-1][1] and sp["mu_low"] == hi)]
        by_mu.append({"mu_low_range": [lo, hi], **metrics.summarize(sel)})
    return {**metrics.summarize(ms), "feasible": metrics.summarize(feas),
            "feasible_share": float(np.mean([lb["feasible"] for lb in labels]))
            if labels else None, "by_mu_low": by_mu}


def _results(cfg, paper, noise, sweep, specs, lstm_info, seeds=()):
    loop = json.loads(json.dumps(dataclasses.asdict(loop_config("4wisd-dyc", "oracle", False)),
                                 default=str))
    labels = sweep_labels(specs)
    lcfg = loop_config("4wisd-dyc", "oracle", False)
    mcfg = lcfg.mpc
    res = {"config": {**dataclasses.asdict(cfg),
                      "mpc_weights": {k: float(v) for k, v in vars(WEIGHTS).items()},
                      "mpc_dt_pred_s": mcfg.dt_pred, "planner": PLANNER,
                      "dyc_mu_mode": lcfg.dyc.mu_mode, "dyc_yaw_model": lcfg.dyc.yaw_model,
                      "sideslip": lcfg.sideslip, "sideslip_gain_per_s": lcfg.sideslip_gain,
                      "ekf_covariance": "paper",
                      "loop": loop, "sweep_ranges": scenarios.SWEEP.to_json(),
                      "sweep_stream": SWEEP_STREAM},
           "lstm": lstm_info,
           "paper_scene": {f"{c}/{e}": m for (c, e), m in paper.items()},
           "noise_cases": {}, "sweep": {}, "paper": PAPER}
    for est, cases in noise.items():
        res["noise_cases"][est] = _noise_entry(cases, paper["4wisd-dyc", est])
    for key, ms in sweep.items():
        res["sweep"][key] = {"summary": _summary(ms, specs, labels),
                             "runs": [{"scenario": sp, "feasibility": lb, "metrics": m}
                                      for sp, lb, m in zip(specs, labels, ms)]}
    if len(seeds) > 1:
        res["lstm_seeds"] = over_seeds(seeds, specs, labels)
    if seeds and "integrate" in seeds[0]:
        res["sideslip_lstm"] = sideslip_entry(seeds)
    return res


def _field(ms, k):
    """Field ``k`` of each run's metrics (None for a failed run)."""
    return [None if m is None else m[k] for m in ms]


def sideslip_entry(seeds):
    """The paper scene with the LSTM's forces and each side-slip estimate (the default
    observer; eq. 21-22 integrated, the paper's), noise-free and with case-1 noise: per
    network and the ``spread`` over them."""
    per = [{"observer": {"case0": o["paper"], "case1": o["noise"].get(1)},
            "integrate": o["integrate"]} for o in seeds]
    over = {}
    for mode in ("observer", "integrate"):
        over[mode] = {}
        for case in ("case0", "case1"):
            ms = [p[mode][case] for p in per]
            over[mode][case] = {"max_departure_m": spread(_field(ms, "max_departure_m")),
                                "max_beta_error_deg": spread(_field(ms, "max_beta_error_deg")),
                                "failed_runs": sum(not clean(m) for m in ms)}
    return {"per_seed": per, "over_seeds": over}


def _noise_entry(cases, base):
    """{"case1": {metrics, eq. 58 relative errors to ``base``}, ...}."""
    entry = {}
    for case, m in cases.items():
        e = {"metrics": m}
        if m is not None and base is not None:
            e["relative_error_fx"] = relative_error(m["rmse_fx_N"], base["rmse_fx_N"])
            e["relative_error_fy"] = relative_error(m["rmse_fy_N"], base["rmse_fy_N"])
        entry[f"case{case}"] = e
    return entry


def spread(values):
    """{median, min, max, n} of the finite values (None: none)."""
    v = [float(x) for x in values if x is not None]
    return ({"median": float(np.median(v)), "min": min(v), "max": max(v), "n": len(v)}
            if v else None)


def over_seeds(seeds, specs, labels):
    """Each trained LSTM's numbers (``per_seed``) and their ``spread`` (``over_seeds``):
    the paper scene, the noise cases and the sweep's feasible scenes."""
    per = []
    for o in seeds:
        summ = _summary(o["sweep"], specs, labels)
        per.append({"paper_scene": o["paper"], "noise_cases": _noise_entry(o["noise"], o["paper"]),
                    "sweep_feasible": summ["feasible"], "sweep_all": metrics.summarize(o["sweep"])})
    ps = [p["paper_scene"] for p in per]
    out = {"paper_scene": {
        "max_departure_m": spread(_field(ps, "max_departure_m")),
        "max_beta_error_deg": spread(_field(ps, "max_beta_error_deg")),
        **{f: {w: spread([None if m is None else m[f][w] for m in ps]) for w in WHEELS}
           for f in ("rmse_fx_N", "rmse_fy_N")},
        "failed_runs": sum(not clean(m) for m in ps)}, "noise_cases": {}, "sweep_feasible": {
        k: spread([p["sweep_feasible"][k] for p in per])
        for k in ("on_road_no_collision_rate", "collision_rate", "left_road_rate",
                  "median_max_departure_m")}}
    for case in ("case1", "case2"):
        es = [p["noise_cases"].get(case) for p in per]
        if not any(es):
            continue
        ms = [e and e["metrics"] for e in es]
        rel = {f: spread([np.mean(list(e[f"relative_error_{f}"].values()))
                          if e and f"relative_error_{f}" in e else None for e in es])
               for f in ("fx", "fy")}
        out["noise_cases"][case] = {"max_departure_m": spread(_field(ms, "max_departure_m")),
                                    "mean_relative_error_fx": rel["fx"],
                                    "mean_relative_error_fy": rel["fy"],
                                    "failed_runs": sum(not clean(m) for m in ms)}
    return {"per_seed": per, "over_seeds": out}
