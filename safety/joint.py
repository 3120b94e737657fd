"""Joint space: the arm's state, its barriers, and the change of variables to the solver's.

The joint-space shield (:meth:`safety.filter.SafetyFilter.project_joint`) solves

.. math::

    \\min_{\\dot q} \\|J \\dot q - V_{ref}\\|^2 + \\mu \\|\\dot q\\|^2
    \\quad \\text{s.t.} \\quad
    \\text{every image certificate on } V = J \\dot q, \\quad
    \\text{arm barriers } G_a \\dot q \\ge g_a, \\quad |\\dot q| \\le \\dot q_{max}

with ``J = J_cam(q)`` the camera Jacobian (camera twist in the camera frame, the twist
action's convention). Everything here is pure numpy on plain arrays: the env hands the
arm's state over as a dict (``env.unwrapped.arm_state()``, read by
:meth:`ArmState.from_context`), so :mod:`safety` still imports nothing from the env.

Change of variables (exact)
---------------------------
``H = J^T J + mu I`` is symmetric positive definite for ``mu > 0``; with its Cholesky factor
``H = R^T R`` (``R`` upper triangular) put ``y = R qd``. Then

.. math::

    \\|J \\dot q - V_{ref}\\|^2 + \\mu \\|\\dot q\\|^2
    = \\dot q^T H \\dot q - 2 V_{ref}^T J \\dot q + \\|V_{ref}\\|^2
    = \\|y - y_{ref}\\|^2 + \\|V_{ref}\\|^2 - \\|y_{ref}\\|^2,
    \\qquad y_{ref} = R^{-T} J^T V_{ref},

so the problem is the compiled solver's own ``min ||y - y_ref||^2`` (identity Hessian).
With ``T = J R^{-1}`` the twist is ``V = T y`` and every constraint maps exactly:

* a linear row ``G V >= g`` (CBC, field of view) becomes ``(G T) y >= g``; an arm row
  ``G_a qd >= g_a`` becomes ``(G_a R^{-1}) y >= g_a``;
* the paper's PrCBC ``-(V^T A V + b V + c) >= 0`` becomes ``A' = T^T A T``, ``b' = b T``;
* the tight block ``q V + c0 + psi(P V + p)`` becomes ``q' = q T``, ``P' = P T``;
* the robust block ``q V + c0 - sum_k alpha_k ||M_k V + n_k||_eps`` becomes ``q' = q T``,
  ``M_k' = M_k T``

(a constraint is a function of ``V``; composing it with the linear map ``y -> T y`` keeps
its kind, its concavity and its values: ``f'(y) = f(T y)``). The rate box
``-qd_max <= R^{-1} y <= qd_max`` becomes 12 *hard* linear rows (never relaxed by the
infeasible path, :func:`safety._kernels.project_block`), and the solver's own box on ``y``
is set to ``|y_i| <= sum_j |R_ij| qd_max_j`` (times ``1 + 1e-9``), which every ``y = R qd``
of the rate box satisfies: it is redundant and changes nothing. The infeasible path
therefore returns the least-violation answer *inside the rate box*.

Why the probabilistic guarantees carry over: each certificate of a mode is a statement
about the twist ``V`` (``P(true barrier condition holds at V) >= sigma`` for every ``V`` in
its set, per (obstacle, feature) pair). The joint-space problem imposes that very
constraint on ``V = J qd``; whatever ``qd`` it returns, the twist the camera executes is
``J qd`` (the env executes ``qd`` exactly), which lies in the certificate's set, so the
probability statement applies to it unchanged. Nothing about the noise model or the
set's shape is used; the map being linear is what keeps the set convex (the problem stays
a convex QP/SOCP in ``qd``) and the block kinds unchanged.

Choice of ``mu``
----------------
``mu = 4e-6`` (default) is the env's own damped-least-squares ``lambda^2`` (``dls_damping
= 0.002``): with no active certificate and the rate box inactive the shield's ``qd`` is
exactly the env's twist-mode joint rate ``(J^T J + lambda^2 I)^{-1} J^T V_ref``. The
twist error of the regularisation is ``J qd - V = -mu (J J^T + mu I)^{-1} V``, i.e. a
relative ``mu / (sigma_i^2 + mu)`` along the ``i``-th singular direction: 0.16% at
``sigma_min = 0.05`` (the opt-in singularity floor's tested value), and it bounds
``||qd|| <= ||V|| / (2 sqrt(mu))`` at an exact singularity. Larger ``mu`` trades tracking
for smaller joint rates near singularities; the singularity barrier (opt-in, off by
default: nearing a singularity breaks no certificate here, docs/RESULTS.md), not ``mu``,
keeps the arm away from them. ``H``'s condition number is at most ``1 + sigma_max^2 / mu`` (~4e5), harmless
in float64.

Arm barriers (rows ``G_a qd >= g_a``; ``dh/dt + gamma h >= 0``)
---------------------------------------------------------------
* joint limits: ``h = q_i - q_min_i - margin`` and ``q_max_i - margin - q_i``, ``dh/dt =
  +-qd_i``. With ``joint_gamma * dt <= 1`` the sampled loop keeps them too: the env
  integrates ``q+ = q + qd dt``, and ``qd_i >= -gamma h`` gives ``h+ = h + qd_i dt >= (1 -
  gamma dt) h >= 0``, so the env never has to clamp a joint (``joint_limit_hit``);
* singularity (only with ``sigma_floor`` set): ``h = sigma_min(J) - sigma_floor``, ``dh/dt
  = (d sigma_min / dq) qd`` with the env's analytic gradient (linearised; a test checks it
  against central differences of ``sigma_min`` along ``qd``). ``sigma_min`` is not
  differentiable where the two smallest singular values cross; there the gradient is one
  of the one-sided ones (the env's documented choice) and the row is still a valid
  first-order model of one branch;
* collision, one per (capsule, present sphere): ``h = d - r_capsule - r_sphere - margin``
  with ``d`` the distance of the centre ``c`` to the segment ``[a, b]`` and, by Danskin
  (:mod:`ibvs_geometry.capsule`), ``dh/dt = n . (c_dot - ((1 - t) Ja + t Jb) qd)``,
  ``n = (c - p) / d``: the sphere's own velocity ``c_dot`` enters as a constant.

Rows that cannot bind anywhere in the rate box are dropped (exact, not a heuristic): a row
``G_a qd >= g_a`` holds for every ``|qd| <= qd_max`` iff ``g_a <= -sum_j |G_aj| qd_max_j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ibvs_geometry.capsule import segment_point_closest
from safety.barriers import NormSumCoefficients, TightCoefficients
from safety.constraints import HuberBlock, NormSumBlock, QuadraticBlock
from safety import _arm_kernels
from safety.exceptions import InputError

#: Families of constraint rows, as reported in ``FilterResult.active``.
FAMILIES = ("occlusion", "fov", "joint_limit", "singularity", "collision", "rate")


def _arr(name: str, value, shape: tuple, dtype=float) -> np.ndarray:
    """``value`` as a finite array of ``shape`` (``-1`` matches any length); InputError naming it."""
    try:
        a = np.array(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise InputError(f"ArmState.{name} must be an array of shape {shape}, got {value!r}") from e
    if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape, strict=True)):
        raise InputError(f"ArmState.{name} must have shape {shape}, got shape {a.shape}")
    if dtype is float and not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InputError(f"ArmState.{name} must be finite, got {a[tuple(bad)]!r} at index {tuple(bad.tolist())}")
    return a


@dataclass(frozen=True)
class ArmState:
    """The arm at one control step, on plain arrays (what ``env.unwrapped.arm_state()`` returns).

    Attributes:
        q, q_min, q_max: ``(6,)`` joint angles and limits (rad), ``q_min < q_max``.
        qd_max: ``(6,)`` joint-rate limits (rad/s), ``> 0``.
        dt: control period (s), ``> 0``.
        J_cam: ``(6, 6)`` camera Jacobian, ``[v; w] = J_cam qd`` in the camera frame.
        sigma_min: smallest singular value of ``J_cam``; ``sigma_min_grad`` ``(6,)`` its
            gradient ``d sigma_min / dq``.
        capsule_a, capsule_b: ``(L, 3)`` world endpoints of the link/camera capsules;
            ``capsule_radius (L,)`` ``>= 0``; ``capsule_Ja``, ``capsule_Jb`` ``(L, 3, 6)``
            their linear-velocity Jacobians (``a_dot = Ja qd``); ``capsule_names``.
        sphere_center, sphere_velocity: ``(M, 3)`` world (m, m/s); ``sphere_radius (M,)``
            ``>= 0``; ``sphere_present (M,)`` bool (slot in use).

    Construction validates every field (shape, finiteness, ranges) and raises
    :class:`~safety.exceptions.InputError` naming the field.
    """

    q: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    dt: float
    J_cam: np.ndarray
    sigma_min: float
    sigma_min_grad: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_radius: np.ndarray
    capsule_Ja: np.ndarray
    capsule_Jb: np.ndarray
    sphere_center: np.ndarray
    sphere_velocity: np.ndarray
    sphere_radius: np.ndarray
    sphere_present: np.ndarray
    capsule_names: tuple = ()

    def __post_init__(self):
        set_ = object.__setattr__
        for name in ("q", "q_min", "q_max", "qd_max", "sigma_min_grad"):
            set_(self, name, _arr(name, getattr(self, name), (6,)))
        set_(self, "J_cam", _arr("J_cam", self.J_cam, (6, 6)))
        for name in ("dt", "sigma_min"):
            v = _arr(name, getattr(self, name), ())
            set_(self, name, float(v))
        if not self.dt > 0.0:
            raise InputError(f"ArmState.dt must be > 0, got {self.dt!r}")
        if not self.sigma_min >= 0.0:
            raise InputError(f"ArmState.sigma_min must be >= 0, got {self.sigma_min!r}")
        if not (self.q_min < self.q_max).all():
            raise InputError(f"ArmState.q_min must be < q_max, got q_min={self.q_min!r}, q_max={self.q_max!r}")
        if not (self.qd_max > 0.0).all():
            raise InputError(f"ArmState.qd_max must be > 0, got {self.qd_max!r}")
        a = _arr("capsule_a", self.capsule_a, (-1, 3))
        L = a.shape[0]
        set_(self, "capsule_a", a)
        set_(self, "capsule_b", _arr("capsule_b", self.capsule_b, (L, 3)))
        set_(self, "capsule_radius", _arr("capsule_radius", self.capsule_radius, (L,)))
        set_(self, "capsule_Ja", _arr("capsule_Ja", self.capsule_Ja, (L, 3, 6)))
        set_(self, "capsule_Jb", _arr("capsule_Jb", self.capsule_Jb, (L, 3, 6)))
        if (self.capsule_radius < 0.0).any():
            raise InputError(f"ArmState.capsule_radius must be >= 0, got {self.capsule_radius!r}")
        c = _arr("sphere_center", self.sphere_center, (-1, 3))
        M = c.shape[0]
        set_(self, "sphere_center", c)
        set_(self, "sphere_velocity", _arr("sphere_velocity", self.sphere_velocity, (M, 3)))
        set_(self, "sphere_radius", _arr("sphere_radius", self.sphere_radius, (M,)))
        if (self.sphere_radius < 0.0).any():
            raise InputError(f"ArmState.sphere_radius must be >= 0, got {self.sphere_radius!r}")
        present = np.asarray(self.sphere_present)
        if present.shape != (M,) or present.dtype != bool:
            raise InputError(f"ArmState.sphere_present must be a ({M},) bool array, got {self.sphere_present!r}")
        set_(self, "sphere_present", present.copy())
        names = tuple(str(n) for n in self.capsule_names) if len(self.capsule_names) else tuple(
            f"capsule{i}" for i in range(L))
        if len(names) != L:
            raise InputError(f"ArmState.capsule_names must have {L} names, got {self.capsule_names!r}")
        set_(self, "capsule_names", names)

    @property
    def num_capsules(self) -> int:
        return self.capsule_a.shape[0]

    @property
    def num_spheres(self) -> int:
        return self.sphere_center.shape[0]

    @classmethod
    def from_context(cls, d: dict) -> ArmState:
        """The :class:`ArmState` of the env's ``arm_state()`` dict (keys of the issue-13 contract:
        ``q``, ``q_min``, ``q_max``, ``qd_max``, ``dt``, ``J_cam``, ``sigma_min``,
        ``sigma_min_grad``, ``capsules`` {``names``, ``a``, ``b``, ``radius``, ``Ja``, ``Jb``}
        and ``spheres`` {``center``, ``velocity``, ``radius``, ``present``}).

        Raises:
            InputError: naming a missing key or a field with a bad shape or value.
        """
        if not isinstance(d, dict):
            raise InputError(f"arm_state() must return a dict, got {type(d).__name__}")
        top = ("q", "q_min", "q_max", "qd_max", "dt", "J_cam", "sigma_min", "sigma_min_grad", "capsules", "spheres")
        missing = [k for k in top if k not in d]
        if missing:
            raise InputError(f"arm_state() lacks keys {missing}; got {sorted(d)}")
        caps, sph = d["capsules"], d["spheres"]
        for group, keys, val in (("capsules", ("a", "b", "radius", "Ja", "Jb"), caps),
                                 ("spheres", ("center", "velocity", "radius", "present"), sph)):
            if not isinstance(val, dict):
                raise InputError(f"arm_state()['{group}'] must be a dict, got {type(val).__name__}")
            lack = [k for k in keys if k not in val]
            if lack:
                raise InputError(f"arm_state()['{group}'] lacks keys {lack}; got {sorted(val)}")
        present = np.asarray(sph["present"])
        if present.dtype != bool:
            raise InputError(f"arm_state()['spheres']['present'] must be bool, got dtype {present.dtype}")
        return cls(
            q=d["q"], q_min=d["q_min"], q_max=d["q_max"], qd_max=d["qd_max"], dt=d["dt"], J_cam=d["J_cam"],
            sigma_min=d["sigma_min"], sigma_min_grad=d["sigma_min_grad"], capsule_a=caps["a"],
            capsule_b=caps["b"], capsule_radius=caps["radius"], capsule_Ja=caps["Ja"], capsule_Jb=caps["Jb"],
            sphere_center=sph["center"], sphere_velocity=sph["velocity"], sphere_radius=sph["radius"],
            sphere_present=present, capsule_names=tuple(caps.get("names", ())),
        )


# ----------------------------------------------------------------------------- barrier rows


def joint_limit_rows(arm: ArmState, gamma: float, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(G, g)`` ``(12, 6)``, ``(12,)``: ``qd_i >= -gamma (q_i - q_min_i - margin)`` (rows 0-5)
    and ``-qd_i >= -gamma (q_max_i - margin - q_i)`` (rows 6-11)."""
    eye = np.eye(6)
    G = np.vstack((eye, -eye))
    h = np.concatenate((arm.q - arm.q_min - margin, arm.q_max - margin - arm.q))
    return G, -gamma * h


def singularity_row(arm: ArmState, gamma: float, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """``(G (1, 6), g (1,))``: ``(d sigma_min/dq) qd >= -gamma (sigma_min - floor)``."""
    return arm.sigma_min_grad.reshape(1, 6).copy(), np.array([-gamma * (arm.sigma_min - floor)])


def collision_terms(arm: ArmState, margin: float = 0.0):
    """Per (capsule, present sphere) pair, capsule-major: ``(h (P,), Jh (P, 6), drift (P,),
    pairs (P, 2))`` with ``h = d - r_capsule - r_sphere - margin`` and
    ``dh/dt = Jh qd + drift``, ``Jh = -n^T ((1 - t) Ja + t Jb)``, ``drift = n . c_dot``
    (Danskin; ``n = (c - p) / d``). ``pairs[j] = (capsule index, sphere index)``.

    Where ``d = 0`` (the centre on the segment: the sphere already penetrates by its radius)
    ``n`` is undefined; any unit vector is a subgradient direction of the distance there,
    and ``n`` is taken orthogonal to the segment (the direction ``d`` grows fastest).
    """
    ks = np.flatnonzero(arm.sphere_present)
    L = arm.num_capsules
    if ks.size == 0 or L == 0:
        return np.zeros(0), np.zeros((0, 6)), np.zeros(0), np.zeros((0, 2), dtype=int)
    a = np.repeat(arm.capsule_a, ks.size, axis=0)
    b = np.repeat(arm.capsule_b, ks.size, axis=0)
    c = np.tile(arm.sphere_center[ks], (L, 1))
    t, p, d = segment_point_closest(a, b, c)
    diff = c - p
    n = np.empty_like(diff)
    pos = d > 1e-12
    n[pos] = diff[pos] / d[pos, None]
    for j in np.flatnonzero(~pos):  # centre on the segment axis
        u = b[j] - a[j]
        e = np.eye(3)[int(np.argmin(np.abs(u)))] if np.any(u) else np.array([0.0, 0.0, 1.0])
        w = e - u * (e @ u) / max(u @ u, 1e-300)
        n[j] = w / np.linalg.norm(w)
    Ja = np.repeat(arm.capsule_Ja, ks.size, axis=0)
    Jb = np.repeat(arm.capsule_Jb, ks.size, axis=0)
    Jp = (1.0 - t)[:, None, None] * Ja + t[:, None, None] * Jb
    Jh = -np.einsum("pi,pij->pj", n, Jp)
    drift = np.einsum("pi,pi->p", n, np.tile(arm.sphere_velocity[ks], (L, 1)))
    r_caps = np.repeat(arm.capsule_radius, ks.size)
    r_sph = np.tile(arm.sphere_radius[ks], L)
    h = d - r_caps - r_sph - margin
    pairs = np.column_stack((np.repeat(np.arange(L), ks.size), np.tile(ks, L)))
    return h, Jh, drift, pairs


def collision_rows(arm: ArmState, gamma: float, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(G (P, 6), g (P,))``: ``Jh qd >= -gamma h - drift`` per pair (:func:`collision_terms`)."""
    h, Jh, drift, _ = collision_terms(arm, margin)
    return Jh, -gamma * h - drift


def arm_rows(arm: ArmState, joint_gamma: float, joint_margin: float, sigma_floor: float | None,
             singularity_gamma: float, collision_gamma: float, collision_margin: float):
    """Every arm row that can bind in the rate box: ``(G (k, 6), g (k,), families (k,) codes into
    ("joint_limit", "singularity", "collision"))``, joint limits (6 lower, 6 upper), then the
    singularity row (if ``sigma_floor`` is not None), then the collision pairs capsule-major.
    The compiled per-step path (:func:`safety._arm_kernels.arm_rows`) of
    :func:`joint_limit_rows`, :func:`singularity_row`, :func:`collision_rows` and
    :func:`never_binding` (the tests check they agree)."""
    return _arm_kernels.arm_rows(
        arm.q, arm.q_min, arm.q_max, arm.qd_max, arm.sigma_min, arm.sigma_min_grad, sigma_floor is not None,
        arm.capsule_a, arm.capsule_b, arm.capsule_radius, arm.capsule_Ja, arm.capsule_Jb, arm.sphere_center,
        arm.sphere_velocity, arm.sphere_radius, arm.sphere_present, float(joint_gamma), float(joint_margin),
        float(singularity_gamma), 0.0 if sigma_floor is None else float(sigma_floor), float(collision_gamma),
        float(collision_margin))


def never_binding(G: np.ndarray, g: np.ndarray, qd_max: np.ndarray) -> np.ndarray:
    """Rows of ``G qd >= g`` that hold for every ``|qd| <= qd_max``: ``g <= -|G| qd_max``."""
    return g <= -(np.abs(G) @ qd_max) - 1e-12 * (1.0 + np.abs(g))


# ----------------------------------------------------------------------------- change of variables


class JointMap:
    """The change of variables ``y = R qd`` of one step (see the module docstring).

    Attributes: ``J (6, 6)``, ``mu``, ``R`` (upper triangular, ``R^T R = J^T J + mu I``),
    ``Rinv``, ``T = J R^-1`` (``V = T y``), ``qd_max``, ``y_bound`` (the redundant box on
    ``y``).
    """

    def __init__(self, J: np.ndarray, mu: float, qd_max: np.ndarray):
        R, Rinv, T, y_bound, ok = _arm_kernels.joint_map(np.ascontiguousarray(J, dtype=np.float64), float(mu),
                                                        np.ascontiguousarray(qd_max, dtype=np.float64))
        if not ok:  # cannot happen for mu > 0 and finite J
            raise InputError(f"J^T J + mu I is not positive definite (mu={mu!r}, J={J!r})")
        self.J = J
        self.mu = mu
        self.R = R
        self.Rinv = Rinv
        self.T = T
        self.qd_max = qd_max
        self.y_bound = y_bound

    def y_ref(self, v_ref: np.ndarray) -> np.ndarray:
        """``R^-T J^T v_ref``."""
        return self.Rinv.T @ (self.J.T @ v_ref)

    def rate_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The rate box as rows on ``y``: ``R^-1 y >= -qd_max``, ``-R^-1 y >= -qd_max``."""
        return np.vstack((self.Rinv, -self.Rinv)), np.concatenate((-self.qd_max, -self.qd_max))

    def block(self, block):
        """The nonlinear block ``f(V)`` as the block ``f(T y)`` of the same kind (exact)."""
        return block_in_y(block, self.T)


def block_in_y(block, T: np.ndarray):
    """The nonlinear block ``f(V)`` as the block ``f(T y)`` of the same kind (exact; None for None)."""
    if block is None:
        return None
    if isinstance(block, QuadraticBlock):
        A = T.T @ block.A @ T  # (T^T A_i T for every i, broadcast)
        return QuadraticBlock(A, block.b @ T, block.c)
    if isinstance(block, HuberBlock):
        return HuberBlock(TightCoefficients(q=block.q @ T, c0=block.c0, P=block.P @ T, p=block.p,
                                            gamma=block.gamma, r=block.r))
    if isinstance(block, NormSumBlock):
        return NormSumBlock(NormSumCoefficients(q=block.q @ T, c0=block.c0, M=block.M @ T, n=block.n,
                                                alpha=block.alpha, eps=float(np.sqrt(block.eps2))))
    raise TypeError(f"unknown block type {type(block).__name__}")
