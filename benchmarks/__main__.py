"""Run every benchmark and write benchmarks/results/summary.json and SUMMARY.md.

    python -m benchmarks [--quick] [--only NAME ...] [--skip NAME ...] [--out DIR]
    (--only re-runs those and keeps the other benchmarks' last results in SUMMARY.md)
    hydra-db bench [--quick] ...                    (the same, from a source checkout)

Benchmarks, in order: kernels, sweep, skips, pele (in pele's own interpreter, see bench_pele), workers, blas,
dispatch, and the other engineers' engine, store and service benchmarks when their modules exist. The ones defined here
run in this process through their ``run(quick, out_dir)``; the others run as subprocesses through their own
command lines (so a crash in one does not stop the rest), and their JSON files are summarised. Each result
file and figure lands in the output directory; every benchmark's status and wall time goes into summary.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

from .common import RESULTS_DIR, ROOT, fmt, log, machine_info, markdown_table, write_json

OWN = ("kernels", "sweep", "skips", "pele", "workers", "blas", "dispatch")
# benchmarks other modules own: command-line arguments for (quick, full) runs and the JSON file they write
EXTERNAL = {
    "engine": {"quick": ["--n-strings", "4", "--repeats", "1"], "full": [], "out": "dir", "json": "engine.json"},
    "store": {"quick": ["--quick"], "full": [], "out": "dir", "json": "store.json"},
    "service": {"quick": ["--minima", "5000", "--requests", "200"], "full": [], "out": "file", "json": "service.json"},
}
ALL = OWN + tuple(EXTERNAL)
EXTERNAL_TIMEOUT_S = 3600


def _own(name: str):
    return importlib.import_module(f"benchmarks.bench_{name}")


def run_own(name: str, quick: bool, out_dir: Path) -> dict:
    module = _own(name)
    result = module.run(quick=quick, out_dir=out_dir)
    return {"result": result, "table": module.table(result)}


def _accepts(module_name: str, flag: str) -> bool:
    spec = importlib.util.find_spec(f"benchmarks.{module_name}")
    return bool(spec and spec.origin and flag in Path(spec.origin).read_text())


def run_external(name: str, quick: bool, out_dir: Path) -> dict:
    """Run benchmarks.bench_<name> as a subprocess through its own command line; read its JSON."""
    module = f"bench_{name}"
    if importlib.util.find_spec(f"benchmarks.{module}") is None:
        return {"status": "not present", "message": f"benchmarks/{module}.py does not exist yet"}
    cfg = EXTERNAL[name]
    args = list(cfg["quick"] if quick else cfg["full"])
    args = [a for a in args if not a.startswith("--") or _accepts(module, a)] if args else args
    if _accepts(module, "--out"):
        args += ["--out", str(out_dir if cfg["out"] == "dir" else out_dir / cfg["json"])]
    cmd = [sys.executable, "-m", f"benchmarks.{module}", *args]
    log(f"[{name}] {' '.join(cmd)}")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        proc = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=EXTERNAL_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "message": f"no result within {EXTERNAL_TIMEOUT_S} s", "command": cmd}
    out = {"command": cmd, "returncode": proc.returncode, "stdout_tail": proc.stdout[-3000:]}
    if proc.returncode != 0:
        out.update(status="failed", message=proc.stderr[-3000:])
        return out
    path = out_dir / cfg["json"]
    if path.exists():
        try:
            out["result"] = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            out["message"] = f"{path.name} is not valid JSON: {exc}"
    out["status"] = "ok"
    out["table"] = "```\n" + proc.stdout.strip()[-3000:] + "\n```" if proc.stdout.strip() else f"see {cfg['json']}"
    return out


def headline(name: str, entry: dict) -> str:
    """One line of key figures per benchmark for the summary table."""
    r = entry.get("result") or {}
    try:
        if name == "kernels":
            c24 = next(c for c in r["cases"] if c["n"] == 24)
            e = r["scaling_exponent"]
            return (f"paper24 {c24['ns_per_gradient']['all_pairs']:.0f} ns/gradient (all pairs); exponent N>=256: "
                    f"all pairs {fmt(e['all_pairs'])}, cells {fmt(e['cells'])}")
        if name == "sweep":
            p = r["ratios"].get("paper24", {})
            base = next(s for s in r["settings"] if s["label"] == "paper24/fast")
            w = p.get("wall_paper_over_fast_per_string", {})
            return (f"paper24 fast {fmt(base['s_per_saddle'])} s per linked saddle; paper/fast per string median "
                    f"{fmt(w.get('median'))} (IQR {fmt(w.get('q1'))}-{fmt(w.get('q3'))}), per saddle "
                    f"{fmt(p.get('per_saddle_paper_over_fast'))}")
        if name == "pele":
            if r.get("status") != "ok":
                return str(r.get("status"))
            parts = []
            for label, sysr in r.get("systems", {}).items():
                ratio = sysr.get("ratios", {}).get("pele_default", {}).get("per_linked_saddle_pele_over_hydra", {})
                parts.append(f"{label}: pele/hydra per linked saddle {fmt(ratio.get('median'))} "
                             f"(min-max {fmt(ratio.get('min'))}-{fmt(ratio.get('max'))})")
            return "; ".join(parts) or "see pele.json"
        if name == "workers":
            sp, wr = r["speedup_2_over_1"], r.get("work_rate_2_over_1")
            work = f"; engine work rate {fmt(wr['median'])} (min-max {fmt(wr['min'])}-{fmt(wr['max'])})" if wr else ""
            return (f"2/1 workers throughput median {fmt(sp['median'])} (min-max {fmt(sp['min'])}-{fmt(sp['max'])})"
                    f"{work}")
        if name == "blas":
            return "; ".join(f"{case}: as is / OMP_NUM_THREADS=1 by hand {fmt(c['ratio_as_is_over_by_hand']['median'])}"
                             for case, c in r["cases"].items())
        if name == "dispatch":
            call, ratio = r["loop_call_s"]["times_s"], r["paper24_memo_over_numba_lookup"]
            return (f"compiled-loop call {fmt(1e6 * call['memo']['median'])} us memoised, "
                    f"{fmt(1e6 * call['numba_lookup']['median'])} us with numba's lookup; paper24 fast strings "
                    f"{fmt(ratio['median'])}x the CPU (same strings: {r['same_strings']})")
        if name == "skips":
            c = r["cell_list"]["cases"][-1]
            return (f"cells save {100 * c['time_saved_fraction']:.0f}% at N={c['n']}; freeze images: "
                    f"{'yes' if r['freeze_converged_images']['available'] else 'not in engine'}; known-saddle stop: "
                    f"{fmt(100 * r['early_stop_known_saddle']['wall_saved_fraction'])}% of climb time saved")
    except (KeyError, StopIteration, TypeError, ZeroDivisionError):
        pass
    return entry.get("message", "")[:160] if entry.get("status") != "ok" else f"see {name}.json"


def earlier_entries(out_dir: Path, rerun: list[str]) -> dict[str, dict]:
    """The benchmarks of the last summary in ``out_dir`` that this invocation does not re-run, rebuilt from their
    JSON files, so that ``--only NAME`` refreshes one benchmark and keeps the others in SUMMARY.md."""
    path = out_dir / "summary.json"
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text()).get("benchmarks", {})
    except json.JSONDecodeError:
        return {}
    out = {}
    for name, e in old.items():
        if name in rerun or name not in ALL:
            continue
        entry = {k: v for k, v in e.items() if k != "headline"}
        result_path = out_dir / (f"{name}.json" if name in OWN else EXTERNAL[name]["json"])
        if result_path.exists():
            entry["result"] = json.loads(result_path.read_text())
            if name in OWN:
                entry["table"] = _own(name).table(entry["result"])
        if name not in OWN and entry.get("stdout_tail"):
            entry["table"] = "```\n" + entry["stdout_tail"].strip()[-3000:] + "\n```"
        out[name] = entry
    return out


def write_summary(entries: dict, out_dir: Path, quick: bool, wall_s: float) -> None:
    machine = machine_info()
    summary = {"benchmark": "summary", "quick": quick, "wall_s": wall_s,
               "benchmarks": {k: {key: v for key, v in e.items() if key not in ("result", "table")} |
                              {"headline": headline(k, e)} for k, e in entries.items()}}
    write_json(summary, "summary.json", out_dir)
    lines = [
        "# Benchmark summary" + (" (quick)" if quick else ""),
        "",
        f"- date: {machine['date_utc']}",
        f"- machine: {machine['nproc']} cores, {machine['cpu_model']}, load average {machine['loadavg_1_5_15']} (shared)",
        f"- python {machine['python']}, numpy {machine['numpy']}, numba {machine['numba']}; commit {machine['git_commit']}",
        f"- command: `python -m benchmarks{' --quick' if quick else ''}` ({wall_s:.0f} s)",
        "",
        "Ratios are measured side by side in one run (interleaved); times are wall seconds on a shared machine.",
        "",
        markdown_table(["benchmark", "status", "s", "key figures"],
                       [[k, e.get("status"), e.get("wall_s"), headline(k, e)] for k, e in entries.items()]),
    ]
    for k, e in entries.items():
        if e.get("table"):
            lines += ["", f"## {k}", "", e["table"]]
    (out_dir / "SUMMARY.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized runs (a minute or two)")
    parser.add_argument("--only", nargs="+", choices=ALL, default=None, help="run only these")
    parser.add_argument("--skip", nargs="+", choices=ALL, default=(), help="leave these out")
    parser.add_argument("--out", default=None, help=f"output directory (default {RESULTS_DIR})")
    args = parser.parse_args(argv)
    out_dir = Path(args.out) if args.out else RESULTS_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [n for n in (args.only or ALL) if n not in args.skip]
    entries: dict[str, dict] = earlier_entries(out_dir, names) if args.only else {}
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        try:
            entry = run_own(name, args.quick, out_dir) if name in OWN else run_external(name, args.quick, out_dir)
            entry.setdefault("status", (entry.get("result") or {}).get("status", "ok"))
        except Exception as exc:  # one broken benchmark must not lose the others' results
            entry = {"status": "failed", "message": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()[-3000:]}
        entry["wall_s"] = time.perf_counter() - t0
        entries[name] = entry
        entries = {k: entries[k] for k in ALL if k in entries}
        log(f"[benchmarks] {name}: {entry['status']} ({entry['wall_s']:.0f} s)")
        write_summary(entries, out_dir, args.quick, time.perf_counter() - t_all)  # partial results survive a kill
    print((out_dir / "SUMMARY.md").read_text())
    return 0 if all(e["status"] in ("ok", "not present", "pele not installed") for e in entries.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
