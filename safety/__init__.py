"""Probabilistic occlusion-free safety shield for image-based visual servoing.

Layers (docs/DESIGN.md §6), each in its own module:

* :mod:`safety.barriers` -- the maths: :class:`ImageState`, CBC rows, PrCBC coefficients
  and the variants beyond the paper (pure numpy);
* :mod:`safety.constraints` -- the certificates as concave functions for the solver;
* :mod:`safety.solver` -- exact dual active-set QP and SQP projection (loops compiled with
  numba in :mod:`safety._kernels`);
* :mod:`safety.filter` -- :class:`SafetyFilter`, :class:`FilterResult`, :data:`FILTER_MODES`;
  :mod:`safety.metric` -- the shield's objective metric (``metric="image"``; compiled in
  :mod:`safety._metric_kernels`);
* :mod:`safety.wrapper` -- :class:`PrCBCSafetyWrapper`, the Gymnasium adapter (imported
  lazily, so the filter can guard a real robot without Gymnasium);
* :mod:`safety.batch` -- :meth:`SafetyFilter.project_batch`, N projections in one compiled
  call; :mod:`safety.vector` -- :class:`PrCBCVectorWrapper`, its Gymnasium ``VectorEnv``
  adapter (lazy); :mod:`safety.sb3` -- a vector env as a stable-baselines3 ``VecEnv``.

The image geometry (:func:`point_interaction_matrix` and friends) lives in
:mod:`ibvs_geometry`, shared with the environment, and is re-exported here.
"""

from ibvs_geometry import point_interaction_matrix, radius_interaction_row
from safety.barriers import (
    ImageState,
    barrier_values,
    cbc_rows,
    confidence_halfwidth,
    disc_confidence_radius,
    fov_rows,
    prcbc_coefficients,
    robust_coefficients,
    tight_coefficients,
)
from safety.exceptions import ConfigError, InputError, ShieldError
from safety.filter import FILTER_MODES, SPACES, FilterResult, SafetyFilter
from safety.joint import ArmState

__all__ = [
    "FILTER_MODES",
    "ArmState",
    "ConfigError",
    "FilterResult",
    "ImageState",
    "InputError",
    "PrCBCSafetyWrapper",
    "PrCBCVectorWrapper",
    "SafetyFilter",
    "SPACES",
    "ShieldError",
    "barrier_values",
    "cbc_rows",
    "confidence_halfwidth",
    "disc_confidence_radius",
    "fov_rows",
    "point_interaction_matrix",
    "prcbc_coefficients",
    "radius_interaction_row",
    "robust_coefficients",
    "tight_coefficients",
]


def __getattr__(name):
    if name == "PrCBCSafetyWrapper":
        from safety.wrapper import PrCBCSafetyWrapper

        return PrCBCSafetyWrapper
    if name == "PrCBCVectorWrapper":
        from safety.vector import PrCBCVectorWrapper

        return PrCBCVectorWrapper
    raise AttributeError(f"module 'safety' has no attribute {name!r}")
