"""Control barrier certificates for occlusion-free IBVS: the maths, in pure numpy.

This module turns one (measured) image state into the coefficients of the shield's
constraints on the camera twist ``V = [vx, vy, vz, wx, wy, wz]`` (camera frame, m/s and
rad/s). It has no solver and no Gymnasium dependency; :mod:`safety.constraints` wraps the
coefficients as concave functions ``f(V) >= 0`` for the solver, and
:mod:`safety.filter` picks which ones to use. The image geometry itself (projection,
``L(x, y, Z)``, the radius rows, the cone radius) is imported from :mod:`ibvs_geometry`,
which the environment imports too, so the shield and the ground truth share one copy of
every formula (docs/DESIGN.md §6).

Notation (docs/DESIGN.md §3): feature ``i`` is ``s_i = (x_i, y_i)`` (normalized), the obstacle
centre is ``s_o``, ``Ds_i = s_i - s_o``, ``DL_i = L(x_i, y_i, Z_i) - L(x_o, y_o, Z_o)``, the
obstacle's image radius is ``R_n`` with rate row ``dR_n/dt = L_r V``, and ``gamma > 0`` is
the class-K gain. With an optional obstacle drift (the image motion caused by the
obstacle's *own* velocity, ``ds_o/dt = L_o V + sdot_d`` and ``dR_n/dt = L_r V + Rdot_d``)
the relative image velocity and radius rate are the affine maps

.. math::

    a_i(V) = DL_i V + a_0, \\quad a_0 = -\\dot s_d, \\qquad
    \\ell(V) = L_r V + \\ell_0, \\quad \\ell_0 = \\dot R_d .

Without drift ``a_0 = 0`` and ``ell_0 = 0``, which is the paper's model.

Several obstacles (``M`` spheres, :attr:`ImageState.num_obstacles`): a feature is occluded
when it lies in *any* keep-out disc, so the safe set is the intersection of the safe sets of
the (obstacle, feature) pairs and every certificate below is imposed once per pair. Rows
are stacked obstacle-major: row ``k m + i`` is obstacle ``k``, feature ``i`` (``m``
features). The features' ``L`` is computed once for all obstacles.

Barrier and certificate (CBC, exact measurements)::

    h_i = ||Ds_i||^2 - R_n^2
    dh_i/dt = 2 Ds_i^T a_i(V) - 2 R_n l(V)
    CBC_i(V) = dh_i/dt + gamma h_i >= 0                      (one affine row per feature)

Radius models (``radius_model``): ``"disc"`` is the paper's ``R_n = R / Z_o`` with
:func:`ibvs_geometry.radius_interaction_row`; ``"cone"`` uses the radius ``R_c`` of the
smallest image disc around ``s_o`` that holds the sphere's whole view cone
(:func:`ibvs_geometry.sphere_image_radius` with ``model="cone"`` and
:func:`ibvs_geometry.cone_radius_interaction_row`). ``||Ds_i|| >= R_c`` proves that the 3-D
line of sight to feature ``i`` misses the sphere; ``||Ds_i|| >= R / Z_o`` does not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.stats import norm

from ibvs_geometry import (
    CONE_RADIUS_CAP,
    SPHERE_RADIUS_MODELS,
    cone_radius_interaction_row,
    interaction_matrix_gradients,
    point_interaction_matrix,
    sphere_image_radius,
    sphere_radius_terms,
)
from safety.exceptions import ConfigError, InputError

RADIUS_MODELS = SPHERE_RADIUS_MODELS

# CONE_RADIUS_CAP (imported above, re-exported): the cone radius used when the true one is
# infinite; every certificate is then violated and the filter reports the state infeasible.

#: Central-difference step (normalized units) for the derivatives of the cone radius with
#: respect to the obstacle centre, used only by the robust variant with ``"cone"``.
_CONE_FD_STEP = 1e-6

_ZERO2 = np.zeros(2)
_ZERO2.setflags(write=False)


def finite_float(name: str, value) -> float:
    """``float(value)``, or :class:`ConfigError` naming ``name`` if it is not a finite number."""
    try:
        out = float(value)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{name} must be a number, got {value!r}") from e
    if not np.isfinite(out):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return out


def _as_float_array(name: str, value, shape: tuple) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be an array of numbers, got {value!r}") from e
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape} (value {value!r})")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr!r}")
    arr.setflags(write=False)
    return arr


def _as_positive_float(name: str, value) -> float:
    try:
        out = float(np.asarray(value, dtype=float).reshape(()))
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be a positive scalar, got {value!r}") from e
    if not np.isfinite(out) or out <= 0.0:
        raise InputError(f"{name} must be finite and > 0, got {value!r}")
    return out


def _as_obstacle_array(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` as a read-only float array of ``shape``; the error names ``name`` and the
    shapes (the obstacle fields must agree on the number of obstacles ``M``)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be an array of numbers, got {value!r}") from e
    if arr.shape != shape:
        raise InputError(
            f"{name} must have shape {shape} (one entry per obstacle, M = {shape[0]} from obstacle_center), "
            f"got shape {arr.shape} (value {value!r})"
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ImageState:
    """One measured image state, everything the shield needs at one control step.

    The state holds ``M >= 1`` spherical obstacles. One obstacle is given as today
    (``obstacle_center`` of shape ``(2,)``, scalar depth, radius and radius rate); several
    as arrays with one row or entry per obstacle (``(M, 2)`` centres, ``(M,)`` depths,
    radii and rates, ``(M, 2)`` drift velocities). A ``(1, 2)`` centre with ``(1,)`` arrays
    is the single-obstacle state in array form: every certificate is bit-identical to the
    scalar form. The fields keep the form they were given in.

    Attributes:
        features: ``(m, 2)`` normalized feature coordinates ``s_i`` (measured, noisy).
        depths: ``(m,)`` feature depths ``Z_i`` in metres (> 0).
        obstacle_center: ``(2,)`` or ``(M, 2)`` normalized obstacle centres ``s_o``
            (measured, noisy).
        obstacle_depth: depth ``Z_o`` of each obstacle centre, metres (> 0): a float, or
            ``(M,)`` with an ``(M, 2)`` centre.
        obstacle_radius: *metric* sphere radius ``R`` in metres (> 0), float or ``(M,)``;
            the paper's normalized radius is ``R_n = R / Z_o``.
        focal_px: focal length in pixels, or ``None``. Only used to convert to pixels.
        image_bounds: ``(x_min, x_max, y_min, y_max)`` in normalized coordinates, needed by
            the field-of-view barriers; ``None`` if unknown.
        obstacle_image_velocity: ``(2,)`` or ``(M, 2)`` image velocity ``sdot_d`` of each
            obstacle centre caused by the obstacle's own motion (1/s), or ``None``.
        obstacle_radius_rate: rate ``Rdot_d`` of ``R_n = R / Z_o`` caused by each
            obstacle's own motion (1/s), float or ``(M,)``, or ``None``. Given together
            with ``obstacle_image_velocity`` or not at all.

    Raises:
        InputError: (a ``ValueError``) on a wrong shape (including centres, depths, radii
            and drifts that disagree on ``M``), a non-numeric or non-finite value or a
            non-positive depth, radius or focal length; the message names the field, the
            shapes and the value.
    """

    features: np.ndarray
    depths: np.ndarray
    obstacle_center: np.ndarray
    obstacle_depth: float | np.ndarray
    obstacle_radius: float | np.ndarray
    focal_px: float | None = None
    image_bounds: tuple[float, float, float, float] | None = None
    obstacle_image_velocity: np.ndarray | None = None
    obstacle_radius_rate: float | np.ndarray | None = None

    def __post_init__(self):
        try:
            feats = np.array(self.features, dtype=float)
        except (TypeError, ValueError) as e:
            raise InputError(f"features must be an (m, 2) array of numbers, got {self.features!r}") from e
        if feats.ndim != 2 or feats.shape[1] != 2 or feats.shape[0] < 1:
            raise InputError(f"features must have shape (m, 2) with m >= 1, got {feats.shape}")
        m = feats.shape[0]
        object.__setattr__(self, "features", _as_float_array("features", feats, (m, 2)))
        depths = _as_float_array("depths", self.depths, (m,))
        if np.any(depths <= 0.0):
            raise InputError(f"depths must be > 0, got {depths!r}")
        object.__setattr__(self, "depths", depths)
        if self.focal_px is not None:
            object.__setattr__(self, "focal_px", _as_positive_float("focal_px", self.focal_px))
        if self.image_bounds is not None:
            b = _as_float_array("image_bounds", self.image_bounds, (4,))
            if not (b[0] < b[1] and b[2] < b[3]):
                raise InputError(f"image_bounds must be (x_min, x_max, y_min, y_max) with min < max, got {tuple(b)}")
            object.__setattr__(self, "image_bounds", tuple(float(v) for v in b))
        has_v = self.obstacle_image_velocity is not None
        has_r = self.obstacle_radius_rate is not None
        if has_v != has_r:
            raise InputError(
                "obstacle_image_velocity and obstacle_radius_rate must be given together, got "
                f"{self.obstacle_image_velocity!r} and {self.obstacle_radius_rate!r}"
            )
        if np.ndim(self.obstacle_center) == 1:
            self._init_single(has_v)
        else:
            self._init_multi(has_v)

        # Stacked layout for one call of point_interaction_matrix (features, then obstacles).
        M = self._obs_centers.shape[0]
        pts = np.empty((m + M, 2))
        pts[:m] = self.features
        pts[m:] = self._obs_centers
        zs = np.empty(m + M)
        zs[:m] = self.depths
        zs[m:] = self._obs_depths
        object.__setattr__(self, "_points", pts)
        object.__setattr__(self, "_point_depths", zs)

    def _init_single(self, has_v: bool) -> None:
        """The single-obstacle form: ``(2,)`` centre, scalar depth, radius and rate."""
        c = _as_float_array("obstacle_center", self.obstacle_center, (2,))
        object.__setattr__(self, "obstacle_center", c)
        Z_o = _as_positive_float("obstacle_depth", self.obstacle_depth)
        R = _as_positive_float("obstacle_radius", self.obstacle_radius)
        object.__setattr__(self, "obstacle_depth", Z_o)
        object.__setattr__(self, "obstacle_radius", R)
        sdot = rate = None
        if has_v:
            sdot = _as_float_array("obstacle_image_velocity", self.obstacle_image_velocity, (2,))
            object.__setattr__(self, "obstacle_image_velocity", sdot)
            try:
                rate = float(np.asarray(self.obstacle_radius_rate, dtype=float).reshape(()))
            except (TypeError, ValueError) as e:
                raise InputError(
                    f"obstacle_radius_rate must be a number for one obstacle (obstacle_center of shape (2,)), "
                    f"got {self.obstacle_radius_rate!r}"
                ) from e
            if not np.isfinite(rate):
                raise InputError(f"obstacle_radius_rate must be finite, got {self.obstacle_radius_rate!r}")
            object.__setattr__(self, "obstacle_radius_rate", rate)
        object.__setattr__(self, "_obs_centers", c.reshape(1, 2))
        object.__setattr__(self, "_obs_depths", np.array([Z_o]))
        object.__setattr__(self, "_obstacles", (_Obstacle(c, Z_o, R, sdot, rate),))

    def _init_multi(self, has_v: bool) -> None:
        """The array form: ``(M, 2)`` centres and ``(M,)`` depths, radii and rates."""
        try:
            c = np.array(self.obstacle_center, dtype=float)
        except (TypeError, ValueError) as e:
            raise InputError(f"obstacle_center must be a (2,) or (M, 2) array of numbers, got "
                             f"{self.obstacle_center!r}") from e
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 1:
            raise InputError(f"obstacle_center must have shape (2,) or (M, 2) with M >= 1, got {c.shape}")
        M = c.shape[0]
        c = _as_float_array("obstacle_center", c, (M, 2))
        Z_o = _as_obstacle_array("obstacle_depth", self.obstacle_depth, (M,))
        R = _as_obstacle_array("obstacle_radius", self.obstacle_radius, (M,))
        if np.any(Z_o <= 0.0):
            raise InputError(f"obstacle_depth must be > 0 for every obstacle, got {Z_o!r}")
        if np.any(R <= 0.0):
            raise InputError(f"obstacle_radius must be > 0 for every obstacle, got {R!r}")
        object.__setattr__(self, "obstacle_center", c)
        object.__setattr__(self, "obstacle_depth", Z_o)
        object.__setattr__(self, "obstacle_radius", R)
        sdot = rate = None
        if has_v:
            sdot = _as_obstacle_array("obstacle_image_velocity", self.obstacle_image_velocity, (M, 2))
            rate = _as_obstacle_array("obstacle_radius_rate", self.obstacle_radius_rate, (M,))
            object.__setattr__(self, "obstacle_image_velocity", sdot)
            object.__setattr__(self, "obstacle_radius_rate", rate)
        object.__setattr__(self, "_obs_centers", c)
        object.__setattr__(self, "_obs_depths", np.array(Z_o))
        obstacles = tuple(
            _Obstacle(c[k], float(Z_o[k]), float(R[k]), None if sdot is None else sdot[k],
                      None if rate is None else float(rate[k]))
            for k in range(M)
        )
        object.__setattr__(self, "_obstacles", obstacles)

    @property
    def num_features(self) -> int:
        return self.features.shape[0]

    @property
    def num_obstacles(self) -> int:
        """``M``, the number of obstacles (1 for the single-obstacle form)."""
        return len(self._obstacles)

    @property
    def has_drift(self) -> bool:
        return self.obstacle_image_velocity is not None

    @property
    def normalized_radius(self) -> float | np.ndarray:
        """The paper's ``R_n = R / Z_o`` (float, or ``(M,)`` for the array form)."""
        return self.obstacle_radius / self.obstacle_depth


class _Obstacle(NamedTuple):
    """One obstacle of an :class:`ImageState` (private): centre ``(2,)``, depth ``Z_o``,
    metric radius ``R``, drift velocity ``(2,)`` and radius rate (or ``None``)."""

    center: np.ndarray
    depth: float
    radius: float
    velocity: np.ndarray | None
    rate: float | None


@dataclass(frozen=True)
class BarrierTerms:
    """The per-feature quantities of one obstacle that every certificate is built from.

    ``Ds (m, 2)``, ``DL (m, 2, 6)``, ``a0 (2,)``, ``R_n``, ``L_r (6,)``, ``l0``,
    ``L (m, 2, 6)`` (features), ``L_o (2, 6)``, ``h (m,)`` (see the module docstring).

    ``radius_capped`` is True when the cone radius is replaced by :data:`CONE_RADIUS_CAP`
    (see :func:`obstacle_radius_terms`): then ``R_n = CONE_RADIUS_CAP`` and
    ``L_r = 0``, ``l0 = 0`` (the rate of a constant), every ``h_i`` is far below 0 and the
    filter reports the state infeasible; nothing is silently zeroed in a valid state.
    """

    Ds: np.ndarray
    DL: np.ndarray
    a0: np.ndarray
    R_n: float
    L_r: np.ndarray
    l0: float
    L: np.ndarray
    L_o: np.ndarray
    h: np.ndarray
    radius_capped: bool = False


@dataclass(frozen=True)
class StackedTerms:
    """The :class:`BarrierTerms` of ``M > 1`` obstacles, one per obstacle in ``parts``.

    The keep-out set of several spheres is the union of their discs, so the safe set is
    the intersection of one barrier per (obstacle, feature) pair. The pair fields are
    stacked obstacle-major: row ``k m + i`` is the pair (obstacle ``k``, feature ``i``):
    ``Ds (M m, 2)``, ``DL (M m, 2, 6)``, ``h (M m,)``. The per-obstacle fields have one
    row per obstacle: ``R_n (M,)``, ``L_r (M, 6)``, ``a0 (M, 2)``, ``l0 (M,)``,
    ``L_o (M, 2, 6)``, ``radius_capped (M,)``; ``L (m, 2, 6)`` is the features' (computed
    once for all obstacles).
    """

    parts: tuple

    @property
    def L(self) -> np.ndarray:
        return self.parts[0].L

    def _rows(self, name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in self.parts])

    def _per_obstacle(self, name: str) -> np.ndarray:
        return np.array([getattr(p, name) for p in self.parts])

    @property
    def Ds(self) -> np.ndarray:
        return self._rows("Ds")

    @property
    def DL(self) -> np.ndarray:
        return self._rows("DL")

    @property
    def h(self) -> np.ndarray:
        return self._rows("h")

    @property
    def R_n(self) -> np.ndarray:
        return self._per_obstacle("R_n")

    @property
    def L_r(self) -> np.ndarray:
        return self._per_obstacle("L_r")

    @property
    def a0(self) -> np.ndarray:
        return self._per_obstacle("a0")

    @property
    def l0(self) -> np.ndarray:
        return self._per_obstacle("l0")

    @property
    def L_o(self) -> np.ndarray:
        return self._per_obstacle("L_o")

    @property
    def radius_capped(self) -> np.ndarray:
        return self._per_obstacle("radius_capped")


def _check_radius_model(radius_model: str) -> None:
    if radius_model not in RADIUS_MODELS:
        raise ConfigError(f"unknown radius_model {radius_model!r}; expected one of {RADIUS_MODELS}")


def obstacle_radius_terms(state: ImageState, radius_model: str = "disc"):
    """``(R_n, L_r)``: each obstacle's image radius under ``radius_model`` and its rate row.

    ``"disc"``: ``R_n = R / Z_o``, ``L_r = [0, 0, R/Z_o^2, R y_o/Z_o, -R x_o/Z_o, 0]``.
    ``"cone"``: ``R_c`` and ``L_c`` from :mod:`ibvs_geometry.sphere`. A radius that is
    infinite or above :data:`CONE_RADIUS_CAP` is replaced by the cap with a zero row (the
    rate of a constant; :func:`ibvs_geometry.sphere_radius_terms`, shared with the
    MPC-CBF): every certificate is then violated and the state is reported infeasible
    (:func:`barrier_terms` sets ``radius_capped``).

    Returns:
        ``(float, (6,))`` for a single-obstacle state, ``((M,), (M, 6))`` for the array form.
    """
    _check_radius_model(radius_model)
    if np.ndim(state.obstacle_center) == 1:
        return _radius_terms(state._obstacles[0], radius_model)
    pairs = [_radius_terms(ob, radius_model) for ob in state._obstacles]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _radius_terms(ob: _Obstacle, radius_model: str) -> tuple[float, np.ndarray]:
    x_o, y_o = ob.center.tolist()  # Python floats: faster scalar maths
    return sphere_radius_terms(x_o, y_o, ob.depth, ob.radius, radius_model)


def _capped_cone_radius(x_o: float, y_o: float, Z_o: float, R: float) -> float | None:
    """The cone radius ``R_c``, or ``None`` when it is infinite or above the cap."""
    R_c = sphere_image_radius(x_o, y_o, Z_o, R, "cone")
    if not (R_c <= CONE_RADIUS_CAP):  # (also catches inf and NaN)
        return None
    return float(R_c)


class _CapReached(Exception):
    """A central-difference point of the cone radius lies beyond the cap (private)."""


def _cone_rc(x: float, y: float, z: float, R: float) -> float:
    R_c = _capped_cone_radius(x, y, z, R)
    if R_c is None:
        raise _CapReached
    return R_c


def _drift_terms(ob: _Obstacle, radius_model: str) -> tuple[np.ndarray, float]:
    """``(a0, l0) = (-sdot_d, Rdot_d)`` of obstacle ``ob`` in the chosen radius model.

    The state carries ``Rdot_d`` for ``R_n = R / Z_o``. For the cone model the obstacle's
    own motion changes ``R_c(x_o, y_o, Z_o)`` through all three arguments: with
    ``Zdot_o = -Z_o^2 Rdot_d / R`` (from ``R_n = R / Z_o``),
    ``Rdot_c = dR_c/dx_o xdot + dR_c/dy_o ydot + dR_c/dZ_o Zdot_o`` (central differences).

    Raises:
        _CapReached: (private, handled by :func:`barrier_terms`) when a difference point
            lies beyond :data:`CONE_RADIUS_CAP`, where ``R_c`` has no derivative.
    """
    sdot = ob.velocity
    rdot = ob.rate
    if radius_model == "cone":
        x_o, y_o = ob.center.tolist()  # Python floats: faster scalar maths
        Z_o, R = ob.depth, ob.radius
        z_dot = -(Z_o**2) * rdot / R
        hstep = _CONE_FD_STEP
        hz = _CONE_FD_STEP * Z_o
        dx = (_cone_rc(x_o + hstep, y_o, Z_o, R) - _cone_rc(x_o - hstep, y_o, Z_o, R)) / (2 * hstep)
        dy = (_cone_rc(x_o, y_o + hstep, Z_o, R) - _cone_rc(x_o, y_o - hstep, Z_o, R)) / (2 * hstep)
        dz = (_cone_rc(x_o, y_o, Z_o + hz, R) - _cone_rc(x_o, y_o, Z_o - hz, R)) / (2 * hz)
        rdot = dx * sdot[0] + dy * sdot[1] + dz * z_dot
    return -sdot, float(rdot)


def _capped_terms(t: BarrierTerms) -> BarrierTerms:
    """``t`` with the obstacle radius at :data:`CONE_RADIUS_CAP` (rate 0), flagged."""
    h = (t.Ds * t.Ds).sum(1) - CONE_RADIUS_CAP**2
    return BarrierTerms(
        Ds=t.Ds, DL=t.DL, a0=t.a0, R_n=CONE_RADIUS_CAP, L_r=np.zeros(6), l0=0.0, L=t.L, L_o=t.L_o, h=h,
        radius_capped=True,
    )


def barrier_terms(state: ImageState, radius_model: str = "disc", drift: bool = False):
    """Compute ``Ds``, ``DL``, ``R_n``, ``L_r``, the drift offsets and ``h`` for ``state``.

    One call of :func:`ibvs_geometry.point_interaction_matrix` evaluates ``L`` at the
    ``m`` features and the ``M`` obstacle centres together. With ``"cone"``, a radius beyond
    :data:`CONE_RADIUS_CAP` at the state, or (with drift) at one of the central-difference
    points of its rate, gives the capped, flagged terms (``radius_capped=True``) of that
    obstacle.

    Returns:
        :class:`BarrierTerms` for one obstacle; :class:`StackedTerms` (one
        :class:`BarrierTerms` per obstacle, pair rows obstacle-major) for ``M > 1``.

    Raises:
        InputError: if ``drift`` is requested and the state carries no drift.
        ConfigError: on an unknown ``radius_model``.
    """
    _check_radius_model(radius_model)
    if drift and not state.has_drift:
        raise InputError("obstacle drift requested but the ImageState carries no obstacle_image_velocity")
    pts = state._points
    m = state.num_features
    L_all = point_interaction_matrix(pts[:, 0], pts[:, 1], state._point_depths)
    L, feats = L_all[:m], pts[:m]
    parts = []
    for k, ob in enumerate(state._obstacles):  # one BarrierTerms per obstacle, in order
        L_o = L_all[m + k]
        R_n, L_r = _radius_terms(ob, radius_model)
        Ds = feats - ob.center
        DL = L - L_o
        capped = radius_model == "cone" and R_n == CONE_RADIUS_CAP and not L_r.any()
        if drift:
            if capped:
                a0, l0 = -ob.velocity, 0.0
            else:
                try:
                    a0, l0 = _drift_terms(ob, radius_model)
                except _CapReached:
                    a0, l0 = -ob.velocity, 0.0
                    capped = True
        else:
            a0, l0 = _ZERO2, 0.0
        h = (Ds * Ds).sum(1) - R_n * R_n
        t = BarrierTerms(Ds=Ds, DL=DL, a0=a0, R_n=R_n, L_r=L_r, l0=l0, L=L, L_o=L_o, h=h)
        parts.append(_capped_terms(t) if capped else t)
    return parts[0] if len(parts) == 1 else StackedTerms(tuple(parts))


def barrier_values(state: ImageState, radius_model: str = "disc") -> np.ndarray:
    """``h = ||s_i - s_o||^2 - R_n^2`` for every (obstacle, feature) pair; ``h >= 0`` is safe.

    Returns:
        ``(M m,)``, obstacle-major (entry ``k m + i`` is obstacle ``k``, feature ``i``);
        ``(m,)`` for one obstacle.
    """
    _check_radius_model(radius_model)
    f = state.features
    out = []
    for ob in state._obstacles:
        R_n, _ = _radius_terms(ob, radius_model)
        Ds = f - ob.center
        out.append(np.einsum("ij,ij->i", Ds, Ds) - R_n * R_n)
    return out[0] if len(out) == 1 else np.concatenate(out)


def _cbc_from_terms(t, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """CBC rows ``(G, g)`` of one obstacle's terms, or stacked for :class:`StackedTerms`."""
    if type(t) is StackedTerms:
        rows = [_cbc_from_terms(p, gamma) for p in t.parts]
        return np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])
    # (matmul rather than einsum: this runs at every control step and einsum's dispatch dominates)
    G = 2.0 * (t.Ds[:, None, :] @ t.DL)[:, 0] - (2.0 * t.R_n) * t.L_r
    if t.a0 is _ZERO2 and t.l0 == 0.0:
        return G, -gamma * t.h
    g = -gamma * t.h - 2.0 * (t.Ds @ t.a0) + 2.0 * t.R_n * t.l0
    return G, g


def _nonnegative(name: str, value) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}") from e
    if not np.isfinite(out) or out < 0.0:
        raise ConfigError(f"{name} must be finite and >= 0, got {value!r}")
    return out


def _check_gamma(gamma: float) -> float:
    try:
        gamma = float(gamma)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"gamma must be a finite number > 0, got {gamma!r}") from e
    if not np.isfinite(gamma) or gamma <= 0.0:
        raise ConfigError(f"gamma must be finite and > 0, got {gamma!r}")
    return gamma


def cbc_rows(
    state: ImageState, gamma: float, radius_model: str = "disc", drift: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Control barrier certificate rows ``G V >= g`` (docs/DESIGN.md §3, the paper's CBC).

    .. math::

        \\dot h_i + \\gamma h_i
            = 2 \\Delta s_i^T (\\Delta L_i V + a_0) - 2 R_n (L_r V + \\ell_0)
              + \\gamma (\\|\\Delta s_i\\|^2 - R_n^2) \\ge 0

    so ``G_i = 2 Ds_i^T DL_i - 2 R_n L_r`` and
    ``g_i = -gamma h_i - 2 Ds_i^T a_0 + 2 R_n l_0`` (``a_0 = l_0 = 0`` without drift).

    Args:
        state: the image state.
        gamma: class-K gain (1/s), > 0.
        radius_model: ``"disc"`` (paper, ``R / Z_o``) or ``"cone"`` (conservative).
        drift: include the obstacle's own image motion carried by ``state``.

    Returns:
        ``G (M m, 6)``, ``g (M m,)``: one row per (obstacle, feature) pair, obstacle-major
        (row ``k m + i`` is obstacle ``k``, feature ``i``); ``(m, 6)``, ``(m,)`` for one
        obstacle.
    """
    gamma = _check_gamma(gamma)
    return _cbc_from_terms(barrier_terms(state, radius_model, drift), gamma)


def confidence_halfwidth(sigma: float, std: float) -> float:
    """Half-width ``e`` of the centred square holding an isotropic 2-D Gaussian w.p. ``sigma``.

    The two axes are independent, so ``Pr(|w_x| <= e)^2 = sigma`` and

    .. math::  e = s \\, \\Phi^{-1}\\left(\\frac{1 + \\sqrt{\\sigma}}{2}\\right)

    with ``s`` the per-axis standard deviation (``sqrt(2)`` times the per-measurement std
    for the difference ``w_i - w_o``, docs/DESIGN.md §3).
    """
    sigma, std = _prob_and_std("sigma", sigma, std)
    return std * float(norm.ppf((1.0 + np.sqrt(sigma)) / 2.0))


def disc_confidence_radius(prob: float, std: float) -> float:
    """Radius ``r`` of the centred disc holding an isotropic 2-D Gaussian w.p. ``prob``.

    ``||w|| / s`` is Rayleigh distributed, ``Pr(||w|| <= r) = 1 - exp(-r^2 / (2 s^2))``, so

    .. math::  r = s \\sqrt{-2 \\ln(1 - p)} .
    """
    prob, std = _prob_and_std("prob", prob, std)
    return std * float(np.sqrt(-2.0 * np.log1p(-prob)))


def _prob_and_std(name: str, p, std) -> tuple[float, float]:
    """``(p, std)`` as floats, checked: ``p`` in (0, 1) (called ``name``), ``std >= 0``."""
    try:
        p = float(p)
        std = float(std)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{name} and std must be numbers, got {p!r} and {std!r}") from e
    if not 0.0 < p < 1.0:
        raise ConfigError(f"{name} must lie in (0, 1), got {p!r}")
    if not np.isfinite(std) or std < 0.0:
        raise ConfigError(f"std must be finite and >= 0, got {std!r}")
    return p, std


def fov_quantile_shift(sigma: float, std: float) -> float:
    """Shift ``q = std * Phi^-1(sigma)`` of a field-of-view barrier for confidence ``sigma``.

    For ``h = x_max - x`` with ``x = x_hat - w``, ``w ~ N(0, std^2)`` and ``L`` at the
    estimate, the measured certificate ``-L_x V + gamma (x_max - x_hat - q) >= 0`` implies
    the true one whenever ``w >= -q``, which has probability ``Phi(q / std) = sigma``.
    (The true certificate is ``-L_x V + gamma (x_max - x_hat + w) >= 0``; the measured one
    with ``q`` is it shifted by ``gamma (w + q)``.) ``q > 0`` for ``sigma > 1/2``: the
    barrier is tightened, never loosened.

    Raises:
        ConfigError: if ``sigma`` is not in (0, 1) or ``std`` is negative or not finite.
    """
    sigma, std = _prob_and_std("sigma", sigma, std)
    return std * float(norm.ppf(sigma))


def fov_rows(state: ImageState, gamma: float, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Field-of-view certificates ``G V >= g``: four linear rows per feature.

    Barriers ``h = x_max - x_i - q``, ``x_i - x_min - q``, ``y_max - y_i - q``,
    ``y_i - y_min - q`` (``q = shift``), with ``dx_i/dt = L_x,i V``, ``dy_i/dt = L_y,i V``;
    the certificate ``dh/dt + gamma h >= 0`` gives, for the first,
    ``-L_x,i V >= -gamma (x_max - x_i - q)``.

    Returns:
        ``G (4m, 6)``, ``g (4m,)``, rows ordered feature by feature.

    Raises:
        InputError: if ``state.image_bounds`` is ``None``.
        ConfigError: if ``gamma`` is not finite and positive.
    """
    gamma = _check_gamma(gamma)
    if state.image_bounds is None:
        raise InputError("field-of-view barriers need state.image_bounds, got None")
    f = state.features
    return _fov_from_L(state, point_interaction_matrix(f[:, 0], f[:, 1], state.depths), gamma, shift)


def _fov_from_L(state: ImageState, L: np.ndarray, gamma: float, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fov_rows` with the features' interaction matrices ``L (m, 2, 6)`` given."""
    if state.image_bounds is None:
        raise InputError("field-of-view barriers need state.image_bounds, got None")
    return _fov_arrays(state.features, L, state.image_bounds, gamma, shift)


def _fov_arrays(f: np.ndarray, L: np.ndarray, bounds, gamma: float, shift: float) -> tuple[np.ndarray, np.ndarray]:
    x_min, x_max, y_min, y_max = bounds
    m = f.shape[0]
    G = np.empty((m, 4, 6))
    G[:, 0] = -L[:, 0]
    G[:, 1] = L[:, 0]
    G[:, 2] = -L[:, 1]
    G[:, 3] = L[:, 1]
    h = np.empty((m, 4))
    h[:, 0] = x_max - f[:, 0]
    h[:, 1] = f[:, 0] - x_min
    h[:, 2] = y_max - f[:, 1]
    h[:, 3] = f[:, 1] - y_min
    h -= shift
    return G.reshape(4 * m, 6), (-gamma * h).reshape(4 * m)


def fov_rows_of_features(
    features, depths, image_bounds, gamma: float, shift: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fov_rows` from plain arrays, for a scene with no obstacle in front.

    The field-of-view certificates involve only the features, their depths and the image
    bounds, so they hold (and must be imposed) whether or not an obstacle is visible; the
    wrapper calls this when the observation reports no obstacle.

    Args:
        features: ``(m, 2)`` normalized coordinates.
        depths: ``(m,)`` depths in metres, > 0.
        image_bounds: ``(x_min, x_max, y_min, y_max)``, normalized, min < max.
        gamma: class-K gain, > 0.
        shift: the barrier shift ``q`` (:func:`fov_quantile_shift`), finite.

    Raises:
        InputError: on a wrong shape, a non-finite value, a non-positive depth or
            inverted bounds (the message names the field and the value).
        ConfigError: on a bad ``gamma`` or ``shift``.
    """
    gamma = _check_gamma(gamma)
    shift = finite_float("shift", shift)
    f = _as_float_array("features", features, np.shape(features))
    if f.ndim != 2 or f.shape[1] != 2 or f.shape[0] < 1:
        raise InputError(f"features must have shape (m, 2) with m >= 1, got {f.shape}")
    z = _as_float_array("depths", depths, (f.shape[0],))
    if np.any(z <= 0.0):
        raise InputError(f"depths must be > 0, got {z!r}")
    b = _as_float_array("image_bounds", image_bounds, (4,))
    if not (b[0] < b[1] and b[2] < b[3]):
        raise InputError(f"image_bounds must be (x_min, x_max, y_min, y_max) with min < max, got {tuple(b)}")
    return _fov_arrays(f, point_interaction_matrix(f[:, 0], f[:, 1], z), tuple(b), gamma, shift)


def prcbc_coefficients(
    state: ImageState, gamma: float, e: float, radius_model: str = "disc", drift: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's PrCBC, one convex quadratic ``V^T A_i V + b_i V + c_i <= 0`` per feature.

    Derivation (docs/DESIGN.md §3, with the paper's typo in ``b`` corrected). Divide the CBC by
    ``gamma`` and complete the square, ``a = DL V + a_0``, ``l = L_r V + l_0``:

    .. math::

        \\|\\Delta s + a/\\gamma\\|^2 \\ge R_n^2 + \\tfrac{2}{\\gamma} R_n \\ell
            + \\|a\\|^2/\\gamma^2 .

    The true ``Ds = Ds_hat - w``, and ``||x - w||^2 >= ||x||^2 / 2 - ||w||^2``. Inside the
    confidence square ``[-e, e]^2`` (probability ``sigma``), ``||w||^2 <= 2 e^2``, so

    .. math::

        \\tfrac12 \\|\\hat{\\Delta s} + a/\\gamma\\|^2 - 2 e^2
            \\ge R_n^2 + \\tfrac{2}{\\gamma} R_n \\ell + \\|a\\|^2/\\gamma^2

    is sufficient. Multiplying by 2 and expanding ``||x||^2`` gives

    .. math::

        A_i = \\frac{\\Delta L_i^T \\Delta L_i}{\\gamma^2}, \\quad
        b_i = -\\frac{2}{\\gamma}(\\hat{\\Delta s}_i^T \\Delta L_i - 2 R_n L_r)
              + \\frac{2}{\\gamma^2} a_0^T \\Delta L_i, \\\\
        c_i = 2 R_n^2 + 4 e^2 - \\|\\hat{\\Delta s}_i\\|^2
              + \\frac{\\|a_0\\|^2}{\\gamma^2} + \\frac{4}{\\gamma} R_n \\ell_0
              - \\frac{2}{\\gamma} \\hat{\\Delta s}_i^T a_0 .

    Without drift these are the paper's ``A`` and ``c`` and docs/DESIGN.md's corrected ``b``.
    ``DL``, ``L_r`` and ``s_o`` are evaluated at the measurement (the paper's assumption).

    Returns:
        ``A (M m, 6, 6)``, ``b (M m, 6)``, ``c (M m,)``, one quadratic per (obstacle,
        feature) pair, obstacle-major (row ``k m + i``); ``M = 1`` gives ``(m, ...)``.
    """
    gamma = _check_gamma(gamma)
    t = barrier_terms(state, radius_model, drift)
    return _prcbc_from_terms(t, gamma, _nonnegative("e", e))


def _prcbc_from_terms(t, gamma: float, e: float):
    """PrCBC ``(A, b, c)`` of one obstacle's terms, or stacked for :class:`StackedTerms`."""
    if type(t) is StackedTerms:
        parts = [_prcbc_from_terms(p, gamma, e) for p in t.parts]
        return tuple(np.concatenate([q[j] for q in parts]) for j in range(3))
    DL, Ds, a0 = t.DL, t.Ds, t.a0
    A = (DL.transpose(0, 2, 1) @ DL) * (1.0 / gamma**2)
    b = -(2.0 / gamma) * ((Ds[:, None, :] @ DL)[:, 0] - 2.0 * t.R_n * t.L_r)
    if a0 is not _ZERO2:
        b += (2.0 / gamma**2) * (a0 @ DL)
    c = 2.0 * t.R_n**2 + 4.0 * e * e - (Ds * Ds).sum(1)
    # (a0 * a0).sum(), not a0 @ a0: BLAS's dot may fuse a multiply-add (it does on AVX-512
    # CPUs), and the batched path (safety.batch) sums the elementwise products; one bit
    # here moved an infeasible problem's least-violation answer by 6e-12
    c += (a0 * a0).sum() / gamma**2 + (4.0 / gamma) * t.R_n * t.l0 - (2.0 / gamma) * (Ds @ a0)
    return A, b, c


@dataclass(frozen=True)
class TightCoefficients:
    """Robust CBC over the noise disc ``||w|| <= r``: ``phi_i(V) = g0_i(V) + psi(u_i(V)) >= 0``.

    ``g0_i(V) = q_i V + c0_i`` (the measured CBC), ``u_i(V) = P_i V + p_i`` with
    ``P_i = DL_i`` and ``p_i = gamma Ds_hat_i + a_0``, and the negative Huber function

    ``psi(u) = gamma r^2 - 2 r ||u||`` if ``||u|| >= gamma r``, else ``-||u||^2 / gamma``.
    """

    q: np.ndarray
    c0: np.ndarray
    P: np.ndarray
    p: np.ndarray
    gamma: float
    r: float


def tight_coefficients(
    state: ImageState, gamma: float, r: float, radius_model: str = "disc", drift: bool = False
) -> TightCoefficients:
    """The exact robust CBC set for the difference noise ``w = w_i - w_o`` in a disc.

    Derivation. With ``Ds = Ds_hat - w`` and ``L`` at the estimate, the CBC is

    .. math::

        C(V, w) = g_0(V) - 2 w^T u(V) + \\gamma \\|w\\|^2, \\quad
        u = \\gamma \\hat{\\Delta s} + a(V), \\\\
        g_0(V) = \\gamma\\|\\hat{\\Delta s}\\|^2 + 2 \\hat{\\Delta s}^T a(V)
                 - 2 R_n \\ell(V) - \\gamma R_n^2 .

    For every fixed ``w`` it is affine in ``V``, so ``{V : C(V, w) >= 0 for all ||w|| <= r}``
    is an intersection of half-spaces: convex. The minimum over the disc is attained with
    ``w`` along ``u``, ``w = t u / ||u||``: ``min_{0<=t<=r} gamma t^2 - 2 t ||u||`` is
    ``-||u||^2 / gamma`` at ``t = ||u|| / gamma`` when that is ``<= r``, else
    ``gamma r^2 - 2 r ||u||`` at ``t = r``. So ``phi(V) = g0(V) + psi(u(V))`` with ``psi``
    the negative Huber function, concave and ``C^1``. Equivalently (docs/DESIGN.md §3)
    ``(||x|| - r)_+^2 >= ||a||^2/gamma^2 + R_n^2 + (2/gamma) R_n l`` with
    ``x = Ds_hat + a/gamma``. As a second-order cone program it is the inf-convolution
    ``-psi(u) = min_{p+q=u} ||p||^2/gamma + 2 r ||q||``.

    With ``r = s_w sqrt(-2 ln(1 - sigma))`` (:func:`disc_confidence_radius` with the
    difference std ``s_w = sqrt(2) std``) the disc has probability exactly ``sigma``; the
    paper's square-based bound needs ``||w|| <= sqrt(2) e`` and also loses the factor 1/2 of
    ``||x - w||^2 >= ||x||^2/2 - ||w||^2``, so this set contains the paper's.

    Returns:
        :class:`TightCoefficients` with one constraint per (obstacle, feature) pair,
        obstacle-major (row ``k m + i``).
    """
    gamma = _check_gamma(gamma)
    return _tight_from_terms(barrier_terms(state, radius_model, drift), gamma, _nonnegative("r", r))


def _tight_from_terms(t, gamma: float, r: float) -> TightCoefficients:
    """Tight coefficients of one obstacle's terms, or stacked for :class:`StackedTerms`."""
    if type(t) is StackedTerms:
        parts = [_tight_from_terms(p, gamma, r) for p in t.parts]
        return TightCoefficients(
            q=np.concatenate([c.q for c in parts]), c0=np.concatenate([c.c0 for c in parts]),
            P=np.concatenate([c.P for c in parts]), p=np.concatenate([c.p for c in parts]), gamma=gamma, r=r,
        )
    q, g = _cbc_from_terms(t, gamma)
    return TightCoefficients(q=q, c0=-g, P=t.DL, p=gamma * t.Ds + t.a0, gamma=gamma, r=r)


def _radius_gradients(ob: _Obstacle, radius_model: str) -> tuple[np.ndarray, np.ndarray]:
    """Of obstacle ``ob``: ``grad R_n`` (2,) and ``d(L_r V)/d(x_o, y_o)`` as a ``(2, 6)`` matrix ``JLr``.

    Disc: ``grad R_n = 0`` and ``JLr = [[0, 0, 0, 0, -R/Z_o, 0], [0, 0, 0, R/Z_o, 0, 0]]``
    (``L_r`` is linear in ``s_o``). Cone: central differences of the
    :mod:`ibvs_geometry` functions.

    Raises:
        _CapReached: (private, handled by :func:`robust_coefficients`) when a difference
            point lies beyond :data:`CONE_RADIUS_CAP`.
    """
    x_o, y_o = ob.center.tolist()  # Python floats: faster scalar maths
    Z_o, R = ob.depth, ob.radius
    if radius_model == "disc":
        JLr = np.zeros((2, 6))
        JLr[0, 4] = -R / Z_o
        JLr[1, 3] = R / Z_o
        return np.zeros(2), JLr
    grad = np.zeros(2)
    JLr = np.zeros((2, 6))
    hstep = _CONE_FD_STEP
    for k, (dx, dy) in enumerate(((hstep, 0.0), (0.0, hstep))):
        grad[k] = (_cone_rc(x_o + dx, y_o + dy, Z_o, R) - _cone_rc(x_o - dx, y_o - dy, Z_o, R)) / (2 * hstep)
        JLr[k] = (
            cone_radius_interaction_row(x_o + dx, y_o + dy, Z_o, R)
            - cone_radius_interaction_row(x_o - dx, y_o - dy, Z_o, R)
        ) / (2 * hstep)
    return grad, JLr


@dataclass(frozen=True)
class NormSumCoefficients:
    """Constraints ``f_i(V) = q_i V + c0_i - sum_k alpha_ik ||M_ik V + n_ik||_eps >= 0``.

    ``q (m, 6)``, ``c0 (m,)``, ``M (m, K, 4, 6)``, ``n (m, K, 4)``, ``alpha (m, K)``;
    ``||z||_eps = sqrt(||z||^2 + eps^2) >= ||z||`` keeps the function smooth and only
    makes it more conservative (by at most ``eps sum_k alpha_k``).
    """

    q: np.ndarray
    c0: np.ndarray
    M: np.ndarray
    n: np.ndarray
    alpha: np.ndarray
    eps: float


#: Smoothing of the norms in the robust variant (normalized image units per second). It adds
#: at most ``eps * sum_k alpha_k`` (about 1e-8 at the default noise) of conservatism; 1e-6
#: rather than 1e-9 keeps the curvature ``alpha / eps`` of a norm at its kink (a feature at
#: the obstacle centre) moderate, which measured fewer unconverged SQP solves there (2 of
#: 60 such states reported infeasible where clarabel finds a solution, against 5 with 1e-9).
ROBUST_NORM_EPS = 1e-6


def robust_coefficients(
    state: ImageState, gamma: float, r1: float, radius_model: str = "disc", drift: bool = False
) -> NormSumCoefficients:
    """CBC robust to the noise of *both* measurements, ``L`` included (SOC constraints).

    The true state is ``s_i = s_hat_i - w_i``, ``s_o = s_hat_o - w_o`` with
    ``||w_i||, ||w_o|| <= r1``; with ``r1 = std sqrt(-2 ln(1 - sqrt(sigma)))``
    (:func:`disc_confidence_radius` at probability ``sqrt(sigma)``) and independent noises,
    both discs hold together with probability exactly ``sigma``. Write the true CBC as a
    function ``C(V; s_i, s_o)`` of the state, with ``DL``, ``L_r`` and ``R_n`` evaluated at
    the state. Its gradients at the measurement are affine in ``V``:

    .. math::

        g_i(V) = \\partial C/\\partial s_i
               = 2 a(V) + 2 \\gamma \\Delta s + 2 J_i(V)^T \\Delta s, \\\\
        g_o(V) = \\partial C/\\partial s_o
               = -2 a(V) - 2 \\gamma \\Delta s - 2 J_o(V)^T \\Delta s
                 - 2 R_n J_r(V) - 2 (\\ell(V) + \\gamma R_n) \\nabla R_n

    with ``J(V) = d(L V)/d(x, y)`` (:func:`interaction_matrix_gradients`),
    ``J_r(V) = d(L_r V)/d(x_o, y_o)`` (``[-R wy/Z_o, R wx/Z_o]`` for the disc) and
    ``grad R_n = 0`` for the disc. Then ``C(V; s) >= C_hat(V) - r1 (||g_i|| + ||g_o||) - rem``.

    Second-order remainder (disc model, rigorous). ``L V`` is quadratic in ``(x, y)`` with
    Hessians ``H1 = [[-2 wy, wx], [wx, 0]]``, ``H2 = [[0, -wy], [-wy, 2 wx]]`` (rows x, y of
    ``L V``) that depend on ``(wx, wy)`` only, so ``||(w^T H1 w, w^T H2 w)||
    <= kappa ||w||^2`` with ``kappa = sqrt(6) ||(wx, wy)||`` (Frobenius bound). The
    ``L_r`` term is linear in ``s_o`` and ``gamma ||Ds||^2`` has a non-negative second-order
    term, so, with ``||Ds - Ds_hat|| <= 2 r1`` and ``||J||_2 <= ||J||_F``, the exact Taylor
    remainder of ``2 Ds^T a(V; s)`` (a cubic) satisfies

    .. math::

        |rem| \\le 4 r_1^2 (\\|J_i(V)\\|_F + \\|J_o(V)\\|_F)
                 + \\kappa (2 r_1^2 \\|\\hat{\\Delta s}\\| + 4 r_1^3).

    All five terms are norms of affine functions of ``V``, so the constraint
    ``C_hat(V) - sum_k alpha_k ||M_k V + n_k|| >= 0`` is a second-order cone constraint
    that holds for *every* noise in the two discs: per-feature probability ``>= sigma``.
    For ``"cone"`` the derivatives of ``R_c`` and ``L_c`` are central differences and the
    remainder of the radius terms is not bounded (checked by Monte Carlo only).

    With ``M > 1`` obstacles there is one constraint per (obstacle, feature) pair,
    obstacle-major (row ``k m + i``), each with its own pair of discs: per-pair
    probability ``>= sigma``.

    Returns:
        :class:`NormSumCoefficients` with ``K = 5`` terms per pair, in the order
        ``g_i, g_o, J_i, J_o, (wx, wy)``.
    """
    gamma = _check_gamma(gamma)
    r1 = _nonnegative("r1", r1)
    terms = barrier_terms(state, radius_model, drift)
    pts = state._points
    m = state.num_features
    # J(V) = d(L V)/d(x, y) at the features and the obstacle centres: rows 0-1 of a block
    # are d(L V)/dx, rows 2-3 d(L V)/dy (one call for the m + M points).
    dLdx, dLdy = interaction_matrix_gradients(pts[:, 0], pts[:, 1], state._point_depths)  # (m + M, 2, 6)
    parts = []
    per_obstacle = terms.parts if type(terms) is StackedTerms else (terms,)
    for k, (t, ob) in enumerate(zip(per_obstacle, state._obstacles, strict=True)):  # obstacle k's m rows
        if t.radius_capped:  # the cap is a constant: its derivatives vanish
            gradR, JLr = np.zeros(2), np.zeros((2, 6))
        else:
            try:
                gradR, JLr = _radius_gradients(ob, radius_model)
            except _CapReached:  # a difference point is beyond the cap: use the capped terms
                t = _capped_terms(t)
                gradR, JLr = np.zeros(2), np.zeros((2, 6))
        q, g = _cbc_from_terms(t, gamma)
        Ds = t.Ds
        M = np.zeros((m, 5, 4, 6))
        n = np.zeros((m, 5, 4))
        M[:, 2, :2] = dLdx[:m]
        M[:, 2, 2:] = dLdy[:m]
        Jo_x, Jo_y = dLdx[m + k], dLdy[m + k]  # this obstacle's centre
        M[:, 3, :2] = Jo_x
        M[:, 3, 2:] = Jo_y
        # (wx, wy): the Hessians of L V depend on V through these two entries only
        M[:, 4, 0, 3] = 1.0
        M[:, 4, 1, 4] = 1.0
        # K = J(V)^T Ds as a (2, 6) matrix acting on V: rows Ds^T dLdx V, Ds^T dLdy V.
        dsx, dsy = Ds[:, 0, None], Ds[:, 1, None]
        K_i = np.empty((m, 2, 6))  # (filled in place: np.stack costs more than the arithmetic here)
        K_i[:, 0] = dsx * dLdx[:m, 0] + dsy * dLdx[:m, 1]
        K_i[:, 1] = dsx * dLdy[:m, 0] + dsy * dLdy[:m, 1]
        K_o = np.empty((m, 2, 6))
        K_o[:, 0] = Ds @ Jo_x
        K_o[:, 1] = Ds @ Jo_y
        DL2 = 2.0 * t.DL
        M[:, 0, :2] = DL2 + 2.0 * K_i
        gDs2 = 2.0 * gamma * Ds
        n[:, 0, :2] = 2.0 * t.a0 + gDs2
        Mo = -DL2 - 2.0 * K_o
        no = -2.0 * t.a0 - gDs2
        if radius_model == "disc" or t.radius_capped:
            # grad R_n = 0: only -2 R_n J_r remains, and the disc's J_r has two entries
            # (the capped cone radius is a constant: JLr = 0 too)
            Mo[:, 0, 4] -= 2.0 * t.R_n * JLr[0, 4]
            Mo[:, 1, 3] -= 2.0 * t.R_n * JLr[1, 3]
        else:
            Mo = Mo - 2.0 * t.R_n * JLr - 2.0 * np.outer(gradR, t.L_r)
            no -= 2.0 * (t.l0 + gamma * t.R_n) * gradR
        M[:, 1, :2] = Mo
        n[:, 1, :2] = no
        ds_norm = np.sqrt(np.einsum("mk,mk->m", Ds, Ds))
        alpha = np.empty((m, 5))
        r12 = r1 * r1
        alpha[:, 0] = r1
        alpha[:, 1] = r1
        alpha[:, 2] = 4.0 * r12
        alpha[:, 3] = 4.0 * r12
        alpha[:, 4] = np.sqrt(6.0) * (2.0 * r12 * ds_norm + 4.0 * r1**3)
        parts.append(NormSumCoefficients(q=q, c0=-g, M=M, n=n, alpha=alpha, eps=ROBUST_NORM_EPS))
    if len(parts) == 1:
        return parts[0]
    return NormSumCoefficients(
        q=np.concatenate([c.q for c in parts]), c0=np.concatenate([c.c0 for c in parts]),
        M=np.concatenate([c.M for c in parts]), n=np.concatenate([c.n for c in parts]),
        alpha=np.concatenate([c.alpha for c in parts]), eps=ROBUST_NORM_EPS,
    )


def robust_obstacle_data(state: ImageState, radius_model: str = "disc", drift: bool = False) -> tuple:
    """The per-obstacle inputs of the compiled robust certificate
    (:func:`safety._arm_kernels.robust_certificate`, the joint-space shield's per-step path).

    Exactly the per-obstacle choices of :func:`barrier_terms` and :func:`robust_coefficients`:
    the radius and its rate row, the drift offsets, the cone model's central differences and
    its cap (a capped obstacle has ``R_n = CONE_RADIUS_CAP`` and zero rate row, ``l0`` and
    derivatives, its drift ``a0`` kept); the same functions compute them, so the same bad
    states raise the same exceptions.

    Returns:
        ``(Rn (M,), Lr (M, 6), a0 (M, 2), l0 (M,), gradR (M, 2), JLr (M, 2, 6), general (M,))``
        with ``general[k]`` False where obstacle ``k`` has the disc form (``grad R_n = 0``
        and ``J_r`` with its two disc entries: the disc model, or a capped cone radius).
    """
    obs = state._obstacles
    M = len(obs)
    Rn = np.empty(M)
    Lr = np.zeros((M, 6))
    a0 = np.zeros((M, 2))
    l0 = np.zeros(M)
    gradR = np.zeros((M, 2))
    JLr = np.zeros((M, 2, 6))
    general = np.zeros(M, dtype=np.bool_)
    for k, ob in enumerate(obs):
        R_n, L_r = _radius_terms(ob, radius_model)
        capped = radius_model == "cone" and R_n == CONE_RADIUS_CAP and not L_r.any()
        rate = 0.0
        if drift:
            a0[k] = -ob.velocity
            if not capped:
                try:
                    rate = _drift_terms(ob, radius_model)[1]
                except _CapReached:
                    capped = True
        if not capped:
            try:
                gR, J = _radius_gradients(ob, radius_model)
            except _CapReached:  # a difference point is beyond the cap: the capped terms
                capped = True
        if capped:  # the cap is a constant: its rate and derivatives vanish
            Rn[k] = CONE_RADIUS_CAP
            continue
        Rn[k] = R_n
        Lr[k] = L_r
        l0[k] = rate
        gradR[k] = gR
        JLr[k] = J
        general[k] = radius_model != "disc"
    return Rn, Lr, a0, l0, gradR, JLr, general
