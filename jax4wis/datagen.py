"""Batched data generation from the truth plant, written in shards, and a window loader.

A data set is a folder::

    metadata.json              schema version, parameters, seed, counts, channel names,
                               per-scenario settings, dropped (non-finite) scenarios
    shard_00000.sensors.npy    (S, T, 13) float32 noise-free sensor channels (sensors.CHANNELS)
    shard_00000.inputs.npy     (S, T, 8)  commanded steer [rad] x4, torque [N m] x4
    shard_00000.forces.npy     (S, T, 8)  true tire forces Fx x4, Fy x4 [N], wheel frame
    shard_00000.truth.npy      (S, T, 16) Fz x4 [N], mu x4, actual steer x4 [rad],
                               actual motor torque x4 [N m]
    ...

Row k of every array is the reading after control step k (the command of row k was
held during that step). Scenario i of seed s is drawn from
``fold_in(key(s), i)``, so it is the same whatever the batch size or count.
Files are plain ``.npy`` (no zip timestamps) and the metadata holds no wall-clock
time, so the same arguments give the same bytes.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import hostcpu, manoeuvres, rollout, rundir, sensors, units, vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams

N_PATCHES = 2


class Case(NamedTuple):
    """One open-loop rollout's settings (a closed-loop scene is ``scenarios.Scenario``)."""

    speed: jax.Array                # [m/s] initial speed
    road: RoadParams                # friction map with N_PATCHES patches
    manoeuvre: manoeuvres.Manoeuvre
    key: jax.Array                  # PRNG key of the multisine phases


def linear_steer_for(params: VehicleParams, speed, ay):
    """[rad] front steer giving lateral acceleration ``ay`` on the linear bicycle model."""
    return ay * (params.wheelbase + params.understeer_gradient * speed**2) / speed**2


def sample_case(params: VehicleParams, key, seconds) -> Case:
    """One random scenario (vmap over keys for a batch).

    Speed 40-120 km/h; base friction 0.5-1.0 with two patches of friction 0.1-1.0,
    10-80 m long, at random places along the path; each patch covers the full width,
    or the left or right half of the road (split mu); any manoeuvre at a random
    amplitude up to the steer that would give 1 g on the linear model, a random start,
    period, rear-steer ratio (-0.5..0.5) and torque excitation (0-400 N m).
    """
    ks = jax.random.split(key, 12)
    u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa
    speed = u(ks[0], units.kmh(40.0), units.kmh(120.0))
    reach = speed * seconds
    length = u(ks[1], 10.0, 80.0, (N_PATCHES,))
    gap = u(ks[2], 5.0, 60.0, (N_PATCHES,))
    start = u(ks[3], 0.0, 0.6, ()) * reach
    x0 = start + jnp.cumsum(gap + length) - length
    side = jax.random.randint(ks[4], (N_PATCHES,), 0, 3)  # 0 full, 1 left half, 2 right half
    y0 = jnp.where(side == 1, 0.0, -1e6)
    y1 = jnp.where(side == 2, 0.0, 1e6)
    road = RoadParams(mu_base=u(ks[5], 0.5, 1.0), patch_mu=u(ks[6], 0.1, 1.0, (N_PATCHES,)),
                      patch_x0=x0, patch_x1=x0 + length, patch_y0=y0, patch_y1=y1,
                      edge=jnp.asarray(0.2))
    kind = jax.random.randint(ks[7], (), 0, len(manoeuvres.NAMES))
    amp = u(ks[8], 0.1, 1.0) * linear_steer_for(params, speed, units.G)
    lo = jnp.asarray([1.0, 3.0, 1.0 / 0.7 * 0.8, 1.5, 1.5, 2.0])[kind]
    hi = jnp.asarray([1.0, 8.0, 1.0 / 0.7 * 1.2, 4.0, 4.0, 8.0])[kind]
    kp = jax.random.split(ks[9], 3)
    man = manoeuvres.Manoeuvre(
        kind=kind, amplitude=amp, t0=u(kp[0], 0.5, 2.0), period=u(kp[1], lo, hi),
        rear_ratio=u(kp[2], -0.5, 0.5), torque_amp=u(ks[10], 0.0, 400.0))
    return Case(speed=speed, road=road, manoeuvre=man, key=ks[11])


def _log(params, road, s, cmd):
    out = vehicle.outputs(params, road, s, cmd)
    sens = sensors.to_array(sensors.measure(s, out))
    return {
        "sensors": sens,
        "inputs": jnp.concatenate([cmd.steer, cmd.torque], -1),
        "forces": jnp.concatenate([out.fx, out.fy], -1),
        "truth": jnp.concatenate([out.fz, out.mu, s.delta, s.torque], -1),
    }


def run_case(params: VehicleParams, scen: Case, n_steps: int, cfg: PlantConfig):
    """Roll one scenario out; returns the logged groups, each (n_steps, C)."""
    t = jnp.arange(n_steps) * cfg.control_dt
    steer, torque = manoeuvres.commands(params, scen.manoeuvre, t, scen.speed, scen.key)
    s0 = vehicle.initial_state(params, scen.speed)
    _, logs = rollout.simulate(params, scen.road, s0, vehicle.Command(steer, torque), cfg, _log)
    return logs


def case_table(scen: Case):
    """Per-scenario settings as JSON-ready lists (SI units, names in keys)."""
    m = scen.manoeuvre
    r = scen.road
    to = lambda a: np.asarray(a).round(6).tolist()  # noqa: E731
    return {
        "speed_mps": to(scen.speed), "manoeuvre": [manoeuvres.NAMES[int(k)] for k in m.kind],
        "amplitude_rad": to(m.amplitude), "t0_s": to(m.t0), "period_s": to(m.period),
        "rear_ratio": to(m.rear_ratio), "torque_amp_Nm": to(m.torque_amp),
        "mu_base": to(r.mu_base), "patch_mu": to(r.patch_mu), "patch_x0_m": to(r.patch_x0),
        "patch_x1_m": to(r.patch_x1), "patch_y0_m": to(r.patch_y0), "patch_y1_m": to(r.patch_y1),
    }


_BATCH_FNS = {}


def make_batch_fn(params: VehicleParams, n_steps: int, cfg: PlantConfig):
    """A jitted ``(keys (B,)) -> (scenarios, logs)``: sampling and rollout in one program.

    Cached for the default parameters, so repeated runs of one shape compile once.
    """
    if params is None:
        key = (n_steps, cfg)
        if key not in _BATCH_FNS:
            _BATCH_FNS[key] = make_batch_fn(VehicleParams(), n_steps, cfg)
        return _BATCH_FNS[key]
    seconds = n_steps * cfg.control_dt

    @hostcpu.jit
    def batch(keys):
        scen = jax.vmap(lambda k: sample_case(params, k, seconds))(keys)
        logs = jax.vmap(lambda sc: run_case(params, sc, n_steps, cfg))(scen)
        return scen, logs
    return batch


def finite_rows(logs) -> np.ndarray:
    """(B,) bool: scenarios whose every logged value is finite."""
    ok = None
    for a in logs.values():
        f = np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        ok = f if ok is None else ok & f
    return ok


class DataError(ValueError):
    """A data set that cannot be read as one (the message names the file)."""


def read_metadata(path) -> dict:
    """A data set's ``metadata.json``, checked: present, JSON, this schema version."""
    p = os.path.join(path, "metadata.json")
    if not os.path.isfile(p):
        raise DataError(f"{path}: not a data set (no metadata.json; an interrupted "
                        "generation leaves none)")
    try:
        with open(p) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise DataError(f"{p}: not readable as JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("schema_version") != sensors.SCHEMA_VERSION:
        got = meta.get("schema_version") if isinstance(meta, dict) else None
        raise DataError(f"{p}: schema {got}, expected {sensors.SCHEMA_VERSION}")
    for k in ("shards", "channels", "samples_per_scenario", "scenarios_written", "rate_hz"):
        if k not in meta:
            raise DataError(f"{p}: no {k!r} entry (not a jax4wis data set)")
    return meta


def load_shard(path, meta, shard: int, group: str):
    """One shard group's array (memory-mapped), checked against the metadata: a missing,
    truncated or corrupt file, or one of another shape, is a ``DataError`` naming it."""
    sh = meta["shards"][shard]
    f = os.path.join(path, f"{sh['name']}.{group}.npy")
    try:
        a = np.load(f, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise DataError(f"{f}: not a readable array ({type(e).__name__}: {e}); the data set "
                        "is damaged: generate it again") from None
    want = (sh["scenarios"], meta["samples_per_scenario"], len(meta["channels"][group]))
    if a.shape != want:
        raise DataError(f"{f}: shape {a.shape}, the metadata says {want}; the data set is "
                        "damaged: generate it again")
    return a


def check_data_set(path) -> dict:
    """Read the metadata and open every shard (headers and sizes only): a data set that
    would fail part-way through a long job fails here. Returns the metadata."""
    meta = read_metadata(path)
    for i in range(len(meta["shards"])):
        for g in meta["channels"]:
            load_shard(path, meta, i, g)
    return meta


class ShardProgress:
    """What a generation has written so far, kept in ``out_dir/progress.json`` after
    every shard, so that a killed run goes on from the next shard. A non-empty
    ``out_dir`` (hidden files aside) must hold the progress of the same generation
    (``identity``: every setting that decides the bytes)."""

    FILE = "progress.json"

    def __init__(self, out_dir, identity: dict):
        if not os.path.isdir(out_dir):
            raise ValueError(f"out_dir: must be an existing folder, got {out_dir!r}")
        self.path = os.path.join(out_dir, self.FILE)
        self.identity = json.loads(json.dumps(identity))
        self.state = {"identity": self.identity, "chunks_done": 0, "shards": [], "dropped": [],
                      "table": None, "n_written": 0}
        if [n for n in os.listdir(out_dir) if not n.startswith(".")]:
            try:
                with open(self.path) as f:
                    old = json.load(f)
            except (OSError, ValueError):
                old = None
            if not isinstance(old, dict) or old.get("identity") != self.identity:
                raise ValueError(f"out_dir: must be an empty folder or an interrupted "
                                 f"generation of the same data set, got {out_dir!r}")
            self.state = old

    def __getattr__(self, k):
        if k in ("chunks_done", "shards", "dropped", "table", "n_written"):
            return self.state[k]
        raise AttributeError(k)

    def add(self, shard_table, dropped, n_written):
        """Record one more chunk (its shard already written) and save the progress."""
        st = self.state
        st["table"] = shard_table if st["table"] is None else {
            k: st["table"][k] + shard_table[k] for k in st["table"]}
        st["dropped"] = st["dropped"] + dropped
        st["n_written"] += n_written
        st["chunks_done"] += 1
        rundir.write_json(self.path, st)

    def finish(self):
        os.remove(self.path)


def write_shard(out_dir, shards, logs, ok):
    """Write the rows ``ok`` of each logged group as the next shard (``.npy`` per group),
    append its entry to ``shards``; returns the number of scenarios written."""
    name = f"shard_{len(shards):05d}"
    for g, a in logs.items():
        np.save(os.path.join(out_dir, f"{name}.{g}.npy"), np.ascontiguousarray(a[ok]))
    shards.append({"name": name, "scenarios": int(ok.sum())})
    return int(ok.sum())


def generate(out_dir, n_scenarios, seconds, rate_hz, seed, chunk=128,
             params: VehicleParams | None = None, progress=True, batch_fn=None):
    """Generate a data set into ``out_dir`` (which must exist and be empty, or hold an
    interrupted run of the same generation: it goes on from the next shard).

    Runs ``chunk`` scenarios per compiled call (the last chunk is padded, so one
    program serves all) and writes one shard per chunk, so memory stays bounded by
    the chunk size, not the data set size. Non-finite scenarios are not written;
    they are counted and listed (index and seed) in the metadata.
    ``metadata.json`` is written last: a folder without it is an interrupted run
    (the CLI writes into a temporary folder and renames it only when complete).
    Returns the metadata dict.
    """
    from tqdm import tqdm

    if n_scenarios < 1:
        raise ValueError(f"scenarios: must be >= 1, got {n_scenarios}")
    if not seconds > 0:
        raise ValueError(f"seconds: must be > 0, got {seconds}")
    cfg = PlantConfig.at_rate(rate_hz)
    n_steps = int(round(seconds * rate_hz))
    if n_steps < 1:
        raise ValueError(f"seconds x rate gives no sample: {seconds} s at {rate_hz} Hz")
    chunk = max(1, min(chunk, n_scenarios))
    params = VehicleParams() if params is None else params
    prog = ShardProgress(out_dir, {"source": "open-loop", "scenarios": int(n_scenarios),
                                   "seconds": float(seconds), "rate_hz": float(rate_hz),
                                   "seed": int(seed), "chunk": chunk,
                                   "params": _params_json(params)})
    batch = batch_fn or make_batch_fn(params, n_steps, cfg)
    root = jax.random.key(seed)
    starts = range(0, n_scenarios, chunk)
    bar = tqdm(total=n_scenarios, initial=min(prog.chunks_done * chunk, n_scenarios),
               desc="generate", unit="scen", disable=not progress)
    for c0 in starts[prog.chunks_done:]:
        idx = np.arange(c0, c0 + chunk)
        keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(idx % n_scenarios))
        scen, logs = batch(keys)
        logs = {k: np.asarray(v, np.float32) for k, v in logs.items()}
        real = idx < n_scenarios
        ok = finite_rows(logs) & real
        dropped = [{"index": int(i), "seed": int(seed)} for i in idx[real & ~ok]]
        t = case_table(jax.tree.map(lambda a: np.asarray(a)[ok], scen._replace(key=None)))
        t["index"] = idx[ok].tolist()
        n = write_shard(out_dir, prog.shards, logs, ok)
        prog.add(t, dropped, n)
        bar.update(int(real.sum()))
    bar.close()
    shards, dropped, table, n_written = prog.shards, prog.dropped, prog.table, prog.n_written
    meta = {
        "schema_version": sensors.SCHEMA_VERSION,
        "seed": int(seed), "seconds": float(seconds), "rate_hz": float(rate_hz),
        "plant_dt_s": cfg.dt, "samples_per_scenario": n_steps,
        "scenarios_requested": int(n_scenarios), "scenarios_written": n_written,
        "scenarios_dropped_nonfinite": len(dropped), "dropped": dropped,
        "channels": {g: list(c) for g, c in sensors.GROUPS.items()},
        "shards": shards,
        "params": _params_json(params),
        "scenarios": table,
    }
    with open(os.path.join(out_dir, "metadata.json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    prog.finish()
    return meta


def _params_json(params):
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    return {jax.tree_util.keystr(k).lstrip("."): float(np.asarray(v)) for k, v in leaves}


class WindowLoader:
    """Streams fixed-length windows of a data set for training.

    Windows of ``window`` samples start every ``stride`` samples in every scenario.
    Iterating yields ``(inputs (B, W, len(input_channels)), targets (B, W,
    len(target_channels)))`` float32 batches, read lazily from memory-mapped shards,
    shuffled per epoch by ``seed + epoch`` (a fixed order without shuffling).

    Args:
      path: data set folder.
      window, stride: [samples] window length and start spacing.
      batch_size: windows per batch; the last partial batch is dropped unless
        ``drop_last=False``.
      input_channels, target_channels: names from the metadata's channel lists.
      scenarios: optional subset of scenario positions (0..written-1), e.g. a split.
    """

    def __init__(self, path, window, batch_size, stride=None,
                 input_channels=sensors.IMU_CHANNELS, target_channels=sensors.GROUPS["forces"],
                 scenarios=None, shuffle=True, seed=0, drop_last=True):
        self.meta = read_metadata(path)
        t = self.meta["samples_per_scenario"]
        if not 1 <= window <= t:
            raise ValueError(f"window must be in [1, {t}] samples, got {window}")
        if stride is not None and stride < 1:
            raise ValueError(f"stride must be >= 1 sample, got {stride}")
        self.window, self.stride = window, stride or window
        self.batch_size, self.shuffle, self.seed, self.drop_last = (
            batch_size, shuffle, seed, drop_last)
        self.epoch = 0
        self._root = path
        self._in = [self._locate(c) for c in input_channels]
        self._out = [self._locate(c) for c in target_channels]
        self._arrays = {}
        rows = []  # (shard, row) per scenario position
        for si, sh in enumerate(self.meta["shards"]):
            rows += [(si, r) for r in range(sh["scenarios"])]
        if scenarios is not None:
            rows = [rows[i] for i in scenarios]
        starts = np.arange(0, t - window + 1, self.stride)
        self.index = np.array([(s, r, st) for s, r in rows for st in starts], np.int64)

    def _locate(self, channel):
        for g, names in self.meta["channels"].items():
            if channel in names:
                return g, names.index(channel)
        valid = [c for names in self.meta["channels"].values() for c in names]
        raise ValueError(f"unknown channel {channel!r}; valid: {', '.join(valid)}")

    def _array(self, shard, group):
        k = (shard, group)
        if k not in self._arrays:
            self._arrays[k] = load_shard(self._root, self.meta, shard, group)
        return self._arrays[k]

    def __len__(self):
        n = len(self.index)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def _gather(self, sel, cols):
        out = np.empty((len(sel), self.window, len(cols)), np.float32)
        groups = {}
        for j, (g, c) in enumerate(cols):
            groups.setdefault(g, ([], []))
            groups[g][0].append(j)
            groups[g][1].append(c)
        for b, (s, r, st) in enumerate(sel):
            for g, (js, cs) in groups.items():
                out[b][:, js] = self._array(s, g)[r, st:st + self.window][:, cs]
        return out

    def __iter__(self):
        order = np.arange(len(self.index))
        if self.shuffle:
            order = np.random.default_rng(self.seed + self.epoch).permutation(order)
        self.epoch += 1
        for b in range(len(self)):
            sel = self.index[order[b * self.batch_size:(b + 1) * self.batch_size]]
            yield self._gather(sel, self._in), self._gather(sel, self._out)
