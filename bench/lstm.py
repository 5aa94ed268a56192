"""LSTM training throughput and streaming inference cost, ours against Flax cells and PyTorch.

1. Training: sequences per second of one full training iteration (forward, MSE, backward,
   global-norm clip, Adam update) at the same network size, sequence length and batch:
   - ours: ``jax4wis.training``'s compiled step (custom-VJP layer scan); also with the
     CPU split into one XLA device per core and the batch sharded over them
     (``training.batch_placement``, as ``jax4wis train`` runs),
   - ours with the plain scan differentiated by JAX (``custom_vjp=False``),
   - Flax ``nn.RNN(nn.OptimizedLSTMCell)`` layers + ``nn.Dense``, differentiated by JAX,
   each with XLA's default threading and with XLA on one thread;
   - PyTorch ``nn.LSTM`` + ``nn.Linear`` (Adam, ``clip_grad_norm_``), with
     ``torch.set_num_threads(1)`` and with its default thread count.
   Each runs in its own long-lived worker process; the workers take turns, ``--rounds``
   times, so all see the same load on this shared machine. Rows give the median (and best)
   over all timed iterations.
2. Streaming inference, microseconds per time step at batch 1 and 1024: ours inside one
   ``lax.scan`` over the sequence (how the closed loop runs it) and one jitted
   ``lstm.step`` call per step from Python; PyTorch one ``nn.LSTM`` call per step with the
   state passed back in (no_grad), and one call over the whole sequence.

PyTorch runs in its own interpreter (``--torch-python``, default ``.venv-bench/bin/python``:
a separate venv, so the project's environment stays free of torch); without it the rows say
"torch not installed".

    python bench/lstm.py                                  # writes bench/results/lstm.json
    python bench/lstm.py --hidden 64 --batch 116 --seq 655 --no-infer --out /tmp/l.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
N_IN, N_OUT = 5, 8  # the paper's five IMU inputs, eight tire forces
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
OURS = "jax4wis custom-VJP scan (training default)"


def _times(fn, repeats):
    """[s] wall time of each of ``repeats`` calls of ``fn()``."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _median_time(fn, repeats, warmup=2):
    """(compile-or-first seconds, median steady seconds) of ``fn()``."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        fn()
    return first, float(np.median(_times(fn, repeats)))


# ---------------------------------------------------------------------------------------
# JAX side

def _jax_train_rows(a):
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from jax4wis import lstm, training

    cfg = lstm.LSTMConfig(hidden=a.hidden, layers=a.layers)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(a.batch, a.seq, N_IN)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(a.batch, a.seq, N_OUT)), jnp.float32)
    lr, thr = jnp.float32(1e-3), jnp.float32(1.0)
    rows = []

    est = lstm.init(jax.random.key(0), cfg)
    # a worker whose CPU is split into several XLA devices: the mini-batch sharded over
    # them (what ``jax4wis train`` does), and only our training step
    place, replicate, n_dev = training.batch_placement(a.batch)

    def run_ours():
        p0, o0, norm = replicate((est.params, training._tx(1.0).init(est.params), est.norm))
        xs, ys = place(x), place(y)
        state = {"p": p0, "o": o0}

        def step():
            p, o, loss = training._train_step(state["p"], state["o"], norm, xs, ys, lr, thr, cfg)
            jax.block_until_ready(loss)
            state.update(p=p, o=o)
        return step
    rows.append((OURS, run_ours()))
    if n_dev > 1:
        return _compiled(rows)

    def make_autodiff(apply, params):
        @jax.jit
        def train_step(params, opt_state):
            loss, g = jax.value_and_grad(lambda p: jnp.mean((apply(p) - y) ** 2))(params)
            upd, opt_state = training._tx(thr).update(g, opt_state, params)
            return jax.tree.map(lambda w, u: w - lr * u, params, upd), opt_state, loss
        state = {"p": params, "o": training._tx(1.0).init(params)}

        def step():
            p, o, loss = train_step(state["p"], state["o"])
            jax.block_until_ready(loss)
            state.update(p=p, o=o)
        return step

    carry = lstm._zeros_carry(cfg, (a.batch,), jnp.float32)
    rows.append(("jax4wis plain scan, JAX autodiff", make_autodiff(
        lambda p: lstm.apply_normalised(p, cfg, carry, x, custom_vjp=False)[1], est.params)))

    class FlaxNet(nn.Module):
        @nn.compact
        def __call__(self, xs):
            for _ in range(a.layers):
                xs = nn.RNN(nn.OptimizedLSTMCell(a.hidden))(xs)
            return nn.Dense(N_OUT)(xs)
    fnet = FlaxNet()
    fparams = fnet.init(jax.random.key(0), x)
    rows.append(("Flax nn.RNN(OptimizedLSTMCell), JAX autodiff",
                 make_autodiff(lambda p: fnet.apply(p, x), fparams)))

    return _compiled(rows)


def _compiled(rows):
    out = []
    for name, step in rows:
        t0 = time.perf_counter()
        step()  # compile
        first = time.perf_counter() - t0
        step()
        out.append((name, step, first))
    return out


def _jax_infer_rows(a):
    import jax
    import jax.numpy as jnp

    from jax4wis import lstm

    est = lstm.init(jax.random.key(0), lstm.LSTMConfig(hidden=a.hidden, layers=a.layers))
    predict = jax.jit(lstm.predict)
    step = jax.jit(lstm.step)
    out = []
    for b in a.infer_batches:
        xs = jnp.asarray(np.random.default_rng(1).normal(size=(b, a.infer_steps, N_IN)),
                         jnp.float32)
        first, med = _median_time(lambda: jax.block_until_ready(predict(est, xs)),
                                  max(3, a.repeats // 3))
        out.append({"impl": "jax4wis predict (one lax.scan)", "batch": b,
                    "us_per_step": 1e6 * med / a.infer_steps, "compile_s": round(first - med, 2)})
        n = min(a.infer_steps, 200)
        xs_host = [xs[:, t] for t in range(n)]

        def loop():
            c = lstm.init_carry(est, (b,))
            for t in range(n):
                c, yy = step(est, c, xs_host[t])
            jax.block_until_ready(yy)
        first, med = _median_time(loop, 3)
        out.append({"impl": "jax4wis step, one jitted call per step", "batch": b,
                    "us_per_step": 1e6 * med / n, "compile_s": round(first - med, 2)})
    return out


# ---------------------------------------------------------------------------------------
# PyTorch side (runs in the torch interpreter, imports no jax)

def _torch_train_setup(a):
    import torch

    default = torch.get_num_threads()
    torch.manual_seed(0)
    lstm_m = torch.nn.LSTM(N_IN, a.hidden, a.layers, batch_first=True)
    head = torch.nn.Linear(a.hidden, N_OUT)
    params = list(lstm_m.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    x = torch.randn(a.batch, a.seq, N_IN)
    y = torch.randn(a.batch, a.seq, N_OUT)

    def step():
        opt.zero_grad()
        loss = torch.mean((head(lstm_m(x)[0]) - y) ** 2)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()

    def run():
        out = {}
        for th in sorted({1, default}):
            torch.set_num_threads(th)
            step()  # warm up at this thread count
            out[str(th)] = _times(step, a.repeats)
        return out
    return {"torch": torch.__version__, "default_threads": default}, run


def _torch_infer(a):
    import torch

    default_threads = torch.get_num_threads()
    torch.manual_seed(0)
    res = {"torch": torch.__version__, "default_threads": default_threads, "infer": []}
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        lstm_m = torch.nn.LSTM(N_IN, a.hidden, a.layers, batch_first=True)
        head = torch.nn.Linear(a.hidden, N_OUT)
        with torch.no_grad():
            for b in a.infer_batches:
                xs = torch.randn(b, a.infer_steps, N_IN)
                first, med = _median_time(lambda: head(lstm_m(xs)[0]), max(3, a.repeats // 3))
                res["infer"].append({"impl": f"PyTorch nn.LSTM whole sequence, {threads} thr",
                                     "batch": b, "us_per_step": 1e6 * med / a.infer_steps,
                                     "compile_s": 0.0})
                n = min(a.infer_steps, 200)

                def loop():
                    hc = None
                    for t in range(n):
                        o, hc = lstm_m(xs[:, t:t + 1], hc)
                        head(o)
                first, med = _median_time(loop, 3)
                res["infer"].append({"impl": f"PyTorch nn.LSTM one call per step, {threads} thr",
                                     "batch": b, "us_per_step": 1e6 * med / n,
                                     "compile_s": 0.0})
    return res


def _jax_train_setup(a):
    import jax

    steps = _jax_train_rows(a)
    return ({"jax": jax.__version__, "compile_s": {n: round(f, 2) for n, _, f in steps}},
            lambda: {n: _times(st, a.repeats) for n, st, _ in steps})


def _serve(setup, a):
    """Worker protocol: one JSON line of setup info, then one JSON line of timings per
    "go" read from stdin (so the parent can alternate workers under the same load)."""
    info, run = setup(a)
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            break
        print(json.dumps(run()), flush=True)


class _Worker:
    """A timing worker in its own interpreter (own XLA flags or the torch venv)."""

    def __init__(self, python, kind, a, env=None):
        import tempfile

        self.err = tempfile.TemporaryFile(mode="w+")
        self.p = subprocess.Popen([python, os.path.abspath(__file__), "--worker", kind]
                                  + a.raw_argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=self.err, text=True, env=env)
        self.info = self._read()

    def _read(self):
        line = self.p.stdout.readline()
        if not line:
            self.p.wait()
            self.err.seek(0)
            text = self.err.read()
            last = (text.strip().splitlines() or ["?"])[-1]
            raise RuntimeError("torch not installed" if "No module named 'torch'" in text
                               else f"worker failed: {last}")
        return json.loads(line)

    def go(self):
        self.p.stdin.write("go\n")
        self.p.stdin.flush()
        return self._read()

    def close(self):
        if self.p.poll() is None:
            self.p.stdin.write("quit\n")
            self.p.stdin.flush()
            self.p.wait()


def _torch_python(a):
    try:
        import torch  # noqa: F401
        return sys.executable
    except ImportError:
        return a.torch_python if a.torch_python and os.path.exists(a.torch_python) else None


def _parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hidden", type=int, default=64, help="units per layer (default 64)")
    ap.add_argument("--layers", type=int, default=2, help="LSTM layers (default 2)")
    ap.add_argument("--batch", type=int, default=32, help="training mini-batch (default 32)")
    ap.add_argument("--seq", type=int, default=500, help="training sequence length [samples]")
    ap.add_argument("--repeats", type=int, default=10, help="timed iterations (median)")
    ap.add_argument("--infer-batches", type=int, nargs="+", default=[1, 1024])
    ap.add_argument("--infer-steps", type=int, default=1000,
                    help="sequence length of the inference timing [steps]")
    ap.add_argument("--torch-python", default=os.path.join(HERE, "..", ".venv-bench", "bin",
                                                           "python"),
                    help="interpreter with torch (default .venv-bench/bin/python)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="training timings alternate ours and PyTorch this many times, so "
                    "both see the same load on a shared machine (default 3)")
    ap.add_argument("--no-infer", action="store_true", help="skip the inference timings")
    ap.add_argument("--worker", choices=("jax-train", "torch-train", "torch-infer"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/lstm.json)")
    return ap


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    a = _parser().parse_args(argv)
    a.raw_argv = list(argv)
    if a.worker == "torch-infer":
        print(json.dumps(_torch_infer(a)))
        return
    if a.worker:
        _serve(_jax_train_setup if a.worker == "jax-train" else _torch_train_setup, a)
        return
    sys.path.insert(0, HERE)
    import _results
    import jax

    # training: persistent workers, alternated round by round under the same machine load
    one = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + XLA_ONE_THREAD))
    n_cpu = os.cpu_count() or 1
    split = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                        f" --xla_force_host_platform_device_count={n_cpu}"))
    workers = {"XLA default": _Worker(sys.executable, "jax-train", a),
               "XLA 1 thread": _Worker(sys.executable, "jax-train", a, env=one)}
    if n_cpu > 1:
        workers[f"XLA {n_cpu} devices"] = _Worker(sys.executable, "jax-train", a, env=split)
    why, torch_info = None, None
    tp = _torch_python(a)
    if tp is None:
        why = "torch not installed"
    else:
        try:
            workers["torch"] = _Worker(tp, "torch-train", a)
            torch_info = workers["torch"].info
        except RuntimeError as e:
            why = str(e)
    times = {}
    try:
        for _ in range(a.rounds):
            for label, w in workers.items():
                for name, ts in w.go().items():
                    key = ("PyTorch nn.LSTM", int(name)) if label == "torch" else (name, label)
                    times.setdefault(key, []).extend(ts)
    finally:
        for w in workers.values():
            w.close()

    def row(name, threads, ts, compile_s):
        med, best = float(np.median(ts)), float(min(ts))
        return {"impl": name, "threads": threads, "sequences_per_s": a.batch / med,
                "sequences_per_s_best": a.batch / best, "ms_per_iteration": 1e3 * med,
                "ms_per_iteration_best": 1e3 * best, "iterations_timed": len(ts),
                "compile_s": compile_s}
    train_rows = [row(name, th, ts, workers[th].info["compile_s"][name]
                      if th in workers and th != "torch" else 0.0)
                  for (name, th), ts in times.items()]
    train_rows.sort(key=lambda r: (r["impl"].startswith("PyTorch"), r["impl"], str(r["threads"])))
    infer_rows = [] if a.no_infer else _jax_infer_rows(a)
    if torch_info is not None and not a.no_infer:
        p = subprocess.run([tp, os.path.abspath(__file__), "--worker", "torch-infer"]
                           + a.raw_argv, capture_output=True, text=True)
        if p.returncode == 0:
            infer_rows += json.loads(p.stdout.strip().splitlines()[-1])["infer"]
    if torch_info is None:
        train_rows.append({"impl": "PyTorch nn.LSTM", "threads": None, "sequences_per_s": None,
                           "ms_per_iteration": None, "compile_s": None, "note": why})
        infer_rows.append({"impl": "PyTorch nn.LSTM", "batch": None, "us_per_step": None,
                           "compile_s": None, "note": why})
    torch_res = None if torch_info is None else {"torch": torch_info["torch"],
                                                 "default_threads": torch_info["default_threads"]}
    dev = jax.devices()[0].device_kind
    print(f"device: {dev}, {os.cpu_count()} cpus, jax {jax.__version__}"
          + (f", torch {torch_res['torch']}" if torch_res else f", {why}"))
    print(f"training: hidden {a.hidden}, layers {a.layers}, batch {a.batch}, sequence {a.seq}, "
          f"{N_IN} inputs, {N_OUT} outputs, float32")
    print(f"{'implementation':48} {'threads':>11} {'seq/s med':>10} {'seq/s best':>10} "
          f"{'ms/it med':>9} {'compile s':>9}")
    for r in train_rows:
        if r["sequences_per_s"] is None:
            print(f"{r['impl']:48} {r['note']}")
            continue
        print(f"{r['impl']:48} {str(r['threads']):>11} {r['sequences_per_s']:10.1f} "
              f"{r['sequences_per_s_best']:10.1f} {r['ms_per_iteration']:9.1f} "
              f"{r['compile_s']:9.2f}")
    print(f"inference over {a.infer_steps} steps")
    print(f"{'implementation':48} {'batch':>6} {'us/step':>10}")
    for r in infer_rows:
        if r["us_per_step"] is None:
            print(f"{r['impl']:48} {r['note']}")
            continue
        print(f"{r['impl']:48} {r['batch']:6d} {r['us_per_step']:10.1f}")
    ours = max(r["sequences_per_s"] for r in train_rows if r["impl"] == OURS)
    torch_best = max((r["sequences_per_s"] for r in train_rows
                      if r["impl"].startswith("PyTorch") and r["sequences_per_s"]), default=None)
    target = None if torch_best is None else bool(ours >= torch_best)
    if torch_best:
        print(f"ours / best PyTorch training throughput (medians): {ours / torch_best:.2f} "
              f"(target >= 1: {'met' if target else 'not met'})")
    result = {"benchmark": "lstm",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "device": dev, "jax": jax.__version__,
                          "torch": torch_res["torch"] if torch_res else why,
                          "torch_default_threads": torch_res["default_threads"]
                          if torch_res else None},
              "config": {"hidden": a.hidden, "layers": a.layers, "batch": a.batch,
                         "sequence_length": a.seq, "inputs": N_IN, "outputs": N_OUT,
                         "dtype": "float32", "repeats": a.repeats,
                         "statistic": "median (and best) over rounds x repeats",
                         "infer_batches": a.infer_batches, "infer_steps": a.infer_steps,
                         "rounds": a.rounds,
                         "optimiser": "Adam + global-norm clip 1.0"},
              "train": train_rows, "inference": infer_rows,
              "target_ours_ge_pytorch_training": target}
    _results.write(result, a.out or os.path.join(_results.RESULTS, "lstm.json"))


if __name__ == "__main__":
    main()
