"""Seeded random image states for tests, Monte Carlo checks and benchmarks.

The generator is built the way a reviewer would attack the shield: besides comfortable
states it produces near-occlusion states (a feature on, just outside or already inside the
obstacle's disc) with the obstacle between the camera and the target.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from safety.barriers import ImageState

#: Image of 640 x 480 pixels at f = 800 px, in normalized coordinates.
DEFAULT_FOCAL_PX = 800.0
DEFAULT_BOUNDS = (-0.4, 0.4, -0.3, 0.3)
#: Pixel variance 10 (docs/DESIGN.md §5): std sqrt(10) px, normalized by f = 800.
DEFAULT_NOISE_STD = float(np.sqrt(10.0) / DEFAULT_FOCAL_PX)


def random_state(rng: np.random.Generator, near_occlusion: float = 0.6, num_features: int = 4) -> ImageState:
    """One random state: a square target of ``num_features`` corners and a sphere in front.

    With probability ``near_occlusion`` the obstacle centre is placed so that one feature
    sits at ``||Ds|| / R_n`` drawn from ``[0.5, 1.6]`` (inside, on, or just outside the
    disc); otherwise the obstacle is anywhere in the image.
    """
    Z = rng.uniform(0.6, 2.0)
    half = rng.uniform(0.05, 0.18)
    centre = rng.uniform(-0.15, 0.15, size=2)
    ang = rng.uniform(0, 2 * np.pi)
    k = np.arange(num_features)
    corners = np.stack([np.cos(ang + 2 * np.pi * k / num_features), np.sin(ang + 2 * np.pi * k / num_features)], 1)
    features = centre + half * np.sqrt(2) * corners + rng.normal(0, 0.01, size=(num_features, 2))
    depths = Z + rng.uniform(-0.1, 0.1, size=num_features)
    Z_o = rng.uniform(0.25, 0.8) * Z
    R_n = rng.uniform(0.03, 0.15)
    R = R_n * Z_o
    if rng.random() < near_occlusion:
        i = rng.integers(num_features)
        d = R_n * rng.uniform(0.5, 1.6)
        phi = rng.uniform(0, 2 * np.pi)
        s_o = features[i] + d * np.array([np.cos(phi), np.sin(phi)])
    else:
        s_o = rng.uniform(-0.35, 0.35, size=2)
    return ImageState(
        features=features,
        depths=depths,
        obstacle_center=s_o,
        obstacle_depth=Z_o,
        obstacle_radius=R,
        focal_px=DEFAULT_FOCAL_PX,
        image_bounds=DEFAULT_BOUNDS,
    )


def random_multi_state(
    rng: np.random.Generator, num_features: int = 9, num_obstacles: int = 3, near_occlusion: float = 0.6
) -> ImageState:
    """A random state with ``num_obstacles`` spheres in front of one target (array form).

    The features and image bounds are those of :func:`random_state`; each obstacle is drawn
    as :func:`random_state` draws its one (near one feature with probability
    ``near_occlusion``, its depth a fraction of the target's).
    """
    base = random_state(rng, near_occlusion, num_features)
    Z = float(base.depths.mean())
    centres, depths, radii = [], [], []
    for _ in range(num_obstacles):
        Z_o = rng.uniform(0.25, 0.8) * Z
        R_n = rng.uniform(0.03, 0.15)
        if rng.random() < near_occlusion:
            i = rng.integers(num_features)
            d = R_n * rng.uniform(0.5, 1.6)
            phi = rng.uniform(0, 2 * np.pi)
            centres.append(base.features[i] + d * np.array([np.cos(phi), np.sin(phi)]))
        else:
            centres.append(rng.uniform(-0.35, 0.35, size=2))
        depths.append(Z_o)
        radii.append(R_n * Z_o)
    return dataclasses.replace(base, obstacle_center=np.array(centres), obstacle_depth=np.array(depths),
                               obstacle_radius=np.array(radii))


def single_obstacle_states(state: ImageState) -> list[ImageState]:
    """One single-obstacle :class:`ImageState` per obstacle of ``state`` (scalar form), in
    obstacle order; ``[state]`` itself for a state in the single-obstacle form.

    Built with :func:`dataclasses.replace` from the public fields only, so a check that
    compares the stacked certificates with these states' ones is independent of how
    :mod:`safety.barriers` stacks its obstacles.
    """
    if np.ndim(state.obstacle_center) == 1:
        return [state]
    drift = state.has_drift
    return [
        dataclasses.replace(
            state,
            obstacle_center=np.array(state.obstacle_center[k]),
            obstacle_depth=float(state.obstacle_depth[k]),
            obstacle_radius=float(state.obstacle_radius[k]),
            obstacle_image_velocity=np.array(state.obstacle_image_velocity[k]) if drift else None,
            obstacle_radius_rate=float(state.obstacle_radius_rate[k]) if drift else None,
        )
        for k in range(state.num_obstacles)
    ]


def with_measurement(state: ImageState, features, obstacle_center) -> ImageState:
    """A copy of ``state`` with other feature and obstacle-centre coordinates (validated)."""
    return dataclasses.replace(state, features=features, obstacle_center=obstacle_center)


def _radius_row_affine(Z_o: float, R: float):
    """``L_r(x_o, y_o) = r0 + x_o rx + y_o ry`` (exactly, ``L_r`` is affine in ``s_o``)."""
    from ibvs_geometry import radius_interaction_row

    r0 = radius_interaction_row(0.0, 0.0, Z_o, R)
    rx = radius_interaction_row(1.0, 0.0, Z_o, R) - r0
    ry = radius_interaction_row(0.0, 1.0, Z_o, R) - r0
    return r0, rx, ry


def true_cbc_values(
    state_hat: ImageState,
    V: np.ndarray,
    w_features: np.ndarray,
    w_obstacle: np.ndarray,
    gamma: float,
    interaction_at: str = "true",
) -> np.ndarray:
    """The exact CBC ``dh_i/dt + gamma h_i`` at the true states ``s = s_hat - w`` (disc model).

    Args:
        state_hat: the measured state (one obstacle, or ``M`` in the array form).
        V: ``(6,)`` twist.
        w_features: ``(N, m, 2)`` noise draws of the features.
        w_obstacle: ``(N, 2)`` noise draws of the obstacle centre; ``(N, M, 2)``, one per
            obstacle, for a state in the array form.
        gamma: class-K gain.
        interaction_at: ``"true"`` evaluates ``DL`` and ``L_r`` at each true state (the
            physical truth); ``"estimate"`` keeps them at the measurement (the paper's
            assumption; only ``Ds`` and ``h`` use the true state).

    Returns:
        ``(N, m)``, or ``(N, M m)`` obstacle-major (column ``k m + i`` is the pair
        (obstacle ``k``, feature ``i``)) for the array form; ``>= 0`` where the certificate
        truly holds.
    """
    from ibvs_geometry import point_interaction_matrix

    if np.ndim(state_hat.obstacle_center) == 2:
        w_obstacle = np.asarray(w_obstacle)
        return np.concatenate(
            [true_cbc_values(single, V, w_features, w_obstacle[:, k], gamma, interaction_at)
             for k, single in enumerate(single_obstacle_states(state_hat))],
            axis=1,
        )

    s_i = state_hat.features[None] - w_features
    s_o = state_hat.obstacle_center[None] - w_obstacle
    Z_o, R = state_hat.obstacle_depth, state_hat.obstacle_radius
    R_n = R / Z_o
    Ds = s_i - s_o[:, None, :]
    r0, rx, ry = _radius_row_affine(Z_o, R)
    if interaction_at == "true":
        Li = point_interaction_matrix(s_i[..., 0], s_i[..., 1], state_hat.depths[None])
        Lo = point_interaction_matrix(s_o[:, 0], s_o[:, 1], Z_o)
        a = Li @ V - (Lo @ V)[:, None, :]
        lr = r0 @ V + s_o[:, 0] * (rx @ V) + s_o[:, 1] * (ry @ V)
    elif interaction_at == "estimate":
        Li = point_interaction_matrix(state_hat.features[:, 0], state_hat.features[:, 1], state_hat.depths)
        x_o, y_o = state_hat.obstacle_center
        Lo = point_interaction_matrix(x_o, y_o, Z_o)
        a = (Li @ V - Lo @ V)[None]
        lr = np.full(s_o.shape[0], r0 @ V + x_o * (rx @ V) + y_o * (ry @ V))
    else:
        raise ValueError(f"interaction_at must be 'true' or 'estimate', got {interaction_at!r}")
    h = np.einsum("nmk,nmk->nm", Ds, Ds) - R_n**2
    return 2.0 * np.einsum("nmk,nmk->nm", Ds, a) - 2.0 * R_n * lr[:, None] + gamma * h


def monte_carlo_success(
    state_hat: ImageState,
    V: np.ndarray,
    noise_std: float,
    gamma: float,
    draws: int,
    rng: np.random.Generator,
    interaction_at: str = "true",
) -> np.ndarray:
    """Per-pair fraction of noise draws for which the true CBC holds at ``V``: ``(m,)``, or
    ``(M m,)`` obstacle-major for a state in the array form (each obstacle centre has its own
    independent noise)."""
    m = state_hat.num_features
    w_i = rng.normal(0.0, noise_std, size=(draws, m, 2))
    if np.ndim(state_hat.obstacle_center) == 2:
        w_o = rng.normal(0.0, noise_std, size=(draws, state_hat.num_obstacles, 2))
    else:
        w_o = rng.normal(0.0, noise_std, size=(draws, 2))
    vals = true_cbc_values(state_hat, V, w_i, w_o, gamma, interaction_at)
    return (vals >= 0.0).mean(axis=0)


def probe_twists(filt, state: ImageState, rng: np.random.Generator, count: int = 3) -> list:
    """Twists a reviewer would test: the filter's outputs for random and extreme references.

    The first reference is uniform in the box; the others point far outside it along a
    random direction, so the projection lands on the boundary of the certified set (an
    extreme point, often with the largest admissible speed). Infeasible results are
    dropped.
    """
    out = []
    for k in range(count):
        if k == 0:
            v_ref = rng.uniform(-1.0, 1.0, 6) * filt.v_max
        else:
            d = rng.normal(size=6)
            v_ref = 20.0 * filt.v_max * d / np.linalg.norm(d)
        res = filt.project(state, v_ref)
        if res.feasible:
            out.append(res.twist)
    return out


def kkt_residual(filt, state: ImageState, v_ref, V, W=None, active_tol: float = 1e-7) -> tuple[float, float]:
    """``(residual, min_value)`` of the KKT stationarity of ``min (V - v_ref)^T W (V - v_ref)``
    (``W = I`` by default) at ``V`` under ``filt``'s certificates at ``state`` and the box,
    computed from scratch: ``min ||2 W (V - v_ref) - J_A^T lam||`` over ``lam >= 0`` on the rows
    active within ``active_tol`` (scipy's ``nnls``; the gradient's largest entry when none is
    active), divided by ``1 + max|W|`` when ``W`` is given; ``min_value`` is the smallest
    constraint value at ``V`` (negative: violated)."""
    from scipy.optimize import nnls

    vmax = filt.v_max
    G, g, block = filt.constraints(state)
    rows, vals = [np.eye(6), -np.eye(6)], [V + vmax, vmax - V]
    if G is not None:
        rows.append(G)
        vals.append(G @ V - g)
    if block is not None:
        f, J = block.evaluate(V)
        rows.append(J)
        vals.append(f)
    J, f = np.vstack(rows), np.concatenate(vals)
    act = np.abs(f) <= active_tol * (1 + np.abs(J).sum(1))
    grad = 2.0 * (V - v_ref) if W is None else 2.0 * np.asarray(W) @ (V - v_ref)
    scale = 1.0 if W is None else 1.0 + float(np.abs(W).max())
    if not act.any():
        return float(np.abs(grad).max()) / scale, float(f.min())
    return float(nnls(J[act].T, grad)[1]) / scale, float(f.min())

