"""Coverage: where training samples lie in the duty plane and against P_eff, beside the test sets.

A *sample set* is anything with ``pcsv_duty``, ``sol_duty`` and ``p_eff`` arrays
(a :class:`rig.ident.dataset.Record`, a :class:`rig.plant.SimResult`, or a
mapping with those keys). :func:`coverage_fraction` is the share of a test
set's samples whose duty-plane cell holds training samples;
:func:`coverage_figure` draws the training density and each test set.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rig.profiles import PCSV_RANGE, SOL_RANGE

#: Duty-plane cells (PCSV %, SOL %) over the working ranges, and the fewest training
#: samples (10 ms each) that make a cell count as covered.
CELL = (1.0, 4.0)
MIN_SAMPLES = 5
#: Points drawn per test set (evenly spaced samples), to keep the figure small.
POINTS = 300


def _arrays(samples: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(samples, Mapping):
        get = samples.__getitem__
    else:

        def get(name: str) -> Any:
            return getattr(samples, name)

    return tuple(
        np.asarray(get(k), dtype=float).ravel() for k in ("pcsv_duty", "sol_duty", "p_eff")
    )  # type: ignore[return-value]


def _edges() -> tuple[np.ndarray, np.ndarray]:
    return (
        np.arange(PCSV_RANGE[0], PCSV_RANGE[1] + CELL[0], CELL[0]),
        np.arange(SOL_RANGE[0], SOL_RANGE[1] + CELL[1], CELL[1]),
    )


def _cells(pcsv: np.ndarray, sol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ep, es = _edges()
    i = np.clip(np.searchsorted(ep, pcsv, side="right") - 1, 0, len(ep) - 2)
    j = np.clip(np.searchsorted(es, sol, side="right") - 1, 0, len(es) - 2)
    return i, j


def _training_counts(training: Mapping[str, Any]) -> np.ndarray:
    ep, es = _edges()
    counts = np.zeros((len(ep) - 1, len(es) - 1), dtype=int)
    for samples in training.values():
        pcsv, sol, _ = _arrays(samples)
        i, j = _cells(pcsv, sol)
        np.add.at(counts, (i, j), 1)
    return counts


def coverage_fraction(training: Mapping[str, Any], samples: Any) -> float:
    """Share (0..1) of ``samples`` whose duty-plane cell (:data:`CELL`) holds at least
    :data:`MIN_SAMPLES` samples of the ``training`` sets."""
    counts = _training_counts(training)
    pcsv, sol, _ = _arrays(samples)
    i, j = _cells(pcsv, sol)
    return float(np.mean(counts[i, j] >= MIN_SAMPLES))


def coverage_figure(
    training: Mapping[str, Any],
    tests: Mapping[str, Any],
    path: str | Path,
    title: str = "coverage",
    dpi: int = 72,
) -> Path:
    """PNG at ``path``: training density (grey) and each test set (colour) in PCSV x SOL,
    SOL x P_eff and PCSV x P_eff; the legend gives each test set's duty-plane coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [_arrays(s) for s in training.values()]
    tp, ts, te = (np.concatenate([a[k] for a in train]) for k in range(3))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6))
    pairs = (
        ((tp, ts), "PCSV duty (%)", "SOL duty (%)", (0, 1)),
        ((ts, te), "SOL duty (%)", "P_eff (bar)", (1, 2)),
        ((tp, te), "PCSV duty (%)", "P_eff (bar)", (0, 2)),
    )
    colours = plt.get_cmap("tab20")
    for ax, ((x, y), xlabel, ylabel, _) in zip(axes, pairs, strict=True):
        ax.hist2d(x, y, bins=(40, 40), cmap="Greys", cmin=1, norm=matplotlib.colors.LogNorm())
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for n, (name, samples) in enumerate(tests.items()):
        arrays = _arrays(samples)
        pick = np.linspace(0, len(arrays[0]) - 1, min(POINTS, len(arrays[0]))).astype(int)
        share = coverage_fraction(training, samples)
        for ax, (_, _, _, (a, b)) in zip(axes, pairs, strict=True):
            ax.scatter(
                arrays[a][pick],
                arrays[b][pick],
                s=3,
                marker="os^v"[n // 10 % 4],
                color=colours((2 * n + n // 10) % 20),  # dark shades first
                alpha=0.6,
                label=f"{name} ({100 * share:.0f} %)" if ax is axes[0] else None,
                rasterized=True,
            )
    axes[0].set_title(f"(a) duty plane; grey: training ({', '.join(training)})", fontsize=9)
    axes[1].set_title("(b) SOL duty and P_eff", fontsize=9)
    axes[2].set_title("(c) PCSV duty and P_eff", fontsize=9)
    fig.legend(
        loc="center right",
        fontsize=7,
        title=f"{title}: share of samples in\ntrained cells ({CELL[0]:g} x {CELL[1]:g} %)",
        title_fontsize=7,
        markerscale=3,
    )
    fig.tight_layout(rect=(0, 0, 0.83, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def suite_samples(duration: float = 30.0, seed: int = 0, run_seed: int = 0) -> dict[str, Any]:
    """``{"suite <family>": SimResult}``: every suite family (at suite seed ``run_seed``) run
    offline on the shipped unit at 40 C, plant noise seed ``seed``; for :func:`coverage_figure`."""
    from rig.plant import simulate
    from rig.suite.families import FAMILIES

    return {
        f"suite {name}": simulate(family.profile(duration, run_seed), seed=seed)
        for name, family in FAMILIES.items()
    }


def preset_coverage_figure(
    path: str | Path, duration: float = 30.0, seed: int = 0, dpi: int = 72
) -> Path:
    """:func:`coverage_figure` of the shipped training presets against the validations and
    every suite family, all run offline on the shipped unit at 40 C (plant noise seed ``seed``)."""
    from rig.plant import simulate
    from rig.profiles import PRESETS
    from rig.suite.families import preset_profile

    training = {
        name: simulate(preset_profile(name), seed=seed) for name in PRESETS if name.endswith("-id")
    }
    tests = {
        name: simulate(preset_profile(name), seed=seed)
        for name in PRESETS
        if not name.endswith("-id")
    }
    tests.update(suite_samples(duration, seed))
    return coverage_figure(training, tests, path, title="validations and suite", dpi=dpi)
