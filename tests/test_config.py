"""fleet.toml validation: errors name the key, the value and what was expected."""

from pathlib import Path

import pytest

from fleet import config
from fleet.conf import ConfigError, merge_conf

ROOT = Path(__file__).resolve().parents[1]

GOOD = """
site = "s1"
[[robots]]
robot_id = "r1"
  [[robots.cameras]]
  name = "front"
  intrinsics = { width = 640, height = 480, fx = 500.0, fy = 500.0, cx = 320.0, cy = 240.0 }
"""


def test_example_fleet_toml_loads():
    cfg = config.load(ROOT / "fleet.toml")
    assert cfg.site == "demo"
    assert [r.robot_id for r in cfg.robots] == ["r1", "r2"]
    assert cfg.bus.mode == "router"
    assert cfg.robot("r2").cameras[0].intrinsics.width == 640


def test_defaults_fill_in():
    cfg = config.loads(GOOD)
    assert cfg.detector.max_distance > 0 and cfg.bus.mode == "peer"
    assert cfg.robots[0].cameras[0].rate_hz == 5.0


@pytest.mark.parametrize(
    "text, match",
    [
        (
            GOOD.replace("width = 640", 'width = "wide"'),
            r"Expected `int`, got `str` - at `\$.robots\[0\].cameras\[0\].intrinsics.width`",
        ),
        (GOOD + "\n[bus]\nmode = 'mesh'\n", r"\$.bus.mode"),
        (GOOD + "\n[detector]\nmax_distance = -1.0\n", r"detector.max_distance = -1.0; expected a positive number"),
        (GOOD + "\n[detector]\nrobots = ['r7']\n", r"detector.robots names 'r7'"),
        (GOOD + "\n[detector]\nbackendd = 'sift'\n", r"Object contains unknown field `backendd`"),
        (GOOD.replace('robot_id = "r1"', 'robot_id = "r/1"'), r"robot_id 'r/1' is not a valid key chunk"),
        (GOOD.replace("fx = 500.0", "fx = 0.0"), r"non-positive"),
        ("site = [", "not valid TOML"),
        (GOOD + "  extrinsics = { orientation = [0.0, 0.0, 0.0, 0.0] }\n",
         r"cameras\[0\].extrinsics = .*zero quaternion"),
        (GOOD.replace('name = "front"', 'name = "front"\n  rate_hz = 0.0'),
         r"cameras\[0\].rate_hz = 0.0; expected > 0"),
        (GOOD + GOOD.split('robot_id = "r1"')[1], "cameras\\[1\\].name 'front' appears twice"),
        (GOOD + GOOD.split("site = \"s1\"")[1], "appears twice"),
    ],
)
def test_bad_config_values_are_named(text, match):
    with pytest.raises(ConfigError, match=match):
        config.loads(text, source="fleet.toml")


def test_missing_file_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml"):
        config.load(tmp_path / "nope.toml")


def test_merge_conf_rejects_unknown_keys_listing_valid_ones():
    d = {"a": 1, "nested": {"b": 2}}
    assert merge_conf(d, {"nested": {"b": 3}}, "x") == {"a": 1, "nested": {"b": 3}}
    assert d["nested"]["b"] == 2  # default not mutated
    with pytest.raises(ConfigError, match=r"x: unknown setting 'c' \(valid: a, nested\)"):
        merge_conf(d, {"c": 1}, "x")
    with pytest.raises(ConfigError, match=r"x.nested: unknown setting 'z'"):
        merge_conf(d, {"nested": {"z": 1}}, "x")


def test_weights_dir_resolves_from_the_config_folder(tmp_path):
    text = GOOD + '\n[detector]\nbackend = "superpoint-superglue"\nweights_dir = "weights"\n'
    (tmp_path / "fleet.toml").write_text(text)
    cfg = config.load(tmp_path / "fleet.toml")
    assert cfg.backend_conf() == {"weights_dir": str(tmp_path.resolve() / "weights")}
    assert config.loads(GOOD).backend_conf() == {}
