"""Figures for command-line runs (matplotlib, Agg backend; no display needed).

Plots convert to the units people read (deg, deg/s, g, kN) at this edge only. One style
everywhere: a colour per estimator (``EST_COLOR``), per wheel (``WHEEL_STYLE``) and per
noise case (``CASES``); the true plant signal solid black, references and desired
signals black dashed; legends outside the axes. A run frozen off the road
(``closed_loop.Log.off_road``, ``LoopConfig.stop_off_road``) is drawn up to its stop,
the stop marked (dotted line, "x" on paths) and the frozen stretch shaded; its force
RMSEs are over the steps before the stop, as ``metrics.compute``'s.
"""

from __future__ import annotations

import math
import os
import textwrap

import numpy as np

from jax4wis import units
from jax4wis.params import WHEELS

#: one colour per estimator, in every figure
EST_COLOR = {"oracle": "tab:purple", "none": "tab:brown", "ekf": "tab:blue",
             "ekf-mf": "tab:cyan", "lstm": "tab:orange"}
EST_ORDER = ("ekf", "ekf-mf", "lstm", "none", "oracle")
CTRL_ORDER = ("4wisd-dyc", "4wis", "fws")
#: the controller of a sweep key: its marker (scatter) and hatch (bars)
CTRL_MARKER = {"4wisd-dyc": "o", "4wis": "s", "fws": "^"}
CTRL_HATCH = {"4wisd-dyc": "", "4wis": "//", "fws": ".."}
WHEEL_STYLE = {"FL": ("#1b9e77", "-"), "FR": ("#d95f02", "--"), "RL": ("#7570b3", "-."),
               "RR": ("#e7298a", ":")}
REF = {"color": "k", "ls": (0, (6, 3)), "lw": 1.3}    # reference, desired
TRUE = {"color": "k", "lw": 1.2}                       # the plant's true signal
#: noise cases: key suffix, label, line style, tint of the estimator colour (< 0 darker)
CASES = (("", "no noise", "-", 0.0), ("/noise1", "noise case 1", "--", -0.4),
         ("/noise2", "noise case 2", "-.", 0.45))
STOP_LABEL = "left road: run stopped, frozen after"
STOP_MARK = "x: where the run left the road (stopped)"
DT = 0.01      # [s] the closed loop's log period (``reproduce.CONTROL_DT``)
MAX_POINTS = 2000  # time series longer than this are drawn every k-th step


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fig(plt, *shape, **kw):
    return plt.subplots(*shape, **kw)


def _save(plt, fig, out_dir, name):
    """Lay out (``_layout``), write ``out_dir/name`` at 110 dpi, free the figure, return
    ``name``."""
    _layout(fig)
    fig.savefig(os.path.join(out_dir, name), dpi=110)
    plt.close(fig)
    return name


CHAR_IN = 0.056    # [in] mean width of a character at font size 8
LINE_IN = 0.2      # [in] height of a text line at font size 8-10


def _layout(fig):
    """Margins and gaps in inches from the figure's texts: room for legends outside the
    axes, tick and axis labels, titles (wrapped to their width). Measured: a constrained
    layout doubled the time of a 2 x 4 figure (it renders every tick label twice)."""
    w, h = fig.get_size_inches()
    axes = [a for a in fig.axes if a.get_subplotspec() is not None]
    nr, nc = axes[0].get_subplotspec().get_gridspec().get_geometry()
    right, wgap = 0.3, 1.0
    for a in axes:
        leg = a.get_legend()
        if leg is not None:
            need = 0.75 + CHAR_IN * max(len(t.get_text()) for t in leg.get_texts())
            if a.get_subplotspec().is_last_col():
                right = max(right, need)
            else:
                wgap = max(wgap, 1.0 + need)
    aw = max((w - 1.0 - right - (nc - 1) * wgap) / nc, 0.5)
    lines = max([_wrap(a.title, aw) for a in axes] + [0])
    title = 0.1 + 0.24 * lines
    sup = 0.0 if fig._suptitle is None else 0.26 * _wrap(fig._suptitle, w - 0.4)
    top = title + 0.1 + sup
    bottom = 0.65 + sum(0.1 + LINE_IN * math.ceil(len(g.get_texts()) / g._ncols)
                        for g in fig.legends)
    inner = any(a.get_xlabel() or len(a.get_shared_x_axes().get_siblings(a)) == 1
                for a in axes if not a.get_subplotspec().is_last_row())
    hgap = title + (0.6 if inner else 0.1)
    ah = max((h - top - bottom - (nr - 1) * hgap) / nr, 0.5)
    fig.subplots_adjust(left=1.0 / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wgap / aw, hspace=hgap / ah)


def _wrap(text, width_in):
    """Wrap a Text to ``width_in`` inches (by its font size); its number of lines."""
    s = text.get_text()
    if not s:
        return 0
    chars = max(20, int(width_in / (CHAR_IN * text.get_fontsize() / 8.0)))
    s = "\n".join(textwrap.fill(p, chars) for p in s.split("\n"))
    text.set_text(s)
    return s.count("\n") + 1


def _legend(ax, **kw):
    """A legend beside the axes, never over the data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), borderaxespad=0, fontsize=8, **kw)


def _fig_legend(fig, axes):
    """One legend below the figure from the labelled artists of all ``axes``, as many
    columns as its width holds."""
    seen = {}
    for a in np.ravel(axes):
        for hd, lab in zip(*a.get_legend_handles_labels()):
            seen.setdefault(lab, hd)
    if seen:
        col_in = 0.75 + CHAR_IN * max(len(t) for t in seen)
        ncol = max(1, min(len(seen), int(fig.get_size_inches()[0] // col_in)))
        fig.legend(list(seen.values()), list(seen), loc="lower center",
                   bbox_to_anchor=(0.5, 0.0), ncol=ncol, fontsize=8, frameon=False)


def _tint(color, f):
    """``color`` mixed with white (f > 0) or black (f < 0) by |f|."""
    from matplotlib.colors import to_rgb

    c = np.asarray(to_rgb(color))
    return tuple(c + (1.0 - c) * f if f >= 0 else c * (1.0 + f))


# ---- runs: stop, RMSE, intervals ------------------------------------------------------

def stop_index(off_road):
    """The first step frozen off the road (``Log.off_road``), or None."""
    if off_road is None:
        return None
    hit = np.flatnonzero(np.asarray(off_road, bool))
    return int(hit[0]) if hit.size else None


def rmse_before_stop(true, hat, off_road=None):
    """RMSE per column over the steps not frozen off the road (as ``metrics.compute``)."""
    err = np.asarray(hat, np.float64) - np.asarray(true, np.float64)
    if off_road is not None:
        err = err[~np.asarray(off_road, bool)]
    return np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(err.shape[1:], np.nan)


def wilson(k, n, z=1.96):
    """The Wilson score interval (lo, hi) of a rate k/n (z = 1.96: 95 %); NaNs for n = 0."""
    if n == 0:
        return math.nan, math.nan
    p, d = k / n, 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def _n_live(g):
    k = stop_index(g.get("off_road"))
    return len(g["x"]) if k is None else k


def _ts(g, *keys):
    """t and ``keys`` of a run up to its stop, thinned to at most ``MAX_POINTS``."""
    n = _n_live(g)
    s = slice(0, n, max(1, n // MAX_POINTS + 1))
    return (g["t_s"][s],) + tuple(np.asarray(g[k])[s] for k in keys)


def _mark_stop(ax, g, color="k"):
    """Dotted line at a run's stop and the frozen stretch shaded; True if it stopped."""
    k = stop_index(g.get("off_road"))
    if k is None:
        return False
    t = g["t_s"]
    ax.axvline(t[k], color=color, ls=":", lw=1.4, label=STOP_LABEL)
    ax.axvspan(t[k], t[-1], color="0.88", lw=0, zorder=0, label="frozen stretch (not drawn)")
    return True


def _path(ax, g, color, label, ls="-", lw=1.4):
    """A run's path up to its stop, an "x" where it stopped."""
    n = _n_live(g)
    ax.plot(g["x"][:n], g["y"][:n], color=color, ls=ls, lw=lw, label=label)
    k = stop_index(g.get("off_road"))
    if k is not None:
        ax.plot(g["x"][k], g["y"][k], "x", color=color, ms=10, mew=2.5, label=STOP_MARK)


def _name(key):
    """"4wisd-dyc/ekf/noise1" -> "4WISD-DYC / EKF, noise case 1"."""
    parts = key.split("/")
    s = " / ".join(p.upper() for p in parts[:2])
    return s + (f", noise case {parts[2][-1]}" if len(parts) > 2 else "")


def _est(key):
    return key.split("/")[1] if "/" in key else key


def _order(keys):
    """Keys sorted by controller, then estimator (``CTRL_ORDER``, ``EST_ORDER``)."""
    def rank(k):
        c, e = (k.split("/") + [""])[:2]
        return (CTRL_ORDER.index(c) if c in CTRL_ORDER else 9,
                EST_ORDER.index(e) if e in EST_ORDER else 9, k)
    return sorted(keys, key=rank)


# ---- road panels ----------------------------------------------------------------------

def road_panel(ax, scene=None, road=None, obstacle=True):
    """Road edges, friction patches labelled with their mu, and the obstacle on a path
    axis (X [m] across, Y [m] up). ``scene`` None: the default ``apf.Scene()``'s edges."""
    plt = _plt()
    edge_label = "road edge"
    if scene is None:
        from jax4wis import apf

        scene, obstacle, edge_label = apf.Scene(), False, "road edge (default apf.Scene)"
    lo, hi = float(scene.edge_right), float(scene.edge_left)
    if road is not None:
        _patches(ax, road, lo, hi)
    if obstacle:
        ox, oy = float(scene.obstacle_x), float(scene.obstacle_y)
        ol, ow = float(scene.obstacle_length), float(scene.obstacle_width)
        ax.add_patch(plt.Rectangle((ox - ol / 2, oy - ow / 2), ol, ow, color="tab:red",
                                   alpha=0.7, lw=0, label="obstacle"))
        ax.annotate("obstacle", (ox, oy - ow / 2), (0, -4), textcoords="offset points",
                    ha="center", va="top", fontsize=8, color="tab:red")
    for e, lab in ((lo, edge_label), (hi, None)):
        ax.axhline(e, color="0.25", lw=2.2, label=lab)
    ax.set_ylim(lo - 0.9, hi + 0.9)


def _patches(ax, road, lo, hi):
    """The friction patches of ``road`` between the road edges, each labelled."""
    plt = _plt()
    mus = np.ravel(np.asarray(road.patch_mu, np.float64))
    x0, x1, y0, y1 = (np.ravel(np.asarray(v, np.float64)) if np.size(v) else np.full(mus.shape, d)
                      for v, d in ((road.patch_x0, 0.0), (road.patch_x1, 0.0),
                                   (road.patch_y0, lo), (road.patch_y1, hi)))
    base = float(np.asarray(road.mu_base))
    for k, mu in enumerate(mus):
        b, t = max(y0[k], lo), min(y1[k], hi)
        ax.add_patch(plt.Rectangle((x0[k], b), x1[k] - x0[k], t - b, color="#9ecae1",
                                   alpha=0.45, lw=0, label=None if k else
                                   f"low-mu patch (mu {base:.2f} elsewhere)"))
        ax.text(0.5 * (x0[k] + x1[k]), t - 0.15, f"mu {mu:.2f}", ha="center", va="top",
                fontsize=8, color="#08519c")


def scene_panel(ax, scene, road, x_ref, y_ref):
    """``road_panel`` and the APF reference (black dashed)."""
    road_panel(ax, scene, road)
    ax.plot(x_ref, y_ref, label="APF reference", **REF)


def _path_axes(ax, runs, title):
    """Labels, title and limits of a path axis: X from 0 past the farthest run, Y the
    road with its edges and every run up to its stop."""
    xy = [(g["x"][:max(_n_live(g), 1)], g["y"][:max(_n_live(g), 1)]) for g in runs]
    xmax = max([float(np.max(x)) for x, _ in xy] + [1.0])
    lo, hi = ax.get_ylim()
    lo = min([lo] + [float(np.min(y)) - 0.3 for _, y in xy])
    hi = max([hi] + [float(np.max(y)) + 0.3 for _, y in xy])
    ax.set(xlabel="X [m]", ylabel="Y [m]", title=title, xlim=(0, xmax * 1.02), ylim=(lo, hi))
    ax.grid(alpha=0.3)


# ---- single-run figures (``jax4wis open-loop`` and ``simulate``) -----------------------

def open_loop(a, road, out_dir, title="", scene=None):
    """Write overview.png, wheels.png and path.png from an open-loop trajectory dict;
    the path over ``scene``'s road edges (default: ``apf.Scene()``'s)."""
    plt = _plt()
    t = a["t_s"]
    fig, ax = _fig(plt, 2, 2, figsize=(11, 7), sharex=True)
    for i, w in enumerate(WHEELS):
        c, ls = WHEEL_STYLE[w]
        ax[0, 0].plot(t, units.to_deg(a["steer_cmd_rad"][:, i]), color=c, ls=":", lw=0.9)
        ax[0, 0].plot(t, units.to_deg(a["state_delta"][:, i]), color=c, ls=ls, label=w)
    ax[0, 0].set(ylabel="road-wheel steer [deg]", title="steer (dotted: command)")
    _legend(ax[0, 0])
    ax[0, 1].plot(t, units.to_deg(a["state_r"]), color="k")
    ax[0, 1].set(ylabel="yaw rate [deg/s]", title="yaw rate")
    ax[1, 0].plot(t, a["out_ay"] / units.G, label="ay")
    ax[1, 0].plot(t, a["out_ax"] / units.G, "--", label="ax")
    ax[1, 0].set(ylabel="acceleration [g]", xlabel="t [s]", title="accelerations")
    _legend(ax[1, 0])
    ax[1, 1].plot(t, units.to_deg(a["state_roll"]), label="roll")
    ax[1, 1].plot(t, units.to_deg(a["state_pitch"]), "--", label="pitch")
    ax[1, 1].set(ylabel="angle [deg]", xlabel="t [s]", title="roll and pitch")
    _legend(ax[1, 1])
    for x in ax.flat:
        x.grid(alpha=0.3)
    fig.suptitle(title)
    _save(plt, fig, out_dir, "overview.png")

    fig, ax = _fig(plt, 3, 1, figsize=(10, 9), sharex=True)
    for k, (key, lab) in enumerate((("out_fz", "Fz"), ("out_fx", "Fx"), ("out_fy", "Fy"))):
        for i, w in enumerate(WHEELS):
            c, ls = WHEEL_STYLE[w]
            ax[k].plot(t, a[key][:, i] / 1000.0, color=c, ls=ls, label=w)
        ax[k].set(ylabel=f"{lab} [kN]")
        ax[k].grid(alpha=0.3)
    ax[0].set_title(f"wheel loads Fz and tire forces Fx, Fy (wheel frame); {title}")
    ax[-1].set(xlabel="t [s]")
    fig.align_ylabels(ax)
    _fig_legend(fig, ax[:1])
    _save(plt, fig, out_dir, "wheels.png")

    fig, ax = _fig(plt, figsize=(11, 3.8))
    road_panel(ax, scene, road, obstacle=scene is not None)
    ax.plot(a["state_x"], a["state_y"], color="k", label="car")
    ax.set(xlabel="X [m]", ylabel="Y [m]", ylim=None,
           title=f"path (road mu {float(np.asarray(road.mu_base)):.2f}); {title}")
    ax.autoscale(axis="y")
    ax.grid(alpha=0.3)
    _legend(ax)
    _save(plt, fig, out_dir, "path.png")


def _qp_label(maxiter):
    return (f"ADMM iterations, both stages (hard rows, then soft rows; up to {maxiter} "
            "each); 0: unconstrained minimiser exact, no iterations")


def closed_loop(g, scene, road, x_ref, y_ref, out_dir, title="", qp_maxiter=None):
    """Figures of one closed-loop run (``title`` names it): path.png (road, reference,
    car), controls.png (steer, torques, yaw rate, MPC QP), phase.png (side slip)."""
    if qp_maxiter is None:
        from jax4wis.mpc import MPC_QP

        qp_maxiter = MPC_QP.maxiter
    plt = _plt()
    fig, ax = _fig(plt, figsize=(11, 3.8))
    scene_panel(ax, scene, road, x_ref, y_ref)
    _path(ax, g, "k", "car")
    _path_axes(ax, [g], title)
    _legend(ax)
    _save(plt, fig, out_dir, "path.png")

    fig, ax = _fig(plt, 2, 2, figsize=(12, 7.5), sharex=True)
    _wheels(ax[0, 0], g, "delta", units.to_deg)
    ax[0, 0].set(ylabel="road-wheel steer [deg]", title="road-wheel steer")
    _wheels(ax[0, 1], g, "torque", lambda v: v)
    ax[0, 1].set(ylabel="motor torque [N m]", title="in-wheel motor torques")
    t, r, r_des = _ts(g, "r", "r_des")
    ax[1, 0].plot(t, units.to_deg(r), color="k", label="yaw rate")
    ax[1, 0].plot(t, units.to_deg(r_des), label="desired (DYC)", **{**REF, "color": "tab:red"})
    ax[1, 0].set(ylabel="yaw rate [deg/s]", xlabel="t [s]", title="yaw rate")
    t, it, st = _ts(g, "qp_iterations", "qp_status")
    ax[1, 1].plot(t, it, color="tab:blue", lw=1.0, label="iterations")
    bad = st != 1
    ax[1, 1].plot(t[bad], it[bad], "rx", label="not converged (input held)")
    ax[1, 1].axhline(2 * qp_maxiter, color="0.4", ls=":", label=f"2 x maxiter = {2 * qp_maxiter}")
    ax[1, 1].set(xlabel="t [s]", ylabel="ADMM iterations [-]",
                 title="MPC QP: " + _qp_label(qp_maxiter))
    ax[1, 1].title.set_fontsize(8)
    for x in ax.flat:
        _mark_stop(x, g)
        x.grid(alpha=0.3)
    _fig_legend(fig, ax)
    fig.suptitle(title)
    _save(plt, fig, out_dir, "controls.png")

    fig, ax = _fig(plt, figsize=(5.5, 5))
    _phase(ax, g, "k")
    ax.set_title(f"side-slip phase portrait\n{title}", fontsize=9)
    _save(plt, fig, out_dir, "phase.png")


def _wheels(ax, g, key, conv):
    """A per-wheel signal up to the stop, one style per wheel."""
    t, v = _ts(g, key)
    for i, w in enumerate(WHEELS):
        c, ls = WHEEL_STYLE[w]
        ax.plot(t, conv(v[:, i]), color=c, ls=ls, lw=1.1, label=w)


def _phase(ax, g, color):
    """beta [deg] against d beta/dt [deg/s] over the steps before a stop (no derivative
    of a frozen state); start "o", end "x" if the run stopped."""
    n = _n_live(g)
    b = np.asarray(g["beta"][:n], np.float64)
    if n < 2:
        return
    db = np.gradient(b, g["t_s"][1] - g["t_s"][0])
    ax.plot(units.to_deg(b), units.to_deg(db), color=color, lw=1.0)
    ax.plot(units.to_deg(b[0]), units.to_deg(db[0]), "o", color="k", ms=5, label="start")
    if n < len(g["x"]):
        ax.plot(units.to_deg(b[-1]), units.to_deg(db[-1]), "x", color=color, ms=10, mew=2.5,
                label=STOP_MARK)
    ax.set(xlabel="side slip beta [deg]", ylabel="side-slip rate d beta/dt [deg/s]")
    ax.grid(alpha=0.3)


def _force_grid(plt, runs, suptitle, out_dir, name):
    """2 x 4 panels (Fx top, Fy bottom; FL FR RL RR) of true and estimated forces [kN] of
    ``runs`` [(g, label, colour, line style)]; each panel's title its RMSEs before a stop."""
    fig, ax = _fig(plt, 2, 4, figsize=(16, 7), sharex=True)
    for row, kind in enumerate(("fx", "fy")):
        for i, w in enumerate(WHEELS):
            a, rm, stopped = ax[row, i], [], False
            for j, (g, lab, color, ls) in enumerate(runs):
                t, f, fh = _ts(g, kind, kind + "_hat")
                true = TRUE if j == 0 else {"color": "0.4", "lw": 0.8}
                a.plot(t, f[:, i] / 1e3, ls=ls, zorder=3, **true,
                       label="true (plant)" if len(runs) == 1 else f"true ({lab})")
                a.plot(t, fh[:, i] / 1e3, color=color, ls=ls, lw=0.9,
                       label=f"estimated ({lab})")
                rm.append(rmse_before_stop(g[kind][:, i], g[kind + "_hat"][:, i],
                                           g.get("off_road")))
                stopped |= _mark_stop(a, g, color)
            what = "RMSE before stop" if stopped else "RMSE"
            a.set_title(f"{kind.capitalize()} {w}: {what} " + " / ".join(f"{v:.0f}" for v in rm)
                        + " N", fontsize=9)
            a.set(ylabel=f"{kind.capitalize()} {w} [kN]", xlabel="t [s]" if row else None)
            a.grid(alpha=0.3)
    fig.suptitle(suptitle)
    _fig_legend(fig, ax)
    return _save(plt, fig, out_dir, name)


def forces(g, out_dir, estimator="", name="forces.png", title=None):
    """True against estimated tire forces per wheel (the paper's Figs. 8-9): Fx top row,
    Fy bottom row, FL FR RL RR left to right, each panel with its RMSE (before a stop)."""
    plt = _plt()
    color = EST_COLOR.get(estimator.split(",")[0].strip(), "tab:red")
    return _force_grid(plt, [(g, estimator or "run", color, "-")],
                       title or f"true vs estimated tire forces: {estimator}", out_dir, name)


def sweep(rows, out_dir):
    """Departure and outcome against the low-mu value of a ``simulate`` scenario batch."""
    plt = _plt()
    mu = np.array([r["scenario"]["mu_low"] for r in rows])
    dep = np.array([r["metrics"]["max_departure_m"] for r in rows])
    col = np.array([r["metrics"]["collision"] for r in rows])
    left = np.array([r["metrics"]["left_road"] for r in rows])
    fig, ax = _fig(plt, figsize=(8, 4.5))
    ok = ~(col | left)
    ax.scatter(mu[ok], dep[ok], s=16, color="tab:blue", label="on road, no collision")
    ax.scatter(mu[col & ~left], dep[col & ~left], s=20, color="tab:red", marker="s",
               label="collision")
    ax.scatter(mu[left], dep[left], s=40, color="tab:red", marker="x",
               label="left road (departure capped at the stop)")
    ax.set(xlabel="low-mu value [-]", ylabel="max departure [m]", yscale="log",
           title="closed-loop sweep")
    _legend(ax)
    ax.grid(alpha=0.3)
    return _save(plt, fig, out_dir, "sweep.png")


def _g(log, dt=DT):
    g = {k: np.asarray(v) for k, v in log._asdict().items()}
    g["t_s"] = np.arange(1, len(g["x"]) + 1) * dt
    return g


# ---- the reproduce figures ------------------------------------------------------------

def _e(name, title, paper=""):
    return {"file": name, "title": title, "paper": paper}


def _pair(gs):
    """The estimators of Figs. 10-11: EKF and LSTM (the paper's), else what ran."""
    have = [e for e in EST_ORDER if f"4wisd-dyc/{e}" in gs]
    return [e for e in ("ekf", "lstm") if e in have] or have


def _fig_forces(plt, gs, out, scene_txt):
    figs = []
    for est, name, paper, extra in (
            ("ekf", "fig08_ekf_forces.png", "Fig. 8", ""),
            ("ekf-mf", "fig08b_ekf_mf_forces.png", "Fig. 8",
             " (our EKF with the Magic-Formula tire)"),
            ("lstm", "fig09_lstm_forces.png", "Fig. 9", "")):
        g = gs.get(f"4wisd-dyc/{est}")
        if g is None:
            continue
        t = f"4WISD-DYC / {est.upper()}{extra}: true vs estimated tire forces, {scene_txt}"
        figs.append(_e(_force_grid(plt, [(g, est.upper(), EST_COLOR[est], "-")], t, out, name),
                       t, paper))
    return figs


def _fig_steer_phase(plt, gs, out):
    pair = _pair(gs)
    if not pair:
        return []
    fig, ax = _fig(plt, 2, len(pair), figsize=(6.2 * len(pair), 8.5), squeeze=False)
    for i, e in enumerate(pair):
        g = gs[f"4wisd-dyc/{e}"]
        _wheels(ax[0, i], g, "delta", units.to_deg)
        _mark_stop(ax[0, i], g)
        ax[0, i].set(title=f"(a) 4WISD-DYC / {e.upper()}: road-wheel steer angles",
                     xlabel="t [s]", ylabel="steer angle [deg]")
        ax[0, i].grid(alpha=0.3)
        _phase(ax[1, i], g, EST_COLOR[e])
        ax[1, i].set_title(f"(b) 4WISD-DYC / {e.upper()}: side-slip phase plane")
    _fig_legend(fig, ax)
    t = ("road-wheel steer angles and side-slip phase plane (own axis scale per estimator), "
         + ", ".join(f"4WISD-DYC / {e.upper()}" for e in pair))
    return [_e(_save(plt, fig, out, "fig10_steer_phase.png"), t, "Fig. 10")]


def _fig_torques(plt, gs, out):
    pair = _pair(gs)
    if not pair:
        return []
    fig, ax = _fig(plt, 1, len(pair), figsize=(6.2 * len(pair), 4.5), squeeze=False)
    for i, e in enumerate(pair):
        g = gs[f"4wisd-dyc/{e}"]
        _wheels(ax[0, i], g, "torque", lambda v: v)
        _mark_stop(ax[0, i], g)
        ax[0, i].set(title=f"({'abcde'[i]}) 4WISD-DYC / {e.upper()}: wheel torques",
                     xlabel="t [s]", ylabel="motor torque [N m]")
        ax[0, i].grid(alpha=0.3)
    _fig_legend(fig, ax)
    t = "in-wheel motor torque of each wheel, " + ", ".join(f"4WISD-DYC / {e.upper()}"
                                                           for e in pair)
    return [_e(_save(plt, fig, out, "fig11_torques.png"), t, "Fig. 11")]


def _fig_paths(plt, gs, out, scen, ref, scene_txt):
    keys = [f"4wisd-dyc/{e}" for e in EST_ORDER if f"4wisd-dyc/{e}" in gs]
    if not keys:
        return []
    fig, ax = _fig(plt, figsize=(13, 4.5))
    scene_panel(ax, scen.scene, scen.road, *ref)
    for k in keys:
        _path(ax, gs[k], EST_COLOR[_est(k)], _name(k))
    t = f"paths of 4WISD-DYC by estimator with the APF reference, {scene_txt}"
    _path_axes(ax, [gs[k] for k in keys], t)
    _legend(ax)
    return [_e(_save(plt, fig, out, "fig12_paths.png"), t, "Fig. 12")]


def _fig_yaw_rate(plt, gs, out):
    keys = [f"4wisd-dyc/{e}" for e in EST_ORDER if f"4wisd-dyc/{e}" in gs]
    if not keys:
        return []
    fig, ax = _fig(plt, len(keys), 1, figsize=(11, 2.3 * len(keys) + 1), sharex=True,
                   squeeze=False)
    for a, k in zip(ax[:, 0], keys):
        t, r, rd = _ts(gs[k], "r", "r_des")
        a.plot(t, units.to_deg(r), color=EST_COLOR[_est(k)], lw=1.3, label=f"yaw rate ({_name(k)})")
        a.plot(t, units.to_deg(rd), label="desired yaw rate (DYC)", **REF)
        _mark_stop(a, gs[k])
        a.set(ylabel="yaw rate [deg/s]", title=f"{_name(k)}: yaw rate and DYC desired yaw rate")
        a.grid(alpha=0.3)
        _legend(a)
    ax[-1, 0].set(xlabel="t [s]")
    t = "true yaw rate vs the DYC's desired yaw rate, 4WISD-DYC by estimator"
    return [_e(_save(plt, fig, out, "yaw_rate.png"), t)]


def _noisy(gs):
    """Estimators with at least one noise run, in ``EST_ORDER``."""
    return [e for e in EST_ORDER if any(f"4wisd-dyc/{e}/noise{c}" in gs for c in (1, 2))]


def _fig_yaw_noise(plt, gs, out):
    ests = [e for e in ("ekf", "lstm") if e in _noisy(gs)] or _noisy(gs)[:2]
    if not ests:
        return []
    fig, ax = _fig(plt, 2, len(ests), figsize=(7 * len(ests), 7), sharex=True, squeeze=False)
    for row, case in enumerate((1, 2)):
        for i, e in enumerate(ests):
            a, g = ax[row, i], gs.get(f"4wisd-dyc/{e}/noise{case}")
            a.set(title=f"({'abcd'[2 * row + i]}) case {case}: the {e.upper()}'s yaw-rate "
                        f"sensor (4WISD-DYC / {e.upper()})",
                  xlabel="t [s]" if row else None, ylabel="yaw rate [deg/s]")
            a.grid(alpha=0.3)
            if g is None:
                a.text(0.5, 0.5, "no run", transform=a.transAxes, ha="center")
                continue
            t, rm, r = _ts(g, "r_meas", "r")
            # r_meas is read at the start of a step, r logged after it: one step apart
            a.plot(t - DT, units.to_deg(rm), color=_tint(EST_COLOR[e], 0.25), lw=0.6,
                   label="measured (with white Gaussian noise)")
            a.plot(t, units.to_deg(r), label="true yaw rate", **TRUE)
            _mark_stop(a, g)
    _fig_legend(fig, ax)
    t = "yaw-rate sensor signal contaminated by white Gaussian noise, cases 1 and 2"
    return [_e(_save(plt, fig, out, "fig13_yaw_rate_noise.png"), t, "Fig. 13")]


def _fig_forces_noise(plt, gs, out, scene_txt):
    figs = []
    for est, name, paper in (("ekf", "fig14_ekf_forces_noise.png", "Fig. 14"),
                             ("ekf-mf", "fig14b_ekf_mf_forces_noise.png", "Fig. 14"),
                             ("lstm", "fig15_lstm_forces_noise.png", "Fig. 15")):
        runs = [(gs[f"4wisd-dyc/{est}{suf}"], lab, _tint(EST_COLOR[est], f), ls)
                for suf, lab, ls, f in CASES if f"4wisd-dyc/{est}{suf}" in gs]
        if len(runs) < 2 or est not in _noisy(gs):
            continue
        t = (f"4WISD-DYC / {est.upper()}: true vs estimated tire forces under sensor noise "
             f"(RMSEs: {' / '.join(r[1] for r in runs)}), {scene_txt}")
        figs.append(_e(_force_grid(plt, runs, t, out, name), t, paper))
    return figs


def _fig_rel_error(plt, res, out):
    nc = res.get("noise_cases") or {}
    ests = [e for e in EST_ORDER if e in nc] + [e for e in nc if e not in EST_ORDER]
    cases = [c for c in ("case1", "case2")
             if any("relative_error_fx" in (nc[e].get(c) or {}) for e in ests)]
    if not cases:
        return []
    chans = [(k, w) for k in ("fx", "fy") for w in WHEELS]
    fig, ax = _fig(plt, 1, len(cases), figsize=(7 * len(cases), 4.5), squeeze=False)
    width = 0.8 / max(1, len(ests))
    for j, case in enumerate(cases):
        a = ax[0, j]
        for i, e in enumerate(ests):
            d = nc[e].get(case) or {}
            if "relative_error_fx" not in d:
                continue
            v = [d[f"relative_error_{k}"][w] for k, w in chans]
            a.bar(np.arange(8) + (i - (len(ests) - 1) / 2) * width, v, width,
                  color=EST_COLOR.get(e, "0.5"), label=e.upper() + _left_note(res, e, d))
        a.set(xticks=range(8), xticklabels=[f"{k.capitalize()} {w}" for k, w in chans],
              ylabel="relative error (eq. 58) [-]",
              title=f"({'ab'[j]}) {case[:-1]} {case[-1]}: |RMSE_noise - RMSE_0| / RMSE_0, "
                    "4WISD-DYC")
        a.grid(alpha=0.3, axis="y")
    _fig_legend(fig, ax)
    t = "relative error of the force RMSE to the noise-free run per wheel, cases 1 and 2"
    return [_e(_save(plt, fig, out, "fig16_noise_relative_error.png"), t, "Fig. 16")]


def _left_note(res, est, d):
    """" (left road: RMSE before stop)" when the noise run or its noise-free one stopped."""
    base = (res.get("paper_scene") or {}).get(f"4wisd-dyc/{est}") or {}
    m = d.get("metrics") or {}
    return " (left road: RMSE before stop)" if m.get("left_road") or base.get("left_road") else ""


def _fig_noise_paths(plt, gs, out, scen, ref):
    ests = [e for e in ("lstm", "ekf", "ekf-mf") if e in _noisy(gs)]
    if not ests:
        return []
    fig, ax = _fig(plt, len(ests), 1, figsize=(13, 3.9 * len(ests)), squeeze=False)
    for i, e in enumerate(ests):
        a, xs = ax[i, 0], []
        scene_panel(a, scen.scene, scen.road, *ref)
        for suf, lab, ls, f in CASES:
            g = gs.get(f"4wisd-dyc/{e}{suf}")
            if g is not None:
                _path(a, g, _tint(EST_COLOR[e], f), lab, ls)
                xs.append(g)
        _path_axes(a, xs, f"({'abc'[i]}) 4WISD-DYC / {e.upper()}: paths under sensor noise")
        _legend(a)
    t = "paths of 4WISD-DYC under the sensor-noise cases, " + ", ".join(e.upper() for e in ests)
    return [_e(_save(plt, fig, out, "fig17_noise_paths.png"), t, "Fig. 17")]


# ---- the sweep ------------------------------------------------------------------------

RATES = (("ok", "on road and no collision"), ("collision", "collision"),
         ("left_road", "left road"))


def _feasible(runs):
    """The runs of feasible scenes with finite metrics, and how many were feasible."""
    feas = [r for r in runs if (r.get("feasibility") or {}).get("feasible", True)]
    return [r for r in feas if r.get("metrics") is not None], len(feas)


def bin_counts(runs, field, bins):
    """Per bin (lo, hi) of ``scenario[field]`` (the last bin closed): n and the counts of
    each outcome of ``RATES`` over ``runs`` (each with metrics)."""
    out = []
    for j, (lo, hi) in enumerate(bins):
        sel = [r["metrics"] for r in runs if lo <= r["scenario"][field] < hi
               or (j == len(bins) - 1 and r["scenario"][field] == hi)]
        out.append({"n": len(sel), "collision": sum(bool(m["collision"]) for m in sel),
                    "left_road": sum(bool(m["left_road"]) for m in sel),
                    "ok": sum(not (m["collision"] or m["left_road"]) for m in sel)})
    return out


def _speed_bins(res, runs):
    rng = ((res.get("config") or {}).get("sweep_ranges") or {}).get("speed_kmh")
    if rng is None:
        v = [r["scenario"]["speed_kmh"] for r in runs] or [0.0, 1.0]
        rng = (min(v), max(v))
    e = np.linspace(float(rng[0]), float(rng[1]), 5)
    return list(zip(e[:-1], e[1:]))


def _style(key):
    c = key.split("/")[0]
    return EST_COLOR.get(_est(key), "0.5"), CTRL_HATCH.get(c, "xx"), CTRL_MARKER.get(c, "D")


def _fig_rates(plt, sw, field, bins, xlabel, out, name, what):
    keys = _order(sw)
    data = {k: _feasible(sw[k]["runs"]) for k in keys}
    fig, ax = _fig(plt, 3, 1, figsize=(min(18, max(10, 0.3 * len(bins) * len(keys) + 4)), 10),
                   sharex=True)
    width = 0.8 / len(keys)
    for row, (rk, rlab) in enumerate(RATES):
        a = ax[row]
        for i, k in enumerate(keys):
            cnt = bin_counts(data[k][0], field, bins)
            color, hatch, _ = _style(k)
            x = np.arange(len(bins)) + (i - (len(keys) - 1) / 2) * width
            p = np.array([c[rk] / c["n"] if c["n"] else np.nan for c in cnt])
            ci = np.array([wilson(c[rk], c["n"]) for c in cnt])
            a.bar(x, p, width, color=color, hatch=hatch, edgecolor="0.2", lw=0.4, label=_name(k))
            a.errorbar(x, p, yerr=np.abs(np.stack([p - ci[:, 0], ci[:, 1] - p])), fmt="none",
                       ecolor="k", elinewidth=0.8, capsize=2)
            for xi, c, top in zip(x, cnt, ci[:, 1]):
                a.text(xi, (0 if np.isnan(top) else top) + 0.02, f"{c[rk]}/{c['n']}",
                       rotation=90, ha="center", va="bottom", fontsize=7)
        a.set(ylabel=f"{rlab} rate [-]", ylim=(0, 1.4), yticks=np.linspace(0, 1, 6),
              title=f"{rlab} (bars: k/n, whiskers: 95 % Wilson interval)")
        a.grid(alpha=0.3, axis="y")
    ax[-1].set(xticks=range(len(bins)), xlabel=xlabel,
               xticklabels=[f"{lo:.3g}-{hi:.3g}" for lo, hi in bins])
    _legend(ax[0])
    n = ", ".join(f"{len(data[k][0])}/{data[k][1]}" for k in keys)
    fig.suptitle(f"sweep, feasible scenes only (finite/feasible per key: {n}): outcome rates "
                 f"by {what}")
    t = f"sweep outcome rates with counts and 95 % Wilson intervals by {what}, feasible scenes only"
    return _e(_save(plt, fig, out, name), t)


def _fig_departure(plt, sw, out):
    keys = _order(sw)
    fig, ax = _fig(plt, 1, 2, figsize=(14, 5), sharey=True)
    for k in keys:
        runs = _feasible(sw[k]["runs"])[0]
        color, _, marker = _style(k)
        for a, field in zip(ax, ("mu_low", "speed_kmh")):
            for left in (False, True):
                pts = [(r["scenario"][field], max(r["metrics"]["max_departure_m"], 1e-3))
                       for r in runs if bool(r["metrics"]["left_road"]) == left]
                if pts:
                    p = np.array(pts)
                    a.scatter(p[:, 0], p[:, 1], s=40 if left else 12, color=color,
                              marker="x" if left else marker, alpha=0.9 if left else 0.6,
                              label=f"{_name(k)}, left road (capped)" if left else _name(k))
    ax[0].set(xlabel="low-mu value [-]", ylabel="max departure from the reference [m]",
              yscale="log", title="by low-mu value")
    ax[1].set(xlabel="speed [km/h]", title="by speed")
    for a in ax:
        a.grid(alpha=0.3)
    _legend(ax[1])
    fig.suptitle("sweep, feasible scenes only: max departure; x: the run left the road and "
                 "stopped at the road edge, so its departure is capped there (a lower bound)",
                 fontsize=10)
    t = ("sweep max departure by low mu and speed, feasible scenes only; runs that left the "
         "road (x) stop at the edge, their departure capped")
    return _e(_save(plt, fig, out, "sweep_departure.png"), t)


def _fig_sweep(plt, res, out):
    sw = {k: s for k, s in (res.get("sweep") or {}).items() if s.get("runs")}
    if not any(_feasible(s["runs"])[0] for s in sw.values()):
        return []
    from jax4wis.apps.reproduce import MU_BINS

    runs = [r for s in sw.values() for r in s["runs"]]
    figs = []
    for field, bins, xlabel, name, what in (
            ("mu_low", MU_BINS, "low-mu value [-]", "sweep_rates.png", "low-mu bin"),
            ("speed_kmh", _speed_bins(res, runs), "speed [km/h]", "sweep_rates_speed.png",
             "speed bin")):
        figs.append(_fig_rates(plt, sw, field, bins, xlabel, out, name, what))
    figs.append(_fig_departure(plt, sw, out))
    return figs


def _scene_txt(scen):
    """"paper scene: 80 km/h, mu 0.85 -> 0.20 -> 0.85, obstacle at 60 m"."""
    base, mu = float(np.asarray(scen.road.mu_base)), np.ravel(np.asarray(scen.road.patch_mu))
    low = f" -> {float(mu[0]):.2f} -> {base:.2f}" if mu.size else ""
    v = getattr(scen, "speed", None)
    v = "" if v is None else f"{units.to_kmh(float(np.asarray(v))):.0f} km/h, "
    return (f"paper scene ({v}mu {base:.2f}{low}, obstacle at "
            f"{float(scen.scene.obstacle_x):g} m)")


def _paper_scene(res):
    """The paper scene of ``reproduce`` and its APF reference (a short JAX run)."""
    from jax4wis import metrics, scenarios
    from jax4wis.apps.reproduce import PLANNER

    cfg = res.get("config") or {}
    scen = scenarios.paper_scenario(planner=cfg.get("planner", PLANNER))
    return scen, metrics.reference_path(scen.scene, float(scen.speed),
                                        float(cfg.get("seconds", 10.0)))


def reproduce_figures(traj, res, out_dir, scen=None, ref=None):
    """The paper's Figs. 8-17 analogues from ``reproduce`` runs, plus the yaw-rate and
    sweep figures; a figure whose runs or results are missing is skipped.

    ``traj``: name ("4wisd-dyc/ekf", "4wisd-dyc/lstm/noise1", ...) -> ``closed_loop.Log``
    (NumPy, 0.01 s steps); ``res``: ``reproduce``'s results dict; ``scen`` (``.scene``,
    ``.road``) and ``ref`` ((x_ref, y_ref)): the scene the paths are drawn on, by default
    the paper scene of ``res["config"]["planner"]`` and its APF reference.
    Returns [{"file", "title", "paper"}] of the figures written, in reading order."""
    plt = _plt()
    gs = {k: _g(v) for k, v in traj.items()}
    if scen is None or ref is None:
        s, r = _paper_scene(res) if any(k.startswith("4wisd-dyc/") for k in gs) else (None, None)
        scen, ref = (s if scen is None else scen), (r if ref is None else ref)
    txt = _scene_txt(scen) if scen is not None else "paper scene"
    figs = _fig_forces(plt, gs, out_dir, txt)
    figs += _fig_steer_phase(plt, gs, out_dir) + _fig_torques(plt, gs, out_dir)
    if scen is not None:
        figs += _fig_paths(plt, gs, out_dir, scen, ref, txt)
    figs += _fig_yaw_rate(plt, gs, out_dir) + _fig_yaw_noise(plt, gs, out_dir)
    figs += _fig_forces_noise(plt, gs, out_dir, txt) + _fig_rel_error(plt, res, out_dir)
    if scen is not None:
        figs += _fig_noise_paths(plt, gs, out_dir, scen, ref)
    return figs + _fig_sweep(plt, res, out_dir)
