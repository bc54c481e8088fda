"""Base excitation (hal.excitation): what each kind puts under the strut, checked on its own terms."""

from __future__ import annotations

import numpy as np
import pytest

from hal.excitation import (band_random, load_acceleration_csv, recorded, sine, stepped_sine, swept_sine,
                            tone_schedule)

STEP = 5e-4


def sampled(base, t0: float, t1: float, dt: float = STEP):
    t = np.arange(t0, t1, dt)
    w, v, a = np.array([base.state(x) for x in t]).T
    return t, w, v, a


def fitted_amplitude(t, y, f):
    basis = np.column_stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)])
    c, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return float(np.hypot(*c))


def test_sine_has_its_acceleration_amplitude_and_starts_and_ends_at_rest():
    base = sine(0.5, 3.0, 10.0, start_s=2.0, ramp_s=1.0)
    t, w, v, a = sampled(base, 3.5, 10.5)                 # the steady part
    assert fitted_amplitude(t, a, 3.0) == pytest.approx(0.5, rel=0.005)
    assert fitted_amplitude(t, w, 3.0) == pytest.approx(0.5 / (2 * np.pi * 3.0) ** 2, rel=0.005)
    assert base.state(1.0) == (0.0, 0.0, 0.0) and base.state(12.5) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    (tone,) = base.tones
    assert (tone.frequency_hz, tone.t0_s, tone.t1_s) == (3.0, 3.0, 11.0)


def test_the_three_signals_are_consistent_derivatives_of_each_other():
    """Guards the base's velocity and acceleration (the strut is driven by them): integrated
    back (trapezoid, a different operation from the table's central differences), the
    acceleration gives the velocity and the velocity the displacement; and for a table whose
    derivatives are known in closed form, they are those."""
    base = band_random(0.3, (0.5, 20.0), 20.0, seed=4)
    t, w, v, a = sampled(base, 0.0, 20.0)
    v_int = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * STEP)])
    w_int = w[0] + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * STEP)])
    assert np.abs(v_int - v).max() < 0.01 * np.abs(v).max()
    assert np.abs(w_int - w).max() < 0.01 * np.abs(w).max()
    # w = 1 - cos(2 pi f t) over whole periods (at rest at both ends): v and a in closed form
    from hal.excitation import BaseMotion

    f, n = 3.0, 4001
    tt = np.arange(n) * STEP                                  # 2 s: six periods
    table = BaseMotion(1e-3 * (1.0 - np.cos(2 * np.pi * f * tt)), STEP)
    _, w2, v2, a2 = sampled(table, 0.01, 1.99)
    x = np.arange(0.01, 1.99, STEP)
    wf = 2 * np.pi * f
    assert v2 == pytest.approx(1e-3 * wf * np.sin(wf * x), abs=1e-3 * 1e-3 * wf)
    assert a2 == pytest.approx(1e-3 * wf ** 2 * np.cos(wf * x), abs=1e-3 * 1e-3 * wf ** 2)


def test_stepped_sine_plays_each_frequency_in_its_dwell():
    freqs = [1.0, 2.5, 7.0]
    base = stepped_sine(0.4, freqs, 6.0, start_s=1.0, ramp_s=0.5)
    assert base.end_s == pytest.approx(1.0 + 3 * 6.0)
    for tone, f in zip(base.tones, freqs):
        assert tone.frequency_hz == f and tone.t1_s - tone.t0_s == pytest.approx(5.0)
        t, w, v, a = sampled(base, tone.t0_s, tone.t1_s)
        assert fitted_amplitude(t, a, f) == pytest.approx(0.4, rel=0.01)
        others = [g for g in freqs if g != f]
        assert all(fitted_amplitude(t, a, g) < 0.02 for g in others)
    assert base.tones == tone_schedule(freqs, 6.0, 0.5, 1.0)      # what the analysis reads back


def test_swept_sine_rises_through_its_band_at_constant_amplitude():
    base = swept_sine(0.2, 1.0, 16.0, 40.0, log=True, ramp_s=1.0)
    t, w, v, a = sampled(base, 2.0, 38.0)
    # the instantaneous frequency from the upward zero crossings of the acceleration
    up = np.nonzero((a[:-1] < 0) & (a[1:] >= 0))[0]
    f_inst = 1.0 / np.diff(t[up])
    want = 1.0 * 16.0 ** (t[up][1:] / 40.0)               # log sweep: the same time per octave
    assert f_inst == pytest.approx(want, rel=0.05)
    assert np.abs(a).max() == pytest.approx(0.2, rel=0.05)
    lin = swept_sine(0.2, 1.0, 9.0, 10.0, log=False, ramp_s=1.0)
    t, w, v, a = sampled(lin, 1.0, 9.0)                   # between the fades
    up = np.nonzero((a[:-1] < 0) & (a[1:] >= 0))[0]
    mid = 0.5 * (t[up][1:] + t[up][:-1])
    assert 1.0 / np.diff(t[up]) == pytest.approx(1.0 + 0.8 * mid, rel=0.05)   # f0 + (f1 - f0) t / D


def test_random_has_its_rms_inside_its_band_only_and_repeats_for_a_seed():
    base = band_random(0.2, (0.5, 20.0), 60.0, seed=3, ramp_s=2.0)
    t, w, v, a = sampled(base, 2.0, 58.0)
    assert np.sqrt(np.mean(a ** 2)) == pytest.approx(0.2, rel=0.03)
    spec = np.abs(np.fft.rfft(a * np.hanning(len(a)))) ** 2
    f = np.fft.rfftfreq(len(a), STEP)
    inside = (f >= 0.4) & (f <= 21.0)
    assert spec[~inside].sum() < 1e-4 * spec[inside].sum()
    again = band_random(0.2, (0.5, 20.0), 60.0, seed=3, ramp_s=2.0)
    other = band_random(0.2, (0.5, 20.0), 60.0, seed=4, ramp_s=2.0)
    assert again.state(30.0) == base.state(30.0) and other.state(30.0) != base.state(30.0)
    with pytest.raises(ValueError, match="band_hz"):
        band_random(0.2, (20.0, 5.0), 10.0)


def test_a_recorded_acceleration_is_played_without_its_drift(tmp_path):
    t = np.arange(0.0, 30.0, 1e-3)
    rec = 0.3 * np.sin(2 * np.pi * 2.0 * t) + 0.05                 # a tone and an accelerometer's offset
    path = tmp_path / "base.csv"
    path.write_text("t_s,a_m_s2\n" + "\n".join(f"{x:.4f},{y:.6f}" for x, y in zip(t, rec)))
    base = load_acceleration_csv(path, highpass_hz=0.2)
    ts, w, v, a = sampled(base, 3.0, 27.0)
    assert fitted_amplitude(ts, a, 2.0) == pytest.approx(0.3, rel=0.01)
    assert abs(a.mean()) < 0.005                                   # the offset is gone
    assert np.abs(w).max() < 0.3 / (2 * np.pi * 2.0) ** 2 * 1.2    # the base goes nowhere
    with pytest.raises(ValueError, match=r"bad.csv:3: 'nan' is not a finite number"):
        bad = tmp_path / "bad.csv"
        bad.write_text("t_s,a_m_s2\n0,0.1\n0.001,nan\n")
        load_acceleration_csv(bad)
    with pytest.raises(ValueError, match="two finite rows"):
        recorded([0.0], [1.0])
