"""The Cascaded Tanks benchmark: its median ensemble, and free runs from measured outputs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from benchmark_scripts import load_benchmark

ct = load_benchmark("cascaded_tanks")


@pytest.fixture(scope="module")
def record():
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(1.0, 5.0, 20), 12)  # 240 samples, steps every 12
    y = np.empty_like(u)
    y[:2] = 3.0
    for k in range(2, len(u)):
        y[k] = 0.6 * y[k - 1] + 0.2 * y[k - 2] + 0.5 * np.sqrt(u[k - 1])
    return u, y + rng.normal(0.0, 0.01, len(u))


def test_median_ensemble_and_free_run_start_from_measured_outputs(record):
    u, y = record
    args = SimpleNamespace(na=2, nb=2, hidden=2, members=3, seed=0)
    cfgs = [ct.recipe_config(args, seed=s, lower=float(y.min()) - 1.0) for s in range(3)]
    members = []
    for cfg in cfgs:
        cfg.horizons, cfg.max_iter, cfg.sim_max_iter = (20,), 20, 5
        members.append(ct.train_narx(u, y, cfg, dt=4.0))
    ensemble = ct.MedianEnsemble(members)
    out = ct.free_run(ensemble, u, y)
    np.testing.assert_array_equal(out[: ct.INIT], y[: ct.INIT])
    start = ct.INIT - ensemble.n0
    runs = [m.simulate(u[start:], y[start : ct.INIT]) for m in members]
    np.testing.assert_allclose(out[start:], np.median(runs, axis=0))
    assert not np.allclose(runs[0][ensemble.n0 :], runs[1][ensemble.n0 :])  # the members differ
