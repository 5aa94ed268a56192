"""Estimators scored on a data set (``jax4wis generate``): per-wheel tire-force RMSE
(eq. 57) of the EKF over whole records; the LSTM's is ``training.evaluate``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import datagen, ekf, hostcpu, sensors
from jax4wis.params import WHEELS, VehicleParams


_RUNS = {}


def _batched_ekf(cfg: ekf.EKFConfig, dt: float, noise_case: int):
    """A cached jitted ``(params, sensors (B, T, 13), inputs (B, T, 8), keys) -> forces``."""
    k = (cfg, dt, noise_case)
    if k not in _RUNS:
        def one(params, sens, us, key):
            m = sensors.Sensors(*[sens[..., i] for i in range(9)], omega=sens[..., 9:13])
            if noise_case:
                m = sensors.add_noise(key, m, sensors.noise_spec("ekf", noise_case))
            xs = ekf.run(params, cfg, ekf.measurement_vector(m), us, dt)[1]
            return xs[:, 7:15]
        _RUNS[k] = hostcpu.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
    return _RUNS[k]


def evaluate_ekf(params: VehicleParams, cfg: ekf.EKFConfig, data_dir, scenarios=None,
                 noise_case=0, seed=0, batch=64) -> dict:
    """Per-wheel force RMSE (eq. 57) of the EKF over whole records of a data set
    (``jax4wis generate``), each filtered from its first sample with the actual steer
    angles and motor torques as inputs; optional Table V noise (case 1 or 2), keyed by
    ``seed`` and the scenario position.

    Returns ``{"rmse_fx_N": {FL..RR}, "rmse_fy_N": {...}, "scenarios": n, "samples": T}``.
    """
    meta = datagen.read_metadata(data_dir)
    if list(meta["channels"]["sensors"]) != list(sensors.CHANNELS):
        raise datagen.DataError(f"{data_dir}: sensor channels {meta['channels']['sensors']} are not "
                         f"{list(sensors.CHANNELS)}")
    rows = [(si, r) for si, sh in enumerate(meta["shards"]) for r in range(sh["scenarios"])]
    scenarios = list(range(len(rows))) if scenarios is None else [int(s) for s in scenarios]
    bad = [s for s in scenarios if not 0 <= s < len(rows)]
    if not scenarios or bad:
        raise ValueError(f"evaluate: scenario positions must be in 0..{len(rows) - 1}, "
                         f"got {bad or 'none'}")
    dt = 1.0 / float(meta["rate_hz"])
    fn = _batched_ekf(cfg, dt, int(noise_case))
    truth_cols = list(sensors.GROUPS["truth"])
    u_idx = [truth_cols.index(f"steer_{w}") for w in WHEELS] + [
        truth_cols.index(f"torque_{w}") for w in WHEELS]
    arrays = {}

    def load(shard, group):
        if (shard, group) not in arrays:
            arrays[shard, group] = datagen.load_shard(data_dir, meta, shard, group)
        return arrays[shard, group]

    se = np.zeros(8)
    count = 0
    root = jax.random.key(seed)
    for b0 in range(0, len(scenarios), batch):
        sel = scenarios[b0:b0 + batch]
        pad = sel + [sel[-1]] * (batch - len(sel)) if len(scenarios) > batch else sel
        sens = np.stack([load(rows[i][0], "sensors")[rows[i][1]] for i in pad])
        us = np.stack([load(rows[i][0], "truth")[rows[i][1]][:, u_idx] for i in pad])
        f_true = np.stack([load(rows[i][0], "forces")[rows[i][1]] for i in pad])
        keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(pad))
        f_hat = np.asarray(fn(params, jnp.asarray(sens), jnp.asarray(us), keys), np.float64)
        n = len(sel)
        if not np.isfinite(f_hat[:n]).all():
            raise FloatingPointError("EKF estimates went non-finite")
        se += ((f_hat[:n] - f_true[:n]) ** 2).sum(axis=(0, 1))
        count += n * f_true.shape[1]
    rmse = np.sqrt(se / count)
    return {"rmse_fx_N": {w: float(v) for w, v in zip(WHEELS, rmse[:4])},
            "rmse_fy_N": {w: float(v) for w, v in zip(WHEELS, rmse[4:])},
            "scenarios": len(scenarios), "samples": int(f_true.shape[1])}
