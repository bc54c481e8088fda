"""State-space MPC with a gain computed once: the design (paper Secs. 4.2 and 5, Eqs. 19-36).

Everything is in deviation variables around the work point: x = p - p0 (Pa),
u = volts - u0 (V). The design functions (numpy/scipy) run once, before the loop starts
(the daemon runs them in a child process, so that it never maps scipy);
the per-MPC-step, real-time part that applies the gain (Eqs. 37-44) is
:mod:`rtctl.control.gainlaw`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from hal.physics import KGF_CM2 as PA_PER_KGF_CM2  # Pa per kgf/cm^2, the paper's unit

__all__ = ["PA_PER_KGF_CM2", "first_order_ss", "c2d_zoh", "augment_input_delay",
           "prediction_matrices", "weight_matrices", "mpc_gain", "closed_loop_poles",
           "MpcDesign", "design_mpc"]


def _num(name, v, *, positive=False):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {v!r}") from None
    if not math.isfinite(f) or (positive and f <= 0.0):
        raise ValueError(f"{name} must be a finite number{' > 0' if positive else ''}, got {v!r}")
    return f


def _int(name, v, lo, hi=None, hi_name=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    if v < lo or (hi is not None and v > hi):
        rng = f"{lo} <= {name}" + (f" <= {hi_name or hi} (= {hi})" if hi is not None else "")
        raise ValueError(f"{name} must satisfy {rng}, got {v}")
    return int(v)


def _mat(name, M):
    try:
        M = np.atleast_2d(np.asarray(M, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 2-D array of finite numbers, got {M!r}") from None
    if M.ndim != 2 or not np.all(np.isfinite(M)):
        bad = int(np.size(M) - np.count_nonzero(np.isfinite(M)))
        raise ValueError(f"{name} must be a 2-D array of finite numbers, got shape {M.shape}"
                         + (f" with {bad} non-finite value(s)" if bad else ""))
    return M


def _vec(name, v, n, *, positive=False):
    """Scalar or length-n sequence -> list of n checked floats."""
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        a = np.empty(0)
    a = np.repeat(a, n) if a.size == 1 else a
    if a.size != n:
        raise ValueError(f"{name} must be a number or a sequence of {n} numbers, got {v!r}")
    return [_num(name, float(x), positive=positive) for x in a]


def _abc(A, B, C):
    A, B, C = _mat("A", A), _mat("B", B), _mat("C", C)
    n = A.shape[0]
    if A.shape != (n, n) or B.shape[0] != n or C.shape[1] != n:
        raise ValueError(f"shapes must be A (n, n), B (n, nu), C (ny, n); "
                         f"got A {A.shape}, B {B.shape}, C {C.shape}")
    return A, B, C


def first_order_ss(K, T):
    """Continuous state space of G(s) = K / (1 + T s), Eqs. 34-35.

    Parameters
    ----------
    K : float
        Static gain (output unit per volt, e.g. Pa/V).
    T : float
        Time constant (s), > 0.

    Returns
    -------
    A, B, C : ndarray
        ``[[-1/T]], [[K/T]], [[1]]``. Erratum: the paper's A = -1.39, B = 3.09 are these
        CONTINUOUS matrices (-1/0.7191, 2.22/0.7191), not discrete ones; use :func:`c2d_zoh`.
    """
    K, T = _num("K", K), _num("T", T, positive=True)
    return np.array([[-1.0 / T]]), np.array([[K / T]]), np.array([[1.0]])


def c2d_zoh(A, B, Ts):
    """Zero-order-hold discretisation, giving the discrete model of Eq. 19.

    ``expm([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, I]]``; for K/(1+Ts) this is the erratum
    fix a = exp(-Ts/T), b = K (1 - a).

    Parameters
    ----------
    A : array_like, (n, n)
        Continuous state matrix (1/s).
    B : array_like, (n, nu)
        Continuous input matrix.
    Ts : float
        Sample time (s), > 0.

    Returns
    -------
    Ad, Bd : ndarray
    """
    A, B = _mat("A", A), _mat("B", B)
    n, nu = B.shape
    if A.shape != (n, n):
        raise ValueError(f"shapes must be A (n, n), B (n, nu); got A {A.shape}, B {B.shape}")
    Ts = _num("Ts", Ts, positive=True)
    M = np.zeros((n + nu, n + nu))
    M[:n, :n], M[:n, n:] = A, B
    import scipy.linalg  # here, not at the top: see rtctl.plant.plan_isolated
    E = scipy.linalg.expm(M * Ts)
    return E[:n, :n], E[:n, n:]


def augment_input_delay(A, B, C, d):
    """Discrete model with an input dead time of d periods: x(k+1) = A x(k) + B u(k-d).

    The state becomes ``[x; u(k-1); ...; u(k-d)]`` so Eq. 19 keeps its form.

    Parameters
    ----------
    A, B, C : array_like
        Discrete model (n, n), (n, nu), (ny, n).
    d : int
        Dead time in MPC periods, >= 0.

    Returns
    -------
    Aa, Ba, Ca : ndarray
        (n + d nu) states.
    """
    A, B, C = _abc(A, B, C)
    d = _int("dead_time_steps", d, 0)
    if d == 0:
        return A.copy(), B.copy(), C.copy()
    n, nu = B.shape
    N = n + d * nu
    Aa, Ba = np.zeros((N, N)), np.zeros((N, nu))
    Aa[:n, :n], Aa[:n, N - nu:] = A, B          # x is driven by u(k-d)
    for i in range(1, d):                       # u(k-i-1) <- u(k-i)
        Aa[n + i * nu:n + (i + 1) * nu, n + (i - 1) * nu:n + i * nu] = np.eye(nu)
    Ba[n:n + nu] = np.eye(nu)                   # u(k-1) <- u(k)
    return Aa, Ba, np.hstack([C, np.zeros((C.shape[0], d * nu))])


def prediction_matrices(A, B, C, Hp, Hu):
    """Prediction matrices of Y_p = Psi x(k) + Upsilon u(k-1) + Theta dU(k), Eqs. 24-26.

    Block row i (i = 1..Hp, ny rows) predicts y(k+i); block column j (nu columns) is the
    move du(k+j). With S_i = sum_{l<i} A^l B: Psi_i = C A^i, Upsilon_i = C S_i,
    Theta_ij = C S_{i-j} for i > j, else 0.

    Parameters
    ----------
    A, B, C : array_like
        Discrete model (n, n), (n, nu), (ny, n).
    Hp, Hu : int
        Output and input horizons, 1 <= Hu <= Hp.

    Returns
    -------
    Psi : ndarray, (Hp ny, n)
    Upsilon : ndarray, (Hp ny, nu)
    Theta : ndarray, (Hp ny, Hu nu)
    """
    A, B, C = _abc(A, B, C)
    Hp = _int("Hp", Hp, 1)
    Hu = _int("Hu", Hu, 1, Hp, "Hp")
    (n, nu), ny = B.shape, C.shape[0]
    Psi, Ai, S, CS = np.empty((Hp * ny, n)), np.eye(n), np.zeros((n, nu)), []
    for i in range(1, Hp + 1):
        S = S + Ai @ B
        Ai = Ai @ A
        Psi[(i - 1) * ny:i * ny] = C @ Ai
        CS.append(C @ S)
    Theta = np.zeros((Hp * ny, Hu * nu))
    for i in range(1, Hp + 1):
        for j in range(min(i, Hu)):
            Theta[(i - 1) * ny:i * ny, j * nu:(j + 1) * nu] = CS[i - j - 1]
    return Psi, np.vstack(CS), Theta


def weight_matrices(Hp, Hu, q, alpha, rho, ny=1, nu=1):
    """Weights of the cost Eq. 28: Q = diag(q, alpha q, ..., alpha^(Hp-1) q), Eq. 36; R = rho I.

    Parameters
    ----------
    Hp, Hu : int
        Horizons, 1 <= Hu <= Hp.
    q : float or sequence of ny floats
        Tracking weight per output (1/output unit^2), > 0. With a model in Pa the
        paper's q = 1.5 per (kgf/cm^2)^2 is ``1.5 / PA_PER_KGF_CM2**2``.
    alpha : float
        Forgetting factor, > 0.
    rho : float
        Move weight (1/V^2), > 0.
    ny, nu : int
        Numbers of outputs and inputs.

    Returns
    -------
    Q : ndarray, (Hp ny, Hp ny)
    R : ndarray, (Hu nu, Hu nu)
    """
    Hp = _int("Hp", Hp, 1)
    Hu = _int("Hu", Hu, 1, Hp, "Hp")
    ny, nu = _int("ny", ny, 1), _int("nu", nu, 1)
    qv = _vec("q", q, ny, positive=True)
    alpha, rho = _num("alpha", alpha, positive=True), _num("rho", rho, positive=True)
    with np.errstate(over="ignore", under="ignore"):
        w = alpha ** np.arange(Hp) * max(qv)
    if not np.all(np.isfinite(w)) or (min(qv) * float(np.min(alpha ** np.arange(Hp)))) == 0.0:
        raise ValueError(f"alpha^(Hp-1) q leaves the range of floating point: alpha {alpha:g} with Hp {Hp} "
                         f"weighs the end of the horizon {Hp - 1} powers of alpha from its start; "
                         "lower alpha or Hp")
    Q = np.kron(np.diag(alpha ** np.arange(Hp)), np.diag(qv))
    return Q, rho * np.eye(Hu * nu)


def mpc_gain(Theta, Q, R, nu=1):
    """Unconstrained MPC gain K = (Theta' Q Theta + R)^-1 Theta' Q, Eq. 30, and k_m, Eq. 31.

    Parameters
    ----------
    Theta, Q, R : array_like
        From :func:`prediction_matrices` and :func:`weight_matrices`.
    nu : int
        Number of inputs; k_m = e K with e = [I_nu 0 ... 0].

    Returns
    -------
    K : ndarray, (Hu nu, Hp ny)
    km : ndarray, (nu, Hp ny)
    """
    Theta, Q, R = _mat("Theta", Theta), _mat("Q", Q), _mat("R", R)
    if Q.shape != (Theta.shape[0],) * 2 or R.shape != (Theta.shape[1],) * 2:
        raise ValueError(f"Q must be {(Theta.shape[0],) * 2} and R {(Theta.shape[1],) * 2}, "
                         f"got Q {Q.shape}, R {R.shape}")
    TQ = Theta.T @ Q
    import scipy.linalg  # here, not at the top: see rtctl.plant.plan_isolated
    with warnings.catch_warnings():
        warnings.simplefilter("error", scipy.linalg.LinAlgWarning)
        try:
            K = scipy.linalg.solve(TQ @ Theta + R, TQ, assume_a="pos")
        except (scipy.linalg.LinAlgWarning, np.linalg.LinAlgError) as exc:
            raise ValueError("Theta' Q Theta + R is singular to working precision: the weights q, alpha "
                             f"and rho (and Hp) are too far apart ({str(exc).split(':', 1)[0]})") from None
    return K, K[:_int("nu", nu, 1)].copy()


def _loop_matrix(A, B, Psi, Upsilon, km):
    nu = B.shape[1]
    F = np.eye(nu) - km @ Upsilon   # erratum of Eq. 33: (I - km Upsilon), not (1 - km)
    G = km @ Psi
    return np.block([[A - B @ G, B @ F], [-G, F]])


def closed_loop_poles(design):
    """Poles of the nominal loop (plant = model, x_m = x), from Eq. 40.

    State z = [x; u(k-1)]; u(k) = (I - km Upsilon) u(k-1) - km Psi x + km Gamma.

    Parameters
    ----------
    design : MpcDesign

    Returns
    -------
    ndarray of complex
        Stable iff all have modulus < 1.
    """
    return np.linalg.eigvals(_loop_matrix(design.A, design.B, design.Psi, design.Upsilon,
                                          design.km))


@dataclass(frozen=True, eq=False)
class MpcDesign:
    """A complete MPC design, built by :func:`design_mpc`; arrays are read-only.

    Attributes
    ----------
    Ts : float
        MPC period (s).
    A, B, C : ndarray
        DISCRETE model of Eq. 19, augmented with the last inputs when dead_time_steps > 0.
    Hp, Hu : int
        Output and input horizons.
    Q, R : ndarray
        Weights of Eqs. 28 and 36.
    Psi, Upsilon, Theta : ndarray
        Prediction matrices, Eqs. 25-26.
    K, km : ndarray
        Gain of Eq. 30 and its first nu rows, Eq. 31.
    poles : ndarray
        Nominal closed-loop poles (:func:`closed_loop_poles`); stable iff all |pole| < 1.
    stable : bool
    dead_time_steps : int
        Input dead time in MPC periods.
    """

    Ts: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Hp: int
    Hu: int
    Q: np.ndarray
    R: np.ndarray
    Psi: np.ndarray
    Upsilon: np.ndarray
    Theta: np.ndarray
    K: np.ndarray
    km: np.ndarray
    poles: np.ndarray
    stable: bool
    dead_time_steps: int


def design_mpc(A, B, C, *, Ts, Hp, Hu, q, alpha, rho, dead_time_steps=0, continuous=True):
    """Build an :class:`MpcDesign`: discretise, add dead time, Eqs. 24-26, 30-31, 36, 40.

    Parameters
    ----------
    A, B, C : array_like
        Model (n, n), (n, nu), (ny, n); continuous if ``continuous`` else discrete at Ts.
    Ts : float
        MPC period (s), > 0. The paper's weights suit about 0.05 s (NOTES.md).
    Hp, Hu : int
        Output and input horizons, 1 <= Hu <= Hp.
    q, alpha, rho : float
        Weights of Eq. 36, all > 0; q (may be per output) is per output unit^2, so with
        a model in Pa the paper's q = 1.5 is ``1.5 / PA_PER_KGF_CM2**2``.
    dead_time_steps : int
        Input dead time in MPC periods, >= 0.
    continuous : bool
        Whether A, B are continuous (discretised with :func:`c2d_zoh`).

    Returns
    -------
    MpcDesign
    """
    A, B, C = _abc(A, B, C)
    Ts = _num("Ts", Ts, positive=True)
    Hp = _int("Hp", Hp, 1)
    Hu = _int("Hu", Hu, 1, Hp, "Hp")
    if continuous:
        A, B = c2d_zoh(A, B, Ts)
    A, B, C = augment_input_delay(A, B, C, dead_time_steps)
    (_, nu), ny = B.shape, C.shape[0]
    Q, R = weight_matrices(Hp, Hu, q, alpha, rho, ny=ny, nu=nu)
    Psi, Ups, Theta = prediction_matrices(A, B, C, Hp, Hu)
    K, km = mpc_gain(Theta, Q, R, nu=nu)
    poles = np.linalg.eigvals(_loop_matrix(A, B, Psi, Ups, km))
    arrays = [A, B, C, Q, R, Psi, Ups, Theta, K, km, poles]
    for a in arrays:
        a.setflags(write=False)
    return MpcDesign(Ts, A, B, C, Hp, Hu, Q, R, Psi, Ups, Theta, K, km, poles,
                     bool(np.all(np.abs(poles) < 1.0)), int(dead_time_steps))
