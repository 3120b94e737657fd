"""Every config of the project: the strict YAML loader and the annotation checks.

The cases are the ones a user meets: a broken file, a binary file, a repeated key, a quoted
boolean, a tuple of the wrong length, a config that is not a config. Each must give one
``ValueError`` line that names the file and the line (for a file) or the field and the value.
"""

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401  (registers the id)
from agents.evaluation import EvalConfig, dataclass_from_dict, load_yaml_overrides
from agents.training import TrainConfig
from occlusion_ibvs_env import EnvConfig
from occlusion_ibvs_env.config_tools import ConfigError, check_field_types, load_yaml_mapping

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path, text: str | bytes, name="c.yaml") -> Path:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


def _one_line_error(excinfo, path: Path, line: int):
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    assert str(path) in msg, msg
    assert f"line {line}" in msg, msg
    return msg


# ---------------------------------------------------------------------- the file
BAD_FILES = {
    "duplicate top-level key": ("dt: 0.02\nnoise_std_px: 1.0\ndt: 0.03\n", 3, "duplicate key 'dt'"),
    "duplicate nested key": ("env_overrides:\n  noise_std_px: 0.0\n  noise_std_px: 1.0\n", 3,
                             "duplicate key 'noise_std_px'"),
    "unclosed list": ("dt: 0.02\nobstacle_start: [1, 2\nmax_steps: 3\n", 3, "expected ',' or ']'"),
    "mapping in a scalar": ("dt: 0.02\nmax_steps: 10: 20\n", 2, "mapping values are not allowed"),
    "bad indentation": ("dt: 0.02\n  max_steps: 3\n", 2, "mapping values are not allowed"),
    "binary (not UTF-8)": (b"dt: 0.02\nx: \x89PNG\r\n\x1a\n\x00\x00", 2, "not UTF-8 text"),
    "control character": ("dt: 0.02\nmax_steps: 3\x00\n", 2, "not allowed in YAML"),
    "top level is a list": ("- dt\n- 0.02\n", 1, "must be a mapping"),
    "top level is a scalar": ("\n\nfalse\n", 3, "must be a mapping"),
    "non-string key": ("dt: 0.02\n3: 4\n", 2, "key 3 is not a string"),
    "undefined alias": ("dt: *speed\n", 1, "undefined alias"),
    "python tag": ("dt: !!python/object/apply:os.getcwd []\n", 1, "could not determine a constructor"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
@pytest.mark.parametrize("load", ["env", "eval", "train"])
def test_bad_file_gives_one_line_naming_file_and_line(tmp_path, case, load):
    text, line, problem = BAD_FILES[case]
    path = _write(tmp_path, text)
    loader = {"env": EnvConfig.from_yaml, "eval": EvalConfig.from_yaml, "train": TrainConfig.from_yaml}[load]
    with pytest.raises(ValueError) as excinfo:
        loader(path)
    assert isinstance(excinfo.value, ConfigError)
    assert problem in _one_line_error(excinfo, path, line)


def test_duplicate_key_is_an_error_not_last_one_wins(tmp_path):
    path = _write(tmp_path, "noise_std_px: 0.0\nobstacle_radius: 0.03\nnoise_std_px: 5.0\n")
    with pytest.raises(ValueError, match=r"line 3.*duplicate key 'noise_std_px' \(first at line 1\)"):
        gym.make("OcclusionIBVS-v0", config=str(path))


def test_merge_keys_may_still_be_overridden(tmp_path):
    """YAML merges (``<<: *base``) are not duplicates: an explicit key overrides a merged one."""
    path = _write(tmp_path, "base: &b {gamma: 3.0, fov: false}\nshield_params:\n  <<: *b\n  gamma: 2.0\n")
    data, lines = load_yaml_mapping(path, "eval")
    assert data["shield_params"] == {"gamma": 2.0, "fov": False}
    assert lines == {"base": 1, "shield_params": 2}


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        EnvConfig.from_yaml(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="is not a file"):
        EvalConfig.from_yaml(tmp_path)


def test_empty_file_is_an_empty_mapping(tmp_path):
    assert EnvConfig.from_yaml(_write(tmp_path, "# only a comment\n")) == EnvConfig()


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in ROOT.glob("configs/**/*.yaml")))
def test_every_shipped_config_loads_strictly(path):
    data, _ = load_yaml_mapping(ROOT / path, "shipped")
    if path.startswith(("configs/env/", "configs/paper/_")):
        EnvConfig.from_dict(data)
    elif path.startswith("configs/train/"):
        dataclass_from_dict(TrainConfig, {**data, "env_config": str(ROOT / data["env_config"])})
    else:
        EvalConfig.from_dict(data)
    assert load_yaml_overrides(ROOT / path, "shipped", {"name": None}) == data


# ---------------------------------------------------------------------- typed fields
ENV_BAD_VALUES = [
    ("terminate_on_success", "false"), ("terminate_on_success", "true"), ("terminate_on_success", 0),
    ("terminate_on_success", 1), ("terminate_on_success", None),
    ("max_steps", 400.0), ("max_steps", True), ("max_steps", "400"), ("image_width", 640.5),
    ("focal_px", True), ("focal_px", "800"), ("noise_std_px", None), ("dt", [0.02]),
    ("principal_point", (320.0, 240.0, 1.0)), ("principal_point", (320.0,)), ("principal_point", ("a", 240.0)),
    ("principal_point", 320.0), ("principal_point", "320, 240"),
    ("obstacle_start", "abc"), ("obstacle_start", (0.9, 0.1, 0.5, 0.0)), ("obstacle_end", (0.9, True, 0.5)),
    ("camera_offset", {"x": 0.0}), ("desired_joint_angles_deg", (0.0, 45.0, -180.0, 0.0, 45.0, "0")),
    ("initial_joint_angles_deg", np.zeros((2, 3))), ("obstacle_motion", 3), ("obstacle_motion", None),
]


@pytest.mark.parametrize("field,value", ENV_BAD_VALUES, ids=[f"{f}={v!r}" for f, v in ENV_BAD_VALUES])
def test_env_field_of_the_wrong_type_raises_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=f"EnvConfig.{field} = ") as excinfo:
        gym.make("OcclusionIBVS-v0", **{field: value})
    assert isinstance(excinfo.value, ConfigError) and excinfo.value.field == field


def test_accepted_values_are_normalized_to_the_annotation():
    cfg = EnvConfig(focal_px=800, obstacle_start=np.array([0.95, 0.1, 0.57]), max_steps=np.int64(50),
                    terminate_on_success=np.bool_(True), principal_point=[320, 240.0],
                    desired_joint_angles_deg=[0, 45, -180, 0, 45, 0])
    assert type(cfg.focal_px) is float and cfg.focal_px == 800.0
    assert cfg.obstacle_start == (0.95, 0.1, 0.57) and all(type(v) is float for v in cfg.obstacle_start)
    assert type(cfg.max_steps) is int and cfg.max_steps == 50
    assert cfg.terminate_on_success is True
    assert cfg.principal_point == (320.0, 240.0) and type(cfg.principal_point[0]) is float
    assert cfg.desired_joint_angles_deg == (0.0, 45.0, -180.0, 0.0, 45.0, 0.0)
    assert hash(cfg) == hash(EnvConfig(**cfg.to_dict()))  # hashable: every sequence became a tuple


def test_quoted_bool_in_a_file_names_the_file_line_and_field(tmp_path):
    path = _write(tmp_path, "# my scene\nnoise_std_px: 0.0\nterminate_on_success: \"false\"\n")
    with pytest.raises(ValueError) as excinfo:
        gym.make("OcclusionIBVS-v0", config=str(path))
    msg = _one_line_error(excinfo, path, 3)
    assert ("EnvConfig.terminate_on_success = 'false' is invalid: must be true or false (got the string 'false'; "
            "write true or false without quotes)") in msg


def test_exponent_without_a_dot_is_a_yaml_string_and_the_message_says_so(tmp_path):
    path = _write(tmp_path, "noise_std_px: 1e-3\n")
    with pytest.raises(ValueError) as excinfo:
        EnvConfig.from_yaml(path)
    assert ("EnvConfig.noise_std_px = '1e-3' is invalid: must be a number (got the string '1e-3': YAML reads an "
            "exponent without a decimal point as a string, write 1.0e-3)") in _one_line_error(excinfo, path, 1)
    assert EnvConfig.from_yaml(_write(tmp_path, "noise_std_px: 1.0e-3\n", "ok.yaml")).noise_std_px == 1e-3


def test_an_override_is_not_blamed_on_the_file(tmp_path):
    path = _write(tmp_path, "noise_std_px: 0.0\nmax_steps: 100\n")
    with pytest.raises(ConfigError) as excinfo:
        EnvConfig.from_yaml(path, max_steps=1.5)
    assert str(excinfo.value) == "EnvConfig.max_steps = 1.5 is invalid: must be an integer, got float"
    assert EnvConfig.from_yaml(path, max_steps=7).max_steps == 7


def test_principal_point_of_the_wrong_length_names_the_field():
    with pytest.raises(ValueError, match=r"EnvConfig.principal_point = \(1.0, 2.0, 3.0\) is invalid: must be null or "
                                         r"a list of 2 numbers \(got 3 items\)"):
        EnvConfig(principal_point=(1.0, 2.0, 3.0))


@pytest.mark.parametrize("config", [123, 1.5, ["configs/env/default.yaml"], {"noise_std_px": 0.0}, b"x.yaml"])
def test_make_with_a_config_that_is_not_a_config_names_config(config):
    with pytest.raises(ValueError, match=r"^config = .* is invalid: must be an EnvConfig, the path of a YAML file"):
        gym.make("OcclusionIBVS-v0", config=config)


def test_make_accepts_a_pathlib_path():
    env = gym.make("OcclusionIBVS-v0", config=ROOT / "configs/env/default.yaml")
    assert env.unwrapped.config == EnvConfig()


@pytest.mark.parametrize("values", [[("dt", 0.1)], "dt: 0.1", {1: 2}])
def test_from_dict_needs_a_mapping_with_string_keys(values):
    with pytest.raises(ConfigError, match="EnvConfig values"):
        EnvConfig.from_dict(values)


EVAL_BAD_VALUES = [
    ("max_steps", True), ("max_steps", 10.0), ("episodes", 2.0), ("seed", "0"), ("controller", 5),
    ("shield", None), ("name", 3), ("env_config", 5), ("controller_params", [1]), ("reset_options", {"a": 1}),
    ("workers", False),
]


@pytest.mark.parametrize("field,value", EVAL_BAD_VALUES, ids=[f"{f}={v!r}" for f, v in EVAL_BAD_VALUES])
def test_eval_field_of_the_wrong_type_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=f"EvalConfig.{field} = ") as excinfo:
        EvalConfig(**{field: value})
    assert isinstance(excinfo.value, ConfigError)


def test_eval_reset_options_with_an_unknown_key_are_refused_up_front():
    with pytest.raises(ConfigError, match=r"EvalConfig.reset_options = .* unknown option\(s\) \['obstacle_pos'\]"):
        EvalConfig(reset_options=[{"obstacle_start": [0.9, 0.1, 0.6]}, {"obstacle_pos": [0.9, 0.1, 0.6]}])


TRAIN_BAD_VALUES = [
    ("residual", "false"), ("residual", 0), ("vecnormalize", "yes"), ("residual_scale", True),
    ("residual_scale", "0.5"), ("total_timesteps", 1e5), ("device", 0), ("ppo", None),
]


@pytest.mark.parametrize("field,value", TRAIN_BAD_VALUES, ids=[f"{f}={v!r}" for f, v in TRAIN_BAD_VALUES])
def test_train_field_of_the_wrong_type_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field} = ") as excinfo:
        TrainConfig(**{field: value})
    assert isinstance(excinfo.value, ConfigError)


def test_bad_field_in_an_eval_file_names_file_and_line(tmp_path):
    path = _write(tmp_path, "name: x\nepisodes: '5'\nshield: cbc\n")
    with pytest.raises(ValueError) as excinfo:
        EvalConfig.from_yaml(path)
    assert "EvalConfig.episodes = '5' is invalid: must be an integer (got the string '5'" in _one_line_error(
        excinfo, path, 2)
    with pytest.raises(ValueError) as excinfo:
        EvalConfig.from_yaml(_write(tmp_path, "name: x\nshield: cbc\nepisodez: 5\n", "d.yaml"))
    assert "unknown EvalConfig key(s) ['episodez']" in _one_line_error(excinfo, tmp_path / "d.yaml", 3)


def test_bad_env_file_inside_a_train_config_names_the_env_file(tmp_path):
    env_path = _write(tmp_path, "dt: 0.02\ndt: 0.03\n", "env.yaml")
    train_path = _write(tmp_path, f"env_config: {env_path}\n", "train.yaml")
    with pytest.raises(ConfigError) as excinfo:
        TrainConfig.from_yaml(train_path)
    _one_line_error(excinfo, env_path, 2)
    assert str(train_path) not in str(excinfo.value)


# ---------------------------------------------------------------------- the checker itself
@dataclass(frozen=True)
class _Typed:
    flag: bool = False
    count: int = 1
    scale: float = 1.0
    pair: tuple[int, str] = (1, "a")
    many: tuple[float, ...] = ()
    maybe: str | None = None

    def __post_init__(self):
        check_field_types(self)


def test_checker_on_mixed_tuples_and_optionals():
    t = _Typed(pair=[2, "b"], many=np.arange(3), maybe="m")
    assert t.pair == (2, "b") and t.many == (0.0, 1.0, 2.0) and t.maybe == "m"
    with pytest.raises(ConfigError, match=r"_Typed.pair = \[2, 3\] is invalid: must be a list of an integer, a "
                                          r"string \(item 1 is 3\)"):
        _Typed(pair=[2, 3])
    with pytest.raises(ConfigError, match=r"_Typed.maybe = 1 is invalid: must be null or a string, got int"):
        _Typed(maybe=1)
    with pytest.raises(ConfigError, match=r"_Typed.many = 'abc' is invalid: must be a list of numbers, got str"):
        _Typed(many="abc")


# ---------------------------------------------------------------------- n features, M obstacles (issue 12)
def test_obstacles_list_from_a_file_is_typed_and_round_trips(tmp_path):
    from occlusion_ibvs_env import ObstacleConfig

    p = _write(tmp_path, "target_grid: [2, 3]\nobstacles:\n"
                         "  - {radius: 0.02, start: [0.9, 0.0, 0.6], end: [0.9, -0.2, 0.6], speed: 1}\n"
                         "  - {radius: 0.03, start: [1.0, 0.0, 0.6], motion: static, end: [1.0, 0.0, 0.6]}\n")
    cfg = EnvConfig.from_yaml(p)
    assert cfg.target_grid == (2, 3)
    assert cfg.obstacles[0] == ObstacleConfig(radius=0.02, start=(0.9, 0.0, 0.6), end=(0.9, -0.2, 0.6), speed=1.0)
    assert type(cfg.obstacles[0].speed) is float and cfg.obstacles[1].motion == "static"
    assert cfg.obstacle_configs == cfg.obstacles
    assert EnvConfig.from_dict(cfg.to_dict()) == cfg
    assert EnvConfig().obstacle_configs == (ObstacleConfig(start_jitter=0.03, speed_jitter=0.2),)


BAD_OBSTACLE_FILES = {
    "unknown key": ("  - {radius: 0.02, colour: red}\n", r"unknown key\(s\) \['colour'\]"),
    "negative radius": ("  - {radius: -0.02}\n",
                        r"item 0 .*ObstacleConfig.radius = -0.02 is invalid: must be a finite"),
    "start of 2 numbers": ("  - {}\n  - {start: [0.9, 0.1]}\n", r"item 1 .*ObstacleConfig.start .*got 2 items"),
    "unknown motion": ("  - {motion: zigzag}\n", r"ObstacleConfig.motion = 'zigzag' is invalid: must be one of"),
    "start equals end": ("  - {start: [1, 0, 0.6], end: [1, 0, 0.6]}\n", r"ObstacleConfig.end .*must differ"),
    "speed jitter 1": ("  - {speed_jitter: 1.0}\n", r"ObstacleConfig.speed_jitter = 1.0 .*must be < 1"),
    "not a mapping": ("  - 0.02\n", r"must be a list of mappings of ObstacleConfig fields \(item 0 is 0.02\)"),
}


@pytest.mark.parametrize("case", list(BAD_OBSTACLE_FILES))
def test_bad_obstacle_in_a_file_names_the_file_the_line_and_the_value(tmp_path, case):
    body, pattern = BAD_OBSTACLE_FILES[case]
    p = _write(tmp_path, "dt: 0.02\nobstacles:\n" + body)
    with pytest.raises(ConfigError, match=pattern) as excinfo:
        EnvConfig.from_yaml(p)
    _one_line_error(excinfo, p, 2)
    assert excinfo.value.field == "obstacles"


BAD_TARGETS = [
    ({"target_grid": (1, 4)}, "target_grid", "rows >= 2 and cols >= 2"),
    ({"target_grid": (2, 2.0)}, "target_grid", "a list of 2 integers"),
    ({"target_grid": (2, 2), "target_points": [[0, 0, 0.5]] * 4}, "target_points", "cannot be set together"),
    ({"target_points": [[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5]]}, "target_points", "at least 4 points"),
    ({"target_points": [[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5], [0.1, 0.1, -0.5]]}, "target_points",
     "Z > 0"),
    ({"target_points": [[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5], [0.0, 0.1, 0.5]]}, "target_points",
     "distinct"),
    ({"target_points": [[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5], [0.4, 0.1, 0.5]]}, "target_points",
     "outside the image bounds"),
    ({"target_points": [[0.0, 0.0, 0.5, 1.0]] * 4}, "target_points", "a list of 3 numbers"),
    ({"target_size": 0.5, "target_grid": (3, 3)}, "target_size", "outside the image bounds"),
]


@pytest.mark.parametrize("fields,name,message", BAD_TARGETS, ids=[str(f) for f, _, _ in BAD_TARGETS])
def test_bad_target_layout_raises_naming_the_field(fields, name, message):
    with pytest.raises(ConfigError, match=message) as excinfo:
        EnvConfig(**fields)
    assert excinfo.value.field == name and f"EnvConfig.{name} = " in str(excinfo.value)


def test_scene_yaml_overrides_apply_on_top_of_the_scene_preset(tmp_path):
    p = _write(tmp_path, "max_steps: 123\n")
    env = gym.make("OcclusionIBVS-Multi-v0", config=str(p), noise_std_px=0.0).unwrapped
    assert env.config.max_steps == 123 and env.config.noise_std_px == 0.0
    assert env.n_features == 9 and env.n_obstacles == 3  # the scene's own overrides kept
