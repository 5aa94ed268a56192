"""Sensor channels and the paper's noise cases (Tables V and VI)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import sensors, vehicle
from jax4wis.params import RoadParams, VehicleParams


def _clean():
    p = VehicleParams()
    s = vehicle.initial_state(p, 22.0).replace(r=jnp.asarray(0.2), roll=jnp.asarray(0.01))
    out = vehicle.outputs(p, RoadParams(), s, vehicle.Command(jnp.zeros(4), jnp.zeros(4)))
    return sensors.measure(s, out), s, out


def test_channels_map_the_state():
    m, s, out = _clean()
    arr = np.asarray(sensors.to_array(m))
    assert arr.shape == (len(sensors.CHANNELS),)
    assert arr[sensors.CHANNELS.index("yaw_rate")] == float(s.r)
    assert arr[sensors.CHANNELS.index("roll")] == float(s.roll)
    assert arr[sensors.CHANNELS.index("ay")] == float(out.ay)
    np.testing.assert_array_equal(arr[-4:], np.asarray(s.omega))


# (consumer, channel, printed case-1 variance in SI)
TABLE = [("lstm", "roll_rate", 0.5 * (np.pi / 180) ** 2), ("lstm", "pitch_rate",
         0.031 * (np.pi / 180) ** 2), ("lstm", "yaw_rate", 0.25 * (np.pi / 180) ** 2),
         ("lstm", "roll", 0.125 * (np.pi / 180) ** 2), ("lstm", "yaw", 0.125 * (np.pi / 180) ** 2),
         ("ekf", "vx", 0.02), ("ekf", "vy", 0.2), ("ekf", "ax", 0.02 * 9.81**2),
         ("ekf", "ay", 0.02 * 9.81**2), ("ekf", "yaw_rate", 0.02),
         ("ekf", "omega", 6.0 * (2 * np.pi / 60) ** 2)]


@pytest.mark.parametrize("case", [1, 2])
@pytest.mark.parametrize("consumer,channel,var", TABLE)
def test_noise_variance_matches_printed_tables(consumer, channel, var, case):
    m, _, _ = _clean()
    n = 20000
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), m)
    noisy = sensors.add_noise(jax.random.key(3), batch, sensors.noise_spec(consumer, case))
    err = np.asarray(getattr(noisy, channel) - getattr(batch, channel), np.float64)
    # sample variance of n normals: relative standard error sqrt(2/n) = 1 %; allow 5 %
    np.testing.assert_allclose(err.var(), case * var, rtol=0.05)
    untouched = [c for c in sensors.Sensors._fields
                 if c not in {ch for co, ch, _ in TABLE if co == consumer}]
    for c in untouched:
        assert np.all(np.asarray(getattr(noisy, c)) == np.asarray(getattr(batch, c))), c


def test_noise_is_keyed_and_case_zero_is_clean():
    m, _, _ = _clean()
    spec = sensors.noise_spec("ekf", 2)
    a = sensors.add_noise(jax.random.key(0), m, spec)
    b = sensors.add_noise(jax.random.key(0), m, spec)
    c = sensors.add_noise(jax.random.key(1), m, spec)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert not np.array_equal(np.asarray(a.vx), np.asarray(c.vx))
    z = sensors.add_noise(jax.random.key(0), m, sensors.noise_spec("lstm", 0))
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(z), jax.tree.leaves(m)))
    with pytest.raises(ValueError, match="noise case"):
        sensors.noise_spec("ekf", 3)
    with pytest.raises(ValueError, match="consumer"):
        sensors.noise_spec("gps", 1)
