"""Trained stable-baselines3 policies behind the controller interface, loaded without pickle.

:func:`load_policy` reads a PPO ``.zip``, the observation-normalization statistics beside it
(``<stem>_vecnormalize.npz``) and ``<stem>_policy.yaml`` (the data-only observation and
action spaces, and how the action is formed: ``residual: true`` adds the network's action
to an IBVS law's, as trained with ``train.py --residual``). The result has ``act(obs)`` and
``predict(...)`` like every controller in :mod:`agents`.

Why no pickle: unpickling runs whatever code the file names, so a crafted model folder
could execute code on ``evaluate.py --controller ppo:PATH``. What loading reads:

* ``<stem>_vecnormalize.npz``: plain arrays (``np.load(allow_pickle=False)``), see
  :func:`save_normalizer` for the keys.
* ``<stem>_policy.yaml``: the project's strict YAML loader (data only).
* the ``.zip``: stable-baselines3 stores JSON in its ``data`` entry, except entries with a
  ``":serialized:"`` field, which ``PPO.load`` would ``cloudpickle.loads`` (arbitrary code).
  :func:`rebuilt_objects` passes, as ``custom_objects``, an object the project builds itself
  for every such entry it knows (spaces from the YAML, the policy and buffer classes,
  constant schedules, ``None`` for the rollout state), so cloudpickle never runs; an
  unknown serialized entry is refused. The weights (``*.pth``) are read by stable-baselines3
  with ``torch.load(weights_only=True)``, torch's restricted unpickler that builds only
  tensors and plain containers.

The legacy pickled statistics (``<stem>_vecnormalize.pkl``, a pickled ``VecNormalize``) and
plain ``PPO.load`` are used only with ``trust_pickle=True`` (``evaluate.py --trust-pickle``).

A network is trained for one observation layout (``n`` features, ``M`` obstacle slots). A
model used on an env or an observation of another layout (the shipped 4-feature,
1-obstacle model on ``OcclusionIBVS-Multi-v0``'s 9 features and 3 spheres) raises
:class:`ObservationSpaceError`, a :class:`agents.errors.UserError` that names both layouts,
at :meth:`PPOPolicy.check_observation_space` (``make_controller`` calls it with the env's
space) or at the first :meth:`PPOPolicy.predict`, never a broadcasting error deep in the
normalizer or torch; a benchmark can catch it and mark that cell "n/a".
"""

from __future__ import annotations

import json
import math
import pickle
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agents.errors import ModelFileError, UserError

NORMALIZER_SUFFIX = "_vecnormalize.npz"
LEGACY_NORMALIZER_SUFFIX = "_vecnormalize.pkl"
POLICY_SUFFIX = "_policy.yaml"
#: Serialized ``data`` entries of a PPO zip that only hold rollout state; loaded as ``None``.
TRANSIENT_ENTRIES = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
                     "ep_success_buffer", "env")


class ObservationSpaceError(UserError):
    """A PPO model is used on observations of another layout than it was trained on.

    The message names the model's and the env's (or observation's) key -> shape maps and,
    where they follow the env's layout, the numbers of features and obstacle slots.
    """


def observation_shapes(space_or_obs, batched: bool = False) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a ``Dict`` space or of an observation dict (``batched``: drop the
    leading environment axis of every array)."""
    items = space_or_obs.spaces.items() if hasattr(space_or_obs, "spaces") else space_or_obs.items()
    out = {}
    for k, v in items:
        shape = tuple(int(d) for d in (v.shape if hasattr(v, "shape") and not isinstance(v, (list, tuple))
                                       else np.shape(v)))
        out[str(k)] = shape[1:] if batched else shape
    return out


#: Observation keys a network trained without them ignores (dropped before it sees the
#: observation): ``feature_valid``, which image features add (``features_from="image"``), so
#: a policy trained on projections can be evaluated on image observations.
OPTIONAL_OBSERVATION_KEYS = ("feature_valid",)


def _without_optional(shapes: dict, model_shapes: dict) -> dict:
    """``shapes`` without the optional keys the model does not have."""
    return {k: v for k, v in shapes.items() if k in model_shapes or k not in OPTIONAL_OBSERVATION_KEYS}


def describe_layout(shapes: dict[str, tuple[int, ...]]) -> str:
    """``"{features: (8,), ...} (4 features, 1 obstacle slot)"``: shapes, then ``n`` and ``M``
    when the keys are the env's."""
    text = "{" + ", ".join(f"{k}: {shapes[k]}" for k in sorted(shapes)) + "}"
    if "features" in shapes and "obstacle_depth" in shapes:
        n = int(np.prod(shapes["features"])) // 2
        m = int(np.prod(shapes["obstacle_depth"]))
        text += f" ({n} feature{'s' * (n != 1)}, {m} obstacle slot{'s' * (m != 1)})"
    return text


def check_layout(model_shapes: dict, given_shapes: dict, what: str, model_name: str = "the PPO model") -> None:
    """Raise :class:`ObservationSpaceError` unless ``given_shapes`` equals ``model_shapes``.

    Args:
        model_shapes, given_shapes: key -> shape maps (:func:`observation_shapes`).
        what: what ``given_shapes`` describes (``"this env"``, ``"the observation"``).
        model_name: how the message names the model.
    """
    if model_shapes != given_shapes:
        raise ObservationSpaceError(
            f"{model_name} was trained on observations {describe_layout(model_shapes)}, but {what} gives "
            f"{describe_layout(given_shapes)}; a network cannot be used on another number of features or "
            "obstacles (train one for this scene)")


@dataclass(frozen=True)
class ObsNormalizer:
    """``VecNormalize``'s observation transform, from plain arrays.

    ``normalize_obs(o)[k] = clip((o[k] - mean[k]) / sqrt(var[k] + epsilon), -clip_obs, clip_obs)``
    (as ``float32``) for every key ``k`` in ``mean``; other keys pass unchanged. ``count`` is
    the running sample count of each key (kept so that the statistics can be saved again).
    """

    mean: dict
    var: dict
    count: dict
    clip_obs: float
    epsilon: float

    def __post_init__(self):
        if set(self.mean) != set(self.var) or set(self.mean) != set(self.count):
            raise ModelFileError(f"normalizer keys differ: mean {sorted(self.mean)}, var {sorted(self.var)}, "
                                 f"count {sorted(self.count)}")
        for k in self.mean:
            m, v = np.asarray(self.mean[k]), np.asarray(self.var[k])
            if m.shape != v.shape or not (np.all(np.isfinite(m)) and np.all(np.isfinite(v)) and np.all(v >= 0)):
                raise ModelFileError(f"normalizer statistics of {k!r} are invalid: mean {m!r}, var {v!r}")
        if not (math.isfinite(self.clip_obs) and self.clip_obs > 0 and math.isfinite(self.epsilon)
                and self.epsilon > 0):
            raise ModelFileError(f"normalizer clip_obs={self.clip_obs!r} / epsilon={self.epsilon!r} must be "
                                 "finite and > 0")

    def normalize_obs(self, obs: dict) -> dict:
        out = dict(obs)
        for k, mean in self.mean.items():
            z = (np.asarray(obs[k]) - mean) / np.sqrt(self.var[k] + self.epsilon)
            out[k] = np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)
        return out

    @classmethod
    def from_vecnormalize(cls, vecnormalize) -> "ObsNormalizer":
        """The observation statistics of a (Dict-observation) ``VecNormalize``."""
        rms = vecnormalize.obs_rms if vecnormalize.norm_obs else {}
        if not isinstance(rms, dict):
            raise ModelFileError("only Dict-observation VecNormalize statistics are supported")
        keys = vecnormalize.norm_obs_keys if vecnormalize.norm_obs else []
        return cls(mean={k: np.asarray(rms[k].mean, dtype=np.float64) for k in keys},
                   var={k: np.asarray(rms[k].var, dtype=np.float64) for k in keys},
                   count={k: float(rms[k].count) for k in keys}, clip_obs=float(vecnormalize.clip_obs),
                   epsilon=float(vecnormalize.epsilon))


def save_normalizer(normalizer: ObsNormalizer, path: str | Path) -> Path:
    """Write ``normalizer`` as ``.npz`` of plain arrays: ``keys`` (strings), ``mean/<k>``,
    ``var/<k>``, ``count/<k>``, ``clip_obs``, ``epsilon``."""
    arrays = {"keys": np.array(sorted(normalizer.mean), dtype=str),
              "clip_obs": np.float64(normalizer.clip_obs), "epsilon": np.float64(normalizer.epsilon)}
    for k in normalizer.mean:
        arrays[f"mean/{k}"] = np.asarray(normalizer.mean[k], dtype=np.float64)
        arrays[f"var/{k}"] = np.asarray(normalizer.var[k], dtype=np.float64)
        arrays[f"count/{k}"] = np.float64(normalizer.count[k])
    path = Path(path)
    with open(path, "wb") as fh:  # a file handle: np.savez would append ".npz" to a str path
        np.savez(fh, **arrays)
    return path


def load_normalizer(path: str | Path) -> ObsNormalizer:
    """Read :func:`save_normalizer`'s file without unpickling anything.

    Raises:
        ModelFileError: naming the file if it is truncated, holds objects, or lacks a key.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = [str(k) for k in z["keys"]]
            return ObsNormalizer(mean={k: z[f"mean/{k}"] for k in keys}, var={k: z[f"var/{k}"] for k in keys},
                                 count={k: float(z[f"count/{k}"]) for k in keys}, clip_obs=float(z["clip_obs"]),
                                 epsilon=float(z["epsilon"]))
    except ModelFileError as e:
        raise ModelFileError(f"normalization statistics {str(path)!r}: {e}") from e
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
        raise ModelFileError(f"normalization statistics {str(path)!r} cannot be read ({type(e).__name__}: {e}); "
                             "is the file truncated?") from e


def space_to_data(space) -> dict:
    """A ``Box`` or ``Dict`` of ``Box`` spaces as plain YAML data (lists, strings)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_data(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
                "low": np.asarray(space.low, dtype=float).ravel().tolist(),
                "high": np.asarray(space.high, dtype=float).ravel().tolist()}
    raise ModelFileError(f"cannot store space {space!r}: only Box and Dict of Box are supported")


def space_from_data(data) -> Any:
    """Inverse of :func:`space_to_data`; raises :class:`ModelFileError` on anything else."""
    from gymnasium import spaces

    try:
        if data["type"] == "Dict":
            return spaces.Dict({k: space_from_data(v) for k, v in data["spaces"].items()})
        if data["type"] == "Box":
            shape = tuple(int(n) for n in data["shape"])
            if data["dtype"] not in ("float32", "float64"):
                raise ValueError(f"dtype {data['dtype']!r} is not float32/float64")
            low = np.asarray(data["low"], dtype=data["dtype"]).reshape(shape)
            high = np.asarray(data["high"], dtype=data["dtype"]).reshape(shape)
            return spaces.Box(low, high, shape=shape, dtype=data["dtype"])
        raise ValueError(f"unknown space type {data['type']!r}")
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"invalid space description {data!r}: {e}") from e


def read_zip_data(path: Path) -> dict:
    """The JSON ``data`` entry of a stable-baselines3 zip (``json.loads``: no code runs).

    Raises:
        ModelFileError: naming ``path`` if it is not a zip, is truncated or lacks an entry.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            missing = [n for n in ("data", "policy.pth") if n not in names]
            if missing:
                raise ModelFileError(f"PPO model {str(path)!r} has no {missing} entry: the file is truncated or "
                                     "not a stable-baselines3 model")
            return json.loads(archive.read("data").decode())
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zipfile.LargeZipFile) as e:
        raise ModelFileError(f"PPO model {str(path)!r} is not a readable zip ({type(e).__name__}: {e}); is the "
                             "file truncated?") from e


_CONSTANT = re.compile(r"ConstantSchedule\(val=([-+0-9.eE]+)\)")


def _constant(entry, default: float) -> float:
    """The value of a serialized ``FloatSchedule(ConstantSchedule(val=x))`` from its readable repr."""
    if isinstance(entry, (int, float)) and not isinstance(entry, bool):
        return float(entry)
    m = _CONSTANT.search(str(entry.get("value_schedule", ""))) if isinstance(entry, dict) else None
    return float(m.group(1)) if m else default


def rebuilt_objects(data: dict, meta: dict, path: Path) -> dict[str, Any]:
    """``custom_objects`` for ``PPO.load``: one project-built object per serialized entry.

    Spaces come from ``meta`` (the ``_policy.yaml``); the policy class is SB3's
    ``MultiInputActorCriticPolicy`` (a file of another architecture fails the exact
    state-dict match); schedules become the constants their readable repr shows (they only
    matter for further training); rollout state is ``None``.

    Raises:
        ModelFileError: if ``meta`` lacks the spaces or ``data`` holds a serialized entry
            the project cannot rebuild.
    """
    from stable_baselines3.common.buffers import DictRolloutBuffer
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    serialized = sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)
    if "observation_space" not in meta or "action_space" not in meta:
        raise ModelFileError(f"{str(path.with_name(path.stem + POLICY_SUFFIX))!r} lacks the data-only "
                             "observation_space/action_space, so the spaces pickled in the zip would have to be "
                             "unpickled; pass --trust-pickle if you trust the file (and re-save it with "
                             "agents.policy.resave_policy)")
    known = {"policy_class": MultiInputActorCriticPolicy, "rollout_buffer_class": DictRolloutBuffer,
             "observation_space": space_from_data(meta["observation_space"]),
             "action_space": space_from_data(meta["action_space"]),
             "lr_schedule": _constant(data.get("lr_schedule"), _constant(data.get("learning_rate"), 0.0)),
             "clip_range": _constant(data.get("clip_range"), 0.2),
             "clip_range_vf": None if data.get("clip_range_vf") is None else _constant(data["clip_range_vf"], 0.2),
             **{k: None for k in TRANSIENT_ENTRIES}}
    unknown = [k for k in serialized if k not in known]
    if unknown:
        raise ModelFileError(f"PPO model {str(path)!r} holds pickled entries {unknown} that the project cannot "
                             "rebuild without running the pickle; pass --trust-pickle if you trust the file")
    return {k: known[k] for k in serialized}


class PPOPolicy:
    """A PPO model as a controller: normalizes the observation, predicts, adds the residual base.

    Args:
        model: a loaded ``stable_baselines3.PPO``.
        normalizer: an :class:`ObsNormalizer` (anything with ``normalize_obs``), or ``None``.
        residual_base: a controller whose action the network's output is added to, or ``None``.
        residual_scale: scale of the network's action in residual mode.
    """

    def __init__(self, model, normalizer=None, residual_base=None, residual_scale: float = 1.0,
                 name: str = "the PPO model"):
        self.model = model
        self.normalizer = normalizer
        self.residual_base = residual_base
        self.residual_scale = float(residual_scale)
        self.name = name
        space = getattr(model, "observation_space", None)
        self.observation_shapes = observation_shapes(space) if hasattr(space, "spaces") else None

    def check_observation_space(self, observation_space) -> None:
        """Raise :class:`ObservationSpaceError` if ``observation_space`` (an env's ``Dict``
        space) has another layout than the model's (module docstring)."""
        if self.observation_shapes is not None:
            given = _without_optional(observation_shapes(observation_space), self.observation_shapes)
            check_layout(self.observation_shapes, given, "this env", self.name)

    def _check_observation(self, obs) -> None:
        if self.observation_shapes is None or not isinstance(obs, dict):
            return
        given = _without_optional(observation_shapes(obs), self.observation_shapes)
        if given == self.observation_shapes:
            return
        batched = _without_optional(observation_shapes(obs, batched=True), self.observation_shapes)
        if batched != self.observation_shapes:
            check_layout(self.observation_shapes, given, "the observation", self.name)

    def reset(self):
        if self.residual_base is not None and hasattr(self.residual_base, "reset"):
            self.residual_base.reset()

    def _normalize(self, obs: dict) -> dict:
        if self.normalizer is None:
            return obs
        return self.normalizer.normalize_obs({k: np.asarray(v, dtype=np.float32) for k, v in obs.items()})

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """stable-baselines3's ``predict`` (the residual base added in residual mode).

        Raises:
            ObservationSpaceError: if ``obs`` has another layout than the model's.
        """
        self._check_observation(obs)
        if isinstance(obs, dict) and self.observation_shapes is not None:
            obs = {k: v for k, v in obs.items() if k in self.observation_shapes or k not in OPTIONAL_OBSERVATION_KEYS}
        action, state = self.model.predict(self._normalize(obs), state=state, episode_start=episode_start,
                                           deterministic=deterministic)
        if self.residual_base is not None:
            base, _ = self.residual_base.predict(obs, deterministic=True)
            action = np.clip(base + self.residual_scale * action, -1.0, 1.0)
        return np.asarray(action, dtype=np.float32), state

    def act(self, obs) -> np.ndarray:
        return self.predict(obs, deterministic=True)[0]


def resolve_model_path(path: str | Path) -> Path:
    """``path`` as an existing ``.zip`` (``PATH`` without the suffix is accepted).

    Raises:
        ModelFileError: if no such file exists.
    """
    path = Path(path)
    if path.suffix != ".zip" and path.with_suffix(".zip").is_file():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise ModelFileError(f"PPO model {str(path)!r} does not exist")
    return path


def load_policy(path: str | Path, device: str = "cpu", trust_pickle: bool = False, **unknown: Any) -> PPOPolicy:
    """Load ``path`` (a PPO ``.zip``) with its normalization statistics and policy settings.

    Without ``trust_pickle`` nothing is unpickled (module docstring); with it, the zip is
    read by plain ``PPO.load`` and a legacy ``<stem>_vecnormalize.pkl`` is accepted.
    ``device`` and ``trust_pickle`` are the only ``controller_params`` of ``ppo:PATH``.

    Raises:
        ModelFileError: naming the file if a file is missing, truncated, of an unknown
            layout, or readable only by unpickling (without ``trust_pickle``).
        ConfigError: for any other keyword (a misspelt ``controller_params`` key).
    """
    from stable_baselines3 import PPO

    if unknown:
        from agents.errors import ConfigError

        raise ConfigError(f"unknown ppo controller_params {sorted(unknown)}; valid: ['device', 'trust_pickle']")
    path = resolve_model_path(path)
    settings = path.with_name(path.stem + POLICY_SUFFIX)
    meta = _read_settings(settings)
    data = read_zip_data(path)
    custom = None if trust_pickle else rebuilt_objects(data, meta, path)
    try:
        model = PPO.load(str(path), device=device, custom_objects=custom)
    except (AssertionError, KeyError, RuntimeError, ValueError, EOFError, zipfile.BadZipFile,
            pickle.UnpicklingError) as e:
        raise ModelFileError(f"PPO model {str(path)!r} cannot be loaded ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from e
    normalizer = _load_stats(path, meta, trust_pickle)
    residual_base, scale = None, 1.0
    if meta.get("residual"):
        from agents.ibvs import IBVSController

        if "twist_scale" not in meta:
            raise ModelFileError(f"{str(settings)!r} sets residual: true but lacks twist_scale")
        residual_base = IBVSController(twist_scale=meta["twist_scale"], **meta.get("ibvs_params", {}))
        scale = float(meta.get("residual_scale", 1.0))
    return PPOPolicy(model, normalizer, residual_base, scale, name=f"PPO model {str(path)!r}")


def _read_settings(settings: Path) -> dict:
    """``<stem>_policy.yaml`` through the project's strict YAML loader (data only: no
    duplicate keys, a mapping at the top), or ``{}`` when there is none."""
    from occlusion_ibvs_env.config_tools import ConfigError as EnvConfigError, load_yaml_mapping

    if not settings.is_file():
        return {}
    try:
        return load_yaml_mapping(settings, "policy settings")[0]
    except EnvConfigError as e:
        raise ModelFileError(str(e)) from e


def _load_stats(path: Path, meta: dict, trust_pickle: bool) -> ObsNormalizer | None:
    npz = path.with_name(path.stem + NORMALIZER_SUFFIX)
    if npz.is_file():
        return load_normalizer(npz)
    legacy = [p for p in (path.with_name(path.stem + LEGACY_NORMALIZER_SUFFIX), path.with_name("vecnormalize.pkl"))
              if p.is_file()]
    if legacy and trust_pickle:
        with open(legacy[0], "rb") as fh:
            return ObsNormalizer.from_vecnormalize(pickle.load(fh))
    if legacy:
        raise ModelFileError(f"{str(legacy[0])!r} holds pickled normalization statistics, and unpickling can run "
                             f"arbitrary code; pass --trust-pickle if you trust the file (or re-save it as "
                             f"{npz.name} with agents.policy.resave_policy)")
    if meta.get("vecnormalize"):
        raise ModelFileError(f"{str(npz)!r} is missing: the model was trained with VecNormalize")
    return None


def policy_settings(cfg, observation_space, action_space) -> dict:
    """The ``_policy.yaml`` content for a model trained with ``cfg`` (a ``TrainConfig``)."""
    meta = {"residual": cfg.residual, "residual_scale": cfg.residual_scale, "ibvs_params": cfg.ibvs_params,
            "shield": cfg.shield, "shield_params": cfg.shield_params, "vecnormalize": cfg.vecnormalize,
            "observation_space": space_to_data(observation_space), "action_space": space_to_data(action_space)}
    if cfg.residual:
        from occlusion_ibvs_env import EnvConfig

        env_cfg = EnvConfig.from_yaml(cfg.env_config) if cfg.env_config else EnvConfig()
        meta["twist_scale"] = env_cfg.replace(**cfg.env_overrides).twist_scale.tolist()
    return meta


def resave_policy(path: str | Path) -> Path:
    """Convert a trusted legacy model folder: write ``<stem>_vecnormalize.npz`` from the
    ``.pkl``, add the data-only spaces to ``<stem>_policy.yaml``, remove the ``.pkl``.

    Unpickles the legacy files: run it only on files you trust. Returns the ``.npz`` path.
    """
    path = resolve_model_path(path)
    policy = load_policy(path, trust_pickle=True)
    settings = path.with_name(path.stem + POLICY_SUFFIX)
    meta = _read_settings(settings)
    meta["vecnormalize"] = policy.normalizer is not None
    meta["observation_space"] = space_to_data(policy.model.observation_space)
    meta["action_space"] = space_to_data(policy.model.action_space)
    settings.write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
    npz = path.with_name(path.stem + NORMALIZER_SUFFIX)
    if policy.normalizer is not None:
        save_normalizer(policy.normalizer, npz)
    legacy = path.with_name(path.stem + LEGACY_NORMALIZER_SUFFIX)
    if legacy.is_file():
        legacy.unlink()
    return npz
