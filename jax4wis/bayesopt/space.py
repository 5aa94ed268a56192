"""Search spaces: continuous, log-scaled and integer dimensions, mapped to the unit cube.

The GP works on ``u`` in ``[0, 1]^D``; people and objectives see ``x`` (a dict of
floats and ints). Per dimension with bounds ``lo, hi``:

    Real, linear:      u = (x - lo) / (hi - lo)
    Real, log:         u = (ln x - ln lo) / (ln hi - ln lo)
    Integer, linear:   u = (k - lo + 1/2) / (hi - lo + 1)            (cell centres)
    Integer, log:      u = (ln k - ln(lo - 1/2)) / (ln(hi + 1/2) - ln(lo - 1/2))

An integer ``k`` owns the cell ``[k - 1/2, k + 1/2]`` (in log space for log integers),
so every integer gets a cell of the unit interval and the map back from ``u`` is a
rounding. Integers are proposed only at their centres (see ``snap``).
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np


def _check_name(name):
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a dimension name must be a Python identifier, got {name!r}")


def _check_number(name, what, v):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise ValueError(f"{name}: {what} must be a finite number, got {v!r}")


@dataclasses.dataclass(frozen=True)
class Real:
    """A continuous dimension.

    Attributes:
      name: identifier used as the key in proposed parameter dicts.
      lo, hi: bounds, ``lo < hi`` (both included).
      log: search ``ln x`` uniformly (needs ``lo > 0``), e.g. a learning rate.
    """

    name: str
    lo: float
    hi: float
    log: bool = False

    def __post_init__(self):
        _check_name(self.name)
        _check_number(self.name, "lo", self.lo)
        _check_number(self.name, "hi", self.hi)
        if not self.lo < self.hi:
            raise ValueError(f"{self.name}: need lo < hi, got [{self.lo}, {self.hi}]")
        if self.log and self.lo <= 0:
            raise ValueError(f"{self.name}: a log dimension needs lo > 0, got {self.lo}")
        object.__setattr__(self, "lo", float(self.lo))
        object.__setattr__(self, "hi", float(self.hi))


@dataclasses.dataclass(frozen=True)
class Integer:
    """An integer dimension ``lo, lo + 1, ..., hi`` (both included).

    Attributes:
      name: identifier used as the key in proposed parameter dicts.
      lo, hi: integer bounds, ``lo < hi``.
      log: cells of equal width in ``ln k`` (needs ``lo >= 1``).
    """

    name: str
    lo: int
    hi: int
    log: bool = False

    def __post_init__(self):
        _check_name(self.name)
        for what, v in (("lo", self.lo), ("hi", self.hi)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                if isinstance(v, numbers.Real) and float(v).is_integer():
                    raise ValueError(f"{self.name}: {what} of an Integer must be an int, "
                                     f"got the float {v!r} (write {int(v)})")
                raise ValueError(f"{self.name}: {what} of an Integer must be an int, "
                                 f"got {v!r}")
        if not self.lo < self.hi:
            raise ValueError(f"{self.name}: need lo < hi, got [{self.lo}, {self.hi}] "
                             "(a fixed value is not a search dimension)")
        if self.log and self.lo < 1:
            raise ValueError(f"{self.name}: a log Integer needs lo >= 1, got {self.lo}")
        object.__setattr__(self, "lo", int(self.lo))
        object.__setattr__(self, "hi", int(self.hi))

    @property
    def n_values(self) -> int:
        return self.hi - self.lo + 1


def _edges(d):
    """(a, b): the dimension spans [a, b] in the (log-)coordinate that u is linear in."""
    if isinstance(d, Real):
        return (math.log(d.lo), math.log(d.hi)) if d.log else (d.lo, d.hi)
    if d.log:
        return math.log(d.lo - 0.5), math.log(d.hi + 0.5)
    return d.lo - 0.5, d.hi + 0.5


@dataclasses.dataclass(frozen=True)
class Space:
    """An ordered, named list of dimensions (hashable: usable as a static jit argument).

    Attributes:
      dims: tuple of ``Real`` / ``Integer``; order fixes the columns of ``u``.
    """

    dims: tuple

    def __post_init__(self):
        dims = tuple(self.dims)
        if not dims:
            raise ValueError("a Space needs at least one dimension")
        for d in dims:
            if not isinstance(d, (Real, Integer)):
                raise ValueError(f"dimensions must be Real or Integer, got {d!r}")
        names = [d.name for d in dims]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate dimension names: {dup}")
        object.__setattr__(self, "dims", dims)

    # ---- static descriptions used inside jit (NumPy constants) ----
    @property
    def names(self) -> tuple:
        return tuple(d.name for d in self.dims)

    @property
    def ndim(self) -> int:
        return len(self.dims)

    @property
    def is_int(self) -> np.ndarray:
        """(D,) bool: which columns are integers."""
        return np.array([isinstance(d, Integer) for d in self.dims])

    @property
    def int_index(self) -> tuple:
        return tuple(int(i) for i in np.flatnonzero(self.is_int))

    def describe(self) -> list:
        """JSON-able list of the dimensions (written in run logs, checked on resume)."""
        return [{"type": type(d).__name__, **dataclasses.asdict(d)} for d in self.dims]

    # ---- maps ----
    def to_unit(self, params: dict) -> np.ndarray:
        """(D,) float64 u in [0, 1] from a params dict; refuses values off the space."""
        if not isinstance(params, dict):
            raise ValueError(f"params must be a dict, got {type(params).__name__}")
        missing = [n for n in self.names if n not in params]
        extra = [n for n in params if n not in self.names]
        if missing or extra:
            raise ValueError(f"params do not match the space: missing {missing}, "
                             f"unknown {extra}")
        u = np.empty(self.ndim)
        for i, d in enumerate(self.dims):
            v = params[d.name]
            if isinstance(d, Integer):
                if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                    if not (isinstance(v, numbers.Real) and float(v).is_integer()):
                        raise ValueError(f"{d.name}: integer dimension got {v!r}")
                v = int(v)
            elif isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise ValueError(f"{d.name}: real dimension got {v!r}")
            if not (d.lo <= v <= d.hi):
                raise ValueError(f"{d.name}={v!r} outside [{d.lo}, {d.hi}]")
            a, b = _edges(d)
            t = math.log(v) if d.log else float(v)
            u[i] = min(max((t - a) / (b - a), 0.0), 1.0)
        return u

    def from_unit(self, u) -> dict:
        """Params dict from (D,) u (clipped to [0, 1]); integers come back as int."""
        u = np.asarray(u, np.float64).reshape(-1)
        if u.shape != (self.ndim,):
            raise ValueError(f"u must have shape ({self.ndim},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"u must be finite, got {u}")
        out = {}
        for ui, d in zip(np.clip(u, 0.0, 1.0), self.dims):
            a, b = _edges(d)
            t = a + float(ui) * (b - a)
            v = math.exp(t) if d.log else t
            if isinstance(d, Integer):
                out[d.name] = int(min(max(round(v), d.lo), d.hi))
            else:
                out[d.name] = float(min(max(v, d.lo), d.hi))
        return out

    def snap(self, u: np.ndarray) -> np.ndarray:
        """(..., D) u with integer columns moved to their cell centres (NumPy)."""
        u = np.array(u, np.float64)
        for i in self.int_index:
            a, b, lo, hi, lg = self._int_consts(i)
            k = np.clip(np.round(np.exp(a + u[..., i] * (b - a)) if lg
                                 else a + u[..., i] * (b - a)), lo, hi)
            u[..., i] = ((np.log(k) if lg else k) - a) / (b - a)
        return u

    def _int_consts(self, i):
        d = self.dims[i]
        a, b = _edges(d)
        return a, b, d.lo, d.hi, d.log
