"""Typed, frozen run configurations read from YAML, validated with errors that name the key.

A config describes one experiment: the **data** (a simulated scene with SPAD noise, or a capture
file with its reader options), the voxel **grid**, the **methods** with their options, **sweeps**
over any parameter, the **metrics** and the **outputs**. :func:`load_config` reads a YAML file
(``yaml.safe_load``), builds the dataclasses below and checks them; :func:`expand` turns a config
into its list of :class:`Run` (one per method and sweep point). Every mistake raises
:class:`ConfigError` with the file, the key path (``methods[1].options.snr``) and what was
expected: an unknown key (with the closest known one), a wrong type, a value out of range, an
impossible geometry (a grid or a scene behind the wall, a box with ``lo >= hi``, a scene outside
the grid, a time window that reaches no voxel), an unknown method or method option.

Relative paths (``data.capture.path``, mesh ``path``) are resolved against **the folder of the
config file** (the current folder for a config given as text); ``~`` and environment variables
``${VAR}`` / ``${VAR:-default}`` are expanded first, so ``${NLOSJAX_DATA:-../../shared/data}``
follows the same override as the test suite.

YAML 1.1 reads ``1e6`` (no decimal point) as a string; numeric fields and method options accept
such strings as numbers.

The jobs around the schema live beside it: the typed values (:mod:`nlosjax.typed`, shared with
the methods' options), the error (:mod:`.errors`), the sweep grammar (:mod:`.sweeps`), paths
(:mod:`.paths`) and a simulation's geometry (:mod:`.scenes`); method options are read from
the methods' own options classes (:mod:`nlosjax.options`).

The defaults are those of ``nlosjax demo`` (:class:`nlosjax.simulate.demo.DemoConfig`): its
embedded scene (the paper's S, a sphere and a square), a 32 × 32 confocal scan of a 0.6 m wall,
1 cm bins, SPAD noise, a 32³ grid over depths 0.2-0.6 m.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import re
from pathlib import Path
from typing import Any, Literal

import yaml

from .. import typed
from ..typed import describe as _describe
from ..typed import field as _doc
from .errors import ConfigError
from .paths import resolve_path
from .scenes import build_scene, check_geometry, simulation_grid_box, simulation_time
from .sweeps import check_sweep_key, combinations, parse_sweep, parse_sweep_values, set_path

__all__ = [
    "ConfigError",
    "Noise",
    "ScenePart",
    "Simulation",
    "Capture",
    "Data",
    "Grid",
    "MethodSpec",
    "Metrics",
    "Outputs",
    "RunConfig",
    "LoadedConfig",
    "Run",
    "load_config",
    "loads_config",
    "build",
    "expand",
    "resolve_path",
    "parse_sweep_values",
    "method_options",
    "option_defaults",
    "to_plain",
    "build_scene",
    "simulation_grid_box",
    "simulation_time",
]


def _demo_defaults():
    from ..simulate.demo import DemoConfig

    return DemoConfig()


_DEMO = _demo_defaults()
_DEMO_NOISE = _DEMO.noise


# ---------------------------------------------------------------------------------------------
# the typed values (nlosjax.typed), raising ConfigError
# ---------------------------------------------------------------------------------------------
def _convert(value, tp, key: str):
    """Check and convert a YAML value against a type hint; raise ConfigError naming ``key``."""
    return typed.convert(value, tp, key, ConfigError)


def build(cls, value, key: str = ""):
    """Build the frozen dataclass ``cls`` from a YAML mapping, validating every key
    (:func:`nlosjax.typed.build`); raises :class:`ConfigError`."""
    return typed.build(cls, value, key, ConfigError)


def _positive(key, v, strict=True):
    if v is None:
        return
    if (v <= 0) if strict else (v < 0):
        raise ConfigError(key, f"expected a {'positive' if strict else 'non-negative'} number, "
                               f"got {v!r}")


# ---------------------------------------------------------------------------------------------
# methods
# ---------------------------------------------------------------------------------------------
def options_class(name: str):
    """The typed options class of reconstruct method ``name`` (:mod:`nlosjax.options`).

    Raises
    ------
    ConfigError
        When ``name`` is not registered in :data:`nlosjax.reconstruction.METHODS`.
    """
    from .. import reconstruction

    reconstruction._load_methods()
    if name not in reconstruction.OPTIONS:
        raise ConfigError("method", f"unknown method {name!r}; registered: "
                                    f"{', '.join(sorted(reconstruction.METHODS))}")
    return reconstruction.OPTIONS[name]


def method_options(name: str) -> list[str]:
    """The option names that reconstruct method ``name`` takes (its options class's fields)."""
    return list(options_class(name).names())


def option_defaults(name: str) -> dict:
    """``{option: default}`` of method ``name``."""
    return options_class(name).defaults()


def check_method_options(name: str, options: dict, key: str) -> None:
    """Check ``options`` (names and types) against method ``name``'s options class; raises
    :class:`ConfigError` naming ``key.option``."""
    typed.build(options_class(name), dict(options), key, ConfigError)


# ---------------------------------------------------------------------------------------------
# the schema
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Noise:
    """SPAD noise of a simulated capture (:class:`nlosjax.simulate.SpadNoise`)."""

    photons: float | None = _doc("expected signal detections summed over the scan; null keeps "
                                 "the rendered scale", default=_DEMO_NOISE.photons)
    dark: float = _doc("expected dark counts per bin and scan point", default=_DEMO_NOISE.dark)
    ambient: float = _doc("expected ambient counts per bin and scan point",
                          default=_DEMO_NOISE.ambient)
    jitter_sigma: float | None = _doc("Gaussian timing jitter, standard deviation (m of path)",
                                      default=_DEMO_NOISE.jitter_sigma)
    n_pulses: int | None = _doc("laser pulses per scan point: first-photon pile-up; null: ideal "
                                "Poisson counting", default=None)
    correct_pileup: bool = _doc("apply Coates' pile-up correction (needs n_pulses)",
                                default=False)

    def __post_init__(self):
        _positive("photons", self.photons)
        _positive("dark", self.dark, strict=False)
        _positive("ambient", self.ambient, strict=False)
        _positive("jitter_sigma", self.jitter_sigma)
        if self.n_pulses is not None and self.n_pulses < 1:
            raise ConfigError("n_pulses", f"expected an integer >= 1 or null, got {self.n_pulses}")
        if self.correct_pileup and self.n_pulses is None:
            raise ConfigError("correct_pileup", "needs n_pulses (pile-up) to correct; set "
                                                "n_pulses or correct_pileup: false")

    def to_spad(self):
        from ..simulate.noise import SpadNoise

        return SpadNoise(photons=self.photons, dark=self.dark, ambient=self.ambient,
                         jitter_sigma=self.jitter_sigma, n_pulses=self.n_pulses,
                         correct_pileup=self.correct_pileup)


PART_KINDS = ("letter_s", "text", "plane", "sphere", "mesh")


@dataclasses.dataclass(frozen=True)
class ScenePart:
    """One object of a simulated scene, placed in the hidden space (z > 0)."""

    kind: Literal["letter_s", "text", "plane", "sphere", "mesh"] = _doc(
        "letter_s (the paper's S) | text (block letters) | plane (a square) | sphere | mesh "
        "(a file)")
    center: tuple[float, float, float] = _doc("centre (m); the wall is the plane z = 0",
                                              default=(0.0, 0.0, 0.4))
    size: float = _doc("largest extent (m): letter height, square side, sphere diameter, mesh "
                       "bounding-box size", default=0.3)
    rotation: tuple[float, float, float] | None = _doc(
        "Euler angles (degrees) about x, then y, then z; the Stanford bunny faces the wall with "
        "[0, 180, 0]", default=None)
    albedo: float = _doc("albedo of the part (>= 0)", default=1.0)
    path: str | None = _doc("mesh file (kind mesh), relative to the config file's folder",
                            default=None)
    text: str | None = _doc("the letters (kind text)", default=None)

    def __post_init__(self):
        _positive("size", self.size)
        _positive("albedo", self.albedo, strict=False)
        if self.kind == "mesh" and not self.path:
            raise ConfigError("path", "missing; kind mesh needs the mesh file")
        if self.kind != "mesh" and self.path is not None:
            raise ConfigError("path", f"only used with kind mesh, not {self.kind!r}")
        if self.kind == "text" and not (self.text and self.text.strip()):
            raise ConfigError("text", "missing; kind text needs the letters")
        if self.kind != "text" and self.text is not None:
            raise ConfigError("text", f"only used with kind text, not {self.kind!r}")
        if self.rotation is None and self.center[2] - self.size / 2 <= 0:
            raise ConfigError("center", f"the part reaches z = {self.center[2] - self.size / 2:.3g}"
                                        " m, at or behind the relay wall (z = 0); the hidden "
                                        "scene must lie at z > 0")


def _parse_scene(value, key):
    if value == "demo":
        return "demo"
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(key, "expected 'demo' (the scene of nlosjax demo) or a list of parts "
                               f"{{kind, center, size, ...}}, got {_describe(value)}")
    return tuple(build(ScenePart, v, f"{key}[{i}]") for i, v in enumerate(value))


@dataclasses.dataclass(frozen=True)
class Simulation:
    """A simulated confocal capture: scene, scan, time axis, noise."""

    scene: Any = _doc("'demo' (nlosjax demo's S + sphere + square) or a list of parts, e.g. "
                      "[{kind: letter_s, center: [0, 0, 0.4], size: 0.3}]", default="demo",
                      parse=_parse_scene)
    scan_points: int = _doc("confocal scan of scan_points x scan_points points",
                            default=_DEMO.scan_points)
    wall_width: float = _doc("side of the scanned square on the wall (m)",
                             default=_DEMO.wall_width)
    bin_width: float = _doc("time bin (m of optical path; 0.01 m = 33 ps)",
                            default=_DEMO.bin_width)
    t0: float = _doc("path length at the start of the first bin (m)", default=0.0)
    n_bins: int | None = _doc("number of bins; null: enough for the farthest corner of the "
                              "grid and the scene", default=None)
    n_samples: int = _doc("surface samples of the scene (Monte-Carlo rendering)",
                          default=_DEMO.n_samples)
    noise: Noise | None = _doc("SPAD noise; null renders the clean transient", default=Noise())
    seed: int = _doc("seed of the surface sampling and of the noise", default=_DEMO.seed)
    visibility: bool = _doc("let the scene occlude itself (slower)", default=False)

    def __post_init__(self):
        if self.scan_points < 1:
            raise ConfigError("scan_points", f"expected an integer >= 1, got {self.scan_points}")
        _positive("wall_width", self.wall_width)
        _positive("bin_width", self.bin_width)
        _positive("t0", self.t0, strict=False)
        if self.n_bins is not None and self.n_bins < 1:
            raise ConfigError("n_bins", f"expected an integer >= 1 or null, got {self.n_bins}")
        if self.n_samples < 1:
            raise ConfigError("n_samples", f"expected an integer >= 1, got {self.n_samples}")


@dataclasses.dataclass(frozen=True)
class Capture:
    """A capture file in any format :func:`nlosjax.load` reads."""

    path: str = _doc("the file, relative to the config file's folder; ${VAR:-default} expanded")
    format: str | None = _doc("skip format detection (conv_nlos, stanford_lct, tal, ...)",
                              default=None)
    options: dict[str, Any] = _doc("keywords of the format's reader, e.g. {bin_factor: 4, "
                                   "zero_bins: 600} for Stanford LCT (LCT_REFERENCE)",
                                   default_factory=dict)
    downsample: int = _doc("merge downsample x downsample blocks of scan points (photon "
                           "counts summed)", default=1)
    time_binning: int = _doc("sum groups of this many time bins", default=1)

    def __post_init__(self):
        if not self.path:
            raise ConfigError("path", "expected the capture file, got an empty string")
        if self.format is not None:
            from ..io import FORMATS

            if self.format not in FORMATS:
                raise ConfigError("format", f"expected one of {sorted(FORMATS)} or null, got "
                                            f"{self.format!r}")
        for name in ("downsample", "time_binning"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"expected an integer >= 1, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class Data:
    """Where the measurement comes from: exactly one of ``simulate`` and ``capture``."""

    simulate: Simulation | None = _doc("a simulated scene (the default when capture is not "
                                       "given)", default=None)
    capture: Capture | None = _doc("a capture file instead of a simulation", default=None)

    def __post_init__(self):
        if self.simulate is not None and self.capture is not None:
            raise ConfigError("", "expected one of simulate and capture, got both")
        if self.simulate is None and self.capture is None:
            object.__setattr__(self, "simulate", Simulation())


@dataclasses.dataclass(frozen=True)
class Grid:
    """The reconstruction voxel grid."""

    kind: Literal["default", "box", "auto", "file"] = _doc(
        "default: the box lo/hi when given, else for a simulation the scanned square x depths "
        "[0.2, 0.6] m and for a capture the grid the file suggests (conv_nlos: the paper's) or "
        "auto | box: lo/hi | auto: what nlosjax.reconstruct derives (the scan's footprint, the "
        "depths the time window reaches after the wall return) | file: the file's own grid",
        default="default")
    lo: tuple[float, float, float] | None = _doc("box corner nearest the origin (m)",
                                                 default=None)
    hi: tuple[float, float, float] | None = _doc("opposite box corner (m)", default=None)
    shape: tuple[int, int, int] | None = _doc("voxels along x, y, z; with auto/file, null keeps "
                                              "the derived shape", default=_DEMO.grid_shape)
    max_shape: tuple[int, int, int] = _doc("upper bound on the shape kind auto derives",
                                           default=(128, 128, 128))

    @staticmethod
    def _check_raw(raw):
        kind = raw.get("kind", "default")
        if kind in ("auto", "file"):
            for k in ("lo", "hi"):
                if raw.get(k) is not None:
                    raise ConfigError(k, f"only used with kind box or default, not {kind!r} "
                                         "(the bounds are derived); remove it")

    def __post_init__(self):
        if (self.lo is None) != (self.hi is None):
            raise ConfigError("lo" if self.lo is None else "hi",
                              "expected both lo and hi (box corners, m), or neither")
        if self.kind == "box" and self.lo is None:
            raise ConfigError("lo", "missing; kind box needs lo and hi")
        if self.lo is not None:
            for i, ax in enumerate("xyz"):
                if not self.lo[i] < self.hi[i]:
                    raise ConfigError("hi", f"expected hi > lo along {ax}, got lo = "
                                            f"{self.lo[i]}, hi = {self.hi[i]} (an empty box)")
            if self.lo[2] <= 0:
                raise ConfigError("lo", f"the box starts at z = {self.lo[2]} m, at or behind the "
                                        "relay wall (z = 0); the hidden space is at z > 0")
        if self.shape is not None and min(self.shape) < 1:
            raise ConfigError("shape", f"expected positive voxel counts, got {list(self.shape)}")
        if self.shape is None and (self.kind == "box" or self.lo is not None):
            raise ConfigError("shape", "missing; a box grid needs its voxel counts")
        if min(self.max_shape) < 1:
            raise ConfigError("max_shape", f"expected positive voxel counts, got "
                                           f"{list(self.max_shape)}")


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """One reconstruction method, its options and a sweep over them."""

    method: str = _doc("a method of nlosjax.reconstruction.METHODS (bp, fbp, gram-wiener, ...)")
    options: dict[str, Any] = _doc("options of the method (see nlosjax.reconstruct)",
                                   default_factory=dict)
    sweep: dict[str, tuple] = _doc("option -> values (a list, or {start, stop, num, scale} / "
                                   "{start, stop, step}); one run per value",
                                   default_factory=dict, parse=parse_sweep)
    label: str | None = _doc("name in tables and plots (the method name by default)",
                             default=None)

    @staticmethod
    def _from_scalar(value, key):
        if isinstance(value, str):
            return {"method": value}
        raise ConfigError(key, f"expected a method name or a mapping {{method, options, "
                               f"sweep}}, got {_describe(value)}")

    def __post_init__(self):
        accepted = method_options(self.method)
        for where, names in (("options", self.options), ("sweep", self.sweep)):
            for k in names:
                if k not in accepted:
                    close = difflib.get_close_matches(k, accepted, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                    raise ConfigError(f"{where}.{k}", f"method {self.method!r} has no option "
                                                      f"{k!r}{hint}; it takes "
                                                      f"{', '.join(accepted)}")
        both = sorted(set(self.options) & set(self.sweep))
        if both:
            raise ConfigError(f"sweep.{both[0]}", "is also set in options; give it in one place")
        # the values' types, as the method's options class declares them
        check_method_options(self.method, self.options, "options")
        for k, values in self.sweep.items():
            for i, v in enumerate(values):
                try:
                    check_method_options(self.method, {**self.options, k: v}, "sweep")
                except ConfigError as exc:
                    raise ConfigError(f"sweep.{k}[{i}]", exc.message) from None

    @property
    def name(self) -> str:
        return self.label or self.method


@dataclasses.dataclass(frozen=True)
class Metrics:
    """What is measured for every run."""

    warm: bool = _doc("time a second, compiled call as well (time_warm_s: speed without JIT "
                      "compilation)", default=True)
    warm_max_s: float = _doc("... of runs whose first call took at most this long (s)",
                             default=60.0)
    reference: MethodSpec | None = _doc(
        "a reconstruction to score against when there is no ground truth (a capture), e.g. "
        "{method: full-cg, options: {max_steps: 100}}: adds ref_volume_error, ref_mip_psnr",
        default=None)
    gt_points: int = _doc("surface samples for the Chamfer distance of a simulation (0: none)",
                          default=20000)

    def __post_init__(self):
        _positive("warm_max_s", self.warm_max_s, strict=False)
        if self.reference is not None and self.reference.sweep:
            raise ConfigError("reference.sweep", "a reference is one reconstruction; remove the "
                                                 "sweep")
        if self.gt_points < 0:
            raise ConfigError("gt_points", f"expected an integer >= 0, got {self.gt_points}")


@dataclasses.dataclass(frozen=True)
class Outputs:
    """Files written for every run (metrics, timings and provenance always are)."""

    albedo: bool = _doc("albedo.h5: the volume (dataset albedo, attributes lo, hi)", default=True)
    mips: bool = _doc("mip_xy.png, mip_xz.png, mip_yz.png: maximum-intensity projections; "
                      "depth.png: depth map with a colour bar", default=True)
    dtype: Literal["float32", "float64"] = _doc("dtype of the stored volume", default="float32")


def _default_methods():
    return (MethodSpec("bp"), MethodSpec("fbp"), MethodSpec("gram-wiener"))


def _parse_methods(value, key):
    if isinstance(value, (str, dict)):
        value = [value]
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(key, "expected a list of methods (names or {method, options, sweep}), "
                               f"got {_describe(value)}")
    return tuple(build(MethodSpec, v, f"{key}[{i}]") for i, v in enumerate(value))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One experiment: data, grid, methods, sweeps, metrics and outputs."""

    name: str | None = _doc("name of the experiment (its output folder); the config file's "
                            "name by default", default=None)
    data: Data = _doc("the measurement", default_factory=Data)
    grid: Grid = _doc("the reconstruction grid", default_factory=Grid)
    methods: tuple[MethodSpec, ...] = _doc("the methods to run", default_factory=_default_methods,
                                           parse=_parse_methods)
    sweep: dict[str, tuple] = _doc(
        "any parameter outside methods by its dotted key -> values, e.g. "
        "data.simulate.noise.photons: [1e5, 1e6]; every method runs at every point",
        default_factory=dict, parse=parse_sweep)
    sweep_mode: Literal["product", "zip"] = _doc(
        "product: every combination of the swept values; zip: the i-th value of each "
        "(same lengths); for the top-level sweep and each method's sweep", default="product")
    metrics: Metrics = _doc("what is measured", default_factory=Metrics)
    outputs: Outputs = _doc("what is written per run", default_factory=Outputs)

    def __post_init__(self):
        if self.name is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.name):
            raise ConfigError("name", f"expected letters, digits, '.', '_' or '-' (a folder "
                                      f"name), got {self.name!r}")
        for k in self.sweep:
            check_sweep_key(k, RunConfig)
        if self.sweep_mode == "zip":
            _check_zip(self.sweep, "sweep")
        for i, m in enumerate(self.methods):
            if self.sweep_mode == "zip":
                _check_zip(m.sweep, f"methods[{i}].sweep")
        sim = self.data.simulate
        if sim is not None and self.grid.kind == "file":
            raise ConfigError("grid.kind", "file needs a capture file that suggests a grid; a "
                                           "simulation has none (use default, box or auto)")


def _check_zip(sweep: dict, key: str):
    lengths = {k: len(v) for k, v in sweep.items()}
    if len(set(lengths.values())) > 1:
        raise ConfigError(key, f"sweep_mode zip needs lists of one length, got {lengths}")


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
def to_plain(obj):
    """A dataclass (or value) as plain JSON-able data: dicts, lists, numbers, strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


@dataclasses.dataclass(frozen=True)
class LoadedConfig:
    """A validated config with where it came from.

    Attributes
    ----------
    config : RunConfig
    raw : dict
        The YAML document as read (sweeps are applied to it, then re-validated).
    source : Path or None
        The config file.
    base_dir : Path
        Folder that relative paths are resolved against.
    name : str
        ``config.name`` or the file's stem.
    sha256 : str
        Hash of the file's text.
    """

    config: RunConfig
    raw: dict
    source: Path | None
    base_dir: Path
    name: str
    sha256: str


def loads_config(text: str, *, source=None, base_dir=None, name: str | None = None
                 ) -> LoadedConfig:
    """Validate a config given as YAML text (see :func:`load_config`)."""
    src = None if source is None else str(source)
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError("", f"not valid YAML{where}: {problem}", src) from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError("", f"expected a mapping of sections (data, grid, methods, ...), got "
                              f"{_describe(raw)}", src)
    base = Path(base_dir) if base_dir is not None else (
        Path(source).resolve().parent if source is not None else Path.cwd())
    try:
        cfg = build(RunConfig, raw)
        _check_files(cfg, base)
    except ConfigError as exc:
        raise exc.at(src) from None
    label = cfg.name or name or (Path(source).stem if source is not None else "config")
    label = re.sub(r"[^A-Za-z0-9._-]", "_", label)
    return LoadedConfig(cfg, raw, None if source is None else Path(source), base, label,
                        hashlib.sha256(text.encode()).hexdigest())


def load_config(path) -> LoadedConfig:
    """Read and validate a YAML run config.

    Parameters
    ----------
    path : path-like
        The YAML file; relative paths inside it are resolved against its folder.

    Returns
    -------
    LoadedConfig

    Raises
    ------
    ConfigError
        With the file, the key and what was expected; also when the file cannot be read.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read the config ({exc.strerror or exc})", str(path)) \
            from None
    return loads_config(text, source=path)


def _check_files(cfg: RunConfig, base: Path):
    cap = cfg.data.capture
    if cap is not None:
        p = resolve_path(cap.path, base, "data.capture.path")
        if not p.exists():
            raise ConfigError("data.capture.path", f"no such file {p} (relative paths are "
                                                   f"resolved against {base})")
    sim = cfg.data.simulate
    if sim is not None and sim.scene != "demo":
        for i, part in enumerate(sim.scene):
            if part.kind == "mesh":
                key = f"data.simulate.scene[{i}].path"
                p = resolve_path(part.path, base, key)
                if not p.exists():
                    raise ConfigError(key, f"no such file {p} (relative paths are resolved "
                                           f"against {base})")


# ---------------------------------------------------------------------------------------------
# expansion into runs
# ---------------------------------------------------------------------------------------------
SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Run:
    """One reconstruction of a batch: a config at one sweep point with one method.

    Attributes
    ----------
    config : RunConfig
        The config with the top-level sweep values put in.
    method : MethodSpec
        The method with its sweep values put into ``options`` (and no sweep).
    params : dict
        The swept values of this run (dotted key or option name -> value).
    name : str
        The experiment (config) name.
    run_id : str
        Folder name: method, swept values and a hash of everything that determines the result,
        so a restarted batch finds its finished runs and an edited config gets new ones.
    base_dir : Path
    source : Path or None
    data_key, grid_key : str
        Hashes of the data and of data + grid (runs sharing them share a measurement).
    """

    config: RunConfig
    method: MethodSpec
    params: dict
    name: str
    run_id: str
    base_dir: Path
    source: Path | None
    data_key: str
    grid_key: str

    def resolved(self) -> dict:
        """Everything that determines the run, as plain data (stored in provenance)."""
        c = self.config
        return {"schema_version": SCHEMA_VERSION, "name": self.name,
                "data": to_plain(c.data), "grid": to_plain(c.grid),
                "method": self.method.method, "label": self.method.name,
                "options": to_plain(self.method.options), "params": to_plain(self.params),
                "metrics": to_plain(c.metrics), "outputs": to_plain(c.outputs)}


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _slug_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "x".join(_slug_value(x) for x in v)
    return str(v)


def _slug(params: dict) -> str:
    s = "_".join(f"{k.split('.')[-1]}={_slug_value(v)}" for k, v in params.items())
    s = re.sub(r"[^A-Za-z0-9.=_+-]", "-", s)
    return s[:60]


def expand(loaded: LoadedConfig) -> list[Run]:
    """The runs of a config: every top-level sweep point × every method × its sweep points.

    Each top-level sweep point is validated as a whole config (a swept value of the wrong type
    or an impossible geometry is reported with its sweep key); method sweep values are put into
    the options (their values are checked by the method when it runs).

    Raises
    ------
    ConfigError
    """
    import copy

    cfg = loaded.config
    src = None if loaded.source is None else str(loaded.source)
    runs: list[Run] = []
    seen: set[str] = set()
    for point in combinations(cfg.sweep, cfg.sweep_mode):
        if point:
            raw = copy.deepcopy(loaded.raw)
            raw.pop("sweep", None)
            for k, v in point.items():
                try:
                    set_path(raw, k, v)
                except ConfigError as exc:
                    raise exc.at(src) from None
            label = ", ".join(f"{k}={v!r}" for k, v in point.items())
            try:
                c = build(RunConfig, raw)
                _check_files(c, loaded.base_dir)
            except ConfigError as exc:
                raise ConfigError(exc.key, f"{exc.message} (at the sweep point {label})",
                                  src) from None
        else:
            c = cfg
        try:
            time_axis = check_geometry(c, loaded.base_dir)
        except ConfigError as exc:
            where = (" (at the sweep point " + ", ".join(f"{k}={v!r}" for k, v in point.items())
                     + ")") if point else ""
            raise ConfigError(exc.key, exc.message + where, src) from None
        # a simulation's derived time axis depends on the grid box: it is part of the data
        data_key = _hash({"v": SCHEMA_VERSION, "data": to_plain(c.data),
                          "time": time_axis})[:16]
        grid_key = _hash({"d": data_key, "grid": to_plain(c.grid)})[:16]
        for m in c.methods:
            for mp in combinations(m.sweep, cfg.sweep_mode):
                spec = MethodSpec(m.method, {**m.options, **mp}, {}, m.label)
                params = {**point, **mp}
                run = Run(c, spec, params, loaded.name, "", loaded.base_dir, loaded.source,
                          data_key, grid_key)
                digest = _hash({k: v for k, v in run.resolved().items()
                                if k not in ("outputs", "label", "name")})[:10]
                slug = _slug(params)
                run_id = "-".join(x for x in (re.sub(r"[^A-Za-z0-9._-]", "_", spec.name), slug,
                                              digest) if x)
                if run_id in seen:
                    continue  # the same run listed twice is run once
                seen.add(run_id)
                runs.append(dataclasses.replace(run, run_id=run_id))
    return runs
