"""Split the host CPU into several XLA devices, so data-parallel code uses every core.

XLA:CPU runs one computation on one device, and the small matrix products of an LSTM's
time steps do not spread over threads. With the CPU split into one XLA device per core,
``training.train`` shards each mini-batch over them (``training.batch_placement``), and
the devices run their halves at once, which raises the sequences per second
(docs/performance.md).

The split must be asked for before JAX's first computation in the process (XLA reads its
flags once); ``jax4wis train``, ``tune`` and ``reproduce`` do it (``--host-devices``). It changes
only the CPU platform: on a GPU machine ``jax.devices()`` are still the GPUs.
"""

from __future__ import annotations

import os
import re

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
