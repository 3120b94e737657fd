"""Gymnasium adapter: shield any policy's action with a :class:`~safety.filter.SafetyFilter`.

The wrapper is thin: it turns the latest observation into an :class:`ImageState`, converts
the normalized action to a twist, projects it, and converts back. All maths lives in
:mod:`safety.barriers`, all solving in :mod:`safety.solver`. It imports nothing from the
environment package (docs/DESIGN.md §6): what it needs comes from the wrapped env at run time.

Env protocol
------------
The wrapped env's ``unwrapped`` object must provide

``safety_context() -> dict`` with
    ``"focal_px"`` (float, pixels), ``"principal_point"`` ``(px, py)`` (pixels),
    ``"image_size"`` ``(width, height)`` (pixels), ``"noise_std_px"`` (float, the pixel
    standard deviation of each measured coordinate, features and obstacle centre alike),
    ``"twist_scale"`` ``(6,)`` (``twist = action * twist_scale``, m/s and rad/s) and
    ``"dt"`` (s, informative);

``obstacle_image_drifts() -> (sdot (M, 2), Rn_dot (M,))``
    only when ``obstacle_drift=True``: for each obstacle slot the image velocity of its
    centre and the rate of ``R_n = R / Z_o`` caused by the obstacle's own motion (zeros for
    a slot that is behind the camera or absent). An env with one obstacle may provide
    ``obstacle_image_drift() -> (sdot_o (2,), Rn_dot)`` instead; the wrapper uses
    ``obstacle_image_drifts()`` when both exist;

in joint space (``space="joint"``) also ``action_mode == "joint_velocity"``,
``joint_rate_limit`` ``(6,)`` (rad/s; the env executes ``qd = action * joint_rate_limit``)
and ``arm_state() -> dict`` (read by :meth:`safety.ArmState.from_context`: joint angles,
limits, camera Jacobian, ``sigma_min`` and its gradient, link capsules, spheres' states);

and its observations must be a ``Dict`` with, for ``n`` features and ``M`` obstacle slots
(both read from the data), ``features`` (2n,) ``[x1, y1, ..., xn, yn]`` (measured,
normalized), ``feature_depths`` (n,), ``obstacle_center`` (2M,) ``[x_1, y_1, ..., x_M,
y_M]`` (measured), ``obstacle_depth`` (M,) and ``obstacle_radius`` (M,) (``R_n``; the
metric radius is ``R_n * Z_o``). A slot with ``obstacle_depth <= 0`` or
``obstacle_radius <= 0`` (behind the camera, or absent) is skipped. ``OcclusionIBVS-v0``
(``n = 4``, ``M = 1``) and the other registered scenes provide all of this; so can a real
robot's driver.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safety.barriers import ImageState
from safety.exceptions import ConfigError, InputError
from safety.filter import FILTER_MODES, SPACES, FilterResult, SafetyFilter
from safety.joint import ArmState
from safety.metric import DEFAULT_IMAGE_WEIGHT, DEFAULT_METRIC

#: Default of ``PrCBCSafetyWrapper(invalid_margin_px=...)``: how far (px) a missing or
#: suspect feature is moved towards the obstacle. Measured (docs/RESULTS.md, image
#: features; ``tools/perception_study.py``): the split-conformal 0.99 bound of the error of
#: the invalid features' reported positions (PnP reprojections of covered markers and, from
#: the second image on, of partly covered ones; centroids of border-cut ones) over 600 seeded states at 640x480 is
#: 9.0 px (8.7 px at 320x240; 10.4 and 9.1 px while partly covered markers reported their
#: centroids).
DEFAULT_INVALID_MARGIN_PX = 9.0

_CONTEXT_KEYS = ("focal_px", "principal_point", "image_size", "noise_std_px", "twist_scale")

#: Flat episode-statistics keys added to the final step's ``info`` (for ``Monitor``).
EPISODE_INFO_KEYS = (
    "safety_steps",
    "safety_intervention_rate",
    "safety_infeasible_steps",
    "safety_mean_correction_norm",
)


class PrCBCSafetyWrapper(gym.ActionWrapper):
    """Project every action onto the certified (occlusion-free, optionally in-view) set.

    ## Behaviour
    At each ``step(action)`` the wrapper checks the action as the env does (shape
    ``(6,)``, finite, else :class:`~safety.exceptions.InputError`, a ``ValueError``; no
    broadcasting or reshaping), clips it to the action box ``[-1, 1]`` (flagged in
    ``info["action_clipped"]``: the env would clip it too, and projecting a huge reference
    would make the shield's correction and the penalty meaningless), builds an
    :class:`ImageState` from the *latest observation* (the noisy measurement: all that a
    real robot has) and the env's camera constants, maps the clipped action to the twist
    ``V_ref = action * twist_scale``, calls :meth:`SafetyFilter.project`, and steps the
    env with ``twist / twist_scale`` (float32, clipped to ``[-1, 1]``). The twist bounds of
    the filter are ``twist_scale``, i.e. the action box. Every obstacle slot in front of the
    camera (``obstacle_depth > 0`` and ``obstacle_radius > 0``) enters the state, with one
    certificate per (obstacle, feature) pair; the others are skipped. If no obstacle is in
    front there is nothing to avoid, but with ``fov=True`` the action is still projected
    onto the field-of-view certificates (they involve the features only, and must hold
    whether or not an obstacle is visible); otherwise it passes unchanged.

    ## Info
    ``info["safety"]``: the :class:`FilterResult` fields as a dict (``twist``,
    ``feasible``, ``intervened``, ``slack``, ``max_violation``, ``solve_time_s``,
    ``iterations``, ``mode``, ``kkt_residual``) plus ``correction_norm`` (action units,
    ``||a_safe - clip(a)||``: the shield's correction, not the clipping) and
    ``action_clipped``. ``kkt_residual`` is always finite or NaN: NaN means "not
    applicable", on a step where the solver found no KKT point (an infeasible step whose
    least-violating twist did not come from a converged relaxed solve), so loggers never
    see ``inf``. ``info["action_clipped"]`` is True when the wrapper or the env clipped.
    On the step that ends an episode (terminated or truncated), the flat keys
    :data:`EPISODE_INFO_KEYS` hold the episode's statistics, ready for
    ``Monitor(env, info_keywords=EPISODE_INFO_KEYS)``.

    ## Arguments
    - ``mode``: one of :data:`safety.FILTER_MODES`; ``"none"`` passes actions through
      (a baseline behind the same API). Default ``"prcbc_robust"`` (``"prcbc"``, the paper's,
      before 2026-12-22): the only mode whose guarantee holds with ``L`` at the true state,
      and behind the default image metric the plain modes lose the margin the twist
      metric's over-correction gave them (docs/RESULTS.md, "The default mode").
    - ``confidence``, ``gamma``, ``fov``, ``radius_model``, ``obstacle_drift``: as in
      :class:`SafetyFilter`. ``noise_std`` (normalized) defaults to
      ``noise_std_px / focal_px`` from the env's context.
    - Defaults are the configuration measured safe on ``OcclusionIBVS-v0``'s moving
      obstacle (docs/RESULTS.md), not the paper's: ``mode="prcbc_robust"``, ``gamma=3``, field-of-view barriers on
      (``fov=True``), the conservative
      ``radius_model="cone"``, and ``obstacle_drift=None``, which uses the obstacle's image
      drift whenever the env provides ``obstacle_image_drifts()`` or
      ``obstacle_image_drift()``. The paper-exact shield is ``mode="prcbc", fov=False,
      radius_model="disc", obstacle_drift=False, metric="twist"``.
      Why ``gamma=3`` stays the default although it costs liveness: with the obstacle's
      drift in ``dh/dt``, a camera standing still already has ``dh/dt = -2 Ds^T sdot_o``,
      so the certificate ``dh/dt + gamma h >= 0`` binds once ``h < 2 ||Ds|| |sdot_o| /
      gamma``: between ``|sdot_o| / gamma`` and twice that outside the keep-out disc
      (55-110 px at ``gamma=3`` for the default obstacle). ``gamma=10`` cuts that standoff
      to 17-33 px and holds the goal more often, but gives more flagged infeasible steps
      and a higher certificate-violation rate for ``prcbc`` (docs/RESULTS.md, Liveness);
      every published figure is at ``gamma=3``. It is not the default for
      ``prcbc_robust`` either: there it costs nothing on ``OcclusionIBVS-v0`` (no
      infeasible step, no violation), but on ``OcclusionIBVS-Fast-v0`` it lets the fast
      obstacle come closer than the twist limits can escape from, and the occlusion
      episodes rise from 5 to 10 of 30 (IBVS) and from 4 to 9 (MPC). Every certificate
      holds for any ``gamma > 0``; ``gamma * dt`` must stay well below 1 for the sampled loop.
    - ``penalty``: reward penalty ``penalty * ||a_safe - a||_2`` (action units) for
      shield-aware training; 0 disables it.
    - ``space``: ``"camera"`` (default: the shield's variable is the twist) or ``"joint"``:
      the env must be in ``action_mode == "joint_velocity"`` (``gym.make(...,
      action_space="joint_velocity")``); the policy still outputs a twist in ``[-1, 1]^6``,
      the shield finds joint rates ``qd`` (:meth:`SafetyFilter.project_joint`: every image
      certificate on ``V = J_cam qd`` plus joint-limit, singularity and collision barriers
      and the rate box) and steps the env with ``qd / joint_rate_limit`` (float64, so the
      env executes ``qd`` to rounding and its twist is ``J_cam qd``). ``info["safety"]``
      then also has ``joint_rates`` and ``active`` (the binding families); ``twist`` is
      ``J_cam qd``. With ``mode="none"`` the twist is mapped to joint rates by the same
      least-squares problem with the rate box only. ``joint_options``: keyword arguments of
      :class:`SafetyFilter`'s joint-space settings (``mu``, ``joint_gamma``,
      ``joint_margin``, ``sigma_floor``, ``singularity_gamma``, ``collision_margin``,
      ``collision_gamma``).
    - ``invalid_margin_px``: the rule for a missing or suspect feature (below); default
      :data:`DEFAULT_INVALID_MARGIN_PX`.
    - ``metric``, ``image_weight``: the shield's objective, as in :class:`SafetyFilter`:
      ``"image"`` (the default since 2026-12-22; :mod:`safety.metric`: the change of the
      twist is weighted by the change of the features' image velocity it causes, so the
      shield dodges a sphere by parallax instead of pushing the whole pattern; in joint
      space ``||C (J qd - V_ref)||^2 + mu ||qd||^2``) or ``"twist"`` (the paper's ``min
      ||V - V_ref||^2``). Same certified set, same guarantees; measured in docs/RESULTS.md,
      "The shield's metric" and "The image metric as the default".

    ## Missing and suspect features (image observations)
    An observation with a ``feature_valid`` key (``features_from="image"``: 1 = detected
    cleanly, 0 = missing, or suspect because its marker touches the sphere's image or the
    image border, or is smaller than its depth predicts) marks features whose position is
    not a measurement the noise model covers: a covered marker is not seen at all (the env
    reports its PnP prediction from the others), a partly covered one has its centroid
    pushed *away* from the sphere (the visible part is the far part), which overstates its
    clearance. **Rule:** every invalid feature enters the certificates at its reported
    position moved ``invalid_margin_px`` (pixels, converted with ``focal_px``) *towards the
    centre of the nearest obstacle in front* (at most onto that centre). Over a disc of
    radius ``margin`` around the reported position this is the point of smallest barrier
    ``h = ||s - s_o||^2 - R_n^2`` for that obstacle, so the certificate is written for the
    feature's worst position in the disc: it binds earlier and pushes harder to uncover a
    feature that is (or is about to be) occluded. Valid features are unchanged; without a
    ``feature_valid`` key (projection observations) nothing changes.
    ``info["safety"]["n_invalid_features"]`` counts them per step.

    ## Markers and the field of view (image observations)
    When ``safety_context()`` names ``marker_radius_m`` (``features_from="image"``: each
    feature is a marker of that radius), the field-of-view barriers use the image bounds
    shrunk on every side by ``r_m / min_i Z_i``, the largest marker's image radius
    (:meth:`fov_bounds`). A marker cut by the image border is suspect and reports its
    centroid, and the centroid of any visible part of a disc lies inside the disc, so it
    errs by at most that radius, *inwards*: FoV barriers on the plain bounds let such a
    feature's true centre leave the image while its report is still inside (IBVS on
    ``OcclusionIBVS-Pass-v0`` ended 6 of 20 seeded episodes that way, pushed to the border by
    the passing sphere; docs/RESULTS.md). With the inset, a report inside the bounds means a
    true centre inside the image. Without the key the bounds are the image's.

    The wrapper pickles (for ``SubprocVecEnv``) whenever the wrapped env does.
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "prcbc_robust",
        confidence: float = 0.9,
        gamma: float = 3.0,
        fov: bool = True,
        radius_model: str = "cone",
        obstacle_drift: bool | None = None,
        noise_std: float | None = None,
        penalty: float = 0.0,
        space: str = "camera",
        joint_options: dict | None = None,
        invalid_margin_px: float | None = None,
        metric: str = DEFAULT_METRIC,
        image_weight: float = DEFAULT_IMAGE_WEIGHT,
    ):
        super().__init__(env)
        if space not in SPACES:
            raise ConfigError(f"unknown space {space!r}; expected one of {SPACES}")
        margin = DEFAULT_INVALID_MARGIN_PX if invalid_margin_px is None else invalid_margin_px
        try:
            margin = float(margin)
        except (TypeError, ValueError):
            margin = float("nan")
        if not (np.isfinite(margin) and margin >= 0.0):
            raise ConfigError(f"invalid_margin_px must be a finite number >= 0, got {invalid_margin_px!r}")
        self.invalid_margin_px = margin
        if mode not in FILTER_MODES:
            raise ConfigError(f"unknown mode {mode!r}; expected one of {FILTER_MODES}")
        penalty = float(penalty)
        if not np.isfinite(penalty) or penalty < 0.0:
            raise ConfigError(f"penalty must be finite and >= 0, got {penalty!r}")
        base = env.unwrapped
        if not hasattr(base, "safety_context"):
            raise ConfigError(
                f"{type(base).__name__} has no safety_context(); see the PrCBCSafetyWrapper docstring for the protocol"
            )
        ctx = base.safety_context()
        missing = [k for k in _CONTEXT_KEYS if k not in ctx]
        if missing:
            raise ConfigError(f"safety_context() lacks keys {missing}; got {sorted(ctx)}")
        has_drift = hasattr(base, "obstacle_image_drifts") or hasattr(base, "obstacle_image_drift")
        if obstacle_drift is None:
            obstacle_drift = has_drift
        if obstacle_drift and not has_drift:
            raise ConfigError(
                f"obstacle_drift=True but {type(base).__name__} has neither obstacle_image_drifts() nor "
                "obstacle_image_drift()"
            )
        self.focal_px, self.image_bounds, self.twist_scale, noise_std = camera_constants(ctx, noise_std)
        self.marker_radius_m = marker_radius(ctx)
        self.mode = mode
        self.penalty = penalty
        self.space = space
        joint_options = dict(joint_options or {})
        if space == "joint":
            self.joint_rate_limit = self._check_joint_env(base, ctx, joint_options)
        else:
            if joint_options:
                raise ConfigError(f"joint_options={joint_options!r} need space='joint'")
            # the camera-space shield certifies a twist: an env that reads the action as joint
            # rates would execute it as something else, unshielded
            action_mode = getattr(base, "action_mode", "twist")
            if action_mode != "twist":
                raise ConfigError(f"space='camera' certifies twists, but {type(base).__name__} has "
                                  f"action_mode={action_mode!r}: use space='joint' with it, or make the env "
                                  "with action_space='twist'")
        self.filter = SafetyFilter(
            mode=mode,
            confidence=confidence,
            gamma=gamma,
            noise_std=noise_std,
            v_max=self.twist_scale,
            fov=fov,
            radius_model=radius_model,
            obstacle_drift=obstacle_drift,
            space=space,
            metric=metric,
            image_weight=image_weight,
            **joint_options,
        )
        self._last_obs = None
        self._last_result: FilterResult | None = None
        self._last_clipped = False
        self._reset_stats()

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _check_joint_env(base, ctx, joint_options) -> np.ndarray:
        """The env's ``joint_rate_limit`` after checking that it can be shielded in joint space."""
        mode = getattr(base, "action_mode", None)
        if mode != "joint_velocity":
            raise ConfigError(
                f"space='joint' needs the env in action_mode 'joint_velocity', but {type(base).__name__} has "
                f"action_mode={mode!r}; make it with gym.make(..., action_space='joint_velocity')"
            )
        if not hasattr(base, "arm_state"):
            raise ConfigError(f"space='joint' needs {type(base).__name__}.arm_state(); see the wrapper docstring")
        limit = np.array(getattr(base, "joint_rate_limit", np.nan), dtype=float).reshape(-1)
        if limit.shape != (6,) or not (np.isfinite(limit).all() and (limit > 0).all()):
            raise ConfigError(f"the env's joint_rate_limit must be 6 positive values, got {limit!r}")
        gamma_q = float(joint_options.get("joint_gamma", 5.0))
        dt = float(ctx.get("dt", 0.0))
        if dt > 0 and gamma_q * dt > 1.0:
            raise ConfigError(f"joint_gamma * dt = {gamma_q} * {dt} > 1; use joint_gamma <= {1.0 / dt:g}")
        return limit

    def _reset_stats(self):
        self._n_steps = 0
        self._n_interventions = 0
        self._n_infeasible = 0
        self._sum_correction = 0.0

    def image_state(self, obs) -> ImageState | None:
        """The :class:`ImageState` of an observation, or None when no obstacle is in front.

        The obstacle slots with ``obstacle_depth > 0`` and ``obstacle_radius > 0`` enter
        the state; one slot gives the single-obstacle form (``(2,)`` centre, scalars),
        several the array form with the slots in front only.

        Raises:
            InputError: if ``obstacle_center``, ``obstacle_depth`` and ``obstacle_radius``
                disagree on the number of slots (``2M``, ``M``, ``M``), a depth or radius
                is not finite, or the env's drifts have the wrong shape.
        """
        centers = np.asarray(obs["obstacle_center"], dtype=float).reshape(-1)
        Z_o = np.asarray(obs["obstacle_depth"], dtype=float).reshape(-1)
        R_n = np.asarray(obs["obstacle_radius"], dtype=float).reshape(-1)
        M = Z_o.size
        if M < 1 or R_n.size != M or centers.size != 2 * M:
            raise InputError(
                "observation obstacle fields disagree on the number of obstacle slots M: obstacle_center has "
                f"{centers.size} entries (expected 2M), obstacle_depth {Z_o.size} (M), obstacle_radius {R_n.size} (M)"
            )
        if not (np.isfinite(Z_o).all() and np.isfinite(R_n).all()):  # NaN must not read as "no obstacle"
            raise InputError(f"observation has a non-finite obstacle_depth {Z_o!r} or obstacle_radius {R_n!r}")
        present = (Z_o > 0.0) & (R_n > 0.0)
        if not present.any():
            return None
        drift_v = drift_r = None
        if self.filter.obstacle_drift:
            drift_v, drift_r = env_obstacle_drifts(self.env, M)
        features = np.asarray(obs["features"], dtype=float).reshape(-1, 2)
        depths = np.asarray(obs["feature_depths"], dtype=float).reshape(-1)
        bounds = self.fov_bounds(depths)
        if "feature_valid" in obs:
            features = self.conservative_features(features, obs["feature_valid"], centers.reshape(M, 2)[present])
        if M == 1:  # the single-obstacle form, as for OcclusionIBVS-v0
            z, r = float(Z_o[0]), float(R_n[0])
            return ImageState(
                features=features, depths=depths, obstacle_center=centers, obstacle_depth=z,
                obstacle_radius=r * z, focal_px=self.focal_px, image_bounds=bounds,
                obstacle_image_velocity=None if drift_v is None else drift_v[0],
                obstacle_radius_rate=None if drift_r is None else float(drift_r[0]),
            )
        z = Z_o[present]
        return ImageState(
            features=features, depths=depths, obstacle_center=centers.reshape(M, 2)[present], obstacle_depth=z,
            obstacle_radius=R_n[present] * z, focal_px=self.focal_px, image_bounds=bounds,
            obstacle_image_velocity=None if drift_v is None else drift_v[present],
            obstacle_radius_rate=None if drift_r is None else drift_r[present],
        )

    def fov_bounds(self, depths) -> tuple[float, float, float, float]:
        """The field-of-view barriers' bounds for features at ``depths`` (class docstring).

        :attr:`image_bounds`, shrunk on every side by the largest marker image radius
        ``r_m / Z_i`` when the env's ``safety_context()`` names a ``marker_radius_m`` (image
        features); else :attr:`image_bounds` unchanged.
        """
        if self.marker_radius_m is None:
            return self.image_bounds
        z = np.asarray(depths, dtype=float).reshape(-1)
        if z.size == 0 or not np.all(np.isfinite(z)) or np.any(z <= 0.0):
            return self.image_bounds  # the ImageState's own checks name the bad depth
        inset = self.marker_radius_m / float(z.min())
        x0, x1, y0, y1 = self.image_bounds
        # never invert the bounds: they keep at least a tenth of the image on each axis
        inset = min(inset, 0.45 * (x1 - x0), 0.45 * (y1 - y0))
        return (x0 + inset, x1 - inset, y0 + inset, y1 - inset)

    def conservative_features(self, features: np.ndarray, valid, centers: np.ndarray) -> np.ndarray:
        """``features (m, 2)`` with each invalid one moved ``invalid_margin_px`` towards the nearest
        centre of ``centers (K, 2)`` (class docstring, "Missing and suspect features").

        Raises:
            InputError: if ``valid`` does not hold one finite entry per feature.
        """
        valid = np.asarray(valid, dtype=float).reshape(-1)
        if valid.shape != (len(features),) or not np.isfinite(valid).all():
            raise InputError(f"observation feature_valid must hold {len(features)} finite entries, got {valid!r}")
        bad = valid < 0.5
        if not bad.any() or len(centers) == 0 or self.invalid_margin_px == 0.0:
            return features
        out = features.copy()
        margin = self.invalid_margin_px / self.focal_px
        for i in np.flatnonzero(bad):
            d = centers - features[i]
            dist = np.linalg.norm(d, axis=1)
            k = int(np.argmin(dist))
            if dist[k] > 0.0:
                out[i] = features[i] + d[k] * (min(margin, dist[k]) / dist[k])
        return out

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        self._last_result = None
        self._reset_stats()
        return obs, info

    def _checked_action(self, action) -> tuple[np.ndarray, bool]:
        """``(clip(a), clipped)`` for an action of shape ``(6,)`` with finite entries.

        Raises:
            InputError: on another shape (no broadcasting of a scalar or a ``(1,)`` array,
                no reshaping of ``(6, 1)`` or ``(2, 3)``) or a non-finite entry, with the
                env's messages.
        """
        try:
            a = np.array(action, dtype=float)
        except (TypeError, ValueError) as e:
            raise InputError(f"action must be 6 numbers, got {action!r}") from e
        if a.shape != (6,):
            raise InputError(f"action must have shape (6,), got shape {a.shape}: {action!r}")
        if not np.isfinite(a).all():
            raise InputError(f"action must be finite, got {action!r}")
        clipped = bool((a < -1.0).any() or (a > 1.0).any())
        if clipped:
            a = np.clip(a, -1.0, 1.0)
        return a, clipped

    def action(self, action):
        """Shielded action for ``action`` given the latest observation."""
        return self._shield(*self._checked_action(action))[0]

    def _shield(self, a: np.ndarray, clipped: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(safe action float32, checked action)``; stores the filter result."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        v_ref = a * self.twist_scale
        if self.space == "joint":
            return self._shield_joint(a, clipped, v_ref)
        if self.mode == "none":
            res = FilterResult(v_ref, True, False, 0.0, 0.0, 0.0, 0, self.mode)
        else:
            state = self.image_state(self._last_obs)
            if state is not None:
                res = self.filter.project(state, v_ref)
            elif self.filter.fov:  # no obstacle in front: the FoV barriers still hold
                obs = self._last_obs
                depths = np.asarray(obs["feature_depths"], dtype=float).reshape(-1)
                res = self.filter.project_fov_only(np.asarray(obs["features"], dtype=float).reshape(-1, 2),
                                                   depths, self.fov_bounds(depths), v_ref)
            else:
                res = FilterResult(v_ref, True, False, 0.0, 0.0, 0.0, 0, self.mode)
        self._last_result = res
        self._last_clipped = clipped
        return np.clip(res.twist / self.twist_scale, -1.0, 1.0).astype(np.float32), a

    def _shield_joint(self, a, clipped, v_ref) -> tuple[np.ndarray, np.ndarray]:
        """Joint space: ``(qd / joint_rate_limit float64, checked action)``; stores the result."""
        arm = ArmState.from_context(self.env.unwrapped.arm_state())
        state = fov = None
        if self.mode != "none":
            obs = self._last_obs
            state = self.image_state(obs)
            if state is None and self.filter.fov:
                depths = np.asarray(obs["feature_depths"], dtype=float).reshape(-1)
                fov = (np.asarray(obs["features"], dtype=float).reshape(-1, 2), depths, self.fov_bounds(depths))
        feats = None
        if self.filter.metric == "image":  # (the metric's features when no state is built)
            obs = self._last_obs
            feats = (np.asarray(obs["features"], dtype=float).reshape(-1, 2),
                     np.asarray(obs["feature_depths"], dtype=float).reshape(-1))
        res = self.filter.project_joint(state, arm, v_ref, fov_features=fov, features=feats)
        action = np.clip(res.joint_rates / self.joint_rate_limit, -1.0, 1.0)
        # the rates the env will execute (action * limit, to rounding) and their twist
        qd = action * self.joint_rate_limit
        self._last_result = FilterResult(arm.J_cam @ qd, res.feasible, res.intervened, res.slack, res.max_violation,
                                         res.solve_time_s, res.iterations, res.mode, res.kkt_residual, res.status,
                                         res.qp_iterations, joint_rates=qd, active=res.active)
        self._last_clipped = clipped
        return action, a

    def step(self, action):
        safe_action, a = self._shield(*self._checked_action(action))
        shielded_obs = self._last_obs
        obs, reward, terminated, truncated, info = self.env.step(safe_action)
        self._last_obs = obs
        res = self._last_result
        if self.space == "joint":  # the correction of the twist, in action units
            correction = float(np.linalg.norm(res.twist / self.twist_scale - a))
        else:
            correction = float(np.linalg.norm(safe_action - a))
        if self.penalty > 0.0:
            reward = float(reward) - self.penalty * correction
        safety = res.as_info()  # (kkt_residual: finite or NaN, never inf)
        safety["correction_norm"] = correction
        safety["action_clipped"] = self._last_clipped
        if "feature_valid" in shielded_obs:
            safety["n_invalid_features"] = int((np.asarray(shielded_obs["feature_valid"]) < 0.5).sum())
        info = dict(info)
        info["action_clipped"] = bool(self._last_clipped or info.get("action_clipped", False))
        info["safety"] = safety
        self._n_steps += 1
        self._n_interventions += int(res.intervened)
        self._n_infeasible += int(not res.feasible)
        self._sum_correction += correction
        if terminated or truncated:
            info.update(self.episode_statistics())
        return obs, reward, terminated, truncated, info

    def episode_statistics(self) -> dict:
        """The current episode's statistics under the :data:`EPISODE_INFO_KEYS` names."""
        n = max(self._n_steps, 1)
        return {
            "safety_steps": self._n_steps,
            "safety_intervention_rate": self._n_interventions / n,
            "safety_infeasible_steps": self._n_infeasible,
            "safety_mean_correction_norm": self._sum_correction / n,
        }


def camera_constants(ctx: dict, noise_std: float | None) -> tuple[float, tuple, np.ndarray, float]:
    """``(focal_px, image_bounds, twist_scale, noise_std)`` of a ``safety_context()`` dict, for
    both shield wrappers: the normalized image bounds ``(x_min, x_max, y_min, y_max)``, the
    checked twist scale (6 positive values, else ConfigError), and ``noise_std`` (normalized),
    defaulting to ``noise_std_px / focal_px`` when None."""
    f = float(ctx["focal_px"])
    px, py = (float(v) for v in ctx["principal_point"])
    width, height = (float(v) for v in ctx["image_size"])
    bounds = (-px / f, (width - px) / f, -py / f, (height - py) / f)
    twist_scale = np.array(ctx["twist_scale"], dtype=float)
    if twist_scale.shape != (6,) or np.any(twist_scale <= 0.0):
        raise ConfigError(f"safety_context()['twist_scale'] must be 6 positive values, got {ctx['twist_scale']!r}")
    if noise_std is None:
        noise_std = float(ctx["noise_std_px"]) / f
    return f, bounds, twist_scale, noise_std


def marker_radius(ctx: dict) -> float | None:
    """``safety_context()["marker_radius_m"]`` (m, > 0), or None when the key is absent.

    Raises:
        ConfigError: if present but not a finite positive number.
    """
    if ctx.get("marker_radius_m") is None:
        return None
    try:
        r = float(ctx["marker_radius_m"])
    except (TypeError, ValueError):
        r = float("nan")
    if not (np.isfinite(r) and r > 0.0):
        raise ConfigError(f"safety_context()['marker_radius_m'] must be a finite number > 0, got "
                          f"{ctx['marker_radius_m']!r}")
    return r


def env_obstacle_drifts(env: gym.Env, M: int) -> tuple[np.ndarray, np.ndarray]:
    """``env``'s obstacle drifts for ``M`` slots as ``(sdot (M, 2), rdot (M,))`` (env protocol above).

    ``env.unwrapped.obstacle_image_drifts()`` when the env has it, else the single-obstacle
    ``obstacle_image_drift()`` (``M = 1`` only). Shared by the wrapper and by the
    evaluation's true-state certificate check (:func:`agents.evaluation.true_certificate_rows`).

    Raises:
        InputError: on drifts of the wrong shape, or an env with only the
            single-obstacle ``obstacle_image_drift()`` and ``M > 1`` slots.
    """
    base = env.unwrapped
    if hasattr(base, "obstacle_image_drifts"):
        sdot, rdot = base.obstacle_image_drifts()
        sdot = np.asarray(sdot, dtype=float)
        rdot = np.asarray(rdot, dtype=float).reshape(-1)
        if sdot.shape != (M, 2) or rdot.shape != (M,):
            raise InputError(
                f"obstacle_image_drifts() must return ((M, 2), (M,)) = (({M}, 2), ({M},)) for the observation's "
                f"{M} obstacle slots, got {sdot.shape} and {rdot.shape}"
            )
        return sdot, rdot
    if M != 1:
        raise InputError(
            f"the observation has {M} obstacle slots but {type(base).__name__} has only the single-obstacle "
            "obstacle_image_drift(); provide obstacle_image_drifts()"
        )
    sdot, rdot = base.obstacle_image_drift()
    sdot = np.asarray(sdot, dtype=float)
    if sdot.shape != (2,):
        raise InputError(f"obstacle_image_drift() must return a (2,) image velocity, got shape {sdot.shape}")
    return sdot.reshape(1, 2), np.array([float(rdot)])
