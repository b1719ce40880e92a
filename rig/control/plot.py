"""Figures like the paper's: request, pressure and duties over time, one column per run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rig.control.loop import ControlRun


def plot_runs(runs: Sequence[ControlRun], path: str | Path, title: str | None = None) -> Path:
    """Write a PNG: per run, request and measured (and fed-back) P_eff above, duties below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(
        2, len(runs), figsize=(5.5 * len(runs), 6), sharex="col", squeeze=False
    )
    for col, run in enumerate(runs):
        t = run.reference.t
        top, bottom = axes[0][col], axes[1][col]
        top.plot(t, run.p_ref, "k--", lw=1.2, label="request")
        top.plot(t, run.p_meas, "C0", lw=1.0, label="P_eff measured")
        if run.feedback == "observer":
            top.plot(t, run.p_feedback, "C2", lw=0.8, label="P_eff virtual sensor")
        if run.failsafe.any():
            top.fill_between(
                t, -2, 8, where=run.failsafe, color="C3", alpha=0.15, label="safe duty"
            )
        top.set_title(f"{run.controller}, {run.feedback} feedback ({run.reference.name})")
        top.set_ylabel("pressure (bar)")
        top.set_ylim(-2.2, 8)
        top.grid(alpha=0.3)
        top.legend(loc="upper right", fontsize=8)
        bottom.plot(t, run.sol, "C1", lw=1.0, label="SOL duty")
        bottom.plot(t, run.pcsv, "C4", lw=1.0, label="PCSV duty")
        bottom.set_ylabel("duty (%)")
        bottom.set_xlabel("time (s)")
        bottom.set_ylim(-2, 102)
        bottom.grid(alpha=0.3)
        bottom.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
