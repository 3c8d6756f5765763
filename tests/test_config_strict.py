"""The scenario reader is strict where YAML is lenient, and every bound is declared (issue: hostile input).

Each case is a file a user could write; each must give one short line naming the key or the YAML line,
quickly and without a traceback, before anything runs."""

from __future__ import annotations

import json

import pytest

from hil_contracts.scenario import ConfigError, load_scenario, scenario_json_schema
from tests.helpers import CONFIG

BILLION_LAUGHS = "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]\n" for i in range(1, 9))


@pytest.mark.parametrize("text,expect", [
    ("l0: &l0 [x, x, x, x, x, x, x, x, x]\n" + BILLION_LAUGHS, "line 2: YAML aliases"),
    ("name: x\ncontroller:\n  rho: [1, 1]\ncontroller:\n  kb1: [0.1, 0.1]\n",
     "line 4: controller: duplicate key (first on line 2)"),
    ("name: x\ncontroller:\n  rho: [1, 1]\n  rho: [2, 2]\n", "line 4: rho: duplicate key (first on line 3)"),
    ("", "empty scenario"),
    ("run:\n  seed: " + "9" * 5000 + "\n", "invalid value"),
    ("run:\n  seed: " + "9" * 4000 + "\n", "run.seed: must be in [0, 9223372036854775807] (got a number of"),
    ("controller:\n  rho: [" + ", ".join(["1"] * 100_000) + "]\n", "controller.rho: expected a list of 2 numbers"),
    ("run:\n  duration_s: 86400\n", "run.duration_s: must be <= 3600"),
    ("plant:\n  rate_hz: 1.0e+9\n", "plant.rate_hz: must be <= 100000"),
    ("run:\n  inject: ['drop-burst@0.1:n=inf']\n", "run.inject[0]: 'drop-burst@0.1:n=inf': times and values must be"),
    ("run:\n  inject: ['kill-controller@inf']\n", "run.inject[0]: 'kill-controller@inf': times and values"),
    ("run:\n  inject: ['pause-controller@0.2:ms=inf']\n", "run.inject[0]"),
    ("name: !!python/object/apply:os.system ['true']\n", "invalid YAML"),
    ("name: x\n\ncontroller:\n  law: bsm\n  kb1: [0.25, -0.15]\n",
     "controller.kb1[1]: must be > 0 (got -0.15) (line 5)"),
])
def test_hostile_files_are_one_short_line(tmp_path, text, expect):
    f = tmp_path / "s.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scenario(f)
    msg = str(e.value)
    assert expect in msg and "\n" not in msg and len(msg) < 400, msg


def test_a_file_over_a_megabyte_is_refused_unread(tmp_path):
    f = tmp_path / "big.yaml"
    f.write_text("# " + "x" * (1 << 20) + "\nname: x\n")
    with pytest.raises(ConfigError, match="too large for a scenario"):
        load_scenario(f)


def test_json_schema_is_derived_from_the_declarations():
    """Every field the loader accepts is in the schema with its bound, and nothing else is."""
    s = scenario_json_schema()
    ctrl = s["properties"]["controller"]["properties"]
    assert ctrl["kb1"] == {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0.0, "maximum": 1e9},
                           "minItems": 2,
                           "maxItems": 2, "description": "bound on the position error D1 [rad]",
                           "default": [0.25, 0.15]}
    assert s["properties"]["observer"]["properties"]["kind"]["enum"] == ["super_twisting", "eso", "kalman"]
    two_link_plant = s["properties"]["plant"]["anyOf"][0]   # the N-joint plant section is the other alternative
    assert two_link_plant["properties"]["rate_hz"]["maximum"] == 100000.0
    assert "model" not in ctrl and "model" in s["properties"]   # the core's sections are top-level in YAML
    json.dumps(s)  # serialisable


def test_every_shipped_config_validates_against_the_published_schema():
    jsonschema = pytest.importorskip("jsonschema")
    import yaml

    schema = scenario_json_schema()
    for f in sorted(CONFIG.glob("*.yaml")):
        jsonschema.validate(yaml.safe_load(f.read_text()), schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"controller": {"kb1": [-1, 0.1]}}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"controller": {"kb3": 1}}, schema)
