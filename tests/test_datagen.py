"""Data generation: determinism, chunking, non-finite handling, window loader."""

import hashlib
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import datagen, sensors, units
from jax4wis.params import PlantConfig, VehicleParams

SECONDS, RATE = 0.5, 100.0  # 50 samples per scenario keeps compiles small


def _digest(path):
    h = hashlib.sha256()
    for name in sorted(os.listdir(path)):
        with open(os.path.join(path, name), "rb") as f:
            h.update(name.encode() + f.read())
    return h.hexdigest()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    meta = datagen.generate(str(d), 6, SECONDS, RATE, seed=7, chunk=4, progress=False)
    return str(d), meta


def test_layout_and_metadata(dataset):
    path, meta = dataset
    assert meta["scenarios_written"] == 6 and meta["scenarios_dropped_nonfinite"] == 0
    assert [s["scenarios"] for s in meta["shards"]] == [4, 2]  # last chunk padded, pad dropped
    for sh in meta["shards"]:
        for g, names in sensors.GROUPS.items():
            a = np.load(os.path.join(path, f"{sh['name']}.{g}.npy"))
            assert a.shape == (sh["scenarios"], 50, len(names)) and a.dtype == np.float32
    with open(os.path.join(path, "metadata.json")) as f:
        assert json.load(f) == meta
    sc = meta["scenarios"]
    assert all(units.kmh(40) <= v <= units.kmh(120) for v in sc["speed_mps"])
    assert all(0.1 <= m <= 1.0 for mus in sc["patch_mu"] for m in mus)


def test_same_seed_same_bytes_and_scenarios_do_not_depend_on_count(dataset, tmp_path):
    path, _ = dataset
    a = tmp_path / "a"
    a.mkdir()
    datagen.generate(str(a), 6, SECONDS, RATE, seed=7, chunk=4, progress=False)
    assert _digest(str(a)) == _digest(path)
    b = tmp_path / "b"
    b.mkdir()
    datagen.generate(str(b), 4, SECONDS, RATE, seed=7, chunk=4, progress=False)
    np.testing.assert_array_equal(np.load(b / "shard_00000.forces.npy"),
                                  np.load(os.path.join(path, "shard_00000.forces.npy")))
    c = tmp_path / "c"
    c.mkdir()
    datagen.generate(str(c), 4, SECONDS, RATE, seed=8, chunk=4, progress=False)
    assert not np.array_equal(np.load(c / "shard_00000.forces.npy"),
                              np.load(b / "shard_00000.forces.npy"))


def test_nonfinite_scenarios_are_counted_not_written(tmp_path):
    n_steps = int(SECONDS * RATE)
    real = datagen.make_batch_fn(None, n_steps, PlantConfig.at_rate(RATE))

    def poisoned(keys):
        scen, logs = real(keys)
        return scen, {**logs, "forces": logs["forces"].at[1, 10, 0].set(jnp.nan)}

    meta = datagen.generate(str(tmp_path), 4, SECONDS, RATE, seed=0, chunk=4, progress=False,
                            batch_fn=poisoned)
    assert meta["scenarios_written"] == 3 and meta["scenarios_dropped_nonfinite"] == 1
    assert meta["dropped"] == [{"index": 1, "seed": 0}]
    assert meta["scenarios"]["index"] == [0, 2, 3]
    assert np.all(np.isfinite(np.load(tmp_path / "shard_00000.forces.npy")))


def test_loader_windows_equal_the_stored_arrays(dataset):
    path, meta = dataset
    loader = datagen.WindowLoader(path, window=20, stride=10, batch_size=5, shuffle=False)
    assert len(loader.index) == 6 * 4 and len(loader) == 4  # starts 0, 10, 20, 30
    x, y = next(iter(loader))
    assert x.shape == (5, 20, 5) and y.shape == (5, 20, 8)
    sens = np.load(os.path.join(path, "shard_00000.sensors.npy"))
    forces = np.load(os.path.join(path, "shard_00000.forces.npy"))
    np.testing.assert_array_equal(x[1], sens[0, 10:30, :5])  # IMU channels come first
    np.testing.assert_array_equal(y[4], forces[1, 0:20])
    shuffled = datagen.WindowLoader(path, window=20, batch_size=5, seed=3)
    first = [b[0] for b in shuffled]
    second = [b[0] for b in datagen.WindowLoader(path, window=20, batch_size=5, seed=3)]
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    with pytest.raises(ValueError, match="unknown channel"):
        datagen.WindowLoader(path, window=20, batch_size=5, input_channels=("speed",))


def test_rate_must_divide_the_plant_rate():
    with pytest.raises(ValueError, match="divide"):
        PlantConfig.at_rate(300.0)
    assert PlantConfig.at_rate(100.0).n_sub == 10


def test_linear_steer_gives_the_requested_bicycle_acceleration():
    p = VehicleParams()
    v = units.kmh(80.0)
    delta = float(datagen.linear_steer_for(p, v, units.G))
    wb = float(p.wheelbase)
    k = float(p.mass * (p.lr * p.cr - p.lf * p.cf) / (2 * p.cf * p.cr * wb))
    np.testing.assert_allclose(v * v / (wb + k * v * v) * delta, units.G, rtol=1e-6)
