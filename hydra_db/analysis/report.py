"""Writing an analysis to ``DIR/<analysis>.png`` and ``DIR/<analysis>.json`` (data behind the figure, the
suggested value under ``suggested``)."""

from __future__ import annotations

import json
import math
import os

import numpy as np

from . import figures


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o):
    """NaN/inf -> None so the JSON is standard (browsers reject NaN)."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def write_json(data: dict, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(_finite(json.loads(json.dumps(data, default=_default))), fh)
    return path


def write_pairwise(data: dict, out_dir: str, name: str = "pairwise") -> list[str]:
    sets = data["sets"]
    fig, axes = figures.new_figure(1, len(sets), size=(5.0 * len(sets), 3.8))
    for s, ax in zip(sets, axes[0]):
        figures.draw_pairwise(s, ax)
    return [figures.save(fig, os.path.join(out_dir, f"{name}.png")), write_json(data, os.path.join(out_dir, f"{name}.json"))]


def write_basin(data: dict, out_dir: str, name: str = "basin-radius") -> list[str]:
    fig, axes = figures.new_figure(size=(6.0, 4.2))
    figures.draw_basin(data, axes[0, 0])
    return [figures.save(fig, os.path.join(out_dir, f"{name}.png")), write_json(data, os.path.join(out_dir, f"{name}.json"))]


def write_saddles(data: dict, out_dir: str, name: str = "saddles") -> list[str]:
    """One composite figure (Figs. 6, 7, 8) plus one file per panel group for documents."""
    n = len(data["grid"])
    paths = []
    fig = figures.new_figure(size=(max(10.0, 2.2 * n), 7.5))[0]
    fig.clear()
    top, bottom = fig.subfigures(2, 1, height_ratios=[1, 1.3])
    figures.draw_saddle_histograms(data, top.subplots(1, n, sharey=True))
    ax_eff, ax_bar = bottom.subplots(1, 2)
    figures.draw_efficiency(data, ax_eff)
    figures.draw_barrier(data, ax_bar)
    paths.append(figures.save(fig, os.path.join(out_dir, f"{name}.png")))
    f6, a6 = figures.new_figure(1, n, size=(2.2 * n, 2.8), sharey=True)
    figures.draw_saddle_histograms(data, a6[0])
    paths.append(figures.save(f6, os.path.join(out_dir, f"{name}-histograms.png")))
    f7, a7 = figures.new_figure(size=(5.5, 4.0))
    figures.draw_efficiency(data, a7[0, 0])
    paths.append(figures.save(f7, os.path.join(out_dir, f"{name}-efficiency.png")))
    f8, a8 = figures.new_figure(size=(5.5, 4.0))
    figures.draw_barrier(data, a8[0, 0])
    paths.append(figures.save(f8, os.path.join(out_dir, f"{name}-barrier.png")))
    paths.append(write_json(data, os.path.join(out_dir, f"{name}.json")))
    return paths
