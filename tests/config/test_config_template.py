"""``nlosjax config new``: a commented template with every default that runs as it is."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from nlosjax import cli, reconstruction
from nlosjax.config import batch, schema, template


def all_fields(cls, seen=None):
    """Every field name of a schema dataclass and of the dataclasses it holds."""
    import typing

    names = set()
    for f in dataclasses.fields(cls):
        names.add(f.name)
        tp = typing.get_type_hints(cls)[f.name]
        for t in (tp, *typing.get_args(tp)):
            for inner in (t, *typing.get_args(t)):
                if dataclasses.is_dataclass(inner) and inner is not cls:
                    names |= all_fields(inner)
    return names


def test_template_lists_every_key_and_loads_to_the_defaults(tmp_path):
    text = template.template()
    raw = yaml.safe_load(text)
    assert isinstance(raw, dict)
    keys = {ln.lstrip("# -{").split(":")[0].strip() for ln in text.splitlines() if ":" in ln}
    expected = all_fields(schema.RunConfig) | all_fields(schema.ScenePart)
    assert expected <= keys, expected - keys
    lc = schema.loads_config(text, source=tmp_path / "t.yaml")
    cfg = lc.config
    # every value is the default, except the method list with its small sweep
    assert dataclasses.replace(cfg, methods=schema.RunConfig().methods) == schema.RunConfig()
    assert [m.method for m in cfg.methods] == ["bp", "fbp", "gram-wiener"]
    assert cfg.methods[2].sweep == {"snr": (10, 100, 1000)}
    assert len(schema.expand(lc)) == 5
    # the commented-out capture block is a valid capture section when switched on
    lines = text.splitlines()
    start = lines.index(next(ln for ln in lines if ln.startswith("  # capture:")))
    block = []
    for ln in lines[start + 1:]:
        if not ln.startswith("  #   "):
            break
        block.append(ln[6:])
    cap = yaml.safe_load("\n".join(block))
    assert set(cap) == {f.name for f in dataclasses.fields(schema.Capture)}
    (tmp_path / "x.mat").write_bytes(b"")
    cap["path"] = "x.mat"
    got = schema.loads_config(yaml.safe_dump({"data": {"capture": cap}}),
                              source=tmp_path / "c.yaml").config.data.capture
    assert got == schema.Capture("x.mat")
    # the options of every registered method are listed
    reconstruction._load_methods()
    for name in reconstruction.METHODS:
        assert f"#   {name}: " in text


def test_config_new_command(tmp_path, capsys):
    path = tmp_path / "run.yaml"
    assert cli.main(["config", "new", str(path)]) == 0
    assert path.read_text() == template.template()
    assert cli.main(["config", "new", str(path)]) == cli.ExitCode.USAGE  # refuses to overwrite
    assert "--force" in capsys.readouterr().err
    path.write_text("changed")
    assert cli.main(["config", "new", str(path), "--force"]) == 0
    assert path.read_text() == template.template()
    capsys.readouterr()
    assert cli.main(["config", "new", "-"]) == 0
    assert capsys.readouterr().out == template.template()


def test_yaml_value_reads_back():
    for v in (1e-5, 2e6, 0.1, 3, True, None, "demo", "a b", "null", [1.0e-3, 2], {"a": 1.5}):
        assert yaml.safe_load(template.yaml_value(v)) == v


@pytest.mark.slow
def test_template_runs_as_it_is(tmp_path):
    path = template.write_template(tmp_path / "run.yaml")
    res = batch.run_batch([path], tmp_path / "out", quiet=True)
    assert res.exit_code == 0 and len(res.runs) == 5
