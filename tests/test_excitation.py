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


# --------------------------------------------------------------------------- made as it plays
def filter_response_db(design, f_hz):
    """|H_a| in dB of a random kind's acceleration filter (its displacement filter's state
    space times the second difference), exactly, at ``f_hz``."""
    h = design.step_s
    z = np.exp(2j * np.pi * np.asarray(f_hz) * h)
    m = len(design.A)
    Hw = np.array([design.C @ np.linalg.solve(zi * np.eye(m) - design.A, design.B) + design.D for zi in z])
    return 20 * np.log10(np.abs(Hw * (z - 2 + 1 / z)) / h ** 2)


def test_random_keeps_its_spectrum_rms_and_band_over_a_long_draw():
    """Guards the random kind's statistics (the shaker's spec): over a 600 s draw the RMS is
    within 2 % of rms_m_s2, the PSD in 1 Hz bands within +-0.6 dB of flat over the band, the
    power above high * 1.05 under 1e-6 of the whole, below low / 1.05 under 2e-5 (mostly the
    Welch window's leakage at 0.06 Hz resolution); the filter itself is
    flat within 0.1 dB over the band and at least 79 dB down from those edges on."""
    from scipy import signal

    lo, hi = 1.0, 40.0
    base = band_random(0.3, (lo, hi), 620.0, seed=11, ramp_s=2.0)
    a = base._derivatives(int(10 / STEP), int(600 / STEP))[2]
    assert np.sqrt(np.mean(a ** 2)) == pytest.approx(0.3, rel=0.02)
    f, P = signal.welch(a, fs=1 / STEP, nperseg=1 << 15)
    bands = [P[(f >= x) & (f < x + 1.0)].mean() for x in np.arange(lo, hi, 1.0)]
    flat = 10 * np.log10(np.array(bands) / np.mean(bands))
    assert np.abs(flat).max() < 0.6, flat
    above, below = f > hi * 1.05, f < lo / 1.05 - 0.1      # 0.1 Hz: the Welch window's own main lobe
    assert P[above].sum() < 1e-6 * P.sum() and P[below].sum() < 2e-5 * P.sum()
    from hal.excitation import random_design

    d = random_design((lo, hi), STEP)
    inside = filter_response_db(d, np.linspace(lo, hi, 400))
    assert inside.max() - inside.min() < 0.1
    outside = filter_response_db(d, np.concatenate([np.geomspace(0.01, lo / 1.05, 100), np.geomspace(hi * 1.05, 999, 200)]))
    assert outside.max() < inside.min() - 79.0


def test_random_is_the_same_for_a_seed_whatever_the_blocks_it_is_read_in(monkeypatch):
    """Guards repeatability: the same seed gives the same rows read in blocks of 2048 rows or
    of 37, forwards or after a jump back (the stream starts again from its seed); the
    filter's block (its matrices) gives the recursion s' = A s + B x, w = C s + D x; another
    seed gives another draw."""
    from hal import excitation as ex

    t = np.sort(np.random.default_rng(0).uniform(0.0, 30.0, 4000))
    first = band_random(0.2, (0.5, 20.0), 30.0, seed=7)
    one = [first.state(x) for x in t]
    monkeypatch.setattr(ex.BaseMotion, "BLOCK_ROWS", 37)
    small = band_random(0.2, (0.5, 20.0), 30.0, seed=7)
    assert [small.state(x) for x in t] == one
    assert [small.state(x) for x in t[::-400]] == one[::-400]      # read backwards: started again each time
    assert band_random(0.2, (0.5, 20.0), 30.0, seed=8).state(t[2000]) != one[2000]
    monkeypatch.undo()
    d = ex.random_design((0.5, 20.0), STEP)
    rows = ex._RandomRows(1.0, d, 10_000, 1, seed=7)
    w = rows.rows(0, 3000)
    rng = np.random.default_rng(7)
    s = d.L @ rng.standard_normal(len(d.L))
    x = rng.standard_normal(3000)
    want = np.empty(3000)
    for i in range(3000):
        want[i] = d.C @ s + d.D * x[i]
        s = d.A @ s + d.B * x[i]
    want *= ex._envelope(np.arange(3000), 10_000, 1)
    assert np.abs(w - want).max() < 1e-7 * np.abs(want).max()      # rounding, through poles near z = 1


def test_sines_are_made_as_they_play_in_closed_form():
    """Guards the sine kinds made a block at a time: the rows are the closed form (a sine's
    -(A / omega^2) sin(omega t), a log sweep's phase 2 pi f0 D (r^(t/D) - 1) / ln r) read at
    any time however far into a week, and a week costs no table."""
    week = 7 * 86400.0
    base = sine(0.5, 3.0, week, ramp_s=1.0)
    for t in (3.0, 86400.0 + 0.123, week - 10.0):
        w, v, a = base.state(t)
        wf = 2 * np.pi * 3.0
        assert w == pytest.approx(-(0.5 / wf ** 2) * np.sin(wf * t), abs=1e-9 * 0.5 / wf ** 2)
        assert a == pytest.approx(0.5 * np.sin(wf * t), abs=2e-3 * 0.5)
    sweep = swept_sine(0.2, 1.0, 16.0, week, log=True)
    t = 5 * 86400.0
    f = 1.0 * 16.0 ** (t / week)
    theta = 2 * np.pi * 1.0 * week * (16.0 ** (t / week) - 1.0) / np.log(16.0)
    assert sweep.state(t)[0] == pytest.approx(-(0.2 / (2 * np.pi * f) ** 2) * np.sin(theta), rel=1e-6, abs=1e-12)
    assert sweep._src.n == int(round(week / STEP)) + 1 and not hasattr(sweep._src, "_w")


def check_usage(path) -> tuple[float, float]:
    """(max RSS MB, CPU s) of ``rtctl check PATH`` and what it forked (os.wait4), exit 0."""
    import os
    import resource
    import subprocess
    import sys

    def limit():            # a table of a week (the old way) fails here instead of eating the machine
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))

    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "check", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, preexec_fn=limit)
    _, status, ru = os.wait4(proc.pid, 0)
    err = proc.stderr.read().decode()
    proc.stdout.close(), proc.stderr.close()
    assert os.waitstatus_to_exitcode(status) == 0, err[-2000:]
    return ru.ru_maxrss / 1024.0, ru.ru_utime + ru.ru_stime


@pytest.mark.parametrize("excitation", [
    "{kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20.0], duration_s: 604800, seed: 3}",
    "{kind: sine, amplitude_m_s2: 0.2, frequency_hz: 3.0, duration_s: 604800}",
])
def test_rtctl_check_of_a_week_of_excitation_is_small_and_quick(tmp_path, excitation):
    """Guards memory and start-up independent of the excitation's length: ``rtctl check`` of an
    end: hold isolation experiment shaken for 7 days (the old tables took 5.5 GB and 34 s for
    4 h of random) stays under 300 MB (the process and the design child it forks) and 5 s of
    CPU."""
    exp = tmp_path / "week.yaml"
    exp.write_text(f"kind: experiment\nname: week\nrig: sim\nend: hold\n"
                   f"isolation: {{skyhook_damping_ratio: 0.3, geophone_extend_to_hz: 0.2}}\nexcitation: {excitation}\n")
    rss_mb, cpu_s = check_usage(exp)
    assert rss_mb < 300 and cpu_s < 5.0, (rss_mb, cpu_s)
