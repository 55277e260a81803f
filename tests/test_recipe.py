"""Pipeline recipes: shipped recipes validate; bad keys/values name the key and allowed values."""

from __future__ import annotations

import tomllib

import pytest

from recon.config import mission_from_mapping
from recon.errors import ConfigError
from recon.recipe import (
    DEFAULT_STAGES, STAGES, apply_recipe, load_recipe, options_class, pipelines_dir, recipe_from_mapping, recipe_hash,
)

MISSION = {
    "satellite": {"name": "FREJA", "norad_id": 22161},
    "spacecraft": {"principal_inertia_kgm2": [118.0, 131.0, 159.7], "kind": "spinner"},
    "magnetometer": {"noise_nT": 1.5},
    "detector": {"threshold": 15.0, "dilate_s": 2.0},
}


@pytest.mark.parametrize("name", ["freja", "orsted", "demo"])
def test_shipped_recipes_validate(name):
    r = load_recipe(name)
    assert r.name == name
    assert set(r.stages) <= set(STAGES)
    assert len(r.hash) == 64
    # each stage section also passes the stage's own options dataclass where it exists
    for sec in r.sections:
        assert options_class(sec) is not None, f"{name}: [{sec}] has no options class to validate against"


def test_all_pipeline_files_are_recipes():
    files = sorted(pipelines_dir().glob("*.toml"))
    assert {f.stem for f in files} >= {"freja", "orsted", "demo"}
    for f in files:
        load_recipe(f)


@pytest.mark.parametrize("doc, match", [
    ({"stagez": {}}, r"unknown key\(s\) 'stagez' in the top level; allowed: recipe, outputs"),
    ({"recipe": {"stages": ["ingest", "fly"]}}, r"unknown stage 'fly'; allowed: ingest, orbit"),
    ({"recipe": {"stages": ["orbit", "ingest", "field", "calibrate", "estimate", "smooth", "products"]}},
     "out of order"),
    ({"recipe": {"stages": ["ingest", "orbit", "field", "calibrate", "estimate", "products"]}},
     "lacks required stage.*smooth"),
    ({"recipe": {"mission_kind": "rocket"}}, "allowed: spinner, gravity_gradient, free, any"),
    ({"outputs": {"residuals": "rows"}}, r"outputs.residuals = 'rows'; allowed: columns, table, none"),
    ({"outputs": {"aem_frame": "TOD"}}, "allowed: ICRF, EME2000"),
    ({"outputs": {"attitude": False}}, "allowed: true"),
    ({"outputs": {"aem": "yes"}}, "allowed: true, false"),
    ({"outputs": {"report": True}}, "needs 'report' in recipe.stages"),
    ({"outputs": {"colour": True}}, r"unknown key\(s\) 'colour' in \[outputs\]"),
    ({"detector": {"treshold": 3.0}}, r"unknown key\(s\) 'treshold' in \[detector\]; allowed: enabled"),
    ({"detector": {"threshold": "high"}}, r"\[detector\] threshold = 'high': expected float"),
    ({"calibration": {"loss": "cauchy"}}, "allowed: l2, huber, tukey"),
    ({"estimator": {"inertia_state": "maybe"}}, "inertia_state"),
])
def test_bad_recipes_name_key_and_allowed_values(doc, match):
    with pytest.raises(ConfigError, match=match):
        recipe_from_mapping(doc, source="r.toml")


def test_defaults_and_hash_are_canonical():
    a = recipe_from_mapping({}, default_name="x")
    assert a.stages == DEFAULT_STAGES
    b = recipe_from_mapping({"recipe": {"name": "x", "stages": list(DEFAULT_STAGES)}, "outputs": {"events": True}})
    assert a.hash == b.hash  # same content spelled differently
    c = recipe_from_mapping({"recipe": {"name": "x"}, "detector": {"threshold": 21.0}})
    assert c.hash != a.hash
    assert recipe_hash(None) == "none"


def test_overlay_recipe_keys_win_mission_keys_kept():
    m = mission_from_mapping(MISSION)
    r = recipe_from_mapping({"recipe": {"mission_kind": "spinner"}, "detector": {"threshold": 25.0},
                             "estimator": {"eclipse_resets": False}})
    out = apply_recipe(m, r)
    assert out.section("detector") == {"threshold": 25.0, "dilate_s": 2.0}
    assert out.section("estimator") == {"eclipse_resets": False}
    assert m.section("detector")["threshold"] == 15.0  # the input mission is not modified
    assert apply_recipe(m, None) is m


def test_overlay_refuses_wrong_mission_kind():
    m = mission_from_mapping(MISSION)
    with pytest.raises(ConfigError, match="mission_kind = 'gravity_gradient'.*spacecraft.kind = 'spinner'"):
        apply_recipe(m, load_recipe("orsted"))


def test_overlay_validates_the_merged_section():
    d = dict(MISSION, detector={"sigma1_nT": 5.0})  # alone fine for the mission parser (free-form)
    m = mission_from_mapping(d)
    r = recipe_from_mapping({"detector": {"sigma0_nT": 10.0}})
    with pytest.raises(ConfigError, match="sigma1_nT"):
        apply_recipe(m, r)


def test_unknown_recipe_name_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError, match="freja"):
        load_recipe("nonesuch")
    bad = tmp_path / "r.toml"
    bad.write_text("[recipe\nname=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_recipe(bad)
    assert tomllib.loads((pipelines_dir() / "freja.toml").read_text())["recipe"]["mission_kind"] == "spinner"
