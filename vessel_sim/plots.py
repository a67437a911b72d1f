"""``fleet-sim plot``: PNG figures like the chapter's Figs. 10.4-10.51 (needs matplotlib).

Systems: ``ship-ekf`` / ``ship-pf`` (dynamic positioning with the joint EKF or the particle
filter, Figs. 10.4-10.33), ``usv-hinf`` (estimation-based H-infinity control, Figs.
10.42-10.51), ``hovercraft-flat`` (flatness-based control with the DFNKF, Figs. 10.36-10.40).
Each writes: the x-y track against the reference, the states against their references, the
disturbance and its estimate, the control inputs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

SYSTEMS = ("ship-ekf", "ship-pf", "usv-hinf", "hovercraft-flat")


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("fleet-sim plot needs matplotlib: pip install -e '.[plots]'") from None
    return plt


def _save(fig: Any, out: Path, name: str) -> Path:
    path = out / name
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def plot(system: str, path: str, steps: int | None, out: Path, seed: int = 0) -> list[Path]:
    """Run ``system`` on reference ``path`` and write its figures into ``out``."""
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    tag = f"{system}_{path}"
    if system in ("ship-ekf", "ship-pf"):
        written = _plot_ship(plt, system, path, steps, out, seed, tag)
    elif system in ("usv-hinf", "hovercraft-flat"):
        written = _plot_usv(plt, system, path, steps, out, seed, tag)
    else:
        raise SystemExit(f"unknown system {system!r}; choose from {', '.join(SYSTEMS)}")
    plt.close("all")
    return written


def _plot_ship(
    plt: Any, system: str, path: str, steps: int | None, out: Path, seed: int, tag: str
) -> list[Path]:
    """The ship with its EKF or PF estimate: track, states, disturbance, inputs."""
    written: list[Path] = []
    from .positioning import PositioningConfig, simulate

    kind = "ekf" if system == "ship-ekf" else "pf"
    r = simulate(PositioningConfig(path=path, filter=kind, steps=steps or 1500, seed=seed))  # type: ignore[arg-type]
    t, names = r.t, ("x [m]", "y [m]", "psi [rad]")
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(r.eta_ref[:, 0], r.eta_ref[:, 1], "r", label="reference")
    ax.plot(r.eta[:, 0], r.eta[:, 1], "g", label="ship")
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.legend(), ax.axis("equal")
    written.append(_save(fig, out, f"{tag}_track.png"))
    fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for i, a in enumerate(axs):
        a.plot(t, r.eta_ref[:, i], "r", label="reference")
        a.plot(t, r.eta_hat[:, i], "g", label=f"{kind.upper()} estimate")
        a.set_ylabel(names[i])
    axs[0].legend(), axs[-1].set_xlabel("t [s]")
    written.append(_save(fig, out, f"{tag}_states.png"))
    fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for i, (a, n) in enumerate(zip(axs, ("d_x [N]", "d_y [N]", "d_psi [N m]"), strict=True)):
        a.plot(t, r.d[:, i], "r", label="real")
        a.plot(t, r.d_hat[:, i], "b", label="estimate")
        a.set_ylabel(n)
    axs[0].legend(), axs[-1].set_xlabel("t [s]")
    written.append(_save(fig, out, f"{tag}_disturbance.png"))
    fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for i, (a, n) in enumerate(zip(axs, ("tau_x [N]", "tau_y [N]", "tau_psi [N m]"), strict=True)):
        a.plot(t, r.tau[:, i], "k")
        a.set_ylabel(n)
    axs[-1].set_xlabel("t [s]")
    written.append(_save(fig, out, f"{tag}_inputs.png"))
    return written


def _plot_usv(
    plt: Any, system: str, path: str, steps: int | None, out: Path, seed: int, tag: str
) -> list[Path]:
    """The USV under H-infinity control or the hovercraft under flatness control."""
    written: list[Path] = []
    from .references import HOVERCRAFT_PATHS

    by_name = {p.name: p for p in HOVERCRAFT_PATHS}
    if path not in by_name:
        raise SystemExit(f"--path for {system}: one of {', '.join(by_name)}")
    fp = by_name[path]
    if system == "usv-hinf":
        from .usv_tracking import simulate_usv

        run = simulate_usv(fp, steps=steps or 1500, seed=seed)
        x, xr, tau, dt = run.x, run.x_ref, run.tau, 0.1
        est: Any = run.x_hat
        dist = None
    else:
        from .usv_tracking import simulate_flat

        fr = simulate_flat(fp, steps=steps or 15000, seed=seed)
        x, xr, tau, dt, est = fr.x, fr.x_ref, fr.tau, 0.01, None
        dist = (fr.d_flat, fr.d_hat)
    tt = np.arange(x.shape[0]) * dt
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(xr[:, 0], xr[:, 1], "r", label="reference")
    ax.plot(x[:, 0], x[:, 1], "b", label="vessel")
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.legend(), ax.axis("equal")
    written.append(_save(fig, out, f"{tag}_track.png"))
    names6 = ("x [m]", "y [m]", "psi [rad]", "u [m/s]", "v [m/s]", "r [rad/s]")
    fig, axs = plt.subplots(6, 1, figsize=(7, 10), sharex=True)
    for i, a in enumerate(axs):
        a.plot(tt, xr[:, i], "r")
        a.plot(tt, x[:, i], "b")
        if est is not None:
            a.plot(tt, est[:, i], "g")
        a.set_ylabel(names6[i])
    axs[-1].set_xlabel("t [s]")
    written.append(_save(fig, out, f"{tag}_states.png"))
    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, (a, n) in enumerate(zip(axs, ("tau_u [m/s^2]", "tau_r [rad/s^2]"), strict=True)):
        a.plot(tt, tau[:, i], "k")
        a.set_ylabel(n)
    axs[-1].set_xlabel("t [s]")
    written.append(_save(fig, out, f"{tag}_inputs.png"))
    if dist is not None:
        fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for i, a in enumerate(axs):
            a.plot(tt, dist[0][:, i], "r", label="real")
            a.plot(tt, dist[1][:, i], "b", label="DFNKF estimate")
            a.set_ylabel(f"d on {'xy'[i]}^(4) [m/s^4]")
        axs[0].legend(), axs[-1].set_xlabel("t [s]")
        written.append(_save(fig, out, f"{tag}_disturbance.png"))
    return written
