"""The run-config schema: defaults, every kind of bad config, sweeps, run ids, paths."""

from __future__ import annotations

import dataclasses
import textwrap

import pytest

from nlosjax import reconstruction
from nlosjax.config import schema as S
from nlosjax.options import MethodOptions


def load(text, tmp_path=None, name="cfg.yaml"):
    """Validate YAML text as if it were the file ``tmp_path/name``."""
    text = textwrap.dedent(text)
    if tmp_path is None:
        return S.loads_config(text, source=name)
    p = tmp_path / name
    p.write_text(text)
    return S.load_config(p)


def error_of(text, tmp_path=None) -> S.ConfigError:
    with pytest.raises(S.ConfigError) as info:
        S.expand(load(text, tmp_path))
    return info.value


def test_empty_config_is_the_demo_with_defaults():
    lc = load("")
    c = lc.config
    assert c == S.RunConfig()
    sim = c.data.simulate
    assert c.data.capture is None and sim.scene == "demo"
    assert (sim.scan_points, sim.wall_width, sim.bin_width) == (32, 0.6, 0.01)
    assert sim.noise == S.Noise() and sim.noise.photons == 2e6
    runs = S.expand(lc)
    assert [r.method.method for r in runs] == ["bp", "fbp", "gram-wiener"]
    assert lc.name == "cfg"  # the file's stem names the experiment
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.grid.shape = (8, 8, 8)


# (yaml, the key the error names, a phrase of the message)
BAD = [
    # unknown keys, with the closest known one
    ("grid: {shap: [8, 8, 8]}", "grid.shap", "did you mean 'shape'"),
    ("methds: [bp]", "methds", "did you mean 'methods'"),
    ("data: {simulate: {noise: {photon: 10.0}}}", "data.simulate.noise.photon", "unknown key"),
    ("metrics: {reference: {method: bp, option: {}}}", "metrics.reference.option",
     "unknown key"),
    # wrong types
    ("grid: {shape: [8, 8]}", "grid.shape", "a list of 3 integers"),
    ("grid: {shape: 8}", "grid.shape", "a list of 3 integers"),
    ("grid: {shape: [8, 8, 8.5]}", "grid.shape[2]", "expected an integer"),
    ("data: {simulate: {scan_points: many}}", "data.simulate.scan_points", "an integer"),
    ("data: {simulate: {wall_width: true}}", "data.simulate.wall_width", "a number"),
    ("metrics: {warm: yes please}", "metrics.warm", "true or false"),
    ("outputs: {dtype: float16}", "outputs.dtype", "'float32', 'float64'"),
    ("grid: {kind: cube}", "grid.kind", "one of 'default', 'box', 'auto', 'file'"),
    ("methods: 3", "methods", "a list of methods"),
    ("methods: [[bp]]", "methods[0]", "a method name or a mapping"),
    ("data: {simulate: {scene: [{kind: cube}]}}", "data.simulate.scene[0].kind",
     "'letter_s'"),
    ("data: {simulate: {scene: 5}}", "data.simulate.scene", "'demo'"),
    ("name: 'a b'", "name", "folder name"),
    # missing / inconsistent keys
    ("methods: [{options: {}}]", "methods[0].method", "missing"),
    ("grid: {kind: box}", "grid.lo", "kind box needs lo and hi"),
    ("grid: {lo: [-1, -1, 0.1]}", "grid.hi", "both lo and hi"),
    ("grid: {kind: auto, lo: [-1, -1, 0.1], hi: [1, 1, 1]}", "grid.lo", "only used with kind"),
    ("grid: {kind: file}", "grid.kind", "needs a capture file"),
    ("data: {simulate: {}, capture: {path: x.mat}}", "data", "got both"),
    ("data: {simulate: {scene: [{kind: mesh}]}}", "data.simulate.scene[0].path",
     "kind mesh needs"),
    ("data: {simulate: {scene: [{kind: text}]}}", "data.simulate.scene[0].text",
     "kind text needs"),
    ("data: {simulate: {noise: {correct_pileup: true}}}", "data.simulate.noise.correct_pileup",
     "needs n_pulses"),
    # values out of range
    ("data: {simulate: {noise: {photons: -1.0}}}", "data.simulate.noise.photons",
     "positive number"),
    ("data: {simulate: {bin_width: 0.0}}", "data.simulate.bin_width", "positive number"),
    ("data: {simulate: {n_samples: 0}}", "data.simulate.n_samples", ">= 1"),
    ("grid: {shape: [8, 0, 8]}", "grid.shape", "positive voxel counts"),
    # impossible geometry
    ("grid: {lo: [0.1, -0.3, 0.2], hi: [-0.1, 0.3, 0.6]}", "grid.hi", "hi > lo along x"),
    ("grid: {lo: [-0.3, -0.3, -0.1], hi: [0.3, 0.3, 0.6]}", "grid.lo", "behind the"),
    ("data: {simulate: {scene: [{kind: sphere, center: [0, 0, 0.05], size: 0.2}]}}",
     "data.simulate.scene[0].center", "behind the relay wall"),
    ("data: {simulate: {scene: [{kind: plane, center: [0, 0, 0.04], size: 0.1, "
     "rotation: [90, 0, 0]}]}}", "data.simulate.scene", "behind the relay wall"),
    ("grid: {lo: [-1, -1, 2], hi: [1, 1, 3]}", "grid", "outside the grid box"),
    ("data: {simulate: {n_bins: 10}}", "data.simulate", "reaches no voxel"),
    ("data: {simulate: {t0: 5.0, n_bins: 10}}", "data.simulate", "reaches no voxel"),
    # methods and their options (validated against the registered signatures)
    ("methods: [no-such-method]", "methods[0].method", "unknown method"),
    ("methods: [{method: fbp, options: {filtr: log}}]", "methods[0].options.filtr",
     "did you mean 'filter'"),
    ("methods: [{method: fbp, sweep: {snr: [1, 2]}}]", "methods[0].sweep.snr",
     "has no option 'snr'"),
    ("methods: [{method: fbp, options: {sigma: 1.0}, sweep: {sigma: [1.0, 2.0]}}]",
     "methods[0].sweep.sigma", "in one place"),
    ("metrics: {reference: {method: bp, sweep: {falloff: [true, false]}}}",
     "metrics.reference.sweep", "one reconstruction"),
    # sweeps
    ("methods: [{method: fbp, sweep: {sigma: 3}}]", "methods[0].sweep.sigma",
     "a list of values or a range"),
    ("methods: [{method: fbp, sweep: {sigma: []}}]", "methods[0].sweep.sigma", "empty list"),
    ("methods: [{method: fbp, sweep: {sigma: {start: 1, stop: 2}}}]", "methods[0].sweep.sigma",
     "exactly one of num"),
    ("methods: [{method: fbp, sweep: {sigma: {start: 1, stop: 2, num: 3, by: 1}}}]",
     "methods[0].sweep.sigma.by", "unknown key"),
    ("methods: [{method: fbp, sweep: {sigma: {start: 0, stop: 2, num: 3, scale: log}}}]",
     "methods[0].sweep.sigma", "log range needs"),
    ("methods: [{method: fbp, sweep: {sigma: {start: 1, stop: 2, step: -1}}}]",
     "methods[0].sweep.sigma.step", "towards"),
    ("sweep: {data.simulate.nois.photons: [1.0, 2.0]}", "sweep.data.simulate.nois.photons",
     "did you mean 'noise'"),
    ("sweep: {methods.0.options.snr: [1, 2]}", "sweep.methods.0.options.snr",
     "method's own sweep"),
    ("sweep: {grid.shape.x: [1, 2]}", "sweep.grid.shape.x", "is a value"),
    ("sweep: {data.simulate.noise.photons: [1.0e5, -2.0]}", "data.simulate.noise.photons",
     "at the sweep point data.simulate.noise.photons=-2.0"),
    ("sweep: {grid.shape: [[8, 8, 8], [8, 8]]}", "grid.shape", "at the sweep point"),
    ("data: {simulate: {noise: null}}\nsweep: {data.simulate.noise.photons: [1.0, 2.0]}",
     "sweep.data.simulate.noise.photons", "is null in the config"),
    ("sweep_mode: zip\nsweep: {grid.shape: [[8, 8, 8]], data.simulate.seed: [1, 2]}", "sweep",
     "lists of one length"),
    # the document itself
    ("- bp\n- fbp", "", "expected a mapping of sections"),
    ("grid: [", "", "not valid YAML at line 1"),
]


@pytest.mark.parametrize("text, key, phrase", BAD, ids=[b[1] or b[2] for b in BAD])
def test_bad_config_names_the_key_and_what_was_expected(text, key, phrase):
    err = error_of(text)
    assert err.key == key, str(err)
    assert phrase in err.message, str(err)
    assert str(err).startswith("cfg.yaml: ")  # the file is named too
    assert isinstance(err, ValueError)


def test_missing_files_are_config_errors(tmp_path):
    err = error_of("data: {capture: {path: nope.mat}}", tmp_path)
    assert err.key == "data.capture.path" and "no such file" in err.message
    assert str(tmp_path / "nope.mat") in err.message  # resolved against the config's folder
    err = error_of("data: {simulate: {scene: [{kind: mesh, path: m.ply}]}}", tmp_path)
    assert err.key == "data.simulate.scene[0].path"
    with pytest.raises(S.ConfigError, match="cannot read the config"):
        S.load_config(tmp_path / "absent.yaml")


def test_paths_resolve_against_the_config_folder_and_expand_variables(tmp_path, monkeypatch):
    sub = tmp_path / "a" / "b"
    sub.mkdir(parents=True)
    (tmp_path / "a" / "x.mat").write_bytes(b"")
    assert S.resolve_path("../x.mat", sub) == tmp_path / "a" / "x.mat"
    monkeypatch.delenv("NLOSJAX_TEST_ROOT", raising=False)
    assert S.resolve_path("${NLOSJAX_TEST_ROOT:-..}/x.mat", sub) == tmp_path / "a" / "x.mat"
    monkeypatch.setenv("NLOSJAX_TEST_ROOT", str(tmp_path / "elsewhere"))
    assert S.resolve_path("${NLOSJAX_TEST_ROOT:-..}/x.mat", sub) == tmp_path / "elsewhere" / \
        "x.mat"
    monkeypatch.delenv("NLOSJAX_TEST_ROOT")
    with pytest.raises(S.ConfigError, match="NLOSJAX_TEST_ROOT is not set"):
        S.resolve_path("${NLOSJAX_TEST_ROOT}/x.mat", sub)
    # in a config: the file exists relative to the config file, not to the current folder
    (sub / "c.yaml").write_text("data: {capture: {path: ../x.mat}}\n")
    lc = S.load_config(sub / "c.yaml")
    assert lc.base_dir == sub.resolve()


def test_yaml_exponents_without_a_point_are_numbers():
    lc = load("""
        data: {simulate: {noise: {photons: 1e5}, n_samples: 2e3}}
        methods: [{method: gram-wiener, options: {snr: 1e3}}]
        sweep: {data.simulate.noise.dark: [1e-2, 2e-2]}
    """)
    assert lc.config.data.simulate.noise.photons == 1e5
    assert lc.config.data.simulate.n_samples == 2000
    assert lc.config.methods[0].options["snr"] == 1000.0
    assert lc.config.sweep["data.simulate.noise.dark"] == (0.01, 0.02)


def test_sweep_values_lists_and_ranges():
    assert S.parse_sweep_values([1, 2], "k") == (1, 2)
    assert S.parse_sweep_values({"start": 10, "stop": 1000, "num": 3, "scale": "log"},
                                "k") == (10, 100, 1000)
    assert S.parse_sweep_values({"start": 0.0, "stop": 1.0, "num": 5}, "k") == (
        0.0, 0.25, 0.5, 0.75, 1.0)
    assert S.parse_sweep_values({"start": 10, "stop": 50, "step": 20}, "k") == (10, 30, 50)
    assert S.parse_sweep_values({"start": 10, "stop": 55, "step": 20}, "k") == (10, 30, 50)
    assert S.parse_sweep_values({"start": 1.0, "stop": 0.0, "step": -0.5}, "k") == (
        1.0, 0.5, 0.0)
    vals = S.parse_sweep_values({"start": 0, "stop": 1, "step": 0.1}, "k")
    assert len(vals) == 11 and vals[3] == 0.3  # no 0.30000000000000004


def test_sweeps_expand_into_runs_product_and_zip():
    text = """
        sweep: {data.simulate.seed: [1, 2], grid.shape: [[8, 8, 8], [12, 12, 12]]}
        methods:
          - bp
          - {method: gram-wiener, sweep: {snr: {start: 10, stop: 1000, num: 3, scale: log}}}
    """
    runs = S.expand(load(text))
    assert len(runs) == 2 * 2 * (1 + 3)
    snrs = sorted({r.method.options["snr"] for r in runs if r.method.method == "gram-wiener"})
    assert snrs == [10, 100, 1000]
    r = next(r for r in runs if r.method.method == "gram-wiener")
    assert r.method.sweep == {} and set(r.params) == {"data.simulate.seed", "grid.shape", "snr"}
    # each top-level point is a whole validated config
    assert {(r.config.data.simulate.seed, r.config.grid.shape) for r in runs} == {
        (1, (8, 8, 8)), (1, (12, 12, 12)), (2, (8, 8, 8)), (2, (12, 12, 12))}
    assert len({r.run_id for r in runs}) == len(runs)
    # runs sharing data share the data key (one simulation for every method and grid shape)
    assert len({r.data_key for r in runs}) == 2
    assert len({r.grid_key for r in runs}) == 4
    zipped = S.expand(load("sweep_mode: zip\n" + textwrap.dedent(text)))
    assert len(zipped) == 2 * (1 + 3)
    assert {(r.config.data.simulate.seed, r.config.grid.shape) for r in zipped} == {
        (1, (8, 8, 8)), (2, (12, 12, 12))}


def test_data_key_is_shared_by_methods_of_one_data_point():
    runs = S.expand(load("methods: [bp, fbp, {method: fbp, sweep: {filter: [depth, log]}}]"))
    assert len(runs) == 4 and len({r.data_key for r in runs}) == 1
    assert len({r.grid_key for r in runs}) == 1


def test_run_ids_are_stable_and_follow_the_config():
    a = [r.run_id for r in S.expand(load("methods: [bp, fbp]"))]
    b = [r.run_id for r in S.expand(load("methods: [bp, fbp]\nname: other"))]
    assert a == b  # the name chooses the folder, not the run
    c = [r.run_id for r in S.expand(load("methods: [bp, fbp]\ndata: {simulate: {seed: 1}}"))]
    assert set(a).isdisjoint(c)
    d = [r.run_id for r in S.expand(load("methods: [fbp, bp]"))]
    assert sorted(a) == sorted(d)  # the order of the list does not matter
    assert a[0].startswith("bp-") and a[1].startswith("fbp-")
    dup = S.expand(load("methods: [bp, bp]"))
    assert len(dup) == 1  # the same run listed twice is run once


def test_methods_come_from_the_registry(monkeypatch):
    """A method registered later is accepted; its options come from its signature."""

    @dataclasses.dataclass(frozen=True, eq=False)
    class TestOnlyOptions(MethodOptions):
        strength: float = 1.0

    def method(meas, grid, opts, *, timer):  # pragma: no cover - never run
        raise AssertionError

    reconstruction._load_methods()
    monkeypatch.setitem(reconstruction.METHODS, "test-only-method", method)
    monkeypatch.setitem(reconstruction.OPTIONS, "test-only-method", TestOnlyOptions)
    lc = load("methods: [{method: test-only-method, sweep: {strength: [1.0, 2.0]}}]")
    assert [r.method.options for r in S.expand(lc)] == [{"strength": 1.0}, {"strength": 2.0}]
    err = error_of("methods: [{method: test-only-method, options: {strenght: 2.0}}]")
    assert "did you mean 'strength'" in err.message
    # the values' types come from the options class, in options and in sweeps
    err = error_of("methods: [{method: test-only-method, options: {strength: loud}}]")
    assert err.key == "methods[0].options.strength" and "expected a number" in err.message
    err = error_of("methods: [{method: test-only-method, sweep: {strength: [1.0, loud]}}]")
    assert err.key == "methods[0].sweep.strength[1]" and "expected a number" in err.message
    for name in reconstruction.METHODS:  # every registered method validates
        assert S.expand(load(f"methods: [{name}]"))[0].method.method == name


def test_scene_parts_build_and_default_grid_box(tmp_path):
    lc = load("""
        data:
          simulate:
            scene:
              - {kind: letter_s, center: [-0.1, 0.0, 0.35], size: 0.2}
              - {kind: text, text: "NL", center: [0.1, 0.1, 0.45], size: 0.1}
              - {kind: sphere, center: [0.1, -0.1, 0.4], size: 0.08, albedo: 0.5}
              - {kind: plane, center: [0.0, 0.0, 0.5], size: 0.1}
    """)
    sim = lc.config.data.simulate
    scene = S.build_scene(sim, tmp_path)
    b = scene.bounds
    assert b[0, 2] > 0.24 and b[1, 2] < 0.55
    lo, hi = S.simulation_grid_box(sim, lc.config.grid)
    assert lo == (-0.3, -0.3, 0.2) and hi == (0.3, 0.3, 0.6)
    t0, w, n = S.simulation_time(sim, lc.config.grid, b)
    # the time window reaches the far corner of the box from every corner of the wall
    assert t0 + n * w >= 2 * ((0.6**2 * 2 + 0.6**2) ** 0.5)
