"""LSTM training with MATLAB ``trainNetwork`` semantics (Section II-A/B, Table II) and
evaluation by per-wheel RMSE (eq. 57).

The paper's eight hyperparameters are MATLAB's ``trainingOptions``; here they mean:

- ``max_epochs``: passes over the training windows.
- ``validation_frequency``: validate every this many iterations (mini-batch updates), and
  after the last one.
- ``gradient_threshold``: clip the gradient to this global L2 norm (MATLAB's
  ``GradientThresholdMethod="global-l2norm"``, as docs/design.md section 6 fixes; MATLAB's
  default "l2norm" would clip each parameter tensor on its own).
- ``initial_learning_rate``, ``drop_period`` [epochs], ``drop_factor``: piecewise-constant
  schedule ``lr = lr0 * drop_factor ** floor(epoch / drop_period)`` (epoch counted from 0).
- ``mini_batch_size``: windows per update; the last incomplete mini-batch of an epoch is
  dropped, as MATLAB does.
- ``sequence_length`` [samples]: every scenario is cut into consecutive chunks of this many
  samples (MATLAB's ``SequenceLength``); a tail shorter than a chunk is not used. Each
  chunk starts from the zero LSTM state (chunks are shuffled across scenarios every epoch,
  so no state is carried between them). Validation and :func:`evaluate` run whole
  sequences from t = 0, as the closed loop sees them.

The optimiser is Adam (beta1 0.9, beta2 0.999, eps 1e-8: MATLAB's ``"adam"`` defaults,
the solver of MATLAB's LSTM regression examples; the paper does not name its solver).
Loss: mean squared error of the normalised targets (MATLAB's regression layer uses half
the MSE; the factor only rescales the gradient, which Adam undoes).
Validation split by scenario (whole scenarios go to validation), drawn with ``seed``.
Best-validation weights are kept (``out_dir/best/``), as MATLAB's
``OutputNetwork="best-validation"``.

A run folder ``out_dir`` holds::

    train_config.json    TrainConfig + data identity; a resume must match it
    split.json           train / validation scenario positions
    metrics.jsonl        one JSON line per validation
    state/               full training state at the last validation (atomic)
    best/                best-validation estimator (lstm.save)
    learning_curves.png  train and validation loss against iteration
    summary.json         written when the run finishes
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from jax4wis import datagen, hostcpu, lstm, rundir, sensors
from jax4wis.params import WHEELS

_PAPER_RATE_HZ = 1000.0  # the paper's data: 1 kHz (Section II-C)


class TrainingDiverged(RuntimeError):
    """The training loss or the weights became non-finite."""


def _is_int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (MATLAB trainNetwork semantics; see the module docstring).

    Defaults are CPU-sized (a data set of tens of 10 s scenarios at 100 Hz trains in a few
    minutes on two cores); :meth:`paper` gives Table II's optimum.

    Attributes:
      max_epochs: passes over the training windows.
      validation_frequency: [iterations] between validations.
      gradient_threshold: global L2 norm the gradient is clipped to.
      initial_learning_rate: Adam step size at epoch 0.
      drop_period: [epochs] between learning-rate drops.
      drop_factor: multiplier of each drop, in (0, 1].
      mini_batch_size: windows per update.
      sequence_length: [samples] window length (at ``lstm.rate_hz``).
      lstm: network size, channels and sample rate.
      seed: weight initialisation, validation split and shuffling.
      val_fraction: share of scenarios held out for validation, in (0, 1).
      input_noise_case: 0 (none, the paper's training), 1 or 2: Table VI's white noise
        added to every training window's inputs (``input_noise_std``), drawn afresh each
        iteration (keyed by ``seed`` and the iteration: a resumed run draws the same), so
        the network learns to read noisy sensors; validation stays noise-free.
    """
    max_epochs: int = 30
    validation_frequency: int = 10
    gradient_threshold: float = 1.0
    initial_learning_rate: float = 0.005
    drop_period: int = 10
    drop_factor: float = 0.5
    mini_batch_size: int = 16
    sequence_length: int = 200
    lstm: lstm.LSTMConfig = lstm.LSTMConfig()
    seed: int = 0
    val_fraction: float = 0.2
    input_noise_case: int = 0

    def __post_init__(self):
        for name in ("max_epochs", "validation_frequency", "drop_period", "mini_batch_size",
                     "sequence_length"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not _is_int(self.seed):
            raise ValueError(f"seed: must be an integer, got {self.seed!r}")
        for name in ("gradient_threshold", "initial_learning_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and 0 < v < math.inf):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not (isinstance(self.drop_factor, (int, float, np.floating))
                and 0 < self.drop_factor <= 1):
            raise ValueError(f"drop_factor: must be in (0, 1], got {self.drop_factor!r}")
        object.__setattr__(self, "drop_factor", float(self.drop_factor))
        if not (isinstance(self.val_fraction, (int, float)) and 0 < self.val_fraction < 1):
            raise ValueError(f"val_fraction: must be in (0, 1), got {self.val_fraction!r}")
        if self.input_noise_case not in (0, 1, 2) or isinstance(self.input_noise_case, bool):
            raise ValueError(f"input_noise_case: 0, 1 or 2, got {self.input_noise_case!r}")
        if not isinstance(self.lstm, lstm.LSTMConfig):
            raise ValueError(f"lstm: want an LSTMConfig, got {type(self.lstm).__name__}")

    @classmethod
    def paper(cls, rate_hz: float = _PAPER_RATE_HZ, **changes) -> "TrainConfig":
        """Table II's optimal values. The paper's sequence length, 6553 samples, is at
        1 kHz (6.553 s); at another ``rate_hz`` it is converted to the same duration,
        ``round(6553 * rate_hz / 1000)`` samples (655 at the closed loop's 100 Hz). The
        paper gives no network size; ``lstm`` keeps ``LSTMConfig``'s default unless
        changed."""
        net = changes.pop("lstm", lstm.LSTMConfig())
        net = dataclasses.replace(net, rate_hz=rate_hz)
        return cls(max_epochs=508, validation_frequency=10, gradient_threshold=0.886,
                   initial_learning_rate=0.0039, drop_period=162, drop_factor=0.386,
                   mini_batch_size=116, sequence_length=int(round(6553 * rate_hz / 1000.0)),
                   lstm=net, **changes)

    def learning_rate(self, epoch: int) -> float:
        """Step size in ``epoch`` (from 0): lr0 * drop_factor ** floor(epoch / drop_period)."""
        return self.initial_learning_rate * self.drop_factor ** (epoch // self.drop_period)

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["lstm"] = self.lstm.to_json()
        if not d["input_noise_case"]:   # unset: the same record as before the option
            del d["input_noise_case"]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        d["lstm"] = lstm.LSTMConfig.from_json(d["lstm"])
        return cls(**d)


# ---------------------------------------------------------------------------------------
# Compiled pieces (module level: compiled once per shape and config, reused across calls)

def _tx(threshold):
    return optax.chain(optax.clip_by_global_norm(threshold), optax.scale_by_adam())


@hostcpu.jit(static_argnames=("config",))
def _train_step(params, opt_state, norm, x, y, lr, threshold, config):
    """One Adam update on a raw batch x (B, W, n_in), y (B, W, n_out) -> (params, state, loss)."""
    xn = (x - norm.x_mean) / norm.x_std
    yn = (y - norm.y_mean) / norm.y_std
    carry = lstm._zeros_carry(config, (x.shape[0],), x.dtype)

    def loss_fn(p):
        return jnp.mean((lstm.apply_normalised(p, config, carry, xn, True)[1] - yn) ** 2)

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = _tx(threshold).update(grads, opt_state, params)
    params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
    return params, opt_state, loss


@hostcpu.jit(static_argnames=("config",))
def _predict(params, norm, xs, config):
    est = lstm.Estimator(params=params, norm=norm, config=config)
    return lstm.predict(est, xs, custom_vjp=False)


def batch_placement(batch):
    """Data parallelism for mini-batches of ``batch`` rows: over the largest number d of
    this process's devices (``jax.local_devices()``: under ``jax.distributed`` each host
    trains on its own) that divides ``batch`` (on a CPU, as many as XLA was asked for:
    ``jax4wis.hostcpu``). Returns (place_batch, place_replicated, d): the first shards an
    array's leading axis over the d devices, the second copies a pytree to all of them;
    both are the identity where d is 1. XLA partitions the compiled step by the inputs'
    shardings and sums the gradient across devices: the same update as on one device, to
    float32 rounding (a test checks two devices against one)."""
    devs = jax.local_devices()
    d = max(k for k in range(1, len(devs) + 1) if batch % k == 0)
    if d == 1:
        return (lambda a: a), (lambda t: t), 1
    mesh = jax.sharding.Mesh(np.array(devs[:d]), ("batch",))
    rows = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    every = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return (lambda a: jax.device_put(a, rows)), (lambda t: jax.device_put(t, every)), d


def _sequences(data_dir, scenarios, config, batch):
    """Whole sequences of ``scenarios`` in batches of ``batch`` (the last padded with copies
    of its first row, so one compiled shape serves all): yields (x, y, n_real)."""
    meta = datagen.read_metadata(data_dir)
    t = meta["samples_per_scenario"]
    ld = datagen.WindowLoader(data_dir, t, batch, input_channels=config.input_channels,
                              target_channels=config.target_channels, scenarios=list(scenarios),
                              shuffle=False, drop_last=False)
    for x, y in ld:
        n = len(x)
        if n < batch:
            x = np.concatenate([x, np.repeat(x[:1], batch - n, 0)])
            y = np.concatenate([y, np.repeat(y[:1], batch - n, 0)])
        yield x, y, n


class ResumeError(ValueError):
    """A run folder that cannot be resumed (``reason``: why; the message adds the remedy
    in the library's terms, a command line adds its own flags)."""

    def __init__(self, reason, remedy="use another out_dir, or resume=False to start over"):
        super().__init__(f"{reason}; {remedy}")
        self.reason = reason


def _check_rate(meta, config, data_dir):
    if abs(meta["rate_hz"] - config.rate_hz) > 1e-9:
        raise ValueError(f"{data_dir}: sampled at {meta['rate_hz']:g} Hz but the LSTM is "
                         f"configured for {config.rate_hz:g} Hz (LSTMConfig.rate_hz); the "
                         f"estimator must run at the rate it was trained at")


@jax.jit
def _add_noise(xs, keys, std):
    """xs (B, T, n) + white Gaussian noise of per-channel std (n,), one key per row."""
    return xs + std * jax.vmap(lambda k: jax.random.normal(k, xs.shape[1:], xs.dtype))(keys)


def input_noise_std(config: lstm.LSTMConfig, noise_case: int) -> np.ndarray:
    """(n_in,) [SI] Table VI noise std of each input channel for ``noise_case`` 0, 1 or 2
    (``sensors.noise_spec("lstm", case)``; channels it does not list get none)."""
    spec = sensors.noise_spec("lstm", noise_case)
    std = []
    for c in config.input_channels:
        if c.startswith("omega_"):
            std.append(float(np.asarray(spec.omega)[WHEELS.index(c[len("omega_"):])]))
        else:
            std.append(float(np.asarray(getattr(spec, c))) if c in spec._fields else 0.0)
    return np.asarray(std, np.float32)


def _squared_errors(est_params, norm, config, data_dir, scenarios, batch=64, noise_case=0,
                    seed=0):
    """Per-channel sums of squared error [N^2] and [normalised^2] over whole sequences,
    and the sample count per channel. Optional Table VI input noise keyed by
    ``fold_in(key(seed), scenario position)``."""
    se = np.zeros(config.n_out)
    se_n = np.zeros(config.n_out)
    count = 0
    ystd = np.asarray(norm.y_std, np.float64)
    batch = min(batch, len(scenarios))
    std = jnp.asarray(input_noise_std(config, noise_case)) if noise_case else None
    root = jax.random.key(seed)
    place, replicate, _ = batch_placement(batch)
    est_params, norm = replicate((est_params, norm))
    for b0, (x, y, n) in zip(range(0, len(scenarios), batch),
                             _sequences(data_dir, scenarios, config, batch)):
        x = place(jnp.asarray(x))
        if std is not None:
            pos = list(scenarios[b0:b0 + n]) + [scenarios[b0]] * (len(x) - n)
            keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(pos))
            x = _add_noise(x, keys, std)
        yhat = np.asarray(_predict(est_params, norm, x, config), np.float64)[:n]
        e2 = (yhat - np.asarray(y[:n], np.float64)) ** 2
        se += e2.sum((0, 1))
        se_n += (e2 / ystd ** 2).sum((0, 1))
        count += e2.shape[0] * e2.shape[1]
    return se, se_n, count


def evaluate(est: lstm.Estimator, data_dir, scenarios=None, batch=64, noise_case=0,
             seed=0) -> dict:
    """Per-wheel RMSE (eq. 57) over whole sequences streamed from t = 0.

    RMSE of each channel is ``sqrt(mean over every scenario and sample of (F - F_hat)^2)``.

    Args:
      est: trained estimator.
      data_dir: data set folder at ``est.config.rate_hz``.
      scenarios: scenario positions (0..written-1) to use; default all.
      batch: scenarios per compiled call.
      noise_case: 0 (none), 1 or 2: Table VI white Gaussian noise added to the inputs,
        keyed by ``seed`` and the scenario position (as ``evaluation.evaluate_ekf`` does for Table V).
      seed: noise seed.
    Returns:
      ``{"rmse_N": {channel: [N]}, "rmse_fx_N": {FL..RR: [N]}, "rmse_fy_N": {...},
      "scenarios": n, "samples": T per scenario, "samples_total": n * T}``; the fx/fy keys
      appear when those channels are targets.
    """
    meta = datagen.read_metadata(data_dir)
    _check_rate(meta, est.config, data_dir)
    n_all = meta["scenarios_written"]
    scenarios = list(range(n_all)) if scenarios is None else [int(s) for s in scenarios]
    if not scenarios:
        raise ValueError("evaluate: no scenarios")
    bad = [s for s in scenarios if not 0 <= s < n_all]
    if bad:
        raise ValueError(f"evaluate: scenario positions {bad} outside 0..{n_all - 1}")
    if noise_case not in (0, 1, 2):
        raise ValueError(f"noise_case: 0, 1 or 2, got {noise_case!r}")
    se, _, count = _squared_errors(est.params, est.norm, est.config, data_dir, scenarios, batch,
                                   noise_case, seed)
    rmse = np.sqrt(se / count)
    out = {"rmse_N": {c: float(v) for c, v in zip(est.config.target_channels, rmse)}}
    for kind in ("fx", "fy"):
        names = [f"{kind}_{w}" for w in WHEELS]
        if all(n in out["rmse_N"] for n in names):
            out[f"rmse_{kind}_N"] = {w: out["rmse_N"][f"{kind}_{w}"] for w in WHEELS}
    out.update(scenarios=len(scenarios), samples=int(count // len(scenarios)),
               samples_total=int(count))
    return out


# ---------------------------------------------------------------------------------------
# Training loop

def split_scenarios(n_scenarios, val_fraction, seed):
    """(train, val) sorted lists of scenario positions; at least one in each."""
    if n_scenarios < 2:
        raise ValueError(f"need at least 2 scenarios (training + validation), got {n_scenarios}")
    n_val = min(max(1, int(round(val_fraction * n_scenarios))), n_scenarios - 1)
    perm = np.random.default_rng(seed).permutation(n_scenarios)
    return sorted(int(i) for i in perm[n_val:]), sorted(int(i) for i in perm[:n_val])


def _data_identity(meta):
    return {k: meta[k] for k in ("seed", "rate_hz", "samples_per_scenario",
                                 "scenarios_written")}


def _save_state(out_dir, params, opt_state, norm, pos):
    blob = serialization.to_bytes({"params": params, "opt_state": opt_state, "norm": norm})
    rundir.write_folder(os.path.join(out_dir, "state"),
                      {"state.msgpack": blob,
                       "position.json": json.dumps(pos, indent=1, sort_keys=True).encode()})


def _load_state(out_dir, template):
    d = os.path.join(out_dir, "state")
    try:
        with open(os.path.join(d, "position.json")) as f:
            pos = json.load(f)
        with open(os.path.join(d, "state.msgpack"), "rb") as f:
            state = serialization.from_bytes(template, f.read())
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{d}: incomplete training state ({e.filename} missing)") from None
    except Exception as e:
        raise ResumeError(f"{d}: corrupt training state ({e})") from None
    return state, pos


def _read_metrics(path, upto_iteration):
    return [r for r in rundir.read_jsonl(path) if r["iteration"] <= upto_iteration]


def _plot(out_dir, rows):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    it = [r["iteration"] for r in rows]
    ax.semilogy(it, [r["train_loss"] for r in rows], label="train (mean since last validation)")
    ax.semilogy(it, [r["val_loss"] for r in rows], label="validation (whole sequences)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("MSE of normalised targets [-]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "learning_curves.png"), dpi=100)
    plt.close(fig)


def train(data_dir, out_dir, cfg: TrainConfig, resume=True, progress=True, max_seconds=None,
          on_validation=None) -> dict:
    """Train an LSTM estimator on a data set; resumable.

    Args:
      data_dir: data set folder (``datagen.generate``) at ``cfg.lstm.rate_hz``.
      out_dir: run folder (created); see the module docstring for its files.
      cfg: hyperparameters.
      resume: continue the run in ``out_dir`` from its last checkpoint (its config must
        equal ``cfg``); a finished run returns its summary without training. False starts
        over, replacing what ``out_dir`` holds.
      progress: tqdm bar (epoch, iteration, loss, validation RMSE).
      max_seconds: [s] stop (checkpointed, resumable) after this much training time.
      on_validation: optional callable receiving each metrics row after its checkpoint
        (e.g. to stop a run from outside by raising).
    Returns:
      summary dict: ``finished``, ``stopped`` (None, "max_seconds"), ``iterations``,
      ``epochs_done``, ``best_iteration``, ``best_val_loss``, ``best_val_rmse_N``,
      ``train_seconds``, the split sizes, and ``out_dir``.
    Raises:
      ValueError: bad data set (rate, length, too few windows) or a mismatching resume.
      TrainingDiverged: the loss or weights became non-finite (the last checkpoint stays).
    """
    from tqdm import tqdm

    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: want a TrainConfig, got {type(cfg).__name__}")
    if max_seconds is not None and not max_seconds >= 0:
        raise ValueError(f"max_seconds: must be >= 0, got {max_seconds}")
    net = cfg.lstm
    meta = datagen.check_data_set(data_dir)  # before anything is written to out_dir
    _check_rate(meta, net, data_dir)
    t_len = meta["samples_per_scenario"]
    if t_len < cfg.sequence_length:
        raise ValueError(f"{data_dir}: scenarios have {t_len} samples, fewer than the sequence "
                         f"length {cfg.sequence_length} samples")
    train_sc, val_sc = split_scenarios(meta["scenarios_written"], cfg.val_fraction, cfg.seed)
    loader = datagen.WindowLoader(data_dir, cfg.sequence_length, cfg.mini_batch_size,
                                  input_channels=net.input_channels,
                                  target_channels=net.target_channels, scenarios=train_sc,
                                  shuffle=True, seed=cfg.seed, drop_last=True)
    per_epoch = len(loader)
    if per_epoch < 1:
        raise ValueError(f"{data_dir}: {len(loader.index)} training windows of "
                         f"{cfg.sequence_length} samples, fewer than one mini-batch of "
                         f"{cfg.mini_batch_size}")
    total = per_epoch * cfg.max_epochs

    os.makedirs(out_dir, exist_ok=True)
    ident = {"train_config": cfg.to_json(), "data": _data_identity(meta)}
    cfg_path = os.path.join(out_dir, "train_config.json")
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    summary_path = os.path.join(out_dir, "summary.json")
    has_state = os.path.isdir(os.path.join(out_dir, "state"))
    if resume and os.path.exists(cfg_path):
        with open(cfg_path) as f:
            old = json.load(f)
        if old != ident:
            raise ResumeError(f"{out_dir}: holds a run with another config or data set")
        if os.path.exists(summary_path) and has_state:
            with open(os.path.join(out_dir, "state", "position.json")) as f:
                if json.load(f).get("finished"):
                    with open(summary_path) as g:
                        return json.load(g)
    else:
        has_state = False
        for name in ("metrics.jsonl", "summary.json", "learning_curves.png"):
            if os.path.exists(os.path.join(out_dir, name)):
                os.remove(os.path.join(out_dir, name))
        for name in ("state", "best"):
            shutil.rmtree(os.path.join(out_dir, name), ignore_errors=True)
    rundir.write_json(cfg_path, ident, sort_keys=True)
    rundir.write_json(os.path.join(out_dir, "split.json"), {"train": train_sc, "val": val_sc},
                      sort_keys=True)

    key = jax.random.key(cfg.seed)
    if has_state:
        est0 = lstm.init(key, net)
        template = {"params": est0.params, "opt_state": _tx(1.0).init(est0.params),
                    "norm": est0.norm}
        state, pos = _load_state(out_dir, template)
        params, opt_state, norm = state["params"], state["opt_state"], state["norm"]
    else:
        norm = lstm.fit_normaliser((x[:n], y[:n]) for x, y, n in _sequences(
            data_dir, train_sc, net, min(64, len(train_sc))))
        params = lstm.init(key, net, norm).params
        opt_state = _tx(1.0).init(params)
        pos = {"epoch": 0, "batch": 0, "iteration": 0, "best_val_loss": None,
               "best_val_rmse_N": None, "best_iteration": None, "loss_sum": 0.0,
               "loss_count": 0, "train_seconds": 0.0, "finished": False}
    place, replicate, n_devices = batch_placement(cfg.mini_batch_size)
    params, opt_state, norm = replicate((params, opt_state, norm))
    rows = _read_metrics(metrics_path, pos["iteration"])
    rundir.rewrite_jsonl(metrics_path, rows)  # drop lines logged after the checkpoint

    threshold = jnp.float32(cfg.gradient_threshold)
    noise_std = (jnp.asarray(input_noise_std(net, cfg.input_noise_case), jnp.float32)
                 if cfg.input_noise_case else None)
    noise_key = jax.random.fold_in(key, 1)
    t_start = time.perf_counter()
    t_before = pos["train_seconds"]
    elapsed = lambda: t_before + time.perf_counter() - t_start  # noqa: E731
    bar = tqdm(total=total, initial=pos["iteration"], desc="train", unit="it",
               disable=not progress)
    stopped = None

    def validate(epoch, batch_next):
        se, se_n, count = _squared_errors(params, norm, net, data_dir, val_sc)
        val_loss = float(se_n.sum() / (count * net.n_out))
        val_rmse = float(np.sqrt(se.sum() / (count * net.n_out)))
        if not (math.isfinite(val_loss) and math.isfinite(val_rmse)):
            raise TrainingDiverged(f"validation loss became non-finite at iteration "
                                   f"{pos['iteration']}; the checkpoint in {out_dir}/state "
                                   f"holds the last good weights")
        row = {"iteration": pos["iteration"], "epoch": epoch,
               "lr": cfg.learning_rate(epoch),
               "train_loss": pos["loss_sum"] / max(pos["loss_count"], 1),
               "val_loss": val_loss, "val_rmse_N": val_rmse,
               "wall_s": round(elapsed(), 3)}
        rundir.append_jsonl(metrics_path, row)
        rows.append(row)
        if pos["best_val_loss"] is None or val_loss < pos["best_val_loss"]:
            pos.update(best_val_loss=val_loss, best_val_rmse_N=val_rmse,
                       best_iteration=pos["iteration"])
            lstm.save(os.path.join(out_dir, "best"),
                      lstm.Estimator(params=params, norm=norm, config=net),
                      {"iteration": pos["iteration"], "epoch": epoch, "val_loss": val_loss,
                       "val_rmse_N": val_rmse, "train_config": cfg.to_json()})
        pos.update(loss_sum=0.0, loss_count=0)
        return row

    def checkpoint(epoch, batch_next):
        if batch_next >= per_epoch:
            epoch, batch_next = epoch + 1, 0
        pos.update(epoch=epoch, batch=batch_next, train_seconds=elapsed(),
                   finished=pos["iteration"] >= total)
        _save_state(out_dir, params, opt_state, norm, pos)

    try:
        for epoch in range(pos["epoch"], cfg.max_epochs):
            lr = jnp.float32(cfg.learning_rate(epoch))
            loader.epoch = epoch  # the loader shuffles epoch e by seed + e
            skip = pos["batch"] if epoch == pos["epoch"] else 0
            batches = iter(loader)
            for _ in range(skip):
                next(batches)
            for b in range(skip, per_epoch):
                x, y = next(batches)
                if noise_std is not None:   # this iteration's draw, the same on resume
                    keys = jax.random.split(jax.random.fold_in(noise_key, pos["iteration"]),
                                            len(x))
                    x = _add_noise(jnp.asarray(x), keys, noise_std)
                new = _train_step(params, opt_state, norm, place(x), place(y), lr, threshold,
                                  net)
                loss = float(new[2])
                if not math.isfinite(loss):
                    raise TrainingDiverged(
                        f"training loss became non-finite ({loss}) at iteration "
                        f"{pos['iteration'] + 1} (epoch {epoch}); the checkpoint in "
                        f"{out_dir}/state holds the last good weights; try a lower "
                        f"initial_learning_rate or gradient_threshold")
                params, opt_state = new[0], new[1]
                pos["iteration"] += 1
                pos["loss_sum"] += loss
                pos["loss_count"] += 1
                bar.update(1)
                last = pos["iteration"] == total
                if pos["iteration"] % cfg.validation_frequency == 0 or last:
                    row = validate(epoch, b + 1)
                    checkpoint(epoch, b + 1)
                    bar.set_postfix(epoch=epoch, loss=f"{loss:.3g}",
                                    val_rmse_N=f"{row['val_rmse_N']:.1f}")
                    if on_validation is not None:
                        on_validation(row)
                else:
                    bar.set_postfix(epoch=epoch, loss=f"{loss:.3g}")
                if max_seconds is not None and elapsed() >= max_seconds and not last:
                    checkpoint(epoch, b + 1)
                    stopped = "max_seconds"
                    break
            if stopped:
                break
    finally:
        bar.close()

    summary = {"finished": stopped is None, "stopped": stopped, "iterations": pos["iteration"],
               "iterations_total": total, "iterations_per_epoch": per_epoch,
               "epochs_done": pos["epoch"], "best_iteration": pos["best_iteration"],
               "best_val_loss": pos["best_val_loss"], "best_val_rmse_N": pos["best_val_rmse_N"],
               "train_seconds": round(pos["train_seconds"], 3), "train_scenarios": len(train_sc),
               "val_scenarios": len(val_sc), "data_parallel_devices": n_devices,
               "out_dir": os.path.abspath(out_dir)}
    if rows:
        _plot(out_dir, rows)
    if stopped is None:
        rundir.write_json(summary_path, summary, sort_keys=True)
    return summary
