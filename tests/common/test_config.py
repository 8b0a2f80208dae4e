from dataclasses import dataclass, field

import pytest
import yaml

from common.config import ConfigError, load_config, save_config, to_dict


@dataclass
class Inner:
    lr: float = 0.01
    steps: int = 10
    flag: bool = False


@dataclass
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)
    sizes: list[int] = field(default_factory=lambda: [1, 2])
    maybe: float | None = None


def test_defaults_file_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: y\ninner:\n  steps: 20\n")
    cfg = load_config(Outer, path, ["inner.lr=0.5", "inner.flag=true", "sizes=[3,4,5]", "maybe=2"])
    assert cfg.name == "y" and cfg.inner.steps == 20 and cfg.inner.lr == 0.5
    assert cfg.inner.flag is True and cfg.sizes == [3, 4, 5] and cfg.maybe == 2.0


def test_bool_override_false_is_false():
    assert load_config(Outer, None, ["inner.flag=false"]).inner.flag is False


def test_unknown_keys_are_named(tmp_path):
    with pytest.raises(ConfigError, match="inner.nope"):
        load_config(Outer, None, ["inner.nope=1"])
    path = tmp_path / "c.yaml"
    path.write_text("inner:\n  stepz: 3\n")
    with pytest.raises(ConfigError, match="stepz"):
        load_config(Outer, path)


def test_type_errors_name_the_key():
    with pytest.raises(ConfigError, match="inner.steps"):
        load_config(Outer, None, ["inner.steps=abc"])
    with pytest.raises(ConfigError, match="must look like"):
        load_config(Outer, None, ["inner.steps"])


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Outer, tmp_path / "none.yaml")


def test_save_round_trip(tmp_path):
    cfg = load_config(Outer, None, ["inner.lr=0.25"])
    save_config(cfg, tmp_path / "out.yaml")
    assert yaml.safe_load((tmp_path / "out.yaml").read_text()) == to_dict(cfg)
    assert load_config(Outer, tmp_path / "out.yaml") == cfg


def test_the_set_example_in_the_help_is_a_valid_pipeline_setting():
    import argparse
    import re

    from common.config import add_config_arguments
    from stillsplat.pipeline import PipelineConfig

    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    example = re.search(r"e\.g\. --set (\S+)", " ".join(parser.format_help().split())).group(1)
    key, value = example.split("=")
    cfg = load_config(PipelineConfig, None, [example])
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    assert str(node) == value


def test_overrides_keep_the_text_of_string_fields_and_read_exponents_as_numbers():
    cfg = load_config(Outer, None, ["name=0001", "inner.lr=4e-4", "maybe=1e-3"])
    assert cfg.name == "0001" and cfg.inner.lr == 4e-4 and cfg.maybe == 1e-3
    assert load_config(Outer, None, ["name=true"]).name == "true"
    assert load_config(Outer, None, ["maybe=null"]).maybe is None
    assert load_config(Outer, None, ["inner.steps=7"]).inner.steps == 7
    with pytest.raises(ConfigError, match="inner.steps"):
        load_config(Outer, None, ["inner.steps=4e-4"])
    with pytest.raises(ConfigError, match="inner.lr"):
        load_config(Outer, None, ["inner.lr=fast"])


def test_an_override_under_a_missing_section_lists_the_sections():
    from stillsplat.pipeline import PipelineConfig

    with pytest.raises(ConfigError, match="splatt is not a section; did you mean splat") as e:
        load_config(PipelineConfig, None, ["splatt.train.iterations=3"])
    assert "cameras, depth, scene, segmentation, splat, tracks" in str(e.value)
    with pytest.raises(ConfigError, match="did you mean splat.train.*sections here: init, train"):
        load_config(PipelineConfig, None, ["splat.trian.iterations=3"])
