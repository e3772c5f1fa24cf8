"""Plots of an evaluation (matplotlib, Agg backend): trajectory over the track, errors with 3-sigma bounds."""

from __future__ import annotations

import math
from pathlib import Path

COLOURS = {"estimator": "tab:blue", "gnss_raw": "tab:orange", "ins_solution": "tab:green", "smoother": "tab:red"}
ERRORS = (("x", "east error [m]", 1.0, 0), ("y", "north error [m]", 1.0, 1), ("theta", "heading error [deg]",
          math.degrees(1.0), 2), ("vx", "v_x error [m/s]", 1.0, 3), ("vy", "v_y error [m/s]", 1.0, 4),
          ("r", "yaw rate error [deg/s]", math.degrees(1.0), 5))


def write_plots(report: dict, out_dir: str | Path) -> list[Path]:
    """trajectory.png and errors.png from evaluate(..., keep_series=True); returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tracks, series, truth = report["_tracks"], report["_series"], report["_truth"]
    paths = []

    fig, ax = plt.subplots(figsize=(8, 8))
    ax.plot(truth.x, truth.y, color="black", lw=2.5, alpha=0.35, label="truth")
    for name, tr in tracks.items():
        if "x" not in tr.states or name == "smoother":
            continue
        style = {"ls": "none", "marker": ".", "ms": 3} if name == "gnss_raw" else {"lw": 1.0}
        ax.plot(tr.states["x"], tr.states["y"], color=COLOURS.get(name), label=name, **style)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m] (enu, origin p_ref)")
    ax.set_ylabel("north [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("trajectory vs truth")
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(len(ERRORS), 1, figsize=(10, 2.2 * len(ERRORS)), sharex=True)
    t0 = series["estimator"]["stamps"][0] if len(series["estimator"]["stamps"]) else 0
    for ax, (name, label, scale, i) in zip(axes, ERRORS, strict=True):
        for src in ("gnss_raw", "ins_solution", "smoother", "estimator"):
            s = series.get(src)
            if s is None or name not in s:
                continue
            t = (s["stamps"] - t0) / 1e9
            ax.plot(t, s[name] * scale, color=COLOURS[src], lw=0.8, label=src,
                    alpha=1.0 if src == "estimator" else 0.6)
        est = series["estimator"]
        if "sigma3" in est:
            t = (est["stamps"] - t0) / 1e9
            b = est["sigma3"][:, i] * scale
            ax.fill_between(t, -b, b, color=COLOURS["estimator"], alpha=0.15, label="estimator 3 sigma")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=5)
    axes[-1].set_xlabel("time since scoring starts [s]")
    fig.suptitle("errors against truth")
    paths.append(out / "errors.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return paths


