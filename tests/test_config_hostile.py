"""Configs that would pass as something else (issue 16): NaN and inf past range checks, a list or
``run: 5`` merged away by command-line overrides, huge values printed in errors."""
from __future__ import annotations

import pytest

from core.config import load_config
from core.configschema import from_dict
from core.errors import ConfigError
from rover.upload.server import IngestConfig


@pytest.mark.parametrize("section,key", [("camera", "fps"), ("run", "speed_mps"), ("pose", "fixed_heading_rad")])
@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_nan_and_inf_fail_every_range_check_naming_the_key(tmp_path, section, key, value):
    p = tmp_path / "rover.yaml"
    p.write_text(f"{section}:\n  {key}: {value}\n")
    with pytest.raises(ConfigError, match=rf"{p}: key '{section}.{key}': .* not a finite number"):
        load_config(p)


def test_nan_from_a_command_line_override_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="run.speed_mps"):
        load_config(None, {"run": {"speed_mps": float("nan")}})
    with pytest.raises(ConfigError, match="expire_hours"):
        from_dict(IngestConfig, {"expire_hours": float("nan")}, source="<command line>")


@pytest.mark.parametrize("text,match", [("- a\n- b\n", "top level"), ("run: 5\n", "'run'")])
def test_a_config_of_the_wrong_shape_is_refused_also_with_overrides(tmp_path, text, match):
    p = tmp_path / "rover.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p, {"run": {"speed_mps": 0.5}})


def test_a_huge_bad_value_is_not_printed_whole(tmp_path):
    p = tmp_path / "rover.yaml"
    p.write_text("vehicle:\n  id: [" + ", ".join(["xxxxxxxx"] * 20000) + "]\n")
    with pytest.raises(ConfigError, match="vehicle.id") as e:
        load_config(p)
    assert len(str(e.value)) < 400
