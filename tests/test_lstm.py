"""LSTM estimator: config checks, step == sequence, custom VJP == autodiff, Flax-cell
equations, normaliser, save/load round trip and checkpoint errors."""

import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import lstm

HID, T, B = 8, 30, 3
F32_TOL = 1e-5      # float32 relative agreement of two orderings of the same arithmetic
F64_TOL = 1e-10     # float64: the same gradient by two derivations
CFG = lstm.LSTMConfig(hidden=HID)
# jitted once here (eager Flax applies are slow); the functions themselves are pure
predict = jax.jit(lstm.predict, static_argnames=("custom_vjp",))
step = jax.jit(lstm.step)


def _est(seed=0, cfg=CFG):
    est = lstm.init(jax.random.key(seed), cfg)
    rng = np.random.default_rng(seed)
    norm = lstm.Normaliser(jnp.asarray(rng.normal(size=cfg.n_in), jnp.float32),
                           jnp.asarray(rng.uniform(0.5, 2, cfg.n_in), jnp.float32),
                           jnp.asarray(rng.normal(size=cfg.n_out) * 100, jnp.float32),
                           jnp.asarray(rng.uniform(100, 2000, cfg.n_out), jnp.float32))
    return est.replace(norm=norm)


def _xs(shape, seed=1):
    return jax.random.normal(jax.random.key(seed), shape)


@pytest.mark.parametrize("kw, match", [
    (dict(input_channels=("roll", "nope")), "unknown channel"),
    (dict(input_channels="yaw_rate"), "sequence of channel names"),
    (dict(input_channels=()), "at least one"),
    (dict(input_channels=("yaw", "yaw")), "repeated"),
    (dict(input_channels=("yaw", "fx_FL")), "both input and target"),
    (dict(hidden=0), "hidden"),
    (dict(layers=1.5), "layers"),
    (dict(rate_hz=7.0), "rate must divide"),
])
def test_bad_config_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        lstm.LSTMConfig(**kw)


def test_config_accepts_extra_channels_and_lists():
    c = lstm.LSTMConfig(input_channels=["yaw_rate", "ax", "ay", "steer_cmd_FL"], rate_hz=1000)
    assert c.input_channels == ("yaw_rate", "ax", "ay", "steer_cmd_FL") and c.n_in == 4
    assert hash(c) == hash(lstm.LSTMConfig.from_json(c.to_json()))


def test_step_by_step_equals_sequence():
    est = _est()
    xs = _xs((B, T, CFG.n_in))
    ys = predict(est, xs)
    assert ys.shape == (B, T, CFG.n_out)

    @jax.jit
    def stream(xs):  # the closed loop's use: the carry in a scan state, one step per sample
        return jax.lax.scan(lambda c, x: lstm.step(est, c, x), lstm.init_carry(est, (B,)),
                            jnp.swapaxes(xs, 0, 1))[1]
    np.testing.assert_allclose(jnp.swapaxes(stream(xs), 0, 1), ys, rtol=F32_TOL, atol=1e-3)
    # vmap of the unbatched step (a () carry, (n_in,) input) = the batched step
    vstep = jax.jit(jax.vmap(lambda c, x: lstm.step(est, c, x)))
    _, y1 = vstep(lstm.init_carry(est, (B,)), xs[:, 0])
    np.testing.assert_allclose(y1, ys[:, 0], rtol=F32_TOL, atol=1e-3)


def test_predict_continues_from_a_carry():
    est = _est()
    xs = _xs((B, T, CFG.n_in))
    c = lstm.init_carry(est, (B,))
    for t in range(10):
        c, _ = step(est, c, xs[:, t])
    np.testing.assert_allclose(predict(est, xs[:, 10:], carry=c), predict(est, xs)[:, 10:],
                               rtol=F32_TOL, atol=1e-3)


def test_runs_under_x64_with_float64_inputs():
    est = _est()
    xs = np.asarray(_xs((B, 2, CFG.n_in)), np.float64)
    want = np.asarray(predict(est, jnp.asarray(xs, jnp.float32)))
    with jax.enable_x64(True):
        c = lstm.init_carry(est, (B,))
        for t in range(2):
            c, y = lstm.step(est, c, jnp.asarray(xs[:, t]))
            assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(c))  # stable scan carry
    np.testing.assert_allclose(y, want[:, 1], rtol=F32_TOL, atol=1e-3)


def test_wrong_channel_count_refused():
    est = _est()
    with pytest.raises(ValueError, match="5 channels"):
        step(est, lstm.init_carry(est), jnp.zeros(4))
    with pytest.raises(ValueError, match="5 channels"):
        predict(est, jnp.zeros((T, 6)))


@pytest.mark.parametrize("t, chunk", [(T, None), (T, 7), (28, 7), (1, 7), (T, 1)])
def test_custom_vjp_equals_autodiff_float64(t, chunk, monkeypatch):
    """Whole sequence in one chunk, chunks with a remainder, chunks only, one step, and
    one-step chunks: the chunked recompute gives the reference gradient."""
    if chunk is not None:
        monkeypatch.setattr(lstm, "_CHUNK", chunk)
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        n_in = 5
        wi = jnp.asarray(rng.normal(size=(n_in, 4 * HID)) * 0.5)
        wh = jnp.asarray(rng.normal(size=(HID, 4 * HID)) * 0.5)
        b = jnp.asarray(rng.normal(size=4 * HID) * 0.5)
        carry = (jnp.asarray(rng.normal(size=(B, HID))), jnp.asarray(rng.normal(size=(B, HID))))
        xs = jnp.asarray(rng.normal(size=(t, B, n_in)))
        args = (wi, wh, b, carry, xs)
        out_c, vjp_c = jax.vjp(lstm.lstm_sequence, *args)
        out_r, vjp_r = jax.vjp(lstm.lstm_sequence_reference, *args)
        assert out_c[1].dtype == jnp.float64
        jax.tree.map(lambda a, r: np.testing.assert_allclose(a, r, rtol=F64_TOL, atol=F64_TOL),
                     out_c, out_r)
        # random cotangents on every output: hs, hT and cT
        ct = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), out_r)
        g_c, g_r = vjp_c(ct), vjp_r(ct)
        for a, r in zip(jax.tree.leaves(g_c), jax.tree.leaves(g_r)):
            np.testing.assert_allclose(a, r, rtol=F64_TOL, atol=F64_TOL)


def test_custom_vjp_equals_autodiff_through_the_network_float32():
    est = _est()
    xs, ys = _xs((B, T, CFG.n_in)), _xs((B, T, CFG.n_out), seed=2)

    def loss(p, custom):
        c = lstm.init_carry(est, (B,))
        return jnp.mean((lstm.apply_normalised(p, CFG, c, xs, custom)[1] - ys) ** 2)
    g_c = jax.jit(jax.grad(loss), static_argnums=1)(est.params, True)
    g_r = jax.jit(jax.grad(loss), static_argnums=1)(est.params, False)
    for a, r in zip(jax.tree.leaves(g_c), jax.tree.leaves(g_r)):
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-6 * float(jnp.abs(r).max()))


def test_cell_equals_flax_optimized_lstm_cell():
    """Our gate equations are Flax's LSTM (carry (c, h), gates i f g o) with weights mapped."""
    n_in = 5
    cell = nn.OptimizedLSTMCell(HID)
    x = _xs((B, n_in))
    c0, h0 = _xs((B, HID), 3), _xs((B, HID), 4)
    p = cell.init(jax.random.key(5), (c0, h0), x)["params"]
    (c_f, h_f), _ = cell.apply({"params": p}, (c0, h0), x)
    order = ("i", "f", "o", "g")  # ours
    wi = jnp.concatenate([p[f"i{g}"]["kernel"] for g in order], 1)
    wh = jnp.concatenate([p[f"h{g}"]["kernel"] for g in order], 1)
    b = jnp.concatenate([p[f"h{g}"]["bias"] for g in order])
    (h, c), _ = lstm.lstm_cell(wi, wh, b, (h0, c0), x)
    np.testing.assert_allclose(h, h_f, rtol=F32_TOL, atol=1e-6)
    np.testing.assert_allclose(c, c_f, rtol=F32_TOL, atol=1e-6)


def test_matlab_initialisation():
    p = lstm.init(jax.random.key(0), CFG).params["params"]["cells_0"]
    b = np.asarray(p["b"])
    np.testing.assert_array_equal(b[HID:2 * HID], 1.0)  # forget gate
    np.testing.assert_array_equal(np.delete(b, np.s_[HID:2 * HID]), 0.0)
    for k in range(4):
        w = np.asarray(p["wh"][:, k * HID:(k + 1) * HID])
        np.testing.assert_allclose(w.T @ w, np.eye(HID), atol=1e-5)


def test_fit_normaliser_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (4, 50, 5)).astype(np.float32)
    x[..., 2] = 1.5  # constant channel: std 1, so it normalises to 0 and never divides by ~0
    y = rng.normal(-100, 500, (4, 50, 8)).astype(np.float32)
    nm = lstm.fit_normaliser([(x[:2], y[:2]), (x[2:], y[2:])])
    flat_x, flat_y = x.reshape(-1, 5).astype(np.float64), y.reshape(-1, 8).astype(np.float64)
    np.testing.assert_allclose(nm.x_mean, flat_x.mean(0), rtol=1e-6)
    sd = flat_x.std(0)
    sd[2] = 1.0
    np.testing.assert_allclose(nm.x_std, sd, rtol=1e-5)
    np.testing.assert_allclose(nm.y_std, flat_y.std(0), rtol=1e-5)
    with pytest.raises(ValueError, match="non-finite"):
        lstm.fit_normaliser([(np.full((2, 5), np.nan), y[0, :2])])
    with pytest.raises(ValueError, match="no data"):
        lstm.fit_normaliser([])


def test_save_load_round_trip(tmp_path):
    est = _est(seed=3)
    path = tmp_path / "est"
    lstm.save(str(path), est, {"note": "hello", "val_rmse_N": 123.5})
    lstm.save(str(path), est, {"note": "again"})  # overwriting an existing folder is atomic
    assert sorted(os.listdir(tmp_path)) == ["est"]
    est2, extra = lstm.load(str(path))
    assert extra == {"note": "again"} and est2.config == est.config
    xs = _xs((B, T, CFG.n_in))
    np.testing.assert_array_equal(predict(est2, xs), predict(est, xs))
    with pytest.raises(ValueError, match="JSON"):
        lstm.save(str(tmp_path / "bad"), est, {"x": object()})
    assert not os.path.exists(tmp_path / "bad")


def test_missing_and_corrupt_checkpoints_give_clear_errors(tmp_path):
    est = _est()
    with pytest.raises(FileNotFoundError, match="missing file"):
        lstm.load(str(tmp_path / "nothing"))
    path = tmp_path / "est"
    lstm.save(str(path), est)
    w, c = path / "weights.msgpack", path / "config.json"
    blob, text = w.read_bytes(), c.read_text()

    w.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match="weights.msgpack: corrupt"):
        lstm.load(str(path))
    w.write_bytes(blob)

    c.write_text(text[:20])
    with pytest.raises(ValueError, match="config.json: corrupt"):
        lstm.load(str(path))

    meta = json.loads(text)
    meta["config"]["hidden"] = HID * 2
    c.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not match the architecture"):
        lstm.load(str(path))

    meta["config"]["hidden"] = 0
    c.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="bad config"):
        lstm.load(str(path))

    c.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a jax4wis-lstm"):
        lstm.load(str(path))

    os.remove(w)
    c.write_text(text)
    with pytest.raises(FileNotFoundError, match="weights.msgpack"):
        lstm.load(str(path))
