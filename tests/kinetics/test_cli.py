"""`hydra-db kinetics`, `hydra-db db harmonic` and `hydra-db export --format pathsample` end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hydra_db.cli import main

from .conftest import copy_db, read


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def lowest_two(url):
    _, minima, _ = read(url)
    order = sorted(minima, key=lambda m: m.energy)
    return order[0].id, order[1].id, order[-1].id


def test_json_output_and_text_agree_with_the_library(mb_db, capsys):
    from hydra_db.kinetics import compute_kinetics

    a, b, c = lowest_two(mb_db)
    code, out, _ = run_cli(capsys, "kinetics", "--db", mb_db, "--temperature", "8", "--from", str(c),
                           "--to", f"{a},{b}", "--json", "--kmc", "200", "--seed", "1")
    assert code == 0
    got = json.loads(out)
    run_id, minima, saddles = read(mb_db)
    want = compute_kinetics(minima, saddles, temperature=8.0, source=[c], sink=[a, b], kmc=200, seed=1, run_id=run_id)
    assert got == json.loads(json.dumps(want))
    assert got["rate_ab"] == pytest.approx(1 / got["mfpt"], rel=1e-12)
    assert set(got["committor"]) == {str(m.id) for m in minima}
    assert got["dominant_path"]["minima"][0] == c and got["dominant_path"]["minima"][-1] in (a, b)
    code, text, _ = run_cli(capsys, "kinetics", "--db", mb_db, "--temperature", "8", "--from", str(c), "--to", f"{a},{b}")
    assert code == 0 and f"mfpt    = {got['mfpt']:.6g}" in text and "dominant path: m" in text


@pytest.mark.parametrize("argv, message", [
    (["--temperature", "0"], "--temperature must be a finite number > 0"),
    (["--temperature", "-1"], "--temperature must be a finite number > 0"),
    (["--temperature", "nan"], "--temperature must be a finite number > 0"),
    (["--temperature", "inf"], "--temperature must be a finite number > 0"),
    (["--from", ""], "--from needs at least one minimum id"),
    (["--to", " , "], "--to needs at least one minimum id"),
    (["--from", "x"], "--from: minimum ids are integers"),
    (["--kmc", "0"], "--kmc must be an integer >= 1"),
    (["--kmc", "-3"], "--kmc must be an integer >= 1"),
])
def test_bad_input_without_a_database_exits_2_before_opening_it(tmp_path, capsys, argv, message):
    """These are refused before the database is opened (it does not even exist): nothing is computed."""
    base = {"--temperature": "1", "--from": "1", "--to": "2"}
    for flag, value in zip(argv[::2], argv[1::2]):
        base[flag] = value
    args = ["kinetics", "--db", f"sqlite:///{tmp_path / 'absent.db'}"] + [x for kv in base.items() for x in kv]
    code, out, err = run_cli(capsys, *args)
    assert code == 2 and message in err and out == ""
    assert not (tmp_path / "absent.db").exists()


def test_bad_sets_exit_2_naming_the_minima(mb_db, capsys):
    a, b, c = lowest_two(mb_db)
    cases = [(["--from", f"{a},{b}", "--to", f"{b}"], f"--from and --to overlap in minima {b}"),
             (["--from", f"{a}", "--to", "999"], "--to: 999 is not a minimum of this run"),
             (["--from", "998,999", "--to", f"{a}"], "--from: 998, 999 are not minima of this run")]
    for argv, message in cases:
        code, out, err = run_cli(capsys, "kinetics", "--db", mb_db, "--temperature", "5", *argv)
        assert code == 2 and message in err and out == "", err


def test_unreachable_target_names_the_disconnected_part(mb_db, tmp_path, capsys):
    """A minimum stored with no saddle to the rest (as in a run still growing): unreachable, and said so."""
    from hydra_db.store import open_db
    from hydra_db.store.models import Minimum

    url = copy_db(mb_db, tmp_path / "mb.db")
    db = open_db(url)
    try:
        lone = db.write(lambda s: _add_lone_minimum(s, Minimum))
    finally:
        db.dispose()
    a, _, _ = lowest_two(mb_db)
    code, out, err = run_cli(capsys, "kinetics", "--db", url, "--temperature", "5", "--from", str(lone), "--to", str(a))
    assert code == 2 and out == ""
    assert f"is reachable from minimum {lone}" in err and f"part of the stored network of 1 minimum ({lone})" in err


def _add_lone_minimum(session, Minimum):
    from hydra_db.store.arrays import to_bytes

    m = Minimum(run_id=1, energy=-50.0, coords=to_bytes(np.array([0.5, 1.5])), n_particles=1, dim=2, content_key=1,
                contact_hash="lone", ln_prod_eig=10.0, n_zero=0)
    session.add(m)
    session.flush()
    return m.id


def test_missing_harmonic_data_is_named_and_the_backfill_restores_it(mb_db, tmp_path, capsys):
    from sqlalchemy import update

    from hydra_db.store import open_db
    from hydra_db.store.models import Minimum, Saddle

    url = copy_db(mb_db, tmp_path / "mb.db")
    run_id, minima, saddles = read(url)
    a, b, c = lowest_two(url)
    args = ["kinetics", "--db", url, "--temperature", "5", "--from", str(a), "--to", str(b), "--json"]
    code, before, _ = run_cli(capsys, *args)
    assert code == 0
    db = open_db(url)
    try:
        db.write(lambda s: s.execute(update(Saddle).where(Saddle.id == saddles[0].id).values(ln_prod_eig=None, unstable_eig=None)))
        db.write(lambda s: s.execute(update(Minimum).where(Minimum.id == c).values(ln_prod_eig=None)))
    finally:
        db.dispose()
    code, out, err = run_cli(capsys, *args)
    assert code == 2 and out == ""
    assert f"minima {c}; saddles {saddles[0].id}" in err and f"hydra-db db harmonic --db URL --run {run_id}" in err
    code, out, _ = run_cli(capsys, "db", "harmonic", "--db", url, "--json")
    report = json.loads(out)
    assert code == 0 and (report["minima_filled"], report["saddles_filled"]) == (1, 1)
    assert report["minima_failed"] == report["saddles_failed"] == []
    _, refilled_minima, refilled_saddles = read(url)
    assert refilled_minima == minima and [s.ln_prod_eig for s in refilled_saddles] == pytest.approx(
        [s.ln_prod_eig for s in saddles], rel=1e-12)
    code, after, _ = run_cli(capsys, *args)
    assert code == 0 and json.loads(after)["mfpt"] == pytest.approx(json.loads(before)["mfpt"], rel=1e-10)
    code, out, _ = run_cli(capsys, "db", "harmonic", "--db", url, "--json")  # nothing left to do
    assert json.loads(out)["minima_filled"] == json.loads(out)["saddles_filled"] == 0


def test_pathsample_export_round_trips(p24_db, tmp_path, capsys):
    from hydra_db.kinetics import MinimumData, SaddleData, compute_kinetics
    from hydra_db.kinetics.pathsample import read_pathsample
    from hydra_db.store import open_db
    from hydra_db.store.arrays import from_bytes
    from hydra_db.store.models import Minimum, Saddle

    out_dir = tmp_path / "ps"
    out_dir.mkdir()
    code, _, err = run_cli(capsys, "export", "--db", p24_db, "--format", "pathsample", "-o", str(out_dir))
    assert code == 0 and "transition states" in err
    run_id, minima, saddles = read(p24_db)
    db = open_db(p24_db, write=False)
    try:
        xm = db.read(lambda s: {m.id: from_bytes(m.coords) for m in s.query(Minimum)})
        xs = db.read(lambda s: {m.id: from_bytes(m.coords) for m in s.query(Saddle)})
    finally:
        db.dispose()
    ndof = next(iter(xm.values())).size
    data = read_pathsample(str(out_dir), ndof)
    min_ids = [int(x) for x in (out_dir / "hydra_ids.min").read_text().split()]
    ts_ids = [int(x) for x in (out_dir / "hydra_ids.ts").read_text().split()]
    by_id = {m.id: m for m in minima}
    assert sorted(min_ids) == sorted(by_id) and list(data.min_energy) == sorted(data.min_energy)  # lowest first
    assert data.min_energy.tolist() == [by_id[i].energy for i in min_ids]  # repr: exact round trip
    assert data.min_fvib.tolist() == [by_id[i].ln_prod_eig for i in min_ids]
    assert set(data.min_pgorder) == set(data.ts_pgorder) == {1}
    np.testing.assert_array_equal(data.min_coords, np.array([xm[i] for i in min_ids]))
    np.testing.assert_array_equal(data.ts_coords, np.array([xs[i] for i in ts_ids]))
    s_by_id = {s.id: s for s in saddles}
    assert [tuple(sorted((min_ids[a], min_ids[b]))) for a, b in data.ts_minima] == [s_by_id[i].minima for i in ts_ids]
    # the kinetics read back from the files (n_zero and unstable_eig are not in the format: htst) are the same
    ps_minima = [MinimumData(min_ids[k], float(e), float(f), by_id[min_ids[k]].n_zero)
                 for k, (e, f) in enumerate(zip(data.min_energy, data.min_fvib))]
    ps_saddles = [SaddleData(ts_ids[k], float(e), float(f), None, s_by_id[ts_ids[k]].n_zero,
                             tuple(sorted((min_ids[a], min_ids[b]))))
                  for k, (e, f, (a, b)) in enumerate(zip(data.ts_energy, data.ts_fvib, data.ts_minima))]
    request = dict(temperature=0.01, source=[min_ids[0]], sink=[min_ids[-1]])
    assert compute_kinetics(ps_minima, ps_saddles, **request)["mfpt"] == compute_kinetics(minima, saddles, **request)["mfpt"]
    assert math.isfinite(compute_kinetics(ps_minima, ps_saddles, **request)["mfpt"])


def test_pathsample_export_needs_a_directory(p24_db, tmp_path, capsys):
    code, _, err = run_cli(capsys, "export", "--db", p24_db, "--format", "pathsample", "-o", str(tmp_path / "nope"))
    assert code == 2 and "is not a directory" in err


def test_plot_path_draws_the_dominant_path(p24_db, tmp_path, capsys):
    _, minima, _ = read(p24_db)
    order = sorted(minima, key=lambda m: m.energy)
    code, out, _ = run_cli(capsys, "kinetics", "--db", p24_db, "--temperature", "0.01", "--from", str(order[0].id),
                           "--to", str(order[-1].id), "--json")
    assert code == 0
    kin = tmp_path / "k.json"
    kin.write_text(out)
    path = json.loads(out)["dominant_path"]
    code, _, _ = run_cli(capsys, "plot", "path", "--dominant", str(kin), "--db", p24_db, "--out", str(tmp_path))
    assert code == 0 and (tmp_path / "path.png").stat().st_size > 5000
    data = json.loads((tmp_path / "path.json").read_text())
    assert data["minima"] == path["minima"] and data["saddles"] == path["saddles"]
    assert len(data["saddle_positions"]) == len(path["saddles"])
    by_id = {m.id: m.energy for m in minima}
    # the profile starts in A and ends in B, at their stored energies, with arclength rising from 0 to 1
    assert data["energy"][0] == pytest.approx(by_id[path["minima"][0]], abs=1e-12)
    assert data["energy"][-1] == pytest.approx(by_id[path["minima"][-1]], abs=1e-12)
    assert data["s"][0] == 0.0 and data["s"][-1] == pytest.approx(1.0) and data["s"] == sorted(data["s"])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    code, _, err = run_cli(capsys, "plot", "path", "--dominant", str(bad), "--db", p24_db, "--out", str(tmp_path))
    assert code == 2 and "is not the output of `hydra-db kinetics --json`" in err


def test_exports_carry_the_harmonic_data_as_node_attributes(mb_db, tmp_path, capsys):
    import csv

    _, minima, saddles = read(mb_db)
    code, _, _ = run_cli(capsys, "export", "--db", mb_db, "--format", "json", "-o", str(tmp_path / "g.json"))
    assert code == 0
    nodes = {n["id"]: n for n in json.loads((tmp_path / "g.json").read_text())["nodes"]}
    for m in minima:
        assert nodes[f"m{m.id}"]["ln_prod_eig"] == m.ln_prod_eig
    for s in saddles:
        assert (nodes[f"s{s.id}"]["ln_prod_eig"], nodes[f"s{s.id}"]["unstable_eig"]) == (s.ln_prod_eig, s.unstable_eig)
    code, _, _ = run_cli(capsys, "export", "--db", mb_db, "--format", "csv", "-o", str(tmp_path / "g.csv"))
    rows = {r["id"]: r for r in csv.DictReader(open(tmp_path / "g_nodes.csv"))}
    assert code == 0 and all(float(rows[f"s{s.id}"]["unstable_eig"]) == s.unstable_eig for s in saddles)
    code, _, _ = run_cli(capsys, "export", "--db", mb_db, "--format", "graphml", "-o", str(tmp_path / "g.graphml"))
    import networkx as nx

    g = nx.read_graphml(tmp_path / "g.graphml")
    assert code == 0 and all(g.nodes[f"m{m.id}"]["ln_prod_eig"] == m.ln_prod_eig for m in minima)
