"""Fig. 7-style figure of a run: objective per iteration, the best trial as a red star.

Uses matplotlib's Agg canvas directly (no pyplot, no global backend change).
"""

from __future__ import annotations

import os

import numpy as np


def plot_trials(trials, path, title="Bayesian optimisation", ylabel="objective",
                log_y=False):
    """Write a PNG of ``trials`` (a sequence of ``Trial``) to ``path``; returns path.

    Blue dots: objective per iteration (1-based); line: best so far; red star: the
    lowest value; grey crosses on the top edge: failed trials; a dashed line where the
    quasi-random initial design ends and GP-EI proposals begin.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    trials = list(trials)
    if not trials:
        raise ValueError("no trials to plot")
    it = np.array([t.index + 1 for t in trials])
    ok = np.array([t.status == "ok" for t in trials])
    val = np.array([t.value if t.status == "ok" else np.nan for t in trials], float)
    fig = Figure(figsize=(7, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(it[ok], val[ok], "o", ms=4, color="tab:blue", label="objective")
    if ok.any():
        best_so_far = np.fmin.accumulate(np.where(ok, val, np.inf))
        shown = np.isfinite(best_so_far)
        ax.step(it[shown], best_so_far[shown], where="post", color="tab:blue", lw=1,
                alpha=0.6, label="best so far")
        b = int(np.nanargmin(np.where(ok, val, np.nan)))
        ax.plot(it[b], val[b], "*", ms=16, color="red", mec="darkred",
                label=f"best {val[b]:.4g} (#{it[b]})")
    if (~ok).any():
        ax.plot(it[~ok], np.ones((~ok).sum()), "x", color="grey",
                transform=ax.get_xaxis_transform(), clip_on=False,
                label=f"failed ({(~ok).sum()})")
    phase = [getattr(t, "phase", None) for t in trials]
    if "initial" in phase and "gp" in phase:   # where the GP-EI proposals begin
        x0 = max(i for i, p in zip(it, phase) if p == "initial") + 0.5
        ax.axvline(x0, color="grey", ls="--", lw=0.8)
        ax.text(x0, 0.98, " GP-EI proposals", transform=ax.get_xaxis_transform(),
                va="top", ha="left", fontsize=8, color="grey")
        ax.text(x0, 0.98, "quasi-random ", transform=ax.get_xaxis_transform(),
                va="top", ha="right", fontsize=8, color="grey")
    if log_y:
        ax.set_yscale("log")
    ax.set(xlabel="iteration", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
