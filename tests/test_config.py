"""The run configuration: defaults, YAML + overrides, validation with messages naming the key,
YAML round trip, and every shipped config file."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from torchmocap.config import RunConfig, load_config, save_config, to_yaml
from torchmocap.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_defaults_are_the_dataclass_defaults():
    cfg = load_config()
    assert isinstance(cfg, RunConfig)
    # the loaded object equals a freshly built dataclass: OmegaConf added or changed nothing
    assert cfg == RunConfig()
    assert cfg.hull.voxel_size == RunConfig().hull.voxel_size
    assert cfg.silhouettes.params == {}


def test_yaml_then_overrides_merge(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("dtype: float64\nhull:\n  voxel_size: 0.03\n  min_views: 3\ntrack:\n  solve:\n    iterations: 4\n")
    cfg = load_config(y, ["track.solve.iterations=7", "body.model=5", "hull.bounds=[-1,-1,0,1,1,2]",
                          "silhouettes.params.intensity_threshold=0.2", "track.terms.joint_weights.left_knee=2.5"])
    assert cfg.dtype == "float64"                 # from the file
    assert cfg.hull.voxel_size == 0.03 and cfg.hull.min_views == 3
    assert cfg.track.solve.iterations == 7                # the override wins over the file
    assert cfg.body.model == 5
    assert cfg.hull.bounds == [-1, -1, 0, 1, 1, 2]
    assert cfg.silhouettes.params == {"intensity_threshold": 0.2}
    assert cfg.track.terms.joint_weights == {"left_knee": 2.5}
    # keys neither the file nor the overrides touch keep their defaults
    d = RunConfig()
    assert cfg.track.terms.w_joint == d.track.terms.w_joint and cfg.body.num_points == d.body.num_points
    assert cfg.hull.coarse_to_fine == d.hull.coarse_to_fine


@pytest.mark.parametrize("override, key", [
    ("bogus=1", "bogus"),
    ("icp.bogus=1", "icp.bogus"),
    ("track.solve.bogus=1", "track.solve.bogus"),
    ("hull.nested.deeper=1", "hull.nested"),
    ("silhouettes.params.bogus=1", "silhouettes.params.bogus"),
    ("track.terms.joint_weights.left_toe=2", "track.terms.joint_weights.left_toe"),
])
def test_unknown_override_keys_are_named(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert f"'{key}" in str(e.value)


@pytest.mark.parametrize("text, key", [
    ("bogus: 1\n", "bogus"),
    ("icp:\n  bogus: 1\n", "icp.bogus"),
    ("silhouettes:\n  params:\n    bogus: 1\n", "silhouettes.params.bogus"),
])
def test_unknown_yaml_keys_are_named(tmp_path, text, key):
    y = tmp_path / "bad.yaml"
    y.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(y)
    assert f"'{key}'" in str(e.value)


@pytest.mark.parametrize("override, key", [
    ("track.solve.iterations=abc", "track.solve.iterations"),
    ("hull.voxel_size=big", "hull.voxel_size"),
    ("output.overlays=maybe", "output.overlays"),
    ("body.model=first", "body.model"),
])
def test_bad_types_name_the_key_and_value(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    msg = str(e.value)
    assert f"'{key}'" in msg
    assert override.split("=", 1)[1] in msg


@pytest.mark.parametrize("override, key", [
    ("dtype=float16", "dtype"),
    ("device=tpu", "device"),
    ("silhouettes.method=magic", "silhouettes.method"),
    ("track.solve.backend=faiss", "track.solve.backend"),
    ("track.first_frame.init=random", "track.first_frame.init"),
    ("hull.voxel_size=0", "hull.voxel_size"),
    ("hull.voxel_size=-0.01", "hull.voxel_size"),
    ("batch_size=0", "batch_size"),
    ("hull.bounds=[0,0,0,1]", "hull.bounds"),
    ("calibration.refine=markers", "calibration.refine"),
    ("calibration.refine_frames=0", "calibration.refine_frames"),
    ("calibration.refine_prior=0", "calibration.refine_prior"),
])
def test_choices_and_ranges_are_validated(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert f"'{key}'" in str(e.value)


@pytest.mark.parametrize("override", ["dtype=float64", "device=cuda:1", "silhouettes.method=mediapipe",
                                      "track.solve.backend=voxel", "track.first_frame.init=hypotheses", "calibration.refine=landmarks"])
def test_valid_choices_pass(override):
    # device=cuda:1 is a valid *config*; the Pipeline checks that CUDA exists
    key, value = override.split("=")
    cfg = load_config(None, [override])
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    assert obj == value


def test_malformed_inputs():
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["track.solve.iterations"])
    with pytest.raises(ConfigError, match="not found"):
        load_config("/nonexistent/config.yaml")


def test_invalid_yaml_names_the_file(tmp_path):
    y = tmp_path / "broken.yaml"
    y.write_text("icp: [unclosed\n")
    with pytest.raises(ConfigError) as e:
        load_config(y)
    assert str(y) in str(e.value)


def test_to_yaml_round_trip(tmp_path):
    cfg = load_config(None, ["dtype=float64", "track.terms.w_joint=5", "hull.bounds=[-1,-1,0,1,1,2]",
                             "body.model=3", "silhouettes.params.opening_radius=2",
                             "track.terms.joint_weights.right_ankle=0.5", "track.solve.max_normal_angle_deg=null",
                             "stop=10"])
    text = to_yaml(cfg)
    assert "!!python" not in text  # plain YAML, no Python objects
    p = tmp_path / "config.yaml"
    save_config(cfg, p)
    back = load_config(p)
    assert back == cfg
    assert dataclasses.asdict(back) == dataclasses.asdict(cfg)
    assert back.track.solve.max_normal_angle_deg is None and back.stop == 10
    assert to_yaml(back) == text


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")) +
                         sorted((REPO / "torchmocap" / "configs").glob("*.yaml")),
                         ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_configs_load(path):
    cfg = load_config(path)
    assert isinstance(cfg, RunConfig)
    # the file's top-level values are the ones loaded (not silently dropped)
    import yaml

    data = yaml.safe_load(path.read_text()) or {}
    for k, v in data.items():
        if not isinstance(v, dict):
            assert getattr(cfg, k) == v, k
        else:
            for kk, vv in v.items():
                if not isinstance(vv, dict):
                    assert getattr(getattr(cfg, k), kk) == vv, f"{k}.{kk}"


def test_shipped_configs_exist():
    assert (REPO / "configs" / "default.yaml").is_file()


def test_default_yaml_is_the_defaults():
    """configs/default.yaml says it is the built-in defaults written out: it must stay so."""
    assert load_config(REPO / "configs" / "default.yaml") == RunConfig()


def test_landmark_init_needs_the_mediapipe_segmenter():
    with pytest.raises(ConfigError, match="track.first_frame.init"):
        load_config(None, ["track.first_frame.init=landmarks"])
    cfg = load_config(None, ["track.first_frame.init=landmarks", "silhouettes.method=mediapipe"])
    assert cfg.track.first_frame.init == "landmarks"
    for key in ("track.landmarks.weight", "track.terms.temporal_weight", "track.terms.knee_hinge_weight"):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, [f"{key}=-1"])
    with pytest.raises(ConfigError, match="track.landmarks.smooth"):
        load_config(None, ["track.landmarks.smooth=8"])


@pytest.mark.parametrize("override, old, new", [
    ("icp.w_joint=5", "icp.w_joint", "track.terms.w_joint"),
    ("icp.refine_joints=0", "icp.refine_joints", "track.refine.passes"),
    ("icp.silhouette_rays=100", "icp.silhouette_rays", "hull.contour_rays"),
])
def test_a_key_of_the_former_icp_section_names_its_new_key(override, old, new, tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert f"'{old}' is now '{new}'" in str(e.value)
    y = tmp_path / "old.yaml"
    y.write_text(f"icp:\n  {old.split('.')[1]}: 1\n")
    with pytest.raises(ConfigError) as e:
        load_config(y)
    assert f"'{old}' -> '{new}'" in str(e.value)


@pytest.mark.parametrize("override, key", [
    ("track.solve.iterations=-3", "track.solve.iterations"),
    ("track.terms.w_joint=-1", "track.terms.w_joint"),
    ("track.solve.backend=octree", "track.solve.backend"),
    ("track.first_frame.init=magic", "track.first_frame.init"),
    ("track.landmarks.smooth=4", "track.landmarks.smooth"),
    ("track.refine.passes=-1", "track.refine.passes"),
    ("hull.contour_rays=-5", "hull.contour_rays"),
])
def test_track_values_are_checked_when_the_config_loads(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert f"'{key}'" in str(e.value)


def test_a_tracker_built_in_python_has_the_run_defaults():
    """One place for the defaults: the Tracker's options are the run config's ``track`` node."""
    from torchmocap.synthetic.procedural import procedural_body
    from torchmocap.track import Tracker

    body = procedural_body(300)
    assert Tracker(body.points, body.labels, body.joints).options == load_config().track
    assert load_config("configs/default.yaml").track == Tracker(body.points, body.labels, body.joints).options
