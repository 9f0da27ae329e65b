"""The one typed settings loader, acciturn_data.config.from_dict: keys and types checked against
the dataclass annotations, one ConfigError naming the dotted key, a did-you-mean for typos; and
its users (a build recipe's config, PairOptions, the synthetic clip specs)."""

import json
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple

import pytest

from acciturn_data.config import from_dict
from acciturn_data.errors import ConfigError
from acciturn_data.pairs import PairOptions


@dataclass
class Inner:
    overlap: int = 10
    share: float = 0.9


@dataclass
class Outer:
    name: str
    crop_size: int = 256
    inner: Inner = field(default_factory=Inner)
    maybe: Optional[Inner] = None
    fov: Optional[float] = None
    tags: List[str] = field(default_factory=list)
    weights: Dict[str, float] = field(default_factory=dict)
    size: Tuple[int, int] = (1, 2)
    mode: Literal["a", "b"] = "a"
    flag: bool = False


def test_a_valid_mapping_builds_the_dataclass_with_nested_ones():
    got = from_dict(Outer, {"name": "x", "inner": {"overlap": 3, "share": 1}, "maybe": {"overlap": 1}, "fov": 40,
                            "tags": ["t"], "weights": {"w": 2}, "size": [3, 4], "mode": "b", "flag": True}, "cfg")
    assert got == Outer("x", 256, Inner(3, 1), Inner(1), 40, ["t"], {"w": 2}, (3, 4), "b", True)
    assert from_dict(Outer, {"name": "x"}, "cfg") == Outer("x")  # missing keys keep their defaults
    same = Outer("y")
    assert from_dict(Outer, same, "cfg") is same


@pytest.mark.parametrize("data, message", [
    ({"name": "x", "inner": {"overlapp": 1}}, "cfg.inner.overlapp: unknown key; did you mean 'overlap'? (keys: overlap, share)"),
    ({"name": "x", "zzz": 1}, "cfg.zzz: unknown key (keys: name, crop_size,"),
    ({"name": "x", "crop_size": "big"}, "cfg.crop_size: expected an integer, got 'big'"),
    ({"name": "x", "crop_size": True}, "cfg.crop_size: expected an integer, got True"),
    ({"name": "x", "inner": {"share": "half"}}, "cfg.inner.share: expected a number, got 'half'"),
    ({"name": "x", "maybe": {"overlap": 1.5}}, "cfg.maybe.overlap: expected an integer, got 1.5"),
    ({"name": "x", "maybe": 3}, "cfg.maybe: expected an object (Inner) or null, got 3"),
    ({"name": "x", "fov": "wide"}, "cfg.fov: expected a number or null, got 'wide'"),
    ({"name": "x", "tags": ["a", 2]}, "cfg.tags[1]: expected a string, got 2"),
    ({"name": "x", "tags": "a"}, "cfg.tags: expected a list of strings, got 'a'"),
    ({"name": "x", "weights": {"w": None}}, "cfg.weights.w: expected a number, got None"),
    ({"name": "x", "size": [1]}, "cfg.size: expected a list of 2 items, got 1"),
    ({"name": "x", "mode": "c"}, "cfg.mode: expected one of 'a', 'b', got 'c'"),
    ({"name": "x", "inner": [1]}, "cfg.inner: expected an object of Inner settings, got list"),
    ({}, "cfg.name: missing (expected a string)"),
])
def test_each_problem_is_one_error_naming_the_dotted_key(data, message):
    with pytest.raises(ConfigError) as info:
        from_dict(Outer, data, "cfg")
    assert str(info.value).startswith(message), str(info.value)
    assert "\n" not in str(info.value)


def test_a_file_is_named_before_the_key():
    with pytest.raises(ConfigError, match=r"^run\.json: pairs\.min_gap: expected an integer, got '2'$"):
        PairOptions.from_dict({"min_gap": "2"}, "run.json: pairs")
    with pytest.raises(ConfigError, match=r"^run\.json: min_gapp: unknown key; did you mean .min_gap.\?"):
        from_dict(PairOptions, {"min_gapp": 1}, "run.json:")


def test_pair_options_use_the_loader():
    assert PairOptions.from_dict({"max_gap": None, "min_angle_deg": 5}) == PairOptions(min_angle_deg=5)
    with pytest.raises(ConfigError, match=r"^pairs\.max_angle_deg: expected a number, got None$"):
        PairOptions.from_dict({"max_angle_deg": None})
    with pytest.raises(ConfigError, match=r"^pairs\.pairs_per_vid: unknown key; did you mean 'pairs_per_video'\?"):
        PairOptions.from_dict({"pairs_per_vid": 3})


def test_build_config_and_synthetic_specs_use_the_loader():
    from builders.pipeline import BuildConfig
    from builders.synthetic import SyntheticClipSpec

    cfg = BuildConfig.from_dict({"crop_size": 128, "sfm": {"overlap": 4}, "qa": {"max_step_gap": 2}})
    assert (cfg.crop_size, cfg.sfm.overlap, cfg.qa.max_step_gap) == (128, 4, 2)
    with pytest.raises(ConfigError, match=r"^config\.qa\.max_jump: unknown key; did you mean 'max_jump_deg'\?"):
        BuildConfig.from_dict({"qa": {"max_jump": 3}})
    spec = SyntheticClipSpec.from_dict({"clip_id": "c0", "frames": 4, "split": "val"})
    assert spec.frames == 4 and spec.category == "car"
    with pytest.raises(ConfigError, match=r"^synthetic\[0\]\.frames: expected an integer, got '4'$"):
        SyntheticClipSpec.from_dict({"clip_id": "c0", "frames": "4"}, "synthetic[0]")
    with pytest.raises(ConfigError, match=r"^synthetic clip: clip c0: motion 'spin'"):  # the spec's own check
        SyntheticClipSpec.from_dict({"clip_id": "c0", "motion": "spin"})


def test_a_generator_entry_is_checked_against_the_generator_parameters():
    from builders.synthetic_cars import expand_recipe

    out = expand_recipe({"name": "x", "generator": {"name": "synthetic-cars", "n_instances": 2, "frames": 8,
                                                    "motion_shares": [0.5, 0.5, 0]}}, "x.json")
    assert len(out["synthetic"]) == 2 and out["name"] == "x"
    with pytest.raises(ConfigError, match=r"^x\.json: generator\.instances: unknown key; did you mean 'n_instances'\?"):
        expand_recipe({"generator": {"name": "synthetic-cars", "instances": 3}}, "x.json")
    with pytest.raises(ConfigError, match=r"^x\.json: generator\.motion_shares: expected a list of numbers, got 'abc'$"):
        expand_recipe({"generator": {"name": "synthetic-cars", "motion_shares": "abc"}}, "x.json")


@pytest.mark.parametrize("config, wanted", [
    ({"sfm": {"overlapp": 10}}, ["sfm.overlapp", "unknown key", "did you mean 'overlap'?"]),
    ({"crop_size": "big"}, ["crop_size", "expected an integer", "'big'"]),
])
def test_acciturn_build_refuses_a_bad_recipe_config_in_one_line(cli, tmp_path, config, wanted):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"name": "bad", "version": "0.1.0", "config": config}))
    rc, out, err = cli("build", recipe, "--out", tmp_path / "rel")
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("acciturn build: error: "), err
    assert all(w in err for w in wanted), err
    assert not (tmp_path / "rel").exists() and not (tmp_path / "rel.work").exists()  # nothing made before the check
