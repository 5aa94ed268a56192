"""Batches across devices and hosts: a scenario batch padded and sharded over every JAX
device (``jax.sharding``, a 1-D mesh), shared arguments replicated, and results gathered
back to NumPy, on one host or under ``jax.distributed``."""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np


def _mesh():
    return jax.sharding.Mesh(np.array(jax.devices()), ("batch",))


def shard_batch(tree, n):
    """Pad the leading axis of every leaf to a multiple of the device count and place it
    sharded across all devices (a 1-D mesh over ``jax.devices()``, every host's under
    ``jax.distributed``). Returns (tree, padded size).

    Every process must pass the same host values (the scenario batch is drawn from the
    seed, so it is): each one places only the shards of its own devices
    (``jax.make_array_from_callback``), so no process holds device memory for another's.
    """
    devs = jax.devices()
    m = -(-n // len(devs)) * len(devs)
    if m != n:
        tree = jax.tree.map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], m - n, 0)]), tree)
    if len(devs) > 1:
        tree = _place(tree, jax.sharding.PartitionSpec("batch"))
    return tree, m


def batch_sharding():
    """The sharding of ``shard_batch``'s leaves (leading axis over every device), for a
    jitted function's ``out_shardings``; None on one device (the compiler's choice)."""
    if len(jax.devices()) == 1:
        return None
    return _named(jax.sharding.PartitionSpec("batch"))


def _named(spec):
    return jax.sharding.NamedSharding(_mesh(), spec)


def _place(tree, spec):
    """Every leaf as a global array over all devices with ``spec``, each process filling
    only its own devices' shards from its host copy."""
    sharding = _named(spec)

    def place(v):
        v = np.asarray(v)
        return jax.make_array_from_callback(v.shape, sharding, lambda idx: v[idx])

    return jax.tree.map(place, tree)


def replicate(tree):
    """Every leaf as a global array replicated on all devices (the arguments shared by a
    sharded batch, e.g. LSTM weights). Under ``jax.distributed`` the processes must hold
    equal values: ``sync_from_first_process`` makes them so."""
    if len(jax.devices()) == 1:
        return tree
    return _place(tree, jax.sharding.PartitionSpec())


def sync_from_first_process(tree, what="LSTM"):
    """Under ``jax.distributed``, process 0's values of ``tree`` on every process (one
    process's floating-point results may differ from another's on other hardware, and a
    sharded batch needs one set of weights). The structure (leaf shapes) must agree: it
    is checked, and a mismatch names the fix."""
    if jax.process_count() == 1 or tree is None:
        return tree
    from jax.experimental import multihost_utils

    leaves, treedef = jax.tree.flatten(tree)
    desc = repr((str(treedef), [(l.shape, str(l.dtype)) for l in leaves]))
    sig = np.array([zlib.crc32(desc.encode())], np.int64)
    sigs = np.asarray(multihost_utils.process_allgather(sig))
    if not np.all(sigs == sigs.flat[0]):
        raise RuntimeError(f"the processes built {what}s of different shapes; run with "
                           "--pretrained under jax.distributed")
    leaves = multihost_utils.broadcast_one_to_all([np.asarray(l) for l in leaves])
    return jax.tree.unflatten(treedef, [np.asarray(l) for l in leaves])


def to_host(tree):
    """A (possibly sharded, possibly multi-host) result as NumPy arrays, whole on every
    process (``process_allgather`` when other hosts hold shards)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)
