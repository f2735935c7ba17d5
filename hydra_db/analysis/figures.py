"""Matplotlib drawing of the analyses (Figs. 4-8 of the paper, MEP profiles, networks).

Every ``draw_*`` function takes the JSON-able data of an analysis (its ``to_dict()``) and a matplotlib Axes,
so the same data can be drawn here, saved as JSON, or sent to the browser. ``new_figure`` and ``save``
use the Agg canvas directly, so nothing depends on (or changes) the global pyplot backend.
"""

from __future__ import annotations

import math
import os

import numpy as np


def new_figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] = (6.0, 4.0), **kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def save(fig, path: str, dpi: int = 130) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def draw_pairwise(data: dict, ax) -> None:
    """Fig. 4: histogram of log10 pairwise distances of one kind, the gap and the suggested tol."""
    h = data["histogram"]
    edges = np.asarray(h["log10_bin_edges"])
    counts = np.asarray(h["counts"])
    ax.set_title(f"{data['kind']}: {data['n_points']} points, {data['n_pairs']} pairs")
    ax.set_xlabel("log10 pairwise distance")
    ax.set_ylabel("pairs")
    if data.get("skipped"):
        ax.text(0.5, 0.5, data["skipped"], transform=ax.transAxes, ha="center", va="center", fontsize=8, wrap=True)
        return
    ax.stairs(counts, edges, fill=True, color="steelblue", alpha=0.8)
    ax.set_yscale("symlog", linthresh=1)
    s = data.get("suggestion") or {}
    gap = s.get("gap")
    if gap:
        ax.axvspan(gap["lower"], gap["upper"], color="orange", alpha=0.2, label="gap")
    if s.get("tol"):
        ax.axvline(math.log10(s["tol"]), color="red", ls="--", label=f"suggested tol = {s['tol']:.2g}")
        ax.legend(fontsize=8)


def draw_basin(data: dict, ax) -> None:
    """Fig. 5: return fraction per minimum (thin), their mean (thick) and the knee (dashed)."""
    d = np.asarray(data["deltas"])
    for row in data["fraction"]:
        ax.plot(d, row, color="slategray", lw=0.6, alpha=0.6)
    ax.plot(d, data["mean_fraction"], color="firebrick", lw=2.5, label="mean")
    de = data["suggested"].get("dist_ext")
    if de is not None:
        ax.axvline(de, color="k", ls="--", lw=1, label=f"knee: dist_ext = {de:.3g}")
    ax.set_xlabel("perturbation distance delta")
    ax.set_ylabel("fraction returned")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"basin radius: {len(data['fraction'])} minima x {data['n_directions']} directions")
    ax.legend(fontsize=8)


def draw_saddle_histograms(data: dict, axes) -> None:
    """Fig. 6: one histogram per K of the distinct saddles found per minimum."""
    n_unique = np.asarray(data["n_unique"])
    top = int(n_unique.max()) if n_unique.size else 1
    bins = np.arange(-0.5, top + 1.5)
    for j, (K, ax) in enumerate(zip(data["grid"], np.ravel(axes))):
        ax.hist(n_unique[:, j], bins=bins, color="steelblue")
        ax.set_title(f"{K} strings", fontsize=9)
        ax.set_xlabel("distinct saddles", fontsize=8)
    np.ravel(axes)[0].set_ylabel("minima")


def draw_efficiency(data: dict, ax) -> None:
    """Fig. 7: fraction of strings that found a distinct saddle against the number of strings."""
    K = np.asarray(data["K"])
    ax.plot(K, np.asarray(data["efficiency"], dtype=float), color="k", lw=1.8, label="first K strings (paper)")
    ax.plot(K, np.asarray(data["efficiency_expected"], dtype=float), color="gray", lw=1, ls=":",
            label="expectation over orderings")
    g = np.asarray(data["grid"])
    ax.plot(g, np.asarray(data["efficiency"], dtype=float)[g - 1], "o", color="k")
    ns = data.get("n_strings_half_efficiency")
    if ns is not None:
        ax.axvline(ns, color="red", ls="--", label=f"expectation at 50%: K = {ns:.1f}")
    ax.set_xlabel("strings sent per minimum K")
    ax.set_ylabel("efficiency (distinct saddles / K)")
    ax.axhline(0.5, color="red", lw=0.6, ls=":")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"string efficiency, mean over {len(data['minima'])} minima")
    ax.legend(fontsize=8)


def draw_barrier(data: dict, ax, max_lines: int = 20) -> None:
    """Fig. 8: mean barrier of the distinct saddles found, against K, one thin line per minimum."""
    K = np.asarray(data["K"])
    rows = data["barrier"]
    step = max(1, len(rows) // max_lines)
    for row in rows[::step]:
        ax.plot(K, np.asarray(row, dtype=float), color="slategray", lw=0.6, alpha=0.7)
    ax.plot(K, np.asarray(data["mean_barrier"], dtype=float), color="firebrick", lw=2.2, label="mean over minima")
    p = data.get("barrier_plateau_strings")
    if p is not None:
        ax.axvline(p, color="k", ls="--", lw=1, label=f"within 10% of final from K = {p:.0f}")
    ax.set_xlabel("strings sent per minimum K")
    ax.set_ylabel("mean barrier E_s - E_min")
    ax.set_title("mean energy barrier against strings sent")
    ax.legend(fontsize=8)


def draw_path_profile(data: dict, ax) -> None:
    """MEP energy against normalised arclength; the saddle is marked."""
    s = np.asarray(data["s"])
    E = np.asarray(data["energy"])
    ax.plot(s, E, "o-", ms=3, color="k")
    i = data.get("saddle_index")
    if i is not None:
        ax.plot(s[i], E[i], "r^", ms=8, label="saddle")
        ax.legend(fontsize=8)
    ax.set_xlabel("normalised arclength")
    ax.set_ylabel("energy")
    ax.set_title(data.get("title", "minimum energy path"))


def draw_network(data: dict, ax) -> None:
    """Minima (coloured by energy) joined by an edge per saddle."""
    from matplotlib.collections import LineCollection

    pos = {n["id"]: (n["x"], n["y"]) for n in data["nodes"]}
    segs = [(pos[e["a"]], pos[e["b"]]) for e in data["edges"] if e["a"] in pos and e["b"] in pos]
    ax.add_collection(LineCollection(segs, colors="0.6", linewidths=0.6, zorder=1))
    xy = np.array([pos[n["id"]] for n in data["nodes"]]).reshape(-1, 2)
    energies = [n["energy"] for n in data["nodes"]]
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=energies, cmap="viridis", s=18, zorder=2)
    ax.figure.colorbar(sc, ax=ax, label="minimum energy")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"network: {len(data['nodes'])} minima, {len(data['edges'])} saddles between two minima")
