"""Figures for command-line runs (matplotlib, Agg backend; no display needed).

Plots convert to the units people read (deg, deg/s, g, kN) at this edge only.
"""

from __future__ import annotations

import os

import numpy as np

from jax4wis import units
from jax4wis.params import WHEELS


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def open_loop(a, road, out_dir, title=""):
    """Write overview.png, wheels.png and path.png from an open-loop trajectory dict."""
    plt = _plt()
    t = a["t_s"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    ax[0, 0].plot(t, units.to_deg(a["steer_cmd_rad"]), "--", lw=0.8)
    ax[0, 0].set_prop_cycle(None)
    ax[0, 0].plot(t, units.to_deg(a["state_delta"]))
    ax[0, 0].set(ylabel="road-wheel steer [deg]", title="steer (dashed: command)")
    ax[0, 0].legend(WHEELS, fontsize=8)
    ax[0, 1].plot(t, units.to_deg(a["state_r"]))
    ax[0, 1].set(ylabel="yaw rate [deg/s]", title="yaw rate")
    ax[1, 0].plot(t, a["out_ay"] / units.G, label="ay")
    ax[1, 0].plot(t, a["out_ax"] / units.G, label="ax")
    ax[1, 0].set(ylabel="acceleration [g]", xlabel="t [s]", title="accelerations")
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].plot(t, units.to_deg(a["state_roll"]), label="roll")
    ax[1, 1].plot(t, units.to_deg(a["state_pitch"]), label="pitch")
    ax[1, 1].set(ylabel="angle [deg]", xlabel="t [s]", title="roll and pitch")
    ax[1, 1].legend(fontsize=8)
    for x in ax.flat:
        x.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "overview.png"), dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for k, (key, lab) in enumerate((("out_fz", "wheel load Fz"), ("out_fx", "longitudinal Fx"),
                                    ("out_fy", "lateral Fy"))):
        ax[k].plot(t, a[key] / 1000.0)
        ax[k].set(ylabel=f"{lab} [kN]")
        ax[k].grid(alpha=0.3)
    ax[0].legend(WHEELS, fontsize=8, ncol=4)
    ax[-1].set(xlabel="t [s]")
    ax[0].set_title("wheel loads and tire forces (wheel frame)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "wheels.png"), dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 3.5))
    x, y = a["state_x"], a["state_y"]
    for k in range(np.size(road.patch_mu)):
        x0, x1 = float(np.ravel(road.patch_x0)[k]), float(np.ravel(road.patch_x1)[k])
        ax.axvspan(x0, x1, color="tab:blue", alpha=0.15,
                   label=f"mu {float(np.ravel(road.patch_mu)[k]):.2f}" if k == 0 else None)
    ax.plot(x, y, color="k")
    ax.set(xlabel="X [m]", ylabel="Y [m]", title=f"path (road mu {float(road.mu_base):.2f})")
    if np.size(road.patch_mu):
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "path.png"), dpi=110)
    plt.close(fig)


def scene_panel(ax, scene, road, x_ref, y_ref):
    """Draw the friction patches, the obstacle box, the road edges and the APF reference
    on a path axis (X [m] across, Y [m] up)."""
    plt = _plt()
    for k in range(np.size(road.patch_mu)):
        x0, x1 = float(np.ravel(road.patch_x0)[k]), float(np.ravel(road.patch_x1)[k])
        ax.axvspan(x0, x1, color="tab:blue", alpha=0.12,
                   label=f"mu {float(np.ravel(road.patch_mu)[k]):.2f}" if k == 0 else None)
    ox, oy = float(scene.obstacle_x), float(scene.obstacle_y)
    ol, ow = float(scene.obstacle_length), float(scene.obstacle_width)
    ax.add_patch(plt.Rectangle((ox - ol / 2, oy - ow / 2), ol, ow, color="tab:red", alpha=0.6,
                               label="obstacle"))
    for e in (float(scene.edge_right), float(scene.edge_left)):
        ax.axhline(e, color="k", lw=1.5)
    ax.plot(x_ref, y_ref, "--", color="tab:green", label="APF reference")


def closed_loop(g, scene, road, x_ref, y_ref, out_dir, title=""):
    """Figures of one closed-loop run: path, steer, torques, yaw rate, phase portrait, QP."""
    plt = _plt()
    t = g["t_s"]
    fig, ax = plt.subplots(figsize=(11, 3.8))
    scene_panel(ax, scene, road, x_ref, y_ref)
    ax.plot(g["x"], g["y"], color="k", label="car")
    ax.set(xlabel="X [m]", ylabel="Y [m]", title=title, xlim=(0, max(g["x"].max(), 1.0)))
    ax.legend(fontsize=8, ncol=4)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "path.png"), dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    ax[0, 0].plot(t, units.to_deg(g["delta"]))
    ax[0, 0].set(ylabel="steer [deg]", title="road-wheel steer")
    ax[0, 0].legend(WHEELS, fontsize=8)
    ax[0, 1].plot(t, g["torque"])
    ax[0, 1].set(ylabel="torque [N m]", title="in-wheel motor torques")
    ax[1, 0].plot(t, units.to_deg(g["r"]), label="yaw rate")
    ax[1, 0].plot(t, units.to_deg(g["r_des"]), "--", label="desired (DYC)")
    ax[1, 0].set(ylabel="[deg/s]", xlabel="t [s]", title="yaw rate")
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].plot(t, g["qp_iterations"], label="ADMM iterations (0: exact)")
    bad = g["qp_status"] != 1
    ax[1, 1].plot(t[bad], g["qp_iterations"][bad], "rx", label="not converged (input held)")
    ax[1, 1].set(xlabel="t [s]", title="MPC QP")
    ax[1, 1].legend(fontsize=8)
    for x in ax.flat:
        x.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "controls.png"), dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4.5))
    beta = g["beta"]
    ax.plot(units.to_deg(beta), units.to_deg(np.gradient(beta, t[1] - t[0])))
    ax.set(xlabel="beta [deg]", ylabel="d beta / dt [deg/s]", title="side-slip phase portrait")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "phase.png"), dpi=110)
    plt.close(fig)


def forces(g, out_dir, estimator="", name="forces.png"):
    """True against estimated tire forces per wheel (the paper's Figs. 8-9): Fx top row,
    Fy bottom row, FL FR RL RR left to right, with the RMSE of each panel."""
    plt = _plt()
    t = g["t_s"]
    fig, ax = plt.subplots(2, 4, figsize=(14, 6), sharex=True)
    for row, (kind, true, hat) in enumerate((("Fx", g["fx"], g["fx_hat"]),
                                             ("Fy", g["fy"], g["fy_hat"]))):
        for i, w in enumerate(WHEELS):
            a = ax[row, i]
            rmse = float(np.sqrt(np.mean((hat[:, i] - true[:, i]) ** 2)))
            a.plot(t, true[:, i], color="k", lw=1.2, label="true (plant)")
            a.plot(t, hat[:, i], color="tab:red", lw=0.9, label=f"estimated ({estimator})")
            a.set(title=f"{kind} {w}  RMSE {rmse:.0f} N", ylabel="[N]" if i == 0 else None)
            a.grid(alpha=0.3)
            if row == 1:
                a.set(xlabel="t [s]")
    ax[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, name), dpi=110)
    plt.close(fig)


def sweep(rows, out_dir):
    """Departure and outcome against the low-mu value of a scenario batch."""
    plt = _plt()
    mu = np.array([r["scenario"]["mu_low"] for r in rows])
    dep = np.array([r["metrics"]["max_departure_m"] for r in rows])
    bad = np.array([r["metrics"]["collision"] or r["metrics"]["left_road"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(mu[~bad], dep[~bad], s=14, label="on road, no collision")
    ax.scatter(mu[bad], dep[bad], s=14, color="tab:red", label="collision or left road")
    ax.set(xlabel="low-mu value", ylabel="max departure [m]", yscale="log",
           title="closed-loop sweep")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "sweep.png"), dpi=110)
    plt.close(fig)
