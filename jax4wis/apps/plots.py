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


def _save(plt, fig, out_dir, name):
    """Lay out, write ``out_dir/name`` at 110 dpi, and free the figure."""
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, name), dpi=110)
    plt.close(fig)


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
    _save(plt, fig, out_dir, "overview.png")

    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for k, (key, lab) in enumerate((("out_fz", "wheel load Fz"), ("out_fx", "longitudinal Fx"),
                                    ("out_fy", "lateral Fy"))):
        ax[k].plot(t, a[key] / 1000.0)
        ax[k].set(ylabel=f"{lab} [kN]")
        ax[k].grid(alpha=0.3)
    ax[0].legend(WHEELS, fontsize=8, ncol=4)
    ax[-1].set(xlabel="t [s]")
    ax[0].set_title("wheel loads and tire forces (wheel frame)")
    _save(plt, fig, out_dir, "wheels.png")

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
    _save(plt, fig, out_dir, "path.png")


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
    _save(plt, fig, out_dir, "path.png")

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
    _save(plt, fig, out_dir, "controls.png")

    fig, ax = plt.subplots(figsize=(5, 4.5))
    beta = g["beta"]
    ax.plot(units.to_deg(beta), units.to_deg(np.gradient(beta, t[1] - t[0])))
    ax.set(xlabel="beta [deg]", ylabel="d beta / dt [deg/s]", title="side-slip phase portrait")
    ax.grid(alpha=0.3)
    _save(plt, fig, out_dir, "phase.png")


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
    _save(plt, fig, out_dir, name)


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
    _save(plt, fig, out_dir, "sweep.png")


def _g(log, dt=0.01):
    g = {k: np.asarray(v) for k, v in log._asdict().items()}
    g["t_s"] = np.arange(1, len(g["x"]) + 1) * dt
    return g


def reproduce_figures(traj, res, out_dir):
    """The paper's Figs. 8-12, 16-17 from ``reproduce`` runs, plus sweep distributions."""
    from jax4wis import metrics, scenarios

    plt = _plt()
    scen = scenarios.paper_scenario(planner=res.get("config", {}).get("planner", "nominal"))
    x_ref, y_ref = metrics.reference_path(scen.scene, float(scen.speed), 12.0)
    gs = {k: _g(v) for k, v in traj.items()}
    for est, name in (("ekf", "fig08_ekf_forces.png"), ("ekf-mf", "fig08b_ekf_mf_forces.png"),
                      ("lstm", "fig09_lstm_forces.png")):
        if f"4wisd-dyc/{est}" in gs:
            forces(gs[f"4wisd-dyc/{est}"], out_dir, est, name)
    pair = [e for e in ("ekf", "lstm") if f"4wisd-dyc/{e}" in gs]
    if pair:
        fig, ax = plt.subplots(1, len(pair) + 1, figsize=(5 * (len(pair) + 1), 4))
        for i, e in enumerate(pair):
            g = gs[f"4wisd-dyc/{e}"]
            ax[i].plot(g["t_s"], units.to_deg(g["delta"]))
            ax[i].set(title=f"4WISD-DYC with {e.upper()}: steer", xlabel="t [s]",
                      ylabel="[deg]")
            ax[i].legend(WHEELS, fontsize=8)
            b = g["beta"]
            ax[-1].plot(units.to_deg(b), units.to_deg(np.gradient(b, 0.01)), label=e.upper())
        ax[-1].set(title="beta - beta-dot phase plane", xlabel="beta [deg]",
                   ylabel="beta-dot [deg/s]")
        ax[-1].legend(fontsize=8)
        for a in ax:
            a.grid(alpha=0.3)
        _save(plt, fig, out_dir, "fig10_steer_phase.png")
        fig, ax = plt.subplots(1, len(pair), figsize=(6 * len(pair), 4), squeeze=False)
        for i, e in enumerate(pair):
            g = gs[f"4wisd-dyc/{e}"]
            ax[0, i].plot(g["t_s"], g["torque"])
            ax[0, i].set(title=f"4WISD-DYC with {e.upper()}: wheel torques", xlabel="t [s]",
                         ylabel="[N m]")
            ax[0, i].legend(WHEELS, fontsize=8)
            ax[0, i].grid(alpha=0.3)
        _save(plt, fig, out_dir, "fig11_torques.png")
    fig, ax = plt.subplots(figsize=(11, 4))
    scene_panel(ax, scen.scene, scen.road, x_ref, y_ref)
    for k, g in gs.items():
        if k.startswith("4wisd-dyc/") and "noise" not in k:
            ax.plot(g["x"], g["y"], label=k)
    ax.set(xlabel="X [m]", ylabel="Y [m]", title="paper scene: 4WISD-DYC by estimator",
           xlim=(0, 230))
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    _save(plt, fig, out_dir, "fig12_paths.png")
    nc = res.get("noise_cases", {})
    if nc:
        fig, ax = plt.subplots(1, 2, figsize=(12, 4))
        chans = [f"{w}" for w in WHEELS]
        width = 0.2
        for j, kind in enumerate(("fx", "fy")):
            k = 0
            for est, cases in nc.items():
                for case, e in cases.items():
                    if f"relative_error_{kind}" in e:
                        v = [e[f"relative_error_{kind}"][w] for w in WHEELS]
                        ax[j].bar(np.arange(4) + (k - 1.5) * width, v, width,
                                  label=f"{est.upper()} {case}")
                    k += 1
            ax[j].set(xticks=range(4), xticklabels=chans, ylabel="relative error (eq. 58)",
                      title=f"{kind.upper()}: noise against noise-free")
            ax[j].legend(fontsize=8)
            ax[j].grid(alpha=0.3, axis="y")
        _save(plt, fig, out_dir, "fig16_noise_relative_error.png")
        fig, ax = plt.subplots(len(nc), 1, figsize=(11, 3.6 * len(nc)), squeeze=False)
        for i, est in enumerate(nc):
            a = ax[i, 0]
            scene_panel(a, scen.scene, scen.road, x_ref, y_ref)
            for suffix, lab in (("", "no noise"), ("/noise1", "case 1"), ("/noise2", "case 2")):
                g = gs.get(f"4wisd-dyc/{est}{suffix}")
                if g is not None:
                    a.plot(g["x"], g["y"], label=lab)
            a.set(title=f"4WISD-DYC with {est.upper()}: sensor-noise cases", xlabel="X [m]",
                  ylabel="Y [m]", xlim=(0, 230))
            a.legend(fontsize=7, ncol=4)
            a.grid(alpha=0.3)
        _save(plt, fig, out_dir, "fig17_noise_paths.png")
    sw = res.get("sweep", {})
    if sw and any(r["runs"] for r in sw.values()):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for est, s in sw.items():
            pts = [(r["scenario"]["mu_low"], r["metrics"]["max_departure_m"])
                   for r in s["runs"] if r["metrics"] is not None]
            if pts:
                p = np.array(pts)
                ax.scatter(p[:, 0], p[:, 1], s=10, label=est, alpha=0.7)
        ax.set(xlabel="low-mu value", ylabel="max departure [m]", yscale="log",
               title="sweep: departure by controller / estimator")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        _save(plt, fig, out_dir, "sweep_departure.png")
        fig, ax = plt.subplots(1, 2, figsize=(12, 4))
        for j, key in enumerate(("collision_rate", "left_road_rate")):
            for est, s in sw.items():
                b = s["summary"]["by_mu_low"]
                mids = [0.5 * sum(x["mu_low_range"]) for x in b if x[key] is not None]
                vals = [x[key] for x in b if x[key] is not None]
                ax[j].plot(mids, vals, "o-", label=est)
            ax[j].set(xlabel="low-mu value", ylabel=key.replace("_", " "), ylim=(-0.05, 1.05),
                      title=f"sweep: {key.replace('_', ' ')} against low mu")
            ax[j].legend(fontsize=8)
            ax[j].grid(alpha=0.3)
        _save(plt, fig, out_dir, "sweep_rates.png")
