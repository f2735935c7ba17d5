"""Run time against error: the climbing string (methods ``paper`` and ``fast``) over its parameters.

    /work/venv/bin/python -m benchmarks.bench_sweep [--quick]

Each *setting* is a system, a method and a change to the paper's Table 1 parameters (one factor at a time from
the baseline: dt, tol_diff, n_images, refine_tol). Every setting climbs strings from the same minimum with the
same seeds (``hydra_db.engine.string_seed(0, i)``, as ``hydra_step`` does), so string i of every setting starts
from the same extension direction. Settings are interleaved string by string (string 0 of every setting, then
string 1, ...), so machine load hits all settings alike, and per-string ratios against the fast baseline are
side by side.

Per setting:
- ``s_per_saddle``: wall seconds of all its strings / number of verified (index 1), linked saddles
  (``ClimbResult.success``), and the same for gradient calls. The link check's descent is part of a climb.
- error of each verified, linked saddle: max |grad V| over free DOF; distance to the same saddle polished by
  Newton to machine precision (``common.newton_polish``); |E - E_polished| (barrier error, E_min is shared).
- fraction verified (index 1 at the stopping point), fraction linked, duplicate rate (successful strings that
  found a saddle within tol_sad of one already found in that setting), counts of every status.

The paper method's share is bounded by few strings per setting on the larger systems (Table 1 parameters:
capping n_step_max would also cut the link check's descent short and leave every paper string unlinked).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from dataclasses import dataclass, field

from hydra_db.identity import identity_distance

from .common import (RESULTS_DIR, fmt, log, markdown_table, prepared, ratio_spread, saddle_error, spread,
                     write_json)


@dataclass(frozen=True)
class Setting:
    system: str
    method: str
    changes: dict = field(default_factory=dict)
    n_strings: int = 4

    @property
    def label(self) -> str:
        extra = ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.changes.items())
        return f"{self.system}/{self.method}" + (f"[{extra}]" if extra else "")


def settings(quick: bool) -> list[Setting]:
    if quick:
        return [
            Setting("paper24", "fast", {}, 6),
            Setting("paper24", "fast", {"refine_tol": 1e-6}, 6),
            Setting("paper24", "paper", {}, 2),
            Setting("paper24", "paper", {"dt": 4e-3}, 2),
        ]
    out = [Setting("paper24", "fast", {}, 12)]
    out += [Setting("paper24", "fast", ch, 12) for ch in (
        {"refine_tol": 1e-6}, {"refine_tol": 1e-8}, {"refine_tol": 1e-12}, {"n_images": 5}, {"n_images": 15},
        {"tol_diff": 1e-6},
    )]
    out += [Setting("paper24", "paper", {}, 4)]
    out += [Setting("paper24", "paper", ch, 4) for ch in (
        # paper's effective step is dt/2 on grad V; 2/lambda_max = 7.7e-3, so dt = 1.6e-2 is just beyond it
        {"dt": 2e-3}, {"dt": 4e-3}, {"dt": 8e-3}, {"dt": 1.6e-2},
        {"tol_diff": 1e-6}, {"tol_diff": 1e-7}, {"n_images": 5}, {"n_images": 15},
    )]
    out += [
        Setting("disks64", "fast", {}, 4),
        Setting("disks64", "fast", {"refine_tol": 1e-6}, 4),
        # Table 1's n_step_max: a smaller cap also cuts the paper link check's descent short (measured: every
        # paper string "not linked" at 5e4 on disks64, linked to the fast method's saddle at 1e5)
        Setting("disks64", "paper", {}, 2),
        Setting("hertz64_walls", "fast", {}, 4),
        Setting("hertz64_walls", "paper", {}, 2),
        Setting("disks256", "fast", {}, 2),
        Setting("disks256", "paper", {}, 1),
    ]
    return out


def _params(setting: Setting):
    from hydra_db.params import HSMParams

    changes = dict(setting.changes)
    if "n_images" in changes:
        changes.setdefault("mep_images", changes["n_images"])
    return HSMParams(method=setting.method, **changes)


def _one_string(bench, params, seed: int) -> dict:
    from hydra_db.engine import climb

    t0 = time.perf_counter()
    c = climb(bench.system.potential, bench.x_min, params, seed)
    wall = time.perf_counter() - t0
    row = {"seed": seed, "status": c.status, "wall_s": wall, "grad_calls": c.grad_calls, "steps": c.steps,
           "climb_steps": c.climb_steps, "refine_steps": c.refine_steps, "n_cuts": c.n_cuts, "n_negative": c.n_negative,
           "linked": bool(c.linked), "success": bool(c.success), "energy": c.energy, "barrier": c.energy - bench.e_min,
           "grad_max": c.grad_max, "timings": c.timings}
    if c.success:
        row.update({"error": saddle_error(bench.system.potential, c.saddle, c.energy, c.grad_max)})
    return row, (c.saddle.copy() if c.success else None)


def _duplicate_rate(potential, saddles: list, tol: float) -> tuple[float | None, int]:
    unique: list = []
    dups = 0
    for s in saddles:
        if any(identity_distance(potential, s, u) <= tol for u in unique):
            dups += 1
        else:
            unique.append(s)
    return (dups / len(saddles) if saddles else None), len(unique)


def summarise(setting: Setting, rows: list[dict], saddles: list, bench, params) -> dict:
    n = len(rows)
    ok = [r for r in rows if r["success"]]
    wall = sum(r["wall_s"] for r in rows)
    calls = sum(r["grad_calls"] for r in rows)
    dup, n_unique = _duplicate_rate(bench.system.potential, [s for s in saddles if s is not None], params.tol_sad)
    errs = [r["error"] for r in ok]
    return {
        "label": setting.label, "system": setting.system, "method": setting.method, "changes": setting.changes,
        "params": {k: getattr(params, k) for k in ("dt", "tol_diff", "n_images", "refine_tol", "n_step_max", "nu",
                                                    "dist_ext", "tol_sad")},
        "n_strings": n, "n_success": len(ok), "n_unique": n_unique,
        "fraction_verified": sum(r["n_negative"] == 1 for r in rows) / n,
        "fraction_linked": sum(r["linked"] for r in rows) / n,
        "duplicate_rate": dup,
        "statuses": dict(Counter(r["status"] for r in rows)),
        "wall_s_total": wall, "grad_calls_total": calls,
        "s_per_saddle": wall / len(ok) if ok else None,
        "grad_calls_per_saddle": calls / len(ok) if ok else None,
        "s_per_string": spread([r["wall_s"] for r in rows]),
        "grad_max": spread([e["grad_max"] for e in errs]),
        "distance": spread([e["distance"] for e in errs]),
        "energy_error": spread([e["energy_error"] for e in errs]),
        "polish_failed": sum(not e["polish_converged"] for e in errs),
        "strings": rows,
    }


def run(quick: bool = False, out_dir=None, only_systems=None) -> dict:
    from hydra_db.engine import string_seed

    chosen = [s for s in settings(quick) if only_systems is None or s.system in only_systems]
    benches = {}
    for label in dict.fromkeys(s.system for s in chosen):
        log(f"[sweep] preparing {label}")
        benches[label] = prepared(label)
    params = {s.label: _params(s) for s in chosen}
    rows: dict[str, list] = {s.label: [] for s in chosen}
    saddles: dict[str, list] = {s.label: [] for s in chosen}
    # warm the compiled loops of both methods on each system (numba cache load, not part of any timing)
    for label, bench in benches.items():
        for method in ("fast", "paper"):
            _one_string(bench, _params(Setting(label, method, {"n_step_max": 200})), string_seed(0, 0))
    t0 = time.perf_counter()
    for i in range(max(s.n_strings for s in chosen)):
        for s in chosen:
            if i < s.n_strings:
                row, saddle = _one_string(benches[s.system], params[s.label], string_seed(0, i))
                row["index"] = i
                rows[s.label].append(row)
                saddles[s.label].append(saddle)
        log(f"[sweep] string {i} done ({time.perf_counter() - t0:.0f} s)")
    summaries = [summarise(s, rows[s.label], saddles[s.label], benches[s.system], params[s.label]) for s in chosen]
    result = {"benchmark": "sweep", "quick": quick, "settings": summaries, "ratios": _ratios(chosen, rows),
              "systems": {k: {"e_min": b.e_min, "ndof": b.system.potential.ndof, "nfree": b.system.potential.nfree,
                              "name": b.system.name} for k, b in benches.items()}}
    write_json(result, "sweep.json", out_dir)
    _plot(result, out_dir)
    return result


def _ratios(chosen: list[Setting], rows: dict) -> dict:
    """Paper baseline against fast baseline per system, string by string (same seed, same extension)."""
    out = {}
    for system in dict.fromkeys(s.system for s in chosen):
        base = {m: next((s.label for s in chosen if s.system == system and s.method == m and not
                         set(s.changes) - {"n_step_max"}), None) for m in ("fast", "paper")}
        if None in base.values():
            continue
        fast, paper = rows[base["fast"]], rows[base["paper"]]
        both = [(p, f) for p, f in zip(paper, fast) if p["success"] and f["success"]]
        per_saddle = {m: (sum(r["wall_s"] for r in rows[base[m]]) / max(1, sum(r["success"] for r in rows[base[m]])))
                      if any(r["success"] for r in rows[base[m]]) else None for m in base}
        same = [abs(p["energy"] - f["energy"]) <= 1e-6 * max(1.0, abs(f["energy"])) for p, f in both]
        out[system] = {
            "paper_label": base["paper"], "fast_label": base["fast"],
            "wall_paper_over_fast_per_string": ratio_spread([p["wall_s"] for p, _ in both], [f["wall_s"] for _, f in both]),
            "grad_calls_paper_over_fast_per_string": ratio_spread([p["grad_calls"] for p, _ in both],
                                                                   [f["grad_calls"] for _, f in both]),
            "per_saddle_paper_over_fast": (per_saddle["paper"] / per_saddle["fast"]
                                           if per_saddle["paper"] and per_saddle["fast"] else None),
            "n_pairs_both_succeeded": len(both),
            "same_saddle_energy": sum(same),
        }
    return out


def _plot(result: dict, out_dir=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    colors = {"fast": "tab:blue", "paper": "tab:red"}
    markers = {"paper24": "o", "disks64": "s", "disks256": "D", "hertz64_walls": "^"}
    for ax, key, xlabel in ((axes[0], "distance", "median distance to Newton-polished saddle"),
                            (axes[1], "grad_max", "median max |grad V| at the saddle")):
        for s in result["settings"]:
            x = s[key]["median"]
            y = s["s_per_saddle"]
            if x is None or y is None:
                continue
            ax.loglog(max(x, 1e-17), y, markers.get(s["system"], "x"), color=colors[s["method"]], alpha=0.8)
            tag = s["label"].split("/", 1)[1].replace(s["method"], "").strip("[]") or "base"
            ax.annotate(tag, (max(x, 1e-17), y), fontsize=5, alpha=0.7)
        # the Pareto front over all settings of paper24
        pts = sorted((s[key]["median"], s["s_per_saddle"]) for s in result["settings"]
                     if s["system"] == "paper24" and s[key]["median"] is not None and s["s_per_saddle"])
        front, best = [], float("inf")
        for x, y in pts:
            if y < best:
                front.append((max(x, 1e-17), y))
                best = y
        if front:
            ax.loglog(*zip(*front), "k--", lw=0.8, label="paper24 Pareto front")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("wall s per verified, linked saddle")
        ax.grid(True, which="both", alpha=0.3)
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=m) for m, c in colors.items()]
    handles += [plt.Line2D([], [], color="gray", marker=mk, ls="", label=sy) for sy, mk in markers.items()
                if any(s["system"] == sy for s in result["settings"])]
    axes[0].legend(handles=handles, fontsize=7)
    fig.suptitle("Climbing string: time per saddle against error (lower left is better)", fontsize=9)
    fig.tight_layout()
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    fig.savefig(out / "sweep_pareto.png", dpi=130)
    plt.close(fig)


def table(result: dict) -> str:
    head = ["setting", "n", "verified", "linked", "dup", "s/saddle", "grad calls/saddle", "max abs grad (med)",
            "dist to polished (med)", "abs dE (med)"]
    rows = [[s["label"] + (f" (n_step_max {s['params']['n_step_max']})" if "n_step_max" in s["changes"] else ""),
             s["n_strings"], f"{s['fraction_verified']:.2f}", f"{s['fraction_linked']:.2f}",
             fmt(s["duplicate_rate"], 2), s["s_per_saddle"], s["grad_calls_per_saddle"], s["grad_max"]["median"],
             s["distance"]["median"], s["energy_error"]["median"]] for s in result["settings"]]
    text = markdown_table(head, rows)
    for system, r in result["ratios"].items():
        w = r["wall_paper_over_fast_per_string"]
        text += (f"\n\n{system}: paper / fast wall per string, same seeds (n = {w['n']} pairs): median {fmt(w['median'])}, "
                 f"IQR {fmt(w['q1'])}-{fmt(w['q3'])}, min-max {fmt(w['min'])}-{fmt(w['max'])}; per verified linked saddle "
                 f"{fmt(r['per_saddle_paper_over_fast'])}; same saddle (energy within 1e-6) in {r['same_saddle_energy']} of "
                 f"{r['n_pairs_both_succeeded']}.")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--system", action="append", default=None, help="only these systems (repeatable)")
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out, only_systems=args.system)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
