"""Certificate coefficients as concave constraint functions ``f(V) >= 0`` for the solver.

Linear rows (CBC, field of view) are passed to the solver as ``(G, g)`` with ``G V >= g``.
Each nonlinear block holds the coefficients of ``m`` constraints (one per feature) and
evaluates, at a twist ``V``:

* ``values(V) -> f (m,)`` and ``gradients -> (m, 6)`` (:meth:`evaluate`);
* ``curvature(lam) -> (6, 6)``: ``sum_j lam_j (-Hess f_j(V))``, the block's contribution
  to the Lagrangian Hessian of ``min ||V - V_ref||^2`` (positive semi-definite because every
  ``f_j`` is concave and ``lam >= 0``).

All functions are concave, so every feasible set is convex and the projection has a
unique solution. Pure numpy; the formulas come from :mod:`safety.barriers`.

``kernel`` is the same block as the typed record the compiled solver evaluates
(:class:`safety._kernels.KernelBlock`: every constraint written ``q_i V + c_i + phi_i(V)``,
one field per coefficient, none with two meanings); ``tests/test_safety_solver.py``
checks that both evaluations agree.
"""

from __future__ import annotations

import numpy as np

from safety._kernels import HUBER, NONE, NORM_SUM, QUADRATIC, KernelBlock
from safety.barriers import NormSumCoefficients, TightCoefficients


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


# empty arrays for a record's unused fields (fixed dimensions: one compiled version)
_NO_A = np.zeros((0, 6, 6))
_NO_P = np.zeros((0, 1, 1, 6))
_NO_p = np.zeros((0, 1, 1))
_NO_alpha = np.zeros((0, 1))

#: ``KernelBlock`` from a plain tuple (``tuple.__new__``: the generated keyword-checking
#: ``__new__`` costs more than the rest of a block's construction).
def _new_record(fields: tuple) -> KernelBlock:
    return tuple.__new__(KernelBlock, fields)


#: The record of "no nonlinear block" (linear rows only).
NO_BLOCK = KernelBlock(NONE, _NO_A, np.zeros((0, 6)), np.zeros(0), _NO_P, _NO_p, _NO_alpha, 0.0, 0.0, 0.0)


class QuadraticBlock:
    """``f(V) = -(V^T A V + b V + c)``: the paper's PrCBC (``A`` positive semi-definite).

    ``grad f = -(2 A V + b)``, ``-Hess f = 2 A``: the quadratic model is exact.
    """

    nonlinear = True

    def __init__(self, A: np.ndarray, b: np.ndarray, c: np.ndarray):
        self.A = np.ascontiguousarray(A, dtype=float)
        self.b = np.ascontiguousarray(b, dtype=float)
        self.c = np.ascontiguousarray(c, dtype=float)
        self.count = self.c.shape[0]
        self._A2 = None  # 2 A flattened, built by the first curvature() (the solver has its own)
        # f = q V + c - V^T A V with q = -b, c = -c (negation returns fresh C-contiguous float64)
        self.kernel = _new_record((QUADRATIC, self.A, -self.b, -self.c, _NO_P, _NO_p, _NO_alpha, 0.0, 0.0, 0.0))

    def evaluate(self, V: np.ndarray):
        AV = self.A @ V
        f = -(AV @ V + self.b @ V + self.c)
        return f, -(2.0 * AV + self.b)

    def values(self, V: np.ndarray) -> np.ndarray:
        return -((self.A @ V) @ V + self.b @ V + self.c)

    def curvature(self, lam: np.ndarray) -> np.ndarray:
        if self._A2 is None:
            self._A2 = 2.0 * self.A.reshape(self.count, 36)
        return (lam @ self._A2).reshape(6, 6)


class HuberBlock:
    """``f(V) = q V + c0 + psi(P V + p)``, ``psi`` the negative Huber function (tight PrCBC).

    With ``u = P V + p``, ``nu = ||u||`` and threshold ``gamma r``:

    * ``nu < gamma r``: ``psi = -nu^2/gamma``, ``grad psi = -2 u / gamma``,
      ``-Hess psi = (2/gamma) I``;
    * ``nu >= gamma r``: ``psi = gamma r^2 - 2 r nu``, ``grad psi = -2 r u / nu``,
      ``-Hess psi = 2 r (I - u u^T / nu^2) / nu``.

    ``psi`` is ``C^1``; its Hessian jumps at the threshold, where the semismooth Newton steps
    of the solver still converge.
    """

    nonlinear = True

    def __init__(self, coeffs: TightCoefficients):
        self.q = coeffs.q
        self.c0 = coeffs.c0
        self.P = coeffs.P
        self.p = coeffs.p
        self.gamma = coeffs.gamma
        self.r = coeffs.r
        self.count = self.c0.shape[0]
        self._u = None
        m = self.count
        self.kernel = _new_record((
            HUBER, _NO_A, _f64(self.q), _f64(self.c0), _f64(self.P).reshape(m, 1, 2, 6),
            _f64(self.p).reshape(m, 1, 2), _NO_alpha, float(self.gamma), float(self.r), 0.0,
        ))
        self._nu = None

    def _psi(self, V):
        u = self.P @ V + self.p
        nu = np.sqrt(np.einsum("mk,mk->m", u, u))
        thr = self.gamma * self.r
        lin = nu >= thr
        psi = np.where(lin, self.gamma * self.r * self.r - 2.0 * self.r * nu, -(nu * nu) / self.gamma)
        if self.r == 0.0:
            psi = np.zeros_like(nu)
        return u, nu, lin, psi

    def evaluate(self, V: np.ndarray):
        u, nu, lin, psi = self._psi(V)
        self._u, self._nu, self._lin = u, nu, lin
        if self.r == 0.0:  # no noise: psi = 0, the plain CBC
            return self.q @ V + self.c0, self.q.copy()
        scale = np.where(lin, -2.0 * self.r / np.where(lin, nu, 1.0), -2.0 / self.gamma)
        dpsi = scale[:, None] * u
        grad = self.q + np.einsum("mk,mkj->mj", dpsi, self.P)
        return self.q @ V + self.c0 + psi, grad

    def values(self, V: np.ndarray) -> np.ndarray:
        return self.q @ V + self.c0 + self._psi(V)[3]

    def curvature(self, lam: np.ndarray) -> np.ndarray:
        u, nu, lin = self._u, self._nu, self._lin
        H = np.zeros((6, 6))
        if self.r == 0.0:
            return H
        for j in np.flatnonzero(lam > 0.0):
            Pj = self.P[j]
            if lin[j]:
                uh = u[j] / nu[j]
                W = (2.0 * self.r / nu[j]) * (np.eye(2) - np.outer(uh, uh))
            else:
                W = (2.0 / self.gamma) * np.eye(2)
            H += lam[j] * (Pj.T @ W @ Pj)
        return H


class NormSumBlock:
    """``f(V) = q V + c0 - sum_k alpha_k sqrt(||M_k V + n_k||^2 + eps^2)`` (robust PrCBC).

    With ``z_k = M_k V + n_k`` and ``nz_k = sqrt(||z_k||^2 + eps^2)``:
    ``grad f = q - sum_k alpha_k M_k^T z_k / nz_k`` and
    ``-Hess f = sum_k alpha_k (M_k^T M_k / nz_k - M_k^T z_k z_k^T M_k / nz_k^3)``.
    """

    nonlinear = True

    def __init__(self, coeffs: NormSumCoefficients):
        self.q = coeffs.q
        self.c0 = coeffs.c0
        self.M = coeffs.M
        self.n = coeffs.n
        self.alpha = coeffs.alpha
        self.eps2 = coeffs.eps**2
        self.count = self.c0.shape[0]
        self._z = None
        self.kernel = _new_record((
            NORM_SUM, _NO_A, _f64(self.q), _f64(self.c0), _f64(self.M), _f64(self.n), _f64(self.alpha),
            0.0, 0.0, float(self.eps2),
        ))
        self._nz = None

    def _norms(self, V):
        z = self.M @ V + self.n
        nz = np.sqrt(np.einsum("mkl,mkl->mk", z, z) + self.eps2)
        return z, nz

    def evaluate(self, V: np.ndarray):
        z, nz = self._norms(V)
        self._z, self._nz = z, nz
        w = self.alpha / nz
        grad = self.q - np.einsum("mk,mkl,mklj->mj", w, z, self.M)
        return self.q @ V + self.c0 - np.einsum("mk,mk->m", self.alpha, nz), grad

    def values(self, V: np.ndarray) -> np.ndarray:
        return self.q @ V + self.c0 - np.einsum("mk,mk->m", self.alpha, self._norms(V)[1])

    def curvature(self, lam: np.ndarray) -> np.ndarray:
        z, nz = self._z, self._nz
        idx = np.flatnonzero(lam > 0.0)
        if idx.size == 0:
            return np.zeros((6, 6))
        M = self.M[idx]
        w = lam[idx, None] * self.alpha[idx] / nz[idx]
        MtM = np.einsum("mk,mklj,mkli->ij", w, M, M)
        Mz = np.einsum("mkl,mklj->mkj", z[idx], M)
        w3 = w / (nz[idx] ** 2)
        return MtM - np.einsum("mk,mki,mkj->ij", w3, Mz, Mz)
