"""The ready configs in configs/: each validates, and each capture config's data path works."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from nlosjax.config import batch, schema

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))
DATA_FILES = {  # config -> the data file it reads
    "sim_bunny": "meshes/bun_zipper_res4.ply",
    "bunny_transient": "conv_nlos/bunny_transient.mat",
    "toy_transient": "conv_nlos/toy_transient.mat",
    "data_s_u": "stanford_lct/data_s_u.mat",
}


def test_the_paper_configs_are_there():
    assert {p.stem for p in CONFIGS} >= {"sim_s", "sim_bunny", "bunny_transient",
                                         "toy_transient", "data_s_u"}


@pytest.mark.data
@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_validates(path, shared_data):
    if path.stem in DATA_FILES:
        shared_data(DATA_FILES[path.stem])  # skips when the data file is absent
    loaded = schema.load_config(path)
    assert loaded.name == path.stem
    runs = schema.expand(loaded)
    assert len(runs) >= 5 and len({r.method.method for r in runs}) >= 4


@pytest.mark.data
@pytest.mark.parametrize("name", ["bunny_transient", "toy_transient", "data_s_u", "sim_bunny"])
def test_config_data_reads_at_a_small_size(name, shared_data, tmp_path):
    """The config's own data section (paths, reader options, pooling, grid kind), one quick
    method on a tiny grid."""
    shared_data(DATA_FILES[name])
    path = next(p for p in CONFIGS if p.stem == name)
    raw = yaml.safe_load(path.read_text())
    raw["grid"]["shape"] = [8, 8, 8]
    raw["methods"] = ["bp"]
    raw["metrics"] = {"warm": False, "gt_points": 200}
    if "capture" in raw["data"]:
        raw["metrics"]["reference"] = {"method": "fbp"}
    if "simulate" in raw["data"]:
        raw["data"]["simulate"].update(scan_points=6, n_samples=2000, visibility=False)
    loaded = schema.loads_config(yaml.safe_dump(raw), source=path, name=name)
    res = batch.run_batch([loaded], tmp_path, quiet=True, report=False)
    assert res.exit_code == 0, [r.error for r in res.runs]
    rec = (res.runs[0].folder / "metrics.json").read_text()
    assert ("ref_volume_error" if "capture" in raw["data"] else "depth_rmse") in rec
