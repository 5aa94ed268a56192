"""Parameter pytrees: validation at construction, batching with axes_like."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import vehicle
from jax4wis.params import PlantConfig, RoadParams, TireParams, VehicleParams, axes_like


@pytest.mark.parametrize("field,value", [
    ("mass", -1.0), ("mass", 0.0), ("iz", 0.0), ("iw", -1.5), ("track", 0.0), ("lf", -1.0),
    ("lr", 0.0), ("r_eff", 0.0), ("h_cg", -0.1), ("tau_steer", 0.0), ("torque_max", 0.0),
    ("m_unsprung", -1.0), ("f_rr", -0.01)])
def test_bad_vehicle_field_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^{field}: "):
        VehicleParams(**{field: value})


def test_unsprung_mass_must_leave_a_sprung_mass():
    with pytest.raises(ValueError, match="m_unsprung"):
        VehicleParams(m_unsprung=500.0)


@pytest.mark.parametrize("field,value", [("sigma_y", 0.0), ("ky_a", -1.0), ("e_y", 1.0),
                                         ("fz0", 0.0)])
def test_bad_tire_field_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^tire\.{field}: "):
        TireParams(**{field: value})


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match="mass"):
        VehicleParams(mass=np.ones((2, 2)))
    with pytest.raises(ValueError, match="disagree"):
        VehicleParams(mass=np.ones(3) * 1500, iz=np.ones(2) * 2000)
    with pytest.raises(ValueError, match="disagree"):
        RoadParams(patch_mu=np.ones(2) * 0.2, patch_x0=np.zeros(3), patch_x1=np.ones(3),
                   patch_y0=-np.ones(2), patch_y1=np.ones(2))


@pytest.mark.parametrize("mu", [0.0, -0.2, 1.6, float("nan")])
def test_friction_outside_range_raises(mu):
    with pytest.raises(ValueError, match="mu_base"):
        RoadParams.uniform(mu)
    with pytest.raises(ValueError, match="patch_mu"):
        RoadParams.patch(0.85, mu, 10.0, 20.0)


def test_patch_must_have_positive_length():
    with pytest.raises(ValueError, match="patch_x1"):
        RoadParams.patch(0.85, 0.2, 20.0, 10.0)


@pytest.mark.parametrize("kw", [{"dt": 0.0}, {"dt": -1e-3}, {"n_sub": 0}, {"n_sub": 2.5}])
def test_bad_plant_config(kw):
    with pytest.raises(ValueError, match=list(kw)[0]):
        PlantConfig(**kw)


def test_traced_values_are_not_validated_and_axes_like_batches_one_field():
    p = VehicleParams()
    masses = jnp.array([1400.0, 1685.2, 2000.0])
    s = vehicle.initial_state(p, 20.0).replace(alpha=jnp.full(4, 0.02))
    cmd = vehicle.Command(jnp.zeros(4), jnp.zeros(4))
    dvy = lambda pp: vehicle.derivative(pp, RoadParams(), s, cmd).vy  # noqa: E731
    batched = jax.jit(jax.vmap(dvy, in_axes=(axes_like(p, mass=0),)))(p.replace(mass=masses))
    looped = [float(dvy(p.replace(mass=m))) for m in masses]
    np.testing.assert_allclose(np.asarray(batched), looped, rtol=1e-6)
    assert len(set(looped)) == 3


def test_derived_static_loads(params):
    fz = np.asarray(params.fz_static)
    np.testing.assert_allclose(fz.sum(), 1685.2 * 9.81, rtol=1e-6)
    # moment balance about the CG
    np.testing.assert_allclose(fz[:2].sum() * 1.110, fz[2:].sum() * 1.756, rtol=1e-6)
    # equal ride frequency puts the elastic centre under the CG (no heave coupling)
    k = np.asarray(params.spring_rate)
    np.testing.assert_allclose(k[0] * 1.110, k[2] * 1.756, rtol=1e-6)
