"""Shared helpers of the benchmark suite: timing statistics, side-by-side ratios, machine description,
Newton polishing of saddles to machine precision, the benchmark systems, and result files.

The machine is shared and noisy, so every comparison between two methods is measured *side by side in one
run*, interleaved (A, B, A, B, ...), and reported as the median and spread of the per-pair ratios.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydra_db.blas import one_blas_thread

# every benchmark process (and the pool children that import this module) times the engine as it runs: one
# BLAS thread per process
one_blas_thread()

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS_DIR = HERE / "results"


# -- statistics ------------------------------------------------------------------------------------------
def spread(values: Sequence[float]) -> dict[str, float | int | None]:
    """Median, interquartile range and min/max of finite values (None entries when there are none)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "median": None, "q1": None, "q3": None, "min": None, "max": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"n": int(v.size), "median": float(med), "q1": float(q1), "q3": float(q3), "min": float(v.min()),
            "max": float(v.max())}


def time_call(fn: Callable[[], Any], repeats: int, warmup: int = 1, inner: int = 1) -> list[float]:
    """Seconds per call of ``fn`` over ``repeats`` timings of ``inner`` calls each, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        out.append((time.perf_counter() - t0) / inner)
    return out


def side_by_side(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1, inner: int = 1,
                 reference: str | None = None, timer: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Time several callables interleaved (one round calls each once, ``repeats`` rounds) and give each one's
    timing spread plus, against ``reference`` (default: the first), the spread of the per-round ratios
    ``t(other) / t(reference)``. Interleaving makes a noisy neighbour hit every method alike. ``timer``:
    wall clock by default; ``time.thread_time`` counts only this thread's CPU time (a loaded machine)."""
    names = list(fns)
    reference = names[0] if reference is None else reference
    for _ in range(warmup):
        for name in names:
            fns[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(repeats):
        for name in names:
            t0 = timer()
            for _ in range(inner):
                fns[name]()
            times[name].append((timer() - t0) / inner)
    return {
        "times_s": {name: spread(t) for name, t in times.items()},
        "ratios_vs_" + reference: {name: ratio_spread(times[name], times[reference]) for name in names if name != reference},
    }


def ratio_spread(numerator: Sequence[float], denominator: Sequence[float]) -> dict[str, float | int | None]:
    """Spread of the pairwise ratios numerator[i] / denominator[i] (pairs with a non-positive or missing
    entry are left out)."""
    pairs = [a / b for a, b in zip(numerator, denominator)
             if a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and b > 0]
    return spread(pairs)


def loglog_slope(n: Sequence[float], t: Sequence[float]) -> float | None:
    """Least-squares slope of log t against log n (the scaling exponent); None with fewer than 2 points."""
    n_arr = np.asarray(n, dtype=np.float64)
    t_arr = np.asarray(t, dtype=np.float64)
    ok = (n_arr > 0) & (t_arr > 0) & np.isfinite(t_arr)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(n_arr[ok]), np.log(t_arr[ok]), 1)[0])


# -- machine -----------------------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """Date (UTC), core count, CPU model and the versions that set the speed of the kernels."""
    import numba

    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "nproc": os.cpu_count(),
        "cpu_model": cpu,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "git_commit": commit,
    }


# -- Newton polishing ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Polished:
    """A stationary point polished by Newton's method on the free DOF."""

    x: np.ndarray
    energy: float
    grad_max: float
    iterations: int
    converged: bool
    n_negative: int
    moved: float  # minimum-image distance from the start point


# |lambda| below this fraction of max |lambda| is a zero mode (rattlers): Newton leaves it alone.
_ZERO_REL = 1e-9


def newton_polish(potential, x0: np.ndarray, tol: float = 1e-13, max_iter: int = 30,
                  max_move: float | None = None) -> Polished:
    """Newton iterations x <- x - H^+ g on the free DOF (zero modes projected out) until max |grad V| <= tol
    or the gradient stops falling (machine precision). The reference point for "distance to the true saddle".

    Positions may be unwrapped; the step is added to the free coordinates and the distance travelled is the
    minimum-image displacement from x0. ``max_move`` caps the total distance (a polish that wanders further
    found a different stationary point and is reported as not converged)."""
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    energy, g = potential.energy_gradient(x)
    gmax = float(np.max(np.abs(g[free]))) if free.size else 0.0
    best = (x.copy(), energy, gmax)
    it = 0
    stalls = 0
    for it in range(1, max_iter + 1):
        if gmax <= tol:
            break
        lam, V = np.linalg.eigh(potential.hessian(x))
        keep = np.abs(lam) > _ZERO_REL * max(1.0, float(np.max(np.abs(lam))))
        coef = V[:, keep].T @ g[free]
        x[free] -= V[:, keep] @ (coef / lam[keep])
        energy, g = potential.energy_gradient(x)
        gmax = float(np.max(np.abs(g[free]))) if free.size else 0.0
        if not math.isfinite(gmax):
            break
        if gmax < best[2]:
            best = (x.copy(), energy, gmax)
            stalls = 0
        else:
            stalls += 1  # at machine precision the gradient only jitters
            if stalls >= 2:
                break
    x, energy, gmax = best
    moved = float(np.linalg.norm(potential.displacement(x, x0)))
    lam = np.linalg.eigvalsh(potential.hessian(x))
    n_neg = int(np.count_nonzero(lam < -_ZERO_REL * max(1.0, float(np.max(np.abs(lam))))))
    converged = gmax <= max(tol, 1e-11) and (max_move is None or moved <= max_move)
    return Polished(x, float(energy), gmax, it, bool(converged), n_neg, moved)


def saddle_error(potential, saddle: np.ndarray, energy: float, grad_max: float) -> dict[str, Any]:
    """Error of a saddle against its Newton-polished twin: |grad V|inf, distance, energy (barrier) error."""
    pol = newton_polish(potential, saddle, max_move=0.05)
    return {
        "grad_max": float(grad_max),
        "distance": pol.moved if pol.converged else None,
        "energy_error": abs(float(energy) - pol.energy) if pol.converged else None,
        "polish_converged": pol.converged,
        "polished_grad_max": pol.grad_max,
        "polished_index": pol.n_negative,
    }


# -- benchmark systems -------------------------------------------------------------------------------------
SYSTEMS = {
    # label: (get_system name, options)
    "paper24": ("paper24", {}),
    "disks64": ("disks", {"n": 64, "phi": 0.9, "seed": 0}),
    "disks256": ("disks", {"n": 256, "phi": 0.9, "seed": 0}),
    "hertz64_walls": ("disks", {"n": 64, "phi": 0.9, "alpha": 2.5, "boundary": "walls", "seed": 0}),
    # 3-D scenes of issue 10 (the starts descend to verified minima: N = 64 in 0.3 s, N = 512 in ~18 s here)
    "spheres64": ("spheres", {"n": 64, "phi": 0.7, "seed": 0}),
    "spheres512": ("spheres", {"n": 512, "phi": 0.68, "seed": 0}),
}


@dataclass(frozen=True)
class BenchSystem:
    label: str
    system: Any
    x_min: np.ndarray
    e_min: float
    prep_s: float


def prepared(label: str) -> BenchSystem:
    """A benchmark system with its start descended to a jammed minimum (fast method, refine_tol 1e-10)."""
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    name, options = SYSTEMS[label]
    system = get_system(name, **options)
    t0 = time.perf_counter()
    m = descend(system.potential, system.start, HSMParams())
    if not m.success:
        raise RuntimeError(f"benchmark system {label}: descent of the start gave {m.status}: {m.message}")
    return BenchSystem(label, system, m.x, m.energy, time.perf_counter() - t0)


# -- output ------------------------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def write_json(data: dict[str, Any], name: str, out_dir: str | Path | None = None) -> Path:
    """Write ``data`` (NaN/inf become null) with the machine description to ``out_dir/name``."""
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    payload = {"machine": machine_info(), **data}
    path.write_text(json.dumps(_jsonable(payload), indent=1, allow_nan=False) + "\n")
    return path


def fmt(value: Any, digits: int = 3) -> str:
    """Compact number for tables: None -> '-', floats in %g."""
    if value is None:
        return "-"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:.{digits}g}"
    return str(value)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
