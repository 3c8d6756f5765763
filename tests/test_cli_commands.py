"""`bsm-hil --version` and `bsm-hil schema`: the scenario JSON Schema accepts every shipped config and rejects a bad
value and an unknown key."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import jsonschema
import pytest
import yaml

from tests.helpers import CONFIG, ROOT
from tools.cli import main


def _schema(tmp_path) -> dict:
    out = tmp_path / "scenario.schema.json"
    assert main(["schema", "--out", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.mark.integration
def test_version_prints_the_package_version():
    r = subprocess.run([sys.executable, "-m", "tools.cli", "--version"], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert r.returncode == 0, r.stderr
    from tools.core_build import describe, reader_walker

    assert r.stdout == f"bsm-hil {version}, control core {describe()}; {reader_walker()}\n"


def test_schema_prints_to_stdout_with_indent_2(capsys):
    assert main(["schema"]) == 0
    text = capsys.readouterr().out
    assert text.startswith('{\n  "$schema": ')
    assert json.loads(text)["title"] == "bsm-hil scenario"


@pytest.mark.parametrize("path", sorted(CONFIG.glob("*.yaml")), ids=lambda p: p.name)
def test_schema_accepts_every_shipped_config(tmp_path, path):
    jsonschema.Draft202012Validator(_schema(tmp_path)).validate(yaml.safe_load(path.read_text()))


def test_schema_rejects_a_bad_value_and_an_unknown_key(tmp_path):
    v = jsonschema.Draft202012Validator(_schema(tmp_path))
    doc = yaml.safe_load((CONFIG / "paper.yaml").read_text())
    bad = json.loads(json.dumps(doc))
    bad["controller"]["kb1"] = [-1, 0.1]
    assert [list(e.absolute_path) for e in v.iter_errors(bad)] == [["controller", "kb1", 0]]
    unknown = json.loads(json.dumps(doc))
    unknown["controller"]["kb3"] = [0.1, 0.1]
    errors = list(v.iter_errors(unknown))
    assert len(errors) == 1 and errors[0].validator == "additionalProperties" and "kb3" in errors[0].message
    top = dict(doc, colour="blue")
    assert any(e.validator == "additionalProperties" for e in v.iter_errors(top))


def test_schema_out_to_an_unwritable_path_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["schema", "--out", str(tmp_path / "no" / "such" / "dir" / "s.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bsm-hil schema: ") and err.count("\n") == 1
