"""rtctl.platform.identify: the six suspension modes identified from a measured 6x6 transmissibility.

The platform is config/platform.yaml's (rtctl.platform.model: M, K and the passive C about the
centre of mass), with modal damping ratios the tests choose; its exact 6x6 transmissibility is
computed in closed form, ``T = (K + jwC - w^2 M)^-1 (K + jwC)`` (an active skyhook adds to the
damping on the left only), and also estimated as a rig would: the platform simulated
(scipy.signal) from six uncorrelated random base accelerations, T by a plain multi-input H1
``S_yx S_xx^-1`` with the multiple coherence.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from rtctl.platform import geometry as geo
from rtctl.platform.identify import (identified_modes_json, identified_modes_text, identify_modes, identify_platform,
                                     sdof_transmissibility)
from rtctl.platform.model import load_platform

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pf():
    return load_platform(ROOT / "config" / "platform.yaml")[1]


def modal_damping(pf, zeta):
    """The damping matrix whose modal damping is ``diag(2 zeta_j w_j)`` on the platform's shapes:
    ``C = M Phi diag(2 zeta w) Phi^T M`` (Phi mass-normalised, so Phi^T C Phi is that diagonal)."""
    phi, w = pf.modes.shapes, 2 * np.pi * pf.modes.frequency_hz
    return pf.M @ phi @ np.diag(2 * np.asarray(zeta) * w) @ phi.T @ pf.M


def exact_T(f, M, K, C, C_sky=None):
    """The base-excited platform's transmissibility, payload over base (accelerations)."""
    C_sky = np.zeros((6, 6)) if C_sky is None else C_sky
    w = 2 * np.pi * np.asarray(f)[:, None, None]
    return np.linalg.solve(K + 1j * w * (C + C_sky) - w * w * M, K + 1j * w * C)


def with_noise(T, share, seed):
    rng = np.random.default_rng(seed)
    return T * (1 + share * (rng.standard_normal(T.shape) + 1j * rng.standard_normal(T.shape)) / np.sqrt(2))


def close(found, truth_f, truth_zeta):
    """Each identified mode within 1 % in frequency and 10 % in damping of the truth."""
    for m in found:
        j = m["mode"] - 1
        assert m["identified"], m
        assert abs(m["frequency_hz"] / truth_f[j] - 1) <= 0.01, (m, truth_f[j])
        assert abs(m["damping_ratio"] / truth_zeta[j] - 1) <= 0.10, (m, truth_zeta[j])


F = np.arange(0.05, 8.0, 0.004)
ZETA = [0.04, 0.04, 0.08, 0.10, 0.15, 0.15]          # the x/y pair and the rocking pair keep one damping each


def test_passive_modes_from_the_exact_transmissibility_with_noise(pf):
    """Guards the fit of Eq. M1: on config/platform.yaml's platform with known modal damping
    and 3 % noise on every entry of T, each of the six modes comes out within 1 % in frequency
    and 10 % in damping, matched to its predicted mode with its shape (MAC against its
    cluster's space near 1). Without the damping term in the fit the damping is lost."""
    T = with_noise(exact_T(F, pf.M, pf.K, modal_damping(pf, ZETA)), 0.03, seed=1)
    found = identify_modes(F, T, np.full((len(F), 6), 0.97), pf.M, pf.K, C=modal_damping(pf, ZETA))
    assert [m["mode"] for m in found] == [1, 2, 3, 4, 5, 6]
    close(found, pf.modes.frequency_hz, ZETA)
    for m in found:
        assert m["mac_space"] > 0.95 and m["fit_error"] < 0.1
        assert m["predicted_damping_ratio"] == pytest.approx(ZETA[m["mode"] - 1], rel=1e-9)


def test_the_configs_own_light_damping(pf):
    """Guards the fit on the passive platform as configured (its struts' dampers: 1.7 % on the
    x/y pair, 6 % on rocking): each mode within 1 % and 10 % of rtctl platform's."""
    T = with_noise(exact_T(F, pf.M, pf.K, pf.C), 0.02, seed=2)
    found = identify_modes(F, T, np.full((len(F), 6), 0.99), pf.M, pf.K, C=pf.C)
    close(found, pf.modes.frequency_hz, pf.modes.damping_ratio)


@pytest.mark.parametrize("added", [0.3, 0.6])
def test_active_skyhook_damps_the_poles_not_the_numerator(pf, added):
    """Guards the free numerator of Eq. M1: a skyhook adding 0.3 (and 0.6: the modal
    responses then have no resonant peak) to every mode's damping, on the payload's absolute
    velocity, is identified as the poles' damping, passive plus skyhook, within 10 %; the
    base-excited form (numerator 2 zeta w_n s + w_n^2) would not."""
    C = modal_damping(pf, ZETA)
    sky = modal_damping(pf, [added] * 6)
    T = with_noise(exact_T(F, pf.M, pf.K, C, sky), 0.03, seed=3)
    found = identify_modes(F, T, np.full((len(F), 6), 0.97), pf.M, pf.K, C=C + sky)
    close(found, pf.modes.frequency_hz, np.add(ZETA, added))


def test_the_degenerate_pair_and_a_split_pair_both_come_out(pf):
    """Guards the clusters: the symmetric platform's x/y pair (0.704 Hz twice) gives two modes,
    matched one to one to predicted modes 1 and 2, each shape inside their 2-D space; and a
    platform whose struts 1 and 4 are 15 % stiffer and 10 % softer than predicted splits each
    pair, and both of each split pair are found at the true frequencies (the enhanced
    responses of the cluster's own directions), shapes still in the predicted space."""
    T = with_noise(exact_T(F, pf.M, pf.K, modal_damping(pf, ZETA)), 0.03, seed=4)
    found = identify_modes(F, T, np.full((len(F), 6), 0.97), pf.M, pf.K)
    pair = [m for m in found if m["cluster"] == [1, 2]]
    assert sorted(m["mode"] for m in pair) == [1, 2]
    for m in pair:
        assert m["identified"] and abs(m["frequency_hz"] / pf.modes.frequency_hz[0] - 1) < 0.01
        assert m["mac_space"] > 0.95

    k = pf.stiffness_n_per_m.copy()
    k[0] *= 1.15
    k[3] *= 0.90
    K_true = geo.cartesian_matrix(pf.J, k)
    C_true = geo.cartesian_matrix(pf.J, pf.damping_n_s_per_m / pf.stiffness_n_per_m * k)   # still proportional
    truth = geo.modes(K_true, pf.M, C_true)
    assert truth.frequency_hz[1] / truth.frequency_hz[0] > 1.015                      # the pair is split
    T = with_noise(exact_T(F, pf.M, K_true, C_true), 0.01, seed=5)
    found = identify_modes(F, T, np.full((len(F), 6), 0.99), pf.M, pf.K)
    got = sorted(m["frequency_hz"] for m in found)
    assert np.allclose(got, truth.frequency_hz, rtol=0.002), (got, truth.frequency_hz)
    got_zeta = [m["damping_ratio"] for m in sorted(found, key=lambda m: m["frequency_hz"])]
    assert np.allclose(got_zeta, truth.damping_ratio, rtol=0.10)
    assert all(m["mac_space"] > 0.95 for m in found)


def test_a_mode_outside_the_measured_band_is_not_invented(pf):
    """Guards 'not identified': measured from 1.2 Hz up (or with the coherence below 0.9
    under 1.2 Hz), the 0.70 Hz pair is reported not identified with the band in the reason,
    its numbers None, and the four modes inside still identified."""
    C = modal_damping(pf, ZETA)
    band = F >= 1.2
    T = with_noise(exact_T(F[band], pf.M, pf.K, C), 0.03, seed=6)
    low_coh = np.where(F[:, None] >= 1.2, 0.97, 0.5) * np.ones((1, 6))
    T_all = with_noise(exact_T(F, pf.M, pf.K, C), 0.03, seed=7)
    for found in (identify_modes(F[band], T, np.full((band.sum(), 6), 0.97), pf.M, pf.K),
                  identify_modes(F, T_all, low_coh, pf.M, pf.K)):
        for m in found[:2]:
            assert not m["identified"] and m["frequency_hz"] is None and m["damping_ratio"] is None
            assert "1.2" in m["reason"], m["reason"]
        close(found[2:], pf.modes.frequency_hz, ZETA)
        text = identified_modes_text(found)
        assert text.count("not identified") == 2


def test_a_band_that_starts_above_the_peak_invents_no_mode(pf):
    """Guards the peak test: measured from 0.8 Hz up, the pair's search band (0.47-1.06 Hz)
    holds coherent points, but only the pair's falling flank above its 0.704 Hz peak: the
    pair is not identified (its response largest at the band's edge), not fitted to a tail."""
    C = modal_damping(pf, ZETA)
    band = F >= 0.8
    T = with_noise(exact_T(F[band], pf.M, pf.K, C), 0.03, seed=9)
    found = identify_modes(F[band], T, np.full((band.sum(), 6), 0.97), pf.M, pf.K)
    for m in found[:2]:
        assert not m["identified"] and m["frequency_hz"] is None, m
        assert "edge" in m["reason"], m["reason"]
    close(found[2:], pf.modes.frequency_hz, ZETA)


def simulate(pf, C, seconds, fs, seed):
    """The platform's payload and base accelerations (N, 6) from six uncorrelated band-limited
    random base accelerations, in relative coordinates z = X - X_b:
    M z'' + C z' + K z = -M a_b, payload a = -M^-1 (K z + C z'); 1 % sensor noise on both."""
    Minv = np.linalg.inv(pf.M)
    A = np.block([[np.zeros((6, 6)), np.eye(6)], [-Minv @ pf.K, -Minv @ C]])
    B = np.vstack([np.zeros((6, 6)), -np.eye(6)])
    Cy = np.hstack([-Minv @ pf.K, -Minv @ C])
    sys = scipy.signal.cont2discrete((A, B, Cy, np.zeros((6, 6))), 1 / fs, method="foh")
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    sos = scipy.signal.butter(4, 6.0, fs=fs, output="sos")
    x = scipy.signal.sosfilt(sos, rng.standard_normal((n, 6)), axis=0)
    x *= np.array([1, 1, 1, 1.5, 1.5, 1.5])                  # rad/s^2 per m/s^2: a rig's rotations are larger per metre
    _, y, _ = scipy.signal.dlsim(sys, x)
    noisy = lambda s: s + 0.01 * np.std(s, axis=0) * rng.standard_normal(s.shape)
    return noisy(x), noisy(y)


def mimo_h1(x, y, fs, nperseg):
    """The plain multi-input H1: T = S_yx S_xx^-1 (Hann, 50 % overlap) and each output's
    multiple coherence (S_yx S_xx^-1 S_xy)_ii / S_yy_ii (Bendat & Piersol)."""
    win = scipy.signal.get_window("hann", nperseg)
    starts = range(0, len(x) - nperseg + 1, nperseg // 2)
    X = np.array([np.fft.rfft(win[:, None] * x[s:s + nperseg], axis=0) for s in starts])    # (seg, nf, 6)
    Y = np.array([np.fft.rfft(win[:, None] * y[s:s + nperseg], axis=0) for s in starts])
    Sxx = np.einsum("sfi,sfj->fij", X, X.conj())
    Syx = np.einsum("sfi,sfj->fij", Y, X.conj())
    Syy = np.einsum("sfi,sfi->fi", Y, Y.conj()).real
    T = Syx @ np.linalg.inv(Sxx)
    coh = np.einsum("fij,fij->fi", T @ Sxx, T.conj()).real / Syy
    return np.fft.rfftfreq(nperseg, 1 / fs), T, coh


def test_modes_from_a_simulated_random_run_and_its_h1(pf):
    """Guards the whole chain as a run gives it: the platform simulated from six random base
    inputs, T and coherence by a multi-input H1, the six modes each within 1 % and 10 % of
    the truth, on the points of coherence 0.9 and more; the JSON form holds plain numbers."""
    zeta = [0.05, 0.05, 0.08, 0.10, 0.12, 0.12]
    fs, nper = 16.0, 2048            # 128 s segments, 0.008 Hz: a ninth of the pair's half-power band (64 s: +7 % on zeta)
    x, y = simulate(pf, modal_damping(pf, zeta), 4000.0, fs, seed=8)
    f, T, coh = mimo_h1(x, y, fs, nper)
    found = identify_modes(f[1:], T[1:], coh[1:], pf.M, pf.K, C=modal_damping(pf, zeta))
    close(found, pf.modes.frequency_hz, zeta)
    js = identified_modes_json(found)
    assert all(isinstance(m["frequency_hz"], float) and isinstance(m["identified"], bool) for m in js)
    json.dumps(js, allow_nan=False)


def test_sdof_form_is_the_base_excited_transmissibility():
    """Guards Eq. M1 itself: with b1 = 2 zeta w_n and b0 = w_n^2 it is the textbook
    base-excited transmissibility, |T| = sqrt(1 + (2 zeta r)^2) / sqrt((1 - r^2)^2 + (2 zeta r)^2)."""
    f_n, z = 1.3, 0.2
    r = np.array([0.3, 1.0, 2.0, 5.0])
    w = 2 * np.pi * f_n
    h = sdof_transmissibility(r * f_n, f_n, z, 2 * z * w, w * w)
    want = np.sqrt(1 + (2 * z * r) ** 2) / np.sqrt((1 - r ** 2) ** 2 + (2 * z * r) ** 2)
    assert np.allclose(np.abs(h), want, rtol=1e-12)


def test_a_runs_modes_beside_the_predicted_loops(pf):
    """Guards identify_platform and the table: an active run (skyhook 0.3 per mode) beside its
    predicted 6x6 gives each mode eig(K, M)'s passive prediction, the loops' predicted one
    (the same fit on the predicted T) and the identified one, and the table prints all three
    per mode; an unidentified mode prints its reason in the same row."""
    sky = modal_damping(pf, [0.3] * 6)
    predicted = exact_T(F, pf.M, pf.K, pf.C, sky)
    measured = with_noise(predicted, 0.02, seed=10)
    coh = np.where(F[:, None] >= 1.2, 0.97, 0.5) * np.ones((1, 6))
    found = identify_platform(pf, F, measured, coh, predicted_T=predicted)
    want = np.add(pf.modes.damping_ratio, 0.3)
    for m in found:
        j = m["mode"] - 1
        assert m["predicted_damping_ratio"] == pytest.approx(pf.modes.damping_ratio[j])
        assert m["predicted_cascade_damping_ratio"] == pytest.approx(want[j], rel=0.02)
    close(found[2:], pf.modes.frequency_hz, want)
    rows = identified_modes_text(found, title="identified from RUN").splitlines()
    assert rows[0] == "identified from RUN"
    row3 = next(r for r in rows if r.split()[:1] == ["3"])
    assert [float(x) for x in row3.split()[1:7]] == pytest.approx(
        [pf.modes.frequency_hz[2], pf.modes.damping_ratio[2], pf.modes.frequency_hz[2], want[2],
         found[2]["frequency_hz"], found[2]["damping_ratio"]], abs=6e-4)
    row1 = next(r for r in rows if r.split()[:1] == ["1"])
    assert "not identified: no coherent measurement" in row1
    stiffer = identify_platform(pf, F, measured, coh, K=1.1 * pf.K)            # the caller's K (a tangent stiffness)
    assert [m["predicted_frequency_hz"] for m in stiffer] == pytest.approx(np.sqrt(1.1) * pf.modes.frequency_hz)
