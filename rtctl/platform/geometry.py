"""Small-motion kinematics of a platform of n struts under one rigid payload.

Everything is in one stated base frame: x and y horizontal, z up (gravity along -z), lengths
in metres. The base joints a_i and the payload joints b_i (the payload at rest) are rows of
(n, 3) arrays. The payload's pose is ``X = [dx dy dz rx ry rz]``, a small translation of the
point P (m) and a small rotation about it (rad); the struts' extensions are ``dl = J X``
and the wrench their axial forces tau put on the payload, about P, is ``J^T tau``
(tdehaeze/stewart-simscape ``computeJacobian.m``; /work/shared/anchors/platform.md).

Each equation is one function, named for what it computes. Not real-time: the platform's
matrices are computed once, before a loop (``rtctl platform`` prints them).
Layering: numpy, scipy and ``hal`` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hal.platform import jacobian as _hal_jacobian
from hal.platform import rotation_matrix

__all__ = ["unit_vectors", "jacobian", "cartesian_matrix", "skew", "mass_matrix", "Modes", "modes",
           "weight_wrench", "min_norm_forces", "rank_and_condition", "RANK_TOLERANCE", "shape_at",
           "preload_stiffness", "gravity_stiffness", "tangent_stiffness", "turned_wrench", "is_positive_definite",
           "exact_extensions", "kinematics_error", "AXES", "LINEARITY_STROKES_M"]

#: The six axes of a pose, in its order.
AXES = ("x", "y", "z", "rx", "ry", "rz")
#: The largest strut strokes at which :func:`kinematics_error` compares J to the exact lengths, m.
LINEARITY_STROKES_M = (0.005, 0.010, 0.020)

#: A singular value of J below this share of the largest counts as zero (``rank_and_condition``).
RANK_TOLERANCE = 1e-9


def unit_vectors(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The struts' unit vectors ``s_i = (b_i - a_i) / |b_i - a_i|`` and lengths ``|b_i - a_i|``.

    ``a``, ``b``: (n, 3) base and payload joints, m. Returns ((n, 3), (n,) m). A strut of
    length 0 has no direction: the caller refuses it first (its s_i is NaN here).
    """
    d = np.asarray(b, float) - np.asarray(a, float)
    length = np.linalg.norm(d, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return d / length[:, None], length


# The Jacobian's one home is hal.platform.jacobian (the sim's; hal cannot import rtctl):
# row i = [s_i^T, ((b_i - P) x s_i)^T] about P, dl = J dX, the wrench J^T tau (platform.md;
# stewart-simscape computeJacobian.m).
jacobian = _hal_jacobian


def cartesian_matrix(J: np.ndarray, per_strut: np.ndarray) -> np.ndarray:
    """A per-strut quantity carried to the payload's six axes: ``J^T diag(d) J``.

    With the struts' stiffnesses k_i (N/m, Eq. 4 at each work point) this is the platform's
    stiffness K about P, with their damping c_i (N s/m) its damping C (platform.md). (6, 6)
    in N/m (N s/m), N/rad (N s/rad) and N m/rad (N m s/rad) by block.
    """
    J = np.asarray(J, float)
    return J.T @ (np.asarray(per_strut, float)[:, None] * J)


def preload_stiffness(a: np.ndarray, b: np.ndarray, point: np.ndarray, forces_n: np.ndarray) -> np.ndarray:
    """The geometric stiffness of the struts' static axial forces: what they give when the
    payload moves and the struts turn with their forces held (no change of length counted:
    that is ``J^T diag(k) J``).

    The stiffness here and below is ``K = -dW/dX`` at the rest pose: X = [dp, theta] the
    translation of P and a rotation vector about it (the pose :meth:`hal.platform.PlatformRig.displace`
    takes), W = [F, M_P'] the wrench on the payload with its moment about the moved point
    P' = P + dp, in the base frame. Strut i of axial force f_i (N, push positive), length
    l_i, axis s_i, arm rho_i = b_i - P moves its payload joint by ``dL_i = D_i X``,
    ``D_i = [I, -[rho_i]x]``; its axis turns by ``ds_i = G_i dL_i``, ``G_i = (I - s_i s_i^T) /
    l_i`` (the projector across the strut over its length), and its arm turns by
    ``theta x rho_i``. From ``F = sum f_i s_i`` and ``M = sum rho_i x f_i s_i``:

        K_f = - sum f_i D_i^T G_i D_i  -  sum f_i [[0, 0], [0, [s_i]x [rho_i]x]]      (G1)

    i.e. per block ``K_tt = -sum f/l (I - s s^T)`` (a strut in compression, f > 0, softens
    the payload across it: the inverted pendulum's ``-f / l``), ``K_tr = sum f G [rho]x``,
    ``K_rt = -sum f [rho]x G``, ``K_rr = sum f [rho]x G [rho]x - sum f (rho s^T - (s . rho) I)``.
    The first sum is symmetric; the second, the arm turning under a fixed force, is not
    (its antisymmetric part is ``[M_s]x / 2``, M_s the struts' moment about P), and it
    cancels against :func:`gravity_stiffness`'s at equilibrium, where the sum is symmetric
    (the Hessian of the potential energy; Geradin & Cardona, *Flexible Multibody Dynamics*,
    Sec. 4.8, geometric stiffness of a preloaded bar).

    Relative or absolute pose: (G1) acts on the payload's pose **relative to the base**
    (X - X_b for a base at pose X_b about the same P); a base that turns by theta_b also turns
    the struts' static wrench W_s with it: ``+ turned_wrench(W_s) theta_b``
    (:func:`turned_wrench`), a term of the base's absolute rotation.

    ``a``, ``b``: (n, 3) joints, m; ``point``: P (3,), m; ``forces_n``: (n,) N. Returns (6, 6),
    N/m, N/rad, N m/m, N m/rad by block.
    """
    a, b, P = np.asarray(a, float), np.asarray(b, float), np.asarray(point, float)
    f = np.asarray(forces_n, float)
    s, length = unit_vectors(a, b)
    K = np.zeros((6, 6))
    for f_i, s_i, l_i, rho in zip(f, s, length, b - P):
        D = np.hstack([np.eye(3), -skew(rho)])                            # dL_i = D_i X
        G = (np.eye(3) - np.outer(s_i, s_i)) / l_i                       # ds_i = G_i dL_i
        K -= f_i * (D.T @ G @ D)
        K[3:, 3:] -= f_i * (skew(s_i) @ skew(rho))                        # the arm turning: theta x rho
    return K


def gravity_stiffness(mass_kg: float, com: np.ndarray, point: np.ndarray, g: float) -> np.ndarray:
    """The stiffness of the payload's weight about P (same convention as
    :func:`preload_stiffness`): the weight ``w = (0, 0, -m g)`` acts at the centre of mass c,
    whose arm ``r = c - P`` turns with the payload; ``M_P' = R(theta) r x w``, so

        K_g = -[[0, 0], [0, [w]x [r]x]] = [[0, 0], [0, m g (r e_z^T - r_z I)]]          (G2)

    A centre of mass a height h above P gives ``K_g,rr = -m g h diag(1, 1, 0)``: the
    inverted pendulum's negative rocking stiffness; the translations feel nothing (the weight
    does not change as the payload moves). About P = c, K_g = 0.

    Absolute pose: (G2) acts on the payload's **absolute** rotation (gravity does not turn with
    the base). ``mass_kg`` kg, ``com``, ``point`` (3,) m, ``g`` m/s^2. Returns (6, 6)."""
    w = np.array([0.0, 0.0, -float(mass_kg) * float(g)])
    K = np.zeros((6, 6))
    K[3:, 3:] = -skew(w) @ skew(np.asarray(com, float) - np.asarray(point, float))
    return K


def turned_wrench(wrench: np.ndarray) -> np.ndarray:
    """The change of a wrench W = [F, M] (N, N m) that turns rigidly with a small rotation
    theta: ``dW = [theta x F, theta x M] = [[-[F]x], [-[M]x]] theta``, as a (6, 6) that
    multiplies a pose (its translation columns zero). The struts' static wrench turns so with
    a base rotation (:func:`preload_stiffness`, :func:`tangent_stiffness`)."""
    W = np.asarray(wrench, float)
    out = np.zeros((6, 6))
    out[:3, 3:], out[3:, 3:] = -skew(W[:3]), -skew(W[3:])
    return out


def tangent_stiffness(pf) -> np.ndarray:
    """The platform's tangent stiffness about P at its rest pose: the struts' axial stiffness
    (Eq. 4 at each work point, sealed chambers) plus the geometric stiffness of their static
    forces and of the payload's weight,

        K_t = J^T diag(k) J + K_f(tau) + K_g                                           (G3)

    (:func:`cartesian_matrix`, (G1), (G2)); symmetric when tau holds the weight (J^T tau = W).
    It is what the exact wrench of :class:`hal.platform.PlatformRig` differences to; the
    issue's ``K = J^T diag(k) J`` leaves out the last two, which soften the platform wherever
    struts in compression lean (lateral stiffness and rocking). ``pf``: a
    :class:`rtctl.platform.model.Platform` (or anything with ``J``, ``stiffness_n_per_m``,
    ``base``, ``top``, ``point``, ``force_n``, ``mass_kg``, ``com``, ``g``).

    For a base at pose X_b (the translation of its point at P and a rotation about it), the
    linearised change of the wrench on the payload is
    ``-(J^T k J + K_f) (X - X_b) - K_g X + turned_wrench(J^T tau) X_b``: the first on the pose
    relative to the base, K_g on the payload's absolute rotation, the last on the base's
    (tests/test_platform_geometry.py differences all three on the sim)."""
    return (cartesian_matrix(pf.J, pf.stiffness_n_per_m) + preload_stiffness(pf.base, pf.top, pf.point, pf.force_n)
            + gravity_stiffness(pf.mass_kg, pf.com, pf.point, pf.g))


def is_positive_definite(K: np.ndarray) -> bool:
    """Whether a stiffness's symmetric part is positive definite (the rest pose stable):
    its Cholesky factorisation exists."""
    K = np.asarray(K, float)
    try:
        np.linalg.cholesky(0.5 * (K + K.T))
    except np.linalg.LinAlgError:
        return False
    return True


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]x`` with ``[v]x w = v x w``."""
    x, y, z = np.asarray(v, float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def mass_matrix(mass_kg: float, inertia_kg_m2: np.ndarray, com: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The payload's mass matrix about P (platform.md): with r = c - P, c the centre of mass,
    ``M = [[m I, -m [r]x], [m [r]x, I_c - m [r]x [r]x]]``.

    ``inertia_kg_m2``: (3, 3) about the centre of mass, along the base frame's axes; ``com``,
    ``point``: (3,), m. The kinetic energy of the pose's rate X' is ``X'^T M X' / 2``.
    """
    r = skew(np.asarray(com, float) - np.asarray(point, float))
    m = float(mass_kg)
    return np.block([[m * np.eye(3), -m * r], [m * r, np.asarray(inertia_kg_m2, float) - m * r @ r]])


@dataclass(frozen=True)
class Modes:
    """The suspension modes, lowest first: natural frequencies (Hz; 0 for a free direction),
    damping ratios (None for a free direction), mass-normalised shapes (columns, about P,
    ``Phi^T M Phi = I``), and the largest off-diagonal of the modal damping over its diagonal
    (0 for proportional damping)."""

    frequency_hz: np.ndarray
    damping_ratio: list
    shapes: np.ndarray
    coupling: float


def modes(K: np.ndarray, M: np.ndarray, C: np.ndarray | None = None) -> Modes:
    """The six suspension modes from the generalised eigenproblem ``K phi = w^2 M phi``
    (``scipy.linalg.eigh(K, M)``; platform.md), independent of the point P when K and M are
    about the same P.

    Shapes are mass-normalised (``Phi^T M Phi = I``), each signed so that its largest entry
    is positive. Damping ratios from the modal damping ``Phi^T C Phi``: ``zeta_j = (Phi^T C
    Phi)_jj / (2 w_j)``, its diagonal only. The struts' dampers are not proportional to their
    springs in general, so the modal damping has off-diagonal terms that couple the modes;
    :attr:`Modes.coupling` says how large they are (the damping ratios are the usual
    approximation, good while it is small). An eigenvalue within 1e-9 of the largest of zero
    is a free direction (a rank-deficient K): frequency 0, damping None. A negative one (a
    tangent stiffness that is not positive definite) is a divergence, not a mode: its
    "frequency" is ``-sqrt(-w^2) / 2 pi`` (negative: the growth rate over 2 pi), damping None.
    """
    M = np.asarray(M, float)
    w2, phi = scipy.linalg.eigh(np.asarray(K, float), M)
    free = np.abs(w2) <= RANK_TOLERANCE * max(float(np.max(np.abs(w2))), np.finfo(float).tiny)
    phi = _aligned(w2, phi, M)
    w = np.where(free, 0.0, np.sign(w2) * np.sqrt(np.abs(w2)))
    free |= w2 < 0.0
    for j in range(phi.shape[1]):
        if phi[np.argmax(np.abs(phi[:, j])), j] < 0:
            phi[:, j] = -phi[:, j]
    zeta: list = [None] * len(w)
    coupling = 0.0
    if C is not None:
        cm = phi.T @ np.asarray(C, float) @ phi
        zeta = [None if free[j] else float(cm[j, j] / (2.0 * w[j])) for j in range(len(w))]
        d = np.sqrt(np.abs(np.outer(np.diag(cm), np.diag(cm))))
        live = ~free
        off = np.abs(cm - np.diag(np.diag(cm)))[np.ix_(live, live)]
        scale = d[np.ix_(live, live)]
        coupling = float(np.max(off / np.where(scale > 0, scale, np.inf), initial=0.0))
    return Modes(frequency_hz=w / (2.0 * np.pi), damping_ratio=zeta, shapes=phi, coupling=coupling)


def _aligned(w2: np.ndarray, phi: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Shapes of repeated eigenvalues (a symmetric platform's x and y, rx and ry) turned to the
    axes: eigh returns any M-orthonormal basis of such a subspace; this one has each shape
    zero on the axes the others move most along (picked by QR with column pivoting, so they
    are independent), then M-orthonormalised again (Gram-Schmidt, in M), in the order of the
    axes they move most along (x, y, z, rx, ry, rz). Other shapes are untouched."""
    phi = phi.copy()
    scale = max(float(np.max(np.abs(w2))), np.finfo(float).tiny)
    j = 0
    while j < len(w2):
        end = j + 1
        while end < len(w2) and abs(w2[end] - w2[j]) <= 1e-9 * scale:
            end += 1
        if end - j > 1:
            block = phi[:, j:end]
            _, _, pivot = scipy.linalg.qr(block.T, pivoting=True)   # the axes it moves most along, one per shape
            block = block @ np.linalg.inv(block[pivot[:end - j], :])
            for col in range(block.shape[1]):
                v = block[:, col]
                for prev in range(col):
                    v = v - (block[:, prev] @ M @ v) * block[:, prev]
                block[:, col] = v / np.sqrt(v @ M @ v)
            phi[:, j:end] = block[:, np.argsort(np.argmax(np.diag(M)[:, None] * block ** 2, axis=0))]   # x, y, z, rx, ...
        j = end
    return phi


def weight_wrench(mass_kg: float, com: np.ndarray, point: np.ndarray, g: float) -> np.ndarray:
    """The wrench about P that holds the payload up against its weight (gravity along -z):
    ``[0, 0, m g, ((c - P) x (0, 0, m g))^T]``, N and N m. The struts' static forces solve
    ``J^T tau`` = this."""
    f = np.array([0.0, 0.0, float(mass_kg) * g])
    return np.concatenate([f, np.cross(np.asarray(com, float) - np.asarray(point, float), f)])


def min_norm_forces(J: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """The struts' axial forces tau (N, positive pushing the payload away from the base) of
    least norm with ``J^T tau = F``: ``tau = (J^T)^+ F = J (J^T J)^-1 F`` for J of rank 6
    (Liu, Zheng & Huang 2006; platform.md). Eight struts leave a 2-D null space of J^T:
    internal forces that move nothing, which this solution holds at zero."""
    tau, *_ = np.linalg.lstsq(np.asarray(J, float).T, np.asarray(wrench, float), rcond=None)
    return tau


def rank_and_condition(J: np.ndarray) -> tuple[int, float | None, np.ndarray]:
    """(rank, condition number, singular values) of J. A singular value below
    :data:`RANK_TOLERANCE` of the largest counts as zero; the condition number
    ``s_max / s_min`` is None below rank 6 (a free direction). J's rotation columns are in
    metres, so the condition number depends on the unit of length and on P."""
    sv = np.linalg.svd(np.asarray(J, float), compute_uv=False)
    rank = int(np.sum(sv > RANK_TOLERANCE * sv[0])) if sv.size else 0
    return rank, (float(sv[0] / sv[-1]) if rank == 6 else None), sv


def shape_at(shape: np.ndarray, com: np.ndarray, point: np.ndarray) -> np.ndarray:
    """A pose about P moved to the centre of mass c: the rotation is the same, the
    translation ``t + theta x (c - P)``."""
    t, th = np.asarray(shape[:3], float), np.asarray(shape[3:], float)
    return np.concatenate([t + np.cross(th, np.asarray(com, float) - np.asarray(point, float)), th])


def exact_extensions(a: np.ndarray, b: np.ndarray, point: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Each strut's exact change of length (m) with the payload at pose ``X`` = [dp, theta]
    about P (m, rad; theta a rotation vector, as :meth:`hal.platform.PlatformRig.displace`
    takes it) and the base still: ``|P + dp + R(theta) (b_i - P) - a_i| - |b_i - a_i|``, R by
    Rodrigues' formula (:func:`hal.platform.rotation_matrix`, the sim's kinematics)."""
    a, b, P, X = (np.asarray(v, float) for v in (a, b, point, X))
    moved = P + X[:3] + (b - P) @ rotation_matrix(X[3:]).T
    return np.linalg.norm(moved - a, axis=1) - np.linalg.norm(b - a, axis=1)


def kinematics_error(a: np.ndarray, b: np.ndarray, point: np.ndarray,
                     strokes_m=LINEARITY_STROKES_M) -> list[dict]:
    """How far the small-motion ``dl = J X`` is from the struts' exact lengths: for each axis
    alone and each largest stroke s (m), the payload displaced along that axis by the X that
    makes ``max_i |(J X)_i| = s``, the largest ``|dl_exact,i - (J X)_i|`` over the struts
    (:func:`exact_extensions`), in m and relative to s. The difference is second order in X
    (the struts turning: about ``|dX|^2 / 2 l`` across a strut): four times the error for twice
    the stroke, twice its share of the stroke.
    Returns [{axis, stroke_m, pose (the X, m and rad), error_m, relative}], axis by axis, the
    strokes in order within each."""
    J = jacobian(a, b, point)
    out = []
    for k, axis in enumerate(AXES):
        unit = np.zeros(6)
        unit[k] = 1.0
        per = float(np.max(np.abs(J @ unit)))           # m of largest stroke per m (rad) of pose
        for s in strokes_m:
            X = unit * (float(s) / per)
            err = float(np.max(np.abs(exact_extensions(a, b, point, X) - J @ X)))
            out.append({"axis": axis, "stroke_m": float(s), "pose": X.tolist(), "error_m": err,
                        "relative": err / float(s)})
    return out
