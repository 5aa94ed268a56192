"""LSTM tire-force estimator (Section II-A): stacked LSTM + dense head, with a normaliser.

Network, per layer l (inputs x_t = h_t of the layer below, x_t = normalised sensors for l = 0)::

    z_t = x_t Wi + h_{t-1} Wh + b                 (4H,) pre-activations, gate order i f o g
    i, f, o = sigmoid(z_i), sigmoid(z_f), sigmoid(z_o);   g = tanh(z_g)
    c_t = f * c_{t-1} + i * g                     cell state
    h_t = o * tanh(c_t)                           hidden state (output)
    y_t = h_t^(L) Wy + by                         dense head -> normalised forces

Symbols: H hidden units, L layers, n_in inputs, n_out targets. Raw inputs are SI (rad,
rad/s, m/s^2, ...); outputs are tire forces in newtons in the wheel frame, in the order of
``LSTMConfig.target_channels`` (default Fx FL..RR then Fy FL..RR). Normalisation is per
channel: ``x_n = (x - x_mean) / x_std`` and ``y = y_n * y_std + y_mean``, with statistics of
the training data saved beside the weights.

Initialisation follows MATLAB's ``lstmLayer`` defaults (the paper trains in MATLAB):
Glorot-uniform input weights, orthogonal recurrent weights, forget-gate bias 1, other
biases 0; the head is a Flax ``Dense`` (LeCun-normal kernel, zero bias).

Two implementations of one layer's sequence function, with identical values:
``lstm_sequence`` (a ``jax.custom_vjp``) is what training uses: its forward keeps only the
layer output and the carry at the start of each chunk of ``_CHUNK`` steps, and its backward
recomputes one chunk at a time (residuals in buffers of one chunk, reused), runs a reverse
scan that carries only (dh, dc), and forms each chunk's weight gradient as one matmul.
``lstm_sequence_reference`` is a plain ``lax.scan`` of :func:`lstm_cell`, differentiated by
JAX, kept as the reference the tests compare against (and the forward path of inference).
The chunked recompute is there because on XLA:CPU writing fresh memory for the per-step
residuals (page faults) dominated a training step's cost; it shrinks XLA's temporary
buffer and so the step time (docs/performance.md, which also lists what did not help).

In the closed loop the estimator runs one step per control period (:func:`step`), the carry
kept in the loop state; the loop's rate must equal ``LSTMConfig.rate_hz``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from jax4wis import rundir, sensors
from jax4wis.params import PlantConfig

#: the estimator shipped in the package (see its README.md)
DEFAULT_WEIGHTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights", "lstm")

FORMAT = "jax4wis-lstm"
FORMAT_VERSION = 1
_WEIGHTS = "weights.msgpack"
_CONFIG = "config.json"
_STD_FLOOR = 1e-6  # [SI] a channel whose std is below this carries no information: std 1


#: named input sets: the paper's five IMU signals (Table VI, its claim that an IMU
#: suffices) and the loop's own signals, what a car with in-wheel motors and steer-by-wire
#: also knows: accelerations, speed, wheel speeds and its last steer and torque commands
#: (vy, which no sensor reads, left out)
INPUT_SETS = {
    "imu": sensors.IMU_CHANNELS,
    "extended": tuple(c for c in sensors.CHANNELS if c != "vy") + sensors.GROUPS["inputs"],
}


def _all_channels():
    return tuple(c for names in sensors.GROUPS.values() for c in names)


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    """Estimator architecture and the sample rate it is trained and run at.

    Attributes:
      input_channels: data-set channel names fed to the network (default the paper's five
        IMU signals, Table VI); any names of ``sensors.GROUPS`` except targets.
      target_channels: channels estimated (default ``sensors.GROUPS["forces"]``:
        fx_FL..fx_RR, fy_FL..fy_RR [N], wheel frame).
      hidden: H, LSTM units per layer.
      layers: L, stacked LSTM layers.
      rate_hz: [Hz] sample rate of training data and of the loop that calls :func:`step`
        (the closed loop runs at 100 Hz); must divide the plant's 1 kHz.
    """
    input_channels: tuple[str, ...] = sensors.IMU_CHANNELS
    target_channels: tuple[str, ...] = sensors.GROUPS["forces"]
    hidden: int = 64
    layers: int = 2
    rate_hz: float = 100.0

    def __post_init__(self):
        for name in ("input_channels", "target_channels"):
            v = getattr(self, name)
            if isinstance(v, str):
                raise ValueError(f"{name}: want a sequence of channel names, got the string {v!r}")
            object.__setattr__(self, name, tuple(v))
            v = getattr(self, name)
            if not v:
                raise ValueError(f"{name}: need at least one channel")
            if len(set(v)) != len(v):
                raise ValueError(f"{name}: repeated channel in {v}")
            unknown = [c for c in v if c not in _all_channels()]
            if unknown:
                raise ValueError(f"{name}: unknown channel(s) {unknown}; valid: "
                                 f"{', '.join(_all_channels())}")
        both = set(self.input_channels) & set(self.target_channels)
        if both:
            raise ValueError(f"channels cannot be both input and target: {sorted(both)}")
        for name in ("hidden", "layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        PlantConfig.at_rate(self.rate_hz)  # raises ValueError if 1 kHz / rate is no integer
        object.__setattr__(self, "rate_hz", float(self.rate_hz))

    @property
    def n_in(self) -> int:
        return len(self.input_channels)

    @property
    def n_out(self) -> int:
        return len(self.target_channels)

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> "LSTMConfig":
        return cls(**d)


# ---------------------------------------------------------------------------------------
# One LSTM layer: cell, reference scan, custom-VJP scan.  xs are time-major (T, B, n_in).

def _split_act(z, hidden):
    s = jax.nn.sigmoid(z[..., :3 * hidden])
    return s, jnp.tanh(z[..., 3 * hidden:])


def lstm_cell(wi, wh, b, carry, x):
    """One step of one layer. carry = (h, c), each (..., H); x (..., n_in) -> (carry, h)."""
    h, c = carry
    hid = h.shape[-1]
    s, g = _split_act(x @ wi + h @ wh + b, hid)
    i, f, o = s[..., :hid], s[..., hid:2 * hid], s[..., 2 * hid:]
    c = f * c + i * g
    h = o * jnp.tanh(c)
    return (h, c), h


def lstm_sequence_reference(wi, wh, b, carry, xs):
    """Plain ``lax.scan`` of :func:`lstm_cell`; xs (T, B, n_in) -> ((hT, cT), hs (T, B, H))."""
    return jax.lax.scan(lambda cr, x: lstm_cell(wi, wh, b, cr, x), carry, xs)


_CHUNK = 25  # [steps] backward recompute chunk (see lstm_sequence)
_UNROLL = 1  # scan steps per loop iteration in the backward's scans (unrolling: no gain)


def _acts(z, hid):
    """(..., 4H) pre-activations -> [sigmoid(i f o), tanh(g)] in one (..., 4H) array."""
    return jnp.concatenate([jax.nn.sigmoid(z[..., :3 * hid]), jnp.tanh(z[..., 3 * hid:])], -1)


def _chunks(t):
    """A sequence of t steps as r leading steps and then n chunks of c steps (t = r + n c)."""
    c = min(_CHUNK, t)
    return t % c, t // c, c


@jax.custom_vjp
def lstm_sequence(wi, wh, b, carry, xs):
    """Same values as :func:`lstm_sequence_reference`, with a hand-written backward pass.

    Under differentiation the forward is the plain scan, which keeps only the layer output
    hs and the carry at the start of each chunk of ``_CHUNK`` steps. The backward pass
    walks the chunks in reverse; for each it recomputes the chunk's forward (saving the
    rows [x_t, h_{t-1}], c_{t-1} and the gate activations), runs the reverse scan that
    carries only (dh, dc), and adds the chunk's weight gradient as one matmul over its
    steps and batch rows. All per-step residuals then live in buffers of one chunk that
    every chunk reuses: on this CPU writing fresh memory (page faults) costs more than the
    recomputed forward.

    Args:
      wi: (n_in, 4H) input weights; wh: (H, 4H) recurrent weights; b: (4H,) bias
        (gate order i, f, o, g).
      carry: (h0, c0), each (B, H).
      xs: (T, B, n_in) inputs, time-major.
    Returns:
      ((hT, cT), hs) with hs (T, B, H).
    """
    return lstm_sequence_reference(wi, wh, b, carry, xs)  # no residuals when not differentiated


def _fwd(wi, wh, b, carry, xs):
    r, n, c = _chunks(xs.shape[0])
    carry_r, hs_r = lstm_sequence_reference(wi, wh, b, carry, xs[:r])

    def chunk(cr, xc):
        cr_next, hc = lstm_sequence_reference(wi, wh, b, cr, xc)
        return cr_next, (cr, hc)

    carry_t, (starts, hs_c) = jax.lax.scan(chunk, carry_r,
                                           xs[r:].reshape((n, c) + xs.shape[1:]))
    hs = jnp.concatenate([hs_r, hs_c.reshape((n * c,) + hs_c.shape[2:])], 0)
    return (carry_t, hs), (wi, wh, b, carry, carry_r, starts, xs)


def _chunk_bwd(w, b, wh_t, start, xc, dhc, dcarry):
    """Backward of one chunk from its start carry: recompute, reverse scan, weight grads.

        dh   = dh_out_t + dh_next               dc = dc_next + dh * o (1 - tanh(c_t)^2)
        dz_t = [dc g i(1-i), dc c_{t-1} f(1-f), dh tanh(c_t) o(1-o), dc i(1-g^2)]
        dh_prev = dz_t Wh^T                      dc_prev = dc * f
    """
    hid = w.shape[1] // 4

    def fbody(cr, x):
        h, c = cr
        row = jnp.concatenate([x, h], -1)
        a = _acts(row @ w + b, hid)
        cn = a[..., hid:2 * hid] * c + a[..., :hid] * a[..., 3 * hid:]
        return (a[..., 2 * hid:3 * hid] * jnp.tanh(cn), cn), (row, c, a)

    _, (rows, cps, acts) = jax.lax.scan(fbody, start, xc, unroll=_UNROLL)

    # every factor that does not depend on (dh, dc): vectorised over the chunk's steps
    i, f, o, g = (acts[..., k * hid:(k + 1) * hid] for k in range(4))
    tc = jnp.tanh(f * cps + i * g)
    a_c = o * (1.0 - tc * tc)
    p = jnp.concatenate([g * i * (1.0 - i), cps * f * (1.0 - f), tc * o * (1.0 - o),
                         i * (1.0 - g * g)], -1)

    def bbody(cr, inp):
        dh_next, dc_next = cr
        dho, a_t, f_t, p_t = inp
        dh = dho + dh_next
        dc = dc_next + dh * a_t
        dz = jnp.concatenate([dc, dc, dh, dc], -1) * p_t
        return (dz @ wh_t, dc * f_t), dz

    dcarry, dz = jax.lax.scan(bbody, dcarry, (dhc, a_c, f, p), reverse=True,
                              unroll=_UNROLL)
    # [dWi; dWh] of the chunk: one matmul over steps and batch rows (an einsum, not a
    # reshape to (steps x batch) rows, keeps a batch sharded over devices apart)
    d_w = jnp.einsum("tbi,tbk->ik", rows, dz)
    n_in = w.shape[0] - hid
    return dcarry, d_w, dz.sum((0, 1)), dz @ w[:n_in].T


def _bwd(res, cts):
    wi, wh, b, carry0, carry_r, starts, xs = res
    dcarry, dhs = cts
    r, n, c = _chunks(xs.shape[0])
    w = jnp.concatenate([wi, wh], 0)
    wh_t = wh.T

    def chunk(acc, inp):
        dcr, d_w, d_b = acc
        start, xc, dhc = inp
        dcr, dw_c, db_c, dxc = _chunk_bwd(w, b, wh_t, start, xc, dhc, dcr)
        return (dcr, d_w + dw_c, d_b + db_c), dxc

    acc = (dcarry, jnp.zeros_like(w), jnp.zeros_like(b))
    split = lambda a: a[r:].reshape((n, c) + a.shape[1:])  # noqa: E731
    (dcarry, d_w, d_b), dxs_c = jax.lax.scan(chunk, acc, (starts, split(xs), split(dhs)),
                                             reverse=True)
    dxs_c = dxs_c.reshape((n * c,) + dxs_c.shape[2:])
    if r:
        dcarry, dw_r, db_r, dxs_r = _chunk_bwd(w, b, wh_t, carry0, xs[:r], dhs[:r], dcarry)
        d_w, d_b, dxs_c = d_w + dw_r, d_b + db_r, jnp.concatenate([dxs_r, dxs_c], 0)
    n_in = wi.shape[0]
    return d_w[:n_in], d_w[n_in:], d_b, dcarry, dxs_c


lstm_sequence.defvjp(_fwd, _bwd)


# ---------------------------------------------------------------------------------------
# Flax modules

def _orthogonal_blocks(key, shape, dtype=jnp.float32):
    """(H, 4H): one orthogonal H x H block per gate (MATLAB's 'orthogonal' recurrent init)."""
    hid = shape[0]
    keys = jax.random.split(key, 4)
    return jnp.concatenate([nn.initializers.orthogonal()(k, (hid, hid), dtype) for k in keys], 1)


def _unit_forget_bias(key, shape, dtype=jnp.float32):
    hid = shape[0] // 4
    return jnp.zeros(shape, dtype).at[hid:2 * hid].set(1.0)


class LSTMLayer(nn.Module):
    """One LSTM layer; parameters ``wi`` (n_in, 4H), ``wh`` (H, 4H), ``b`` (4H,)."""
    n_in: int
    hidden: int

    def setup(self):
        self.wi = self.param("wi", nn.initializers.glorot_uniform(),
                             (self.n_in, 4 * self.hidden))
        self.wh = self.param("wh", _orthogonal_blocks, (self.hidden, 4 * self.hidden))
        self.b = self.param("b", _unit_forget_bias, (4 * self.hidden,))

    def __call__(self, carry, xs, custom_vjp=True):
        f = lstm_sequence if custom_vjp else lstm_sequence_reference
        return f(self.wi, self.wh, self.b, carry, xs)

    def step(self, carry, x):
        return lstm_cell(self.wi, self.wh, self.b, carry, x)


class LSTMNet(nn.Module):
    """Stacked LSTM + dense head on normalised signals. carry: ((h, c),) * layers."""
    n_in: int
    hidden: int
    layers: int
    n_out: int

    def setup(self):
        self.cells = [LSTMLayer(self.n_in if k == 0 else self.hidden, self.hidden)
                      for k in range(self.layers)]
        self.head = nn.Dense(self.n_out)

    def __call__(self, carry, xs, custom_vjp=True):
        """xs (T, B, n_in) time-major -> (carry, ys (T, B, n_out))."""
        out = []
        for cell, cr in zip(self.cells, carry):
            cr, xs = cell(cr, xs, custom_vjp)
            out.append(cr)
        return tuple(out), self.head(xs)

    def step(self, carry, x):
        """x (..., n_in) -> (carry, y (..., n_out))."""
        out = []
        for cell, cr in zip(self.cells, carry):
            cr, x = cell.step(cr, x)
            out.append(cr)
        return tuple(out), self.head(x)


def network(config: LSTMConfig) -> LSTMNet:
    return LSTMNet(config.n_in, config.hidden, config.layers, config.n_out)


# ---------------------------------------------------------------------------------------
# Normaliser and estimator

@struct.dataclass
class Normaliser:
    x_mean: jax.Array   # (n_in,) [SI unit of each input channel]
    x_std: jax.Array    # (n_in,) [same]
    y_mean: jax.Array   # (n_out,) [N]
    y_std: jax.Array    # (n_out,) [N]


def identity_normaliser(config: LSTMConfig) -> Normaliser:
    z = lambda n: jnp.zeros(n, jnp.float32)  # noqa: E731
    o = lambda n: jnp.ones(n, jnp.float32)  # noqa: E731
    return Normaliser(z(config.n_in), o(config.n_in), z(config.n_out), o(config.n_out))


def fit_normaliser(chunks) -> Normaliser:
    """Per-channel mean and std (float64 sums) of an iterable of ``(x (..., n_in),
    y (..., n_out))`` chunks. A channel with std below 1e-6 (constant) gets std 1."""
    n, sx, sxx, sy, syy = 0, 0.0, 0.0, 0.0, 0.0
    for x, y in chunks:
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        y = np.asarray(y, np.float64).reshape(-1, np.shape(y)[-1])
        if len(x) != len(y):
            raise ValueError(f"fit_normaliser: {len(x)} input rows but {len(y)} target rows")
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise ValueError("fit_normaliser: non-finite values in the data")
        n += len(x)
        sx, sxx = sx + x.sum(0), sxx + (x * x).sum(0)
        sy, syy = sy + y.sum(0), syy + (y * y).sum(0)
    if n == 0:
        raise ValueError("fit_normaliser: no data")

    def ms(s, ss):
        m = s / n
        sd = np.sqrt(np.maximum(ss / n - m * m, 0.0))
        return jnp.asarray(m, jnp.float32), jnp.asarray(np.where(sd < _STD_FLOOR, 1.0, sd),
                                                         jnp.float32)
    return Normaliser(*ms(sx, sxx), *ms(sy, syy))


@struct.dataclass
class Estimator:
    params: Any                 # Flax params of LSTMNet ({"params": ...})
    norm: Normaliser            # statistics of the training data
    config: LSTMConfig = struct.field(pytree_node=False)


def init(key, config: LSTMConfig, norm: Normaliser | None = None) -> Estimator:
    """Fresh estimator with random weights (MATLAB lstmLayer initialisers)."""
    if not isinstance(config, LSTMConfig):
        raise ValueError(f"config: want an LSTMConfig, got {type(config).__name__}")
    carry = _zeros_carry(config, (1,), jnp.float32)
    params = network(config).init(key, carry, jnp.zeros((1, config.n_in)), method=LSTMNet.step)
    return Estimator(params=params, norm=norm or identity_normaliser(config), config=config)


def _zeros_carry(config, batch_shape, dtype):
    z = jnp.zeros(tuple(batch_shape) + (config.hidden,), dtype)
    return tuple((z, z) for _ in range(config.layers))


def _dtype(est):
    return est.params["params"]["cells_0"]["wh"].dtype


def init_carry(est: Estimator, batch_shape=()):
    """Zero LSTM state: a tuple of ``layers`` pairs (h, c), each (*batch_shape, H), in the
    weights' dtype."""
    return _zeros_carry(est.config, batch_shape, _dtype(est))


def _check_last(x, n, what):
    if np.ndim(x) < 1 or np.shape(x)[-1] != n:
        raise ValueError(f"{what}: last axis must have {n} channels, got shape {np.shape(x)}")


def step(est: Estimator, carry, x_raw):
    """One time step on raw SI inputs.

    Args:
      carry: from :func:`init_carry` or the previous step.
      x_raw: (..., n_in) [SI] sensor readings in ``config.input_channels`` order.
    Returns:
      (carry, y): y (..., n_out) [N] estimated forces, ``config.target_channels`` order.
    """
    _check_last(x_raw, est.config.n_in, "x_raw")
    nm = est.norm
    # compute in the weights' dtype, so the carry's dtype is stable under jax_enable_x64
    xn = ((x_raw - nm.x_mean) / nm.x_std).astype(_dtype(est))
    carry, yn = network(est.config).apply(est.params, carry, xn, method=LSTMNet.step)
    return carry, yn * nm.y_std + nm.y_mean


def apply_normalised(params, config: LSTMConfig, carry, xs, custom_vjp=True):
    """Network on normalised batch-major sequences: xs (B, T, n_in) -> (carry, ys (B, T, n_out)).

    ``custom_vjp=False`` takes the plain-scan reference path (same values)."""
    carry, ys = network(config).apply(params, carry, jnp.swapaxes(xs, 0, 1), custom_vjp)
    return carry, jnp.swapaxes(ys, 0, 1)


def predict(est: Estimator, xs_raw, carry=None, custom_vjp=True):
    """Whole sequences from the zero state (or ``carry``), one ``lax.scan``.

    Args:
      xs_raw: (..., T, n_in) [SI] inputs.
      carry: optional start state with batch shape ``xs_raw.shape[:-2]``.
    Returns:
      ys: (..., T, n_out) [N] estimated forces.
    """
    _check_last(xs_raw, est.config.n_in, "xs_raw")
    if np.ndim(xs_raw) < 2:
        raise ValueError(f"xs_raw: want (..., T, n_in), got shape {np.shape(xs_raw)}")
    lead, (t, n) = np.shape(xs_raw)[:-2], np.shape(xs_raw)[-2:]
    nm = est.norm
    xn = ((xs_raw - nm.x_mean) / nm.x_std).astype(_dtype(est)).reshape((-1, t, n))
    if carry is None:
        carry = init_carry(est, (xn.shape[0],))
    else:
        carry = jax.tree.map(lambda a: a.reshape((-1, a.shape[-1])), carry)
    _, yn = apply_normalised(est.params, est.config, carry, xn, custom_vjp)
    return (yn * nm.y_std + nm.y_mean).reshape(tuple(lead) + (t, est.config.n_out))


# ---------------------------------------------------------------------------------------
# Checkpoints

def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def save(path, est: Estimator, extra: dict | None = None):
    """Save weights, normaliser and config to the folder ``path`` (atomically).

    Files: ``weights.msgpack`` (flax.serialization of params and normaliser) and
    ``config.json`` (format, ``LSTMConfig``, the weights' sha256, and ``extra``, which
    must be JSON-serialisable).
    """
    blob = serialization.msgpack_serialize(
        {"params": _to_numpy(est.params), "norm": serialization.to_state_dict(_to_numpy(est.norm))})
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "config": est.config.to_json(),
            "weights_sha256": hashlib.sha256(blob).hexdigest(), "extra": extra or {}}
    try:
        text = json.dumps(meta, indent=1, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"extra: must be JSON-serialisable and finite: {e}") from None
    rundir.write_folder(path, {_WEIGHTS: blob, _CONFIG: text.encode()})


def _shapes(tree):
    return jax.tree.map(lambda a: (tuple(a.shape), str(a.dtype)), tree)


def load(path):
    """Load a folder written by :func:`save` -> ``(Estimator, extra)``.

    Raises FileNotFoundError if the folder or a file is missing, ValueError (naming the file)
    if a file is corrupt, from another format, or does not match its config.
    """
    cfg_path, w_path = os.path.join(path, _CONFIG), os.path.join(path, _WEIGHTS)
    for p in (cfg_path, w_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f"LSTM checkpoint: missing file {p}")
    try:
        with open(cfg_path) as f:
            meta = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{cfg_path}: corrupt (not JSON: {e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{cfg_path}: not a {FORMAT} checkpoint")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{cfg_path}: format version {meta.get('version')}, "
                         f"this code reads {FORMAT_VERSION}")
    try:
        config = LSTMConfig.from_json(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{cfg_path}: bad config: {e}") from None
    with open(w_path, "rb") as f:
        blob = f.read()
    if hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        raise ValueError(f"{w_path}: corrupt (sha256 differs from the one in {cfg_path})")
    try:
        state = serialization.msgpack_restore(blob)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ValueError(f"{w_path}: corrupt (cannot decode msgpack: {e})") from None
    with jax.enable_x64(False):  # the stored (float32) layout, also when x64 is on
        template = jax.eval_shape(lambda: init(jax.random.key(0), config))  # shapes only
    want = {"params": template.params, "norm": serialization.to_state_dict(template.norm)}
    try:
        ok = _shapes(state) == _shapes(want)
    except Exception:
        ok = False
    if not ok:
        raise ValueError(f"{w_path}: weights do not match the architecture in {cfg_path}")
    params = jax.tree.map(jnp.asarray, state["params"])
    norm = serialization.from_state_dict(template.norm, jax.tree.map(jnp.asarray, state["norm"]))
    return Estimator(params=params, norm=norm, config=config), meta.get("extra", {})
