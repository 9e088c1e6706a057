"""Configs: every bad key is named, defaults round-trip, overrides use the same checks."""

from __future__ import annotations

from pathlib import Path

import pytest

from shfit.app.config import (
    Config,
    ConfigError,
    apply_overrides,
    config_from_dict,
    config_to_toml,
    load_config,
    parse_override,
    sweep_product,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.toml")))
def test_shipped_configs_load(name):
    cfg = load_config(ROOT / "configs" / name)
    assert isinstance(cfg, Config)
    # the resolved TOML reads back to the same config
    again = load_config_text(config_to_toml(cfg))
    assert again == cfg


def load_config_text(text):
    import tomllib

    return config_from_dict(tomllib.loads(text))


def test_ablation_config_has_its_sweeps():
    cfg = load_config(ROOT / "configs" / "ablate_samples_degree.toml")
    assert set(cfg.ablate.sweep) == {"sampling.count", "fit.degree"}
    assert len(sweep_product(cfg.ablate.sweep)) == 16


@pytest.mark.parametrize("doc, match", [
    ({"scene": {"colour": 1}}, r"unknown key \[scene\] 'colour'"),
    ({"scenery": {}}, r"unknown section \[scenery\]"),
    ({"sh": {"bands": "four"}}, r"\[sh\] bands: expected an integer"),
    ({"sh": {"bands": 0}}, r"\[sh\] bands: 0 is below the minimum 1"),
    ({"sh": {"bands": 4.5}}, r"\[sh\] bands: expected an integer"),
    ({"fit": {"model": "spline"}}, r"\[fit\] model: 'spline' is not one of"),
    ({"fit": {"model": ["global", "nn"]}}, r"'nn' is not one of"),
    ({"camera": {"origin": [1, 2]}}, r"\[camera\] origin: expected a list of 3 numbers"),
    ({"scene": {"albedo": 1.5}}, r"\[scene\] albedo: 1.5 is above the maximum 1.0"),
    ({"scene": {"kind": "file"}}, r"\[scene\] path is required"),
    ({"light": {"kind": "envmap"}}, r"\[light\] path is required"),
    ({"ablate": {"sweep": {"fit.colour": [1]}}}, r"unknown key 'colour' in \[fit\]"),
    ({"ablate": {"sweep": {"fit.degree": []}}}, r"non-empty list"),
    ({"render": {"methods": ["reference", "magic"]}}, r"'magic' is not one of"),
    ({"scene": {"phase_g": 1.0}}, r"\[scene\] phase_g: 1.0 is outside \(-1, 1\)"),
    ({"scene": {"phase_g": -1.5}}, r"\[scene\] phase_g: -1.5 is below the minimum"),
    ({"light": {"sun_mode": "direct"}}, r"\[light\] sun_strength: must be > 0"),
    ({"light": {"sun_mode": "direct", "sun_strength": 2.0, "sun_dir": [0, 0, 0]}},
     r"\[light\] sun_dir: must be a non-zero direction"),
    ({"light": {"sun_mode": "sun"}}, r"\[light\] sun_mode: 'sun' is not one of"),
    ({"render": {"bounces": 0}}, r"\[render\] bounces: 0 is below the minimum 1"),
    ({"render": {"bounces": 2}, "scene": {"albedo": [0.9, 0.8, 0.9]}},
     r"\[scene\] albedo: bounces > 1 needs one albedo"),
    ({"render": {"bounces": "some"}},
     r"\[render\] bounces: expected an integer 1..64 or \"all\", got 'some'"),
    ({"render": {"bounces": 2.5}}, r"\[render\] bounces: expected an integer or a string"),
    ({"render": {"ms_tol": 0.0}}, r"\[render\] ms_tol: 0.0 is outside \(0, 0.1\]"),
    ({"render": {"ms_tol": 0.5}}, r"\[render\] ms_tol: 0.5 is outside \(0, 0.1\]"),
    ({"render": {"ms_solver": "cg"}}, r"\[render\] ms_solver: 'cg' is not one of"),
    ({"render": {"ms_max_iter": 0}}, r"\[render\] ms_max_iter: 0 is below the minimum 1"),
    ({"render": {"ms_resolution": 1}}, r"\[render\] ms_resolution: 1 is below the minimum"),
    ({"scene": {"albedo": -0.1}}, r"\[scene\] albedo: -0.1 is below the minimum 0.0"),
])
def test_bad_keys_are_named(doc, match):
    with pytest.raises(ConfigError, match=match) as e:
        config_from_dict(doc, source="my.toml")
    assert str(e.value).startswith("my.toml")


def test_malformed_and_missing_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene\nkind = 1\n")
    with pytest.raises(ConfigError, match="bad.toml: malformed TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")


def test_overrides_are_validated(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[sh]\nbands = 3\n')
    cfg = load_config(p, ["sh.bands=5", "light.kind=constant", "camera.origin=[1, 2, 3]",
                          'scene.kind="cumulus"'])
    assert cfg.sh.bands == 5 and cfg.light.kind == "constant"
    assert cfg.camera.origin == (1.0, 2.0, 3.0) and cfg.scene.kind == "cumulus"
    with pytest.raises(ConfigError, match=r"\[sh\] bands: 99 is above"):
        load_config(p, ["sh.bands=99"])
    with pytest.raises(ConfigError, match="unknown key 'band'"):
        load_config(p, ["sh.band=2"])
    with pytest.raises(ConfigError, match="expected section.key=value"):
        parse_override("sh.bands")
    assert apply_overrides({}, ["fit.degree=2"]) == {"fit": {"degree": 2}}


def test_relative_paths_resolve_against_the_config_folder(tmp_path):
    (tmp_path / "vol.npy").write_bytes(b"")
    p = tmp_path / "c.toml"
    p.write_text('[scene]\nkind = "file"\npath = "vol.npy"\n')
    cfg = load_config(p)
    assert cfg.resolve_path(cfg.scene.path) == tmp_path / "vol.npy"


def test_the_model_table_names_real_config_keys():
    """`shfit.app.models.MODELS` is what ``[fit] model`` accepts; every key an entry says
    it reads is a config key, its degree key gives the degree a run records, and the
    plots tell the models apart (one marker each, the degree keys of the table)."""
    from shfit.app.config import FIT_MODELS, config_to_dict
    from shfit.app.models import MODELS, field_degree
    from shfit.app.plots import DEGREE_KEYS

    assert FIT_MODELS == tuple(MODELS) and len(MODELS) >= 6
    cfg = config_from_dict({"fit": {"degree": 5, "local_degree": 3, "mls_degree": 2}})
    doc = config_to_dict(cfg)
    for name, m in MODELS.items():
        assert m.name == name
        for key in m.keys + ((m.degree_key,) if m.degree_key else ()):
            section, k = key.split(".")
            assert k in doc[section], (name, key)
        want = None if m.degree_key is None else doc["fit"][m.degree_key.split(".")[1]]
        assert field_degree(name, cfg) == want
        assert DEGREE_KEYS.get(name) == m.degree_key
    assert field_degree("global", cfg) == 5 and field_degree("octree", cfg) == 3
    assert len({m.marker for m in MODELS.values()}) == len(MODELS)
    assert config_from_dict({"fit": {"model": list(MODELS)}}).fit.models == tuple(MODELS)
