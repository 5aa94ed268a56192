"""Ask/tell GP-EI optimiser, ``minimize`` with a resumable JSON-lines trial log.

Determinism: proposal ``t`` (0-based trial index) depends only on the seed, ``t`` and
the trials told before it: its key is ``fold_in(key(seed), t)``, the initial design is
point ``t`` of the seed's scrambled Halton sequence, the GP inputs are recomputed from
the told parameter dicts, and the hyperparameter fit starts (among others) from the
last proposal's fit, which each trial records (``gp_raw``, exact in JSON). A run resumed
from its log therefore proposes exactly what the uninterrupted run would have. The
header records the settings; ``minimize`` resumes with them (``log_config``), also when
the defaults have changed since the log was begun.

Log format (one JSON object per line, each written, flushed and fsynced before the
next trial starts)::

    {"kind": "header", "format": "jax4wis.bayesopt/1", "seed": 0, "space": [...],
     "config": {...}}
    {"kind": "trial", "index": 0, "params": {...}, "value": 1.23, "status": "ok",
     "reason": null, "wall_s": 0.8, "phase": "initial", "log_ei": null,
     "gp_raw": null}
    {"kind": "trial", "index": 1, ..., "value": null, "status": "failed",
     "reason": "RuntimeError('diverged')", ...}
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

from jax4wis import rundir
from jax4wis.bayesopt import gp, qmc
from jax4wis.bayesopt.propose import BOConfig, bucket, propose
from jax4wis.bayesopt.space import Space

LOG_FORMAT = "jax4wis.bayesopt/1"


class Trial(NamedTuple):
    """One evaluation (or failed attempt)."""

    index: int            # 0-based trial number
    params: dict          # name -> float / int
    value: float | None   # objective; None when failed
    status: str           # "ok" or "failed"
    reason: str | None    # why it failed (None when ok)
    wall_s: float | None  # [s] objective wall time, when known
    phase: str            # "initial" (quasi-random), "gp" (GP-EI) or "told" (user's own)
    log_ei: float | None  # ln EI of the proposal [standardised-y units] (gp phase)
    gp_raw: list | None   # (D + 2,) fitted raw GP hyperparameters behind the proposal

    def to_json(self) -> dict:
        return {"kind": "trial", **self._asdict()}


class Result(NamedTuple):
    best_params: dict | None  # None if every trial failed
    best_value: float | None
    trials: tuple             # of Trial, in order


def _as_float(v):
    """float(v) for real scalars (Python, NumPy, 0-d arrays); None for anything else."""
    if isinstance(v, (bool, str, bytes)) or np.ndim(v) != 0 or np.iscomplexobj(v):
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or \
            not 0 <= seed < 2 ** 32:
        raise ValueError(f"seed must be an int in [0, 2**32), got {seed!r}")
    return int(seed)


def _standardise(y):
    sd = float(np.std(y))
    return (y - np.mean(y)) / (sd if sd > 0 else 1.0)


def _yeo_johnson(y, lam):
    """Yeo-Johnson transform of y (n,) for each exponent: lam () -> (n,), (L, 1) -> (L, n)."""
    lam = np.asarray(lam, np.float64)
    pos = y >= 0
    yp, yn = np.where(pos, y, 0.0), np.where(pos, 0.0, y)
    l0 = np.abs(lam) < 1e-8
    l2 = np.abs(lam - 2.0) < 1e-8
    with np.errstate(divide="ignore", invalid="ignore"):  # the unused side of each where
        t_pos = np.where(l0, np.log1p(yp), ((1 + yp) ** lam - 1) / np.where(l0, 1.0, lam))
        t_neg = np.where(l2, -np.log1p(-yn),
                         -((1 - yn) ** (2 - lam) - 1) / np.where(l2, 1.0, 2 - lam))
    return np.where(pos, t_pos, t_neg)


_WARP_GRID = np.linspace(-2.0, 2.0, 41)


def warp_outputs(y, method="yeo-johnson"):
    """Observed values as the GP sees them: standardised, then (``"yeo-johnson"``) the
    Yeo-Johnson power transform whose exponent maximises the Gaussian likelihood of the
    result (a grid over [-2, 2]), standardised again. Monotone, so the order of the
    values (and the incumbent) is kept; it pulls in a heavy tail of bad values (e.g.
    Rosenbrock's), which would otherwise flatten the standardised model where the good
    values are. ``"none"``: standardised only."""
    y = _standardise(np.asarray(y, np.float64))
    if method == "none" or len(y) < 3 or np.std(y) == 0:
        return y
    logs = np.sign(y) * np.log1p(np.abs(y))
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.var(_yeo_johnson(y, _WARP_GRID[:, None]), axis=1)  # all exponents at once
        ll = -0.5 * len(y) * np.log(v) + (_WARP_GRID - 1.0) * np.sum(logs)
    ll = np.where(np.isfinite(v) & (v > 0), ll, -np.inf)
    best = float(_WARP_GRID[np.argmax(ll)]) if np.any(np.isfinite(ll)) else 1.0
    return _standardise(_yeo_johnson(y, best))


class Optimizer:
    """GP-EI minimiser with an ask/tell interface (the mutable shell around ``propose``).

    Args:
      space: the search space.
      seed: non-negative int; fixes every proposal given the same told trials.
      n_initial: quasi-random trials before GP-EI (overrides ``config.n_initial``).
      config: ``BOConfig`` (``BOConfig(gp=GPConfig(deterministic=False))`` for noisy
        objectives).

    ``ask()`` returns the proposal for the next trial index (asking again before a
    ``tell`` returns the same point); ``tell(params, value)`` records a result, or a
    failure when ``value`` is None or not finite (kept in ``trials``, left out of the
    GP).
    """

    def __init__(self, space: Space, seed: int = 0, n_initial: int | None = None,
                 config: BOConfig = BOConfig()):
        if not isinstance(space, Space):
            raise ValueError(f"space must be a Space, got {type(space).__name__}")
        if not isinstance(config, BOConfig):
            raise ValueError("config must be a BOConfig")
        if n_initial is not None:
            config = dataclasses.replace(config, n_initial=n_initial)
        self.space = space
        self.seed = _check_seed(seed)
        self.config = config
        self._trials: list[Trial] = []
        self._units: list[np.ndarray] = []  # each trial's point in the unit cube
        self._pending = None  # (index, params, phase, log_ei, gp_raw)
        self._centre = None  # GP prior centre (raw), computed on first use
        self._candidates = qmc.halton(config.n_candidates, space.ndim, self.seed, stream=0)

    # ---- state ----
    @property
    def trials(self) -> tuple:
        return tuple(self._trials)

    @property
    def best(self) -> Trial | None:
        ok = [t for t in self._trials if t.status == "ok"]
        return min(ok, key=lambda t: t.value) if ok else None

    def header(self) -> dict:
        """What identifies the run in a log (checked on resume)."""
        return {"kind": "header", "format": LOG_FORMAT, "seed": self.seed,
                "space": self.space.describe(),
                "config": json.loads(json.dumps(dataclasses.asdict(self.config)))}

    # ---- ask / tell ----
    def ask(self) -> dict:
        """Parameters to evaluate next (a fresh dict; integers as int)."""
        t = len(self._trials)
        if self._pending is not None and self._pending[0] == t:
            return dict(self._pending[1])
        ok = [tr for tr in self._trials if tr.status == "ok"]
        if t < self.config.n_initial or len(ok) < 2:
            u = self.space.snap(qmc.halton(1, self.space.ndim, self.seed, start=t,
                                           stream=1)[0])
            params, phase, lei, raw = self.space.from_unit(u), "initial", None, None
        else:
            u, lei, raw = self._propose_gp(t)
            params, phase = self.space.from_unit(u), "gp"
        self._pending = (t, params, phase, lei, raw)
        return dict(params)

    def _propose_gp(self, t):
        ok = [(u, tr.value) for u, tr in zip(self._units, self._trials) if tr.status == "ok"]
        x = np.stack([u for u, _ in ok])
        y = warp_outputs(np.array([v for _, v in ok], np.float64), self.config.output_warp)
        n_pad = bucket(len(ok))
        xp = np.zeros((n_pad, self.space.ndim))
        xp[: len(ok)] = x
        yp = np.zeros(n_pad)
        yp[: len(ok)] = y
        mask = np.arange(n_pad) < len(ok)
        warm = next((tr.gp_raw for tr in reversed(self._trials)
                     if tr.gp_raw is not None and len(tr.gp_raw) == self.space.ndim + 2),
                    None)
        with jax.enable_x64(True):
            # one dispatch per ask: NumPy in, one device_get out (each extra eager op
            # costs a thread hand-off, which dominates on a loaded machine)
            data = gp.GPData(xp, yp, mask)
            if warm is None:
                if self._centre is None:
                    self._centre = np.asarray(gp.prior_centre(self.space.ndim,
                                                              self.config.gp))
                warm = self._centre
            warm = np.asarray(warm, np.float64)
            out = jax.device_get(propose(np.array([self.seed, t], np.uint32), data,
                                         self._candidates, warm, self.space, self.config))
        u = np.asarray(out["u"], np.float64)
        lei = float(out["log_ei"])
        raw = [float(v) for v in np.asarray(out["raw"], np.float64)]
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(raw))):
            raise FloatingPointError(f"GP-EI proposal is not finite (trial {t}): u={u}, "
                                     f"gp_raw={raw}")
        return u, lei, raw

    def tell(self, params: dict, value: float | None, *, reason: str | None = None,
             wall_s: float | None = None) -> Trial:
        """Record the outcome of ``params``.

        Args:
          params: a dict on the space (usually from ``ask``).
          value: the objective, or None for a failed trial.
          reason: why the trial failed (only with ``value=None``; a non-finite value is
            recorded as failed with the value as the reason).
          wall_s: [s] evaluation time, stored in the log.
        """
        u = self.space.to_unit(params)  # validates names, types and bounds
        if value is not None:
            v = _as_float(value)
            if v is None:
                raise ValueError(f"value must be a real scalar or None, got {value!r}")
            value = v
            if reason is not None:
                raise ValueError("reason is for failed trials (value=None) only")
            if not math.isfinite(value):
                reason, value = f"non-finite objective value {value!r}", None
        elif reason is None:
            reason = "failed (no reason given)"
        t = len(self._trials)
        phase, lei, raw = "told", None, None
        if self._pending is not None and self._pending[0] == t and \
                self._pending[1] == params:
            phase, lei, raw = self._pending[2:]
        trial = Trial(t, dict(params), value, "ok" if value is not None else "failed",
                      None if value is not None else str(reason),
                      None if wall_s is None else float(wall_s), phase, lei, raw)
        self._trials.append(trial)
        self._units.append(u)
        self._pending = None
        return trial

    def _replay(self, trial: Trial):
        """Append a trial read from a log (phase and log_ei as recorded)."""
        if trial.index != len(self._trials):
            raise ValueError(f"log trial indices are not consecutive: got {trial.index}, "
                             f"expected {len(self._trials)}")
        u = self.space.to_unit(trial.params)
        self._trials.append(trial)
        self._units.append(u)
        self._pending = None


# ---- log ----
def append_log(path, obj) -> None:
    """Append one JSON line to a log and fsync it (a crash loses at most that line)."""
    rundir.append_jsonl(path, obj)


def _check_header(obj, path):
    if not isinstance(obj, dict) or obj.get("kind") != "header" or \
            obj.get("format") != LOG_FORMAT:
        raise ValueError(f"{path}: not a {LOG_FORMAT} log (no header line)")


def load_log(path) -> tuple:
    """(header dict, [Trial]) from a log. Every line must parse, except a torn last line
    (no final newline: a crash mid-write), which is ignored."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such log")
    objs = rundir.read_jsonl(path, warn_torn=True)
    _check_header(objs[0] if objs else None, path)
    trials = []
    for o in objs[1:]:
        if o.get("kind") != "trial":
            raise ValueError(f"{path}: unexpected line {o!r}")
        trials.append(Trial(**{k: v for k, v in o.items() if k != "kind"}))
    return objs[0], trials


#: BOConfig settings added after logs were first written, with the behaviour of the
#: versions before them: a log whose header lacks one was made with that value.
ADDED_SETTINGS = {"start_selection": "top"}


def _logged_config(header) -> dict:
    """The header's config as JSON, with settings it predates filled in."""
    return {**ADDED_SETTINGS, **header["config"]}


def log_config(path) -> BOConfig:
    """The ``BOConfig`` the log at ``path`` was written with (``minimize`` resumes a log
    with it unless given another; settings added since take the value of the versions
    before them, ``ADDED_SETTINGS``)."""
    with open(path) as f:  # the header line only (the trials are resume's to read)
        first = f.readline()
    try:
        header = json.loads(first)
    except json.JSONDecodeError:
        header = None
    _check_header(header, path)
    cfg = dict(_logged_config(header))
    gp_cfg = dict(cfg.pop("gp", {}))
    for have, cls, pre in ((cfg, BOConfig, ""), (gp_cfg, gp.GPConfig, "gp.")):
        names = {f.name for f in dataclasses.fields(cls)} - {"gp"}
        if set(have) != names:
            raise ValueError(
                f"{path}: the log's settings do not match this version's (unknown: "
                f"{sorted(pre + k for k in set(have) - names)}, missing: "
                f"{sorted(pre + k for k in names - set(have))}): written by another "
                "version of jax4wis, it cannot be continued by this one")
    tup = lambda d: {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}  # noqa: E731
    return BOConfig(**tup(cfg), gp=gp.GPConfig(**tup(gp_cfg)))


def _flat(d, pre=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{pre}{k}.") if isinstance(v, dict) else {pre + k: v})
    return out


def resume(opt: Optimizer, path) -> None:
    """Replay the trials of the log at ``path`` into a fresh ``opt`` (its seed, space and
    config must be the log's, ``log_config``): it then asks what the interrupted run
    would have asked."""
    header, trials = load_log(path)
    want = opt.header()
    for k in ("seed", "space"):
        if header[k] != want[k]:
            raise ValueError(f"{path}: the log was written with a different {k} "
                             f"({header[k]!r} != {want[k]!r}); refusing to resume")
    have, now = _flat(_logged_config(header)), _flat(want["config"])
    show = lambda d, k: repr(d[k]) if k in d else "absent"  # noqa: E731
    diff = [f"{k}: {show(have, k)} in the log, {show(now, k)} now"
            for k in sorted(set(have) | set(now)) if have.get(k, ()) != now.get(k, ())]
    if diff:
        raise ValueError(f"{path}: the log was written with other settings ("
                         + "; ".join(diff) + "); refusing to resume (to continue it as "
                         "it began, pass its own settings, bayesopt.log_config(path), "
                         "and no other n_initial)")
    for tr in trials:
        opt._replay(tr)
    with open(path, "r+") as f:  # drop a torn tail so appends start on a fresh line
        text = f.read()
        if text and not text.endswith("\n"):
            f.seek(0)
            f.truncate(len(text[: text.rfind("\n") + 1].encode()))
            f.flush()
            os.fsync(f.fileno())


def open_run(space: Space, seed: int, log_path: str | os.PathLike,
             n_initial: int | None = None, config: BOConfig | None = None) -> Optimizer:
    """An ``Optimizer`` whose run is logged at ``log_path``.

    A log with content is resumed (``resume``: same seed and space required), with its
    own settings (``log_config``) where ``config`` is None, so that a run begun under
    older defaults goes on as it began. Otherwise a new run starts (``config`` None:
    ``BOConfig()``) and its header is written there, folders created."""
    log_path = os.fspath(log_path)
    resuming = os.path.exists(log_path) and os.path.getsize(log_path) > 0
    if config is None:
        config = log_config(log_path) if resuming else BOConfig()
    opt = Optimizer(space, seed, n_initial=n_initial, config=config)
    if resuming:
        resume(opt, log_path)
    else:
        os.makedirs(os.path.dirname(os.path.abspath(log_path)), exist_ok=True)
        append_log(log_path, opt.header())
    return opt


def minimize(objective: Callable[[dict], float], space: Space, budget: int, seed: int = 0,
             log_path: str | os.PathLike | None = None, progress: bool = True,
             n_initial: int | None = None, config: BOConfig | None = None,
             abort_on: tuple = ()) -> Result:
    """Minimise ``objective(params) -> float`` over ``space`` in ``budget`` trials.

    An exception raised by the objective (``Exception``, not KeyboardInterrupt) or a
    non-finite value marks the trial failed (reason recorded) and the search goes on,
    except an instance of ``abort_on`` (exception types: errors no other trial would
    escape, e.g. a damaged data set), which stops the search unrecorded and propagates.
    With ``log_path``, every trial is appended to that JSON-lines file before the next
    one starts; if the file exists the run resumes from it (``open_run``: same seed and
    space required) and continues to ``budget`` trials in total. ``config``: the
    settings; None means ``BOConfig()`` for a new run and the log's own (``log_config``)
    for a resumed one, so that a run started under older defaults goes on as it began.

    Returns:
      Result(best_params, best_value, trials).
    """
    if isinstance(budget, bool) or not isinstance(budget, numbers.Integral) or budget < 1:
        raise ValueError(f"budget must be an int >= 1, got {budget!r}")
    if log_path is None:
        opt = Optimizer(space, seed, n_initial=n_initial,
                        config=BOConfig() if config is None else config)
    else:
        opt = open_run(space, seed, log_path, n_initial=n_initial, config=config)
    from tqdm.auto import tqdm

    bar = tqdm(total=budget, initial=min(len(opt.trials), budget), disable=not progress,
               desc="GP-EI", unit="trial")
    try:
        _set_postfix(bar, opt)
        while len(opt.trials) < budget:
            params = opt.ask()
            t0 = time.perf_counter()
            try:
                value, reason = objective(dict(params)), None
            except tuple(abort_on):
                raise
            except Exception as e:  # noqa: BLE001 (a failed trial is data, not a crash)
                value, reason = None, f"{type(e).__name__}: {e}"
            wall = time.perf_counter() - t0
            if value is not None and _as_float(value) is None:
                value, reason = None, f"objective returned {value!r}, not a real scalar"
            trial = opt.tell(params, value, reason=reason, wall_s=wall)
            if log_path is not None:
                append_log(log_path, trial.to_json())
            bar.update(1)
            _set_postfix(bar, opt)
    finally:
        bar.close()
    best = opt.best
    return Result(None if best is None else dict(best.params),
                  None if best is None else best.value, opt.trials)


def _set_postfix(bar, opt):
    b = opt.best
    n_fail = sum(t.status == "failed" for t in opt.trials)
    bar.set_postfix_str(("best=n/a" if b is None else f"best={b.value:.6g} @#{b.index}")
                        + (f" failed={n_fail}" if n_fail else ""))
