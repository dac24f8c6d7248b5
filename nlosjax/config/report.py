"""Speed against error across methods and parameters: a Markdown table and a PNG plot.

:func:`write_report` reads every run of an output folder of ``nlosjax run`` (its
``<config>/<run>/result.json`` and ``metrics.json``, so runs of earlier batches into the same
folder are included), groups them by experiment (config name), and writes

* ``report.md``: per experiment a table of the runs (method, swept parameters, reconstruction
  time, the error metric and the other scores), the Pareto-optimal runs marked ★, and the
  failed runs with their errors;
* ``report.png``: per experiment a panel of reconstruction time (log scale) against the error,
  one colour per method, the Pareto front drawn as a staircase.

A run is on the **Pareto front** when no other run of its experiment is at least as fast and at
least as accurate and strictly better in one of the two (:func:`pareto_front`).

*Speed* is the wall time of a warm (already compiled) call, ``time_warm_s``, where it was
measured, else that of the first call including JIT compilation, ``time_total_s`` (marked † in
the table). *Error* is, by default, the first of ``depth_rmse`` (simulations: RMS depth error of
the MIP surface), ``ref_volume_error`` (against a reference reconstruction) and
``volume_error`` that every finished run of the experiment has; metrics where higher is better
(``mip_psnr``, ``iou``, ``ref_mip_psnr``) may be chosen too and are maximised.
"""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path

import numpy as np

__all__ = ["collect", "pareto_front", "choose_error", "write_report", "HIGHER_IS_BETTER",
           "ERROR_PREFERENCE"]

HIGHER_IS_BETTER = frozenset({"mip_psnr", "iou", "ref_mip_psnr"})
ERROR_PREFERENCE = ("depth_rmse", "ref_volume_error", "volume_error")
_MM = {"depth_mean", "depth_median", "depth_rmse", "chamfer"}
_COLUMNS = ("depth_rmse", "depth_mean", "depth_median", "iou", "mip_psnr", "volume_error",
            "chamfer", "ref_volume_error", "ref_mip_psnr")
_LABELS = {"depth_rmse": "depth RMSE (mm)", "depth_mean": "depth mean (mm)",
           "depth_median": "depth median (mm)", "iou": "IoU", "mip_psnr": "MIP PSNR (dB)",
           "volume_error": "volume error", "chamfer": "Chamfer (mm)",
           "ref_volume_error": "error vs ref.", "ref_mip_psnr": "PSNR vs ref. (dB)"}


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def collect(out) -> list[dict]:
    """Every run under ``out`` (``<name>/<run_id>/result.json``), finished or failed.

    Returns
    -------
    list of dict
        ``name``, ``run_id``, ``status`` (``ok``/``failed``), ``method``, ``label``, ``params``,
        ``metrics``, ``timings``, ``error``, ``folder``; sorted by name and run id.
    """
    rows = []
    for res_path in sorted(Path(out).glob("*/*/result.json")):
        folder = res_path.parent
        if folder.name.startswith("_") or folder.parent.name.startswith("_"):
            continue
        res = _read(res_path)
        if not isinstance(res, dict) or res.get("status") not in ("ok", "failed"):
            continue
        row = {"name": res.get("name", folder.parent.name), "run_id": res.get("run_id",
                                                                               folder.name),
               "status": res["status"], "method": res.get("method", "?"),
               "label": res.get("label") or res.get("method", "?"),
               "params": res.get("params") or {}, "metrics": {}, "timings": {},
               "error": res.get("error"), "folder": folder}
        if res["status"] == "ok":
            rec = _read(folder / "metrics.json")
            if not isinstance(rec, dict):
                continue  # a finished run always has its metrics; skip a damaged folder
            row["metrics"] = rec.get("metrics") or {}
            row["timings"] = rec.get("timings") or {}
        rows.append(row)
    return rows


def pareto_front(speed, error, *, higher_is_better: bool = False) -> np.ndarray:
    """Mask of the points that no other point dominates (faster and more accurate).

    Parameters
    ----------
    speed : (n,) array
        Time (s); lower is better.
    error : (n,) array
        Error (lower is better, or higher with ``higher_is_better``).

    Returns
    -------
    (n,) bool array
        Non-finite points are never on the front.
    """
    s = np.asarray(speed, np.float64)
    e = np.asarray(error, np.float64)
    if s.shape != e.shape or s.ndim != 1:
        raise ValueError(f"speed, error: expected two 1-D arrays of one length, got shapes "
                         f"{s.shape} and {e.shape}")
    if higher_is_better:
        e = -e
    ok = np.isfinite(s) & np.isfinite(e)
    front = np.zeros(s.shape, bool)
    for i in np.flatnonzero(ok):
        others = ok.copy()
        others[i] = False
        dominated = others & (s <= s[i]) & (e <= e[i]) & ((s < s[i]) | (e < e[i]))
        front[i] = not dominated.any()
    return front


def _speed(row, speed_key):
    t = row["timings"]
    if speed_key is not None:
        return t.get(speed_key), False
    if t.get("time_warm_s") is not None:
        return t["time_warm_s"], False
    return t.get("time_total_s"), True


def choose_error(rows) -> str | None:
    """The default error metric of a group: the first of :data:`ERROR_PREFERENCE` every
    finished run has."""
    ok = [r for r in rows if r["status"] == "ok"]
    for k in ERROR_PREFERENCE:
        if ok and all(r["metrics"].get(k) is not None for r in ok):
            return k
    return None


def _fmt(key, v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if key in _MM:
        return f"{v * 1e3:.1f}"
    if key in ("mip_psnr", "ref_mip_psnr"):
        return f"{v:.1f}"
    return f"{v:.3f}"


def _params(row) -> str:
    p = row["params"]
    if not p:
        return "-"
    return ", ".join(f"{k.split('.')[-1]}={_short(v)}" for k, v in p.items())


def _short(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, list):
        return "x".join(_short(x) for x in v)
    return str(v)


def _group(rows):
    groups: dict[str, list] = {}
    for r in rows:
        groups.setdefault(r["name"], []).append(r)
    return groups


def _analyse(rows, error, speed):
    ok = [r for r in rows if r["status"] == "ok"]
    key = error or choose_error(rows)
    sp = [_speed(r, speed) for r in ok]
    s = np.array([np.nan if v is None else v for v, _ in sp], float)
    if key is None:
        e = np.full(len(ok), np.nan)
    else:
        e = np.array([np.nan if r["metrics"].get(key) is None else r["metrics"][key]
                      for r in ok], float)
    front = pareto_front(s, e, higher_is_better=key in HIGHER_IS_BETTER) if ok else np.zeros(
        0, bool)
    return ok, key, s, e, front, [first for _, first in sp]


def _markdown(groups, analysis, out: Path, png: str | None) -> str:
    n_ok = sum(len(a[0]) for a in analysis.values())
    n_fail = sum(r["status"] == "failed" for rows in groups.values() for r in rows)
    L = ["# nlosjax batch report", "",
         f"{n_ok} finished and {n_fail} failed runs in `{out}` "
         f"({datetime.datetime.now().isoformat(timespec='seconds')}).", "",
         "*Time*: wall time (s) of a warm, already compiled reconstruction (`time_warm_s`); "
         "† marks the first call, JIT compilation included (`time_total_s`), where no warm call "
         "was timed. ★: on the Pareto front (no other run of the experiment is both at least as "
         "fast and at least as accurate). Depth errors are those of the MIP surface "
         "(paper Fig. 5).", ""]
    if png:
        L += [f"![time against error]({png})", ""]
    for name, rows in groups.items():
        ok, key, s, e, front, first = analysis[name]
        L += [f"## {name}", ""]
        if key is not None:
            L += [f"Error metric: `{key}` ({'higher' if key in HIGHER_IS_BETTER else 'lower'} "
                  "is better).", ""]
        elif ok:
            L += ["No error metric common to all runs (no ground truth and no reference): "
                  "timings only.", ""]
        cols = [c for c in _COLUMNS if any(r["metrics"].get(c) is not None for r in ok)]
        if ok:
            head = ["", "run", "method", "parameters", "time (s)"] + [_LABELS[c] for c in cols]
            L += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            order = sorted(range(len(ok)), key=lambda i: (ok[i]["label"],
                                                          s[i] if np.isfinite(s[i]) else 1e300))
            for i in order:
                r = ok[i]
                t = "-" if not np.isfinite(s[i]) else f"{s[i]:.3g}" + (" †" if first[i] else "")
                cells = ["★" if front[i] else "", f"`{r['run_id']}`", r["label"], _params(r), t]
                cells += [_fmt(c, r["metrics"].get(c)) for c in cols]
                L.append("| " + " | ".join(cells) + " |")
            L.append("")
        failed = [r for r in rows if r["status"] == "failed"]
        if failed:
            L += ["Failed runs:", "", "| run | method | parameters | error |", "|---|---|---|---|"]
            for r in failed:
                err = (r["error"] or "").replace("|", "\\|").replace("\n", " ")
                L.append(f"| `{r['run_id']}` | {r['label']} | {_params(r)} | {err[:300]} |")
            L.append("")
    return "\n".join(L) + "\n"


def _plot(groups, analysis, path: Path) -> bool:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..io.atomic import atomic_path

    names = [n for n in groups if analysis[n][0]]
    if not names:
        return False
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig = Figure(figsize=(5.2 * ncol, 4.2 * nrow))
    FigureCanvasAgg(fig)
    cmap = __import__("matplotlib").colormaps["tab10"]
    # one colour per method across all panels
    every = sorted({r["label"] for n in names for r in analysis[n][0]})
    colour = {lab: cmap(j % 10) for j, lab in enumerate(every)}
    for k, name in enumerate(names):
        ok, key, s, e, front, first = analysis[name]
        ax = fig.add_subplot(nrow, ncol, k + 1)
        labels = sorted({r["label"] for r in ok})
        scale = 1e3 if key in _MM else 1.0
        y = e * scale if key is not None else np.zeros_like(s)
        for lab in labels:
            named = False
            for cold in (False, True):
                idx = [i for i, r in enumerate(ok) if r["label"] == lab and first[i] == cold]
                if not idx:
                    continue
                ax.scatter(s[idx], y[idx], s=28, zorder=3, label=None if named else lab,
                           facecolors="none" if cold else colour[lab],
                           edgecolors=colour[lab])
                named = True
        if any(first):
            ax.scatter([], [], s=28, facecolors="none", edgecolors="0.4",
                       label="hollow: first call (with compilation)")
        for i, r in enumerate(ok):
            if r["params"] and np.isfinite(s[i]) and np.isfinite(y[i]):
                ax.annotate(_params(r), (s[i], y[i]), fontsize=6, xytext=(3, 3),
                            textcoords="offset points", color="0.3")
        fi = np.flatnonzero(front)
        if key is not None and len(fi):
            fi = fi[np.argsort(s[fi])]
            ax.step(s[fi], y[fi], where="post", color="k", lw=1, ls="--", zorder=2,
                    label="Pareto front")
            ax.scatter(s[fi], y[fi], marker="*", s=160, facecolors="none", edgecolors="k",
                       zorder=4)
        finite = s[np.isfinite(s) & (s > 0)]
        if finite.size and finite.max() > 10 * finite.min():
            ax.set_xscale("log")
        ax.set_xlabel("reconstruction time (s)", fontsize=8)
        ax.set_ylabel(_LABELS.get(key, key or "(no error metric)"), fontsize=8)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png.tmp") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return True


def write_report(out, *, error: str | None = None, speed: str | None = None) -> list[Path]:
    """Write ``report.md`` and ``report.png`` for the runs under ``out``.

    Parameters
    ----------
    out : path
        An output folder of ``nlosjax run``.
    error : str, optional
        The metric to plot against time (a key of the runs' ``metrics``); chosen per
        experiment by default (:func:`choose_error`).
    speed : str, optional
        The timing to use (a key of ``timings``, e.g. ``time_total_s``); by default the warm
        time where measured, else the first call's.

    Returns
    -------
    list of Path
        The files written (the PNG only when a run finished).
    """
    from ..io.atomic import write_text_atomic

    out = Path(out)
    rows = collect(out)
    if error is not None and error not in _LABELS and not any(error in r["metrics"]
                                                             for r in rows):
        raise ValueError(f"error: no run has the metric {error!r}; known: {sorted(_LABELS)}")
    groups = _group(rows)
    analysis = {name: _analyse(rs, error, speed) for name, rs in groups.items()}
    png = out / "report.png"
    wrote_png = _plot(groups, analysis, png)
    md = out / "report.md"
    write_text_atomic(md, _markdown(groups, analysis, out, png.name if wrote_png else None))
    return [md] + ([png] if wrote_png else [])
