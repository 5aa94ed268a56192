"""Split the host CPU into several XLA devices, so data-parallel code uses every core.

XLA:CPU runs one computation on one device, and the small matrix products of an LSTM's
time steps do not spread over threads. With the CPU split into one XLA device per core,
``training.train`` shards each mini-batch over them (``training.batch_placement``), and
the devices run their halves at once, which raises the sequences per second
(docs/performance.md).

The split must be asked for before JAX's first computation in the process (XLA reads its
flags once); ``jax4wis train``, ``tune`` and ``reproduce`` do it (``--host-devices``). It changes
only the CPU platform: on a GPU machine ``jax.devices()`` are still the GPUs.

``jit`` compiles the project's large programs (closed loops, trainings, GP-EI proposals)
with LLVM at optimisation level 1 on the CPU (``CPU_COMPILER_OPTIONS``): a closed loop
compiles in about three quarters of the time and runs as fast, its outputs equal to
rounding (docs/performance.md). Other backends keep XLA's defaults.
"""

from __future__ import annotations

import functools
import os
import re

#: XLA options of ``jit`` on the CPU: LLVM's -O1 instead of -O2 (the kernels are mostly
#: elementwise fusions and library calls; -O2's extra passes cost compile time, not speed)
CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def compiler_options():
    """``CPU_COMPILER_OPTIONS`` when JAX's default backend is the CPU, else None (XLA's
    defaults). Starts JAX's backends: call it when about to compile."""
    import jax

    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None


class _Jit:
    """``jax.jit(fun, **kw)`` with ``compiler_options()``, built at first use, so a module
    can define it at import, before ``request`` (which needs JAX not started)."""

    def __init__(self, fun, kw):
        functools.update_wrapper(self, fun)
        self._fun, self._kw, self._jitted = fun, kw, None

    def _get(self):
        if self._jitted is None:
            import jax

            self._jitted = jax.jit(self._fun, compiler_options=compiler_options(), **self._kw)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self._get()(*args, **kwargs)

    def __getattr__(self, name):   # lower, trace, eval_shape, clear_cache, ...
        if name.startswith("__") or name in ("_fun", "_kw", "_jitted"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, **kw):
    """``jax.jit`` (same keywords) with the CPU options above; a decorator too, bare or
    with keywords (``@jit(static_argnames=...)``)."""
    if fun is None:
        return lambda f: _Jit(f, kw)
    return _Jit(fun, kw)

_FLAG = "--xla_force_host_platform_device_count"


def _jax_started():
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API: assume started, change nothing
        return True


def request(n=None):
    """Ask XLA for ``n`` CPU devices (default: one per core) by adding the flag to
    ``XLA_FLAGS``. Changes nothing if ``XLA_FLAGS`` already sets a count (the user's
    choice is kept) or if JAX has computed something already in this process (XLA has
    read its flags; the environment of later subprocesses stays as it was). Returns the
    count in effect or asked for, or None if JAX had started without one."""
    if n is not None and int(n) < 1:
        raise ValueError(f"--host-devices must be >= 1, got {n}")
    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(_FLAG + r"=(\d+)", flags)
    if m:
        return int(m.group(1))
    if _jax_started():
        return None
    n = (os.cpu_count() or 1) if n is None else int(n)
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
    return n
