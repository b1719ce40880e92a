"""rig.ident.filtering: the zero-phase low-pass of identification and its causal twin live."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from rig.errors import ConfigError
from rig.ident.filtering import CausalLowpass, butter_sos, prefilter_header
from rig.vocab import STEP_S as DT


def test_causal_lowpass_equals_scipy_sosfilt_started_at_steady_state():
    sos = butter_sos(DT)
    x = np.random.default_rng(0).normal(size=(400, 3)) + np.array([20.0, 60.0, 3.0])
    zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    expected = signal.sosfilt(sos, x, axis=0, zi=zi)[0]
    f = CausalLowpass(sos, channels=3)
    got = np.array([f.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_causal_lowpass_passes_a_held_signal_and_restarts_after_reset():
    f = CausalLowpass(butter_sos(DT), channels=2)
    assert f.step((12.5, -1.0)) == pytest.approx([12.5, -1.0])
    assert f.step((12.5, -1.0)) == pytest.approx([12.5, -1.0])
    f.step((30.0, 5.0))
    f.reset()
    assert f.step((7.0, 2.0)) == pytest.approx([7.0, 2.0])


def test_prefilter_header_round_trips_into_the_causal_filter():
    header = prefilter_header(DT, 10.0)
    assert header["cutoff_hz"] == 10.0 and header["order"] == 4 and header["zero_phase"]
    f = CausalLowpass.from_header(header, channels=1)
    x = np.sin(np.arange(300) * 2 * np.pi * 2 * DT)  # 2 Hz: well inside the pass band
    zi = signal.sosfilt_zi(butter_sos(DT)) * x[0]
    np.testing.assert_allclose(
        [f.step((v,))[0] for v in x], signal.sosfilt(butter_sos(DT), x, zi=zi)[0], atol=1e-12
    )
    assert prefilter_header(DT, None) is None


def test_bad_coefficients_are_clear_errors():
    with pytest.raises(ConfigError, match="six coefficients"):
        CausalLowpass([[1.0, 0.0, 0.0, 1.0, 0.0]], channels=1)
    with pytest.raises(ConfigError, match="sos"):
        CausalLowpass.from_header({"cutoff_hz": 10.0}, channels=1)
