"""The conventional CLI on a stored paper2d run: `minima | saddles | path` listings checked against the
Python API, `--json` on every command, exit statuses, HYDRA_DB_URL, help text, progress bars."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import sqlite3

import pytest
from sqlalchemy.exc import OperationalError

import hydra_db
from hydra_db.cli import build_parser, exit_status, main
from hydra_db.errors import EXIT_FAILURE, EXIT_TEMPFAIL, EXIT_USAGE
from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.outage import DatabaseUnavailable


def run_json(capsys, *argv):
    assert main([str(a) for a in argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_minima_listing_agrees_with_the_api(paper2d_db, capsys):
    doc = run_json(capsys, "minima", "--db", paper2d_db, "--sort=-energy", "--limit", "3", "--format", "json")
    with hydra_db.open(paper2d_db) as net:
        expected = net.minima(order_by="-energy", limit=3, with_coords=False)
        total = len(net.minima(with_coords=False))
    assert [r["node"] for r in doc["rows"]] == [m.node for m in expected]
    assert [r["energy"] for r in doc["rows"]] == [m.energy for m in expected]
    assert doc["total"] == total and doc["run_id"] == 1
    assert run_json(capsys, "minima", "--db", paper2d_db, "--sort=-energy", "--limit", "3", "--json") == doc


def test_saddles_where_and_csv(paper2d_db, capsys):
    with hydra_db.open(paper2d_db) as net:
        barriers = sorted(s.barrier for s in net.saddles() if s.barrier is not None)
    cut = barriers[len(barriers) // 2]
    assert main(["saddles", "--db", paper2d_db, "--where", f"barrier<={cut!r} and n_negative=1", "--format", "csv",
                 "--limit", "0", "--coords"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert rows and all(float(r["barrier"]) <= cut and r["n_negative"] == "1" for r in rows)
    assert len(rows) == sum(1 for b in barriers if b <= cut)
    assert all(len(json.loads(r["coords"])) == 1 for r in rows)  # paper2d: one particle in 2-D


def test_table_reports_how_many_rows_it_left_out(paper2d_db, capsys):
    assert main(["minima", "--db", paper2d_db, "--limit", "1"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0].split()[:3] == ["id", "node", "energy"] and len(out.splitlines()) == 2
    assert "1 of" in err and "--limit 0 for all" in err and "ε" in err


def test_path_command_matches_the_api(paper2d_db, capsys):
    with hydra_db.open(paper2d_db) as net:
        saddle = net.saddles(order_by="barrier", limit=1)[0]
        mep = net.path(saddle.id)
    doc = run_json(capsys, "path", saddle.id, "--db", paper2d_db, "--json")
    assert doc["saddle_id"] == saddle.id and doc["minimum_ids"] == mep.minimum_ids
    assert [i["energy"] for i in doc["images"]] == mep.energies.tolist()
    assert doc["images"][doc["saddle_index"]]["energy"] == saddle.energy
    assert main(["path", str(saddle.id), "--db", paper2d_db]) == 0
    assert "saddle" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["minima", "--where", "coords<1"], "unknown column 'coords' for minima"),
    (["minima", "--where", "energy<0.4; DROP TABLE minima"], "cannot read"),
    (["saddles", "--sort", "depth"], "--sort: unknown column 'depth' for saddles"),
    (["minima", "--json", "--format", "csv"], "--json and --format csv exclude each other"),
    (["path", "999999"], "no stored path through saddle 999999"),
    (["minima", "--run", "9"], "no run 9"),
])
def test_bad_values_exit_2_naming_them(paper2d_db, capsys, argv, message):
    assert main([*argv, "--db", paper2d_db]) == EXIT_USAGE
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["minima", "--limit", "-1"], ["path", "0"], ["saddles", "--format", "xml"]])
def test_malformed_flags_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == EXIT_USAGE
    assert argv[1] in capsys.readouterr().err or argv[2] in capsys.readouterr().err


def test_no_run_and_no_database_are_runtime_failures(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    assert main(["init", "--db", url]) == 0
    capsys.readouterr()
    for argv in (["minima"], ["export", "-o", str(tmp_path / "x.json")], ["worker"], ["plot", "network", "--out", str(tmp_path)],
                 ["analyze", "pairwise", "--out", str(tmp_path), "--no-progress"]):
        assert main([*argv, "--db", url]) == EXIT_FAILURE, argv
        assert "no run" in capsys.readouterr().err
    assert main(["status", "--db", f"sqlite:///{tmp_path / 'missing.db'}"]) == EXIT_FAILURE
    assert "does not exist" in capsys.readouterr().err


def test_exit_statuses_of_database_errors():
    locked = OperationalError("SELECT 1", {}, sqlite3.OperationalError("database is locked"))
    assert exit_status(locked) == EXIT_TEMPFAIL
    assert exit_status(DatabaseUnavailable("gone for 600 s")) == EXIT_TEMPFAIL
    assert exit_status(OperationalError("SELECT 1", {}, sqlite3.OperationalError("no such table: minima"))) == EXIT_FAILURE
    assert exit_status(ZeroDivisionError()) is None  # a bug keeps its traceback


def test_hydra_db_url_is_the_default_of_every_db_flag(paper2d_db, monkeypatch, capsys):
    monkeypatch.setenv("HYDRA_DB_URL", paper2d_db)
    assert run_json(capsys, "minima", "--json")["run_id"] == 1
    assert run_json(capsys, "status", "--json")[0]["run_id"] == 1
    parser = build_parser()
    for argv in (["status"], ["explore"], ["worker"], ["export", "-o", "x"], ["db", "current"], ["serve"],
                 ["plot", "network"], ["analyze", "pairwise"]):
        assert parser.parse_args(argv).db == paper2d_db, argv


def _leaf_parsers(parser, path=()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(path), parser
        return
    for name, sub in subs[0].choices.items():
        yield from _leaf_parsers(sub, (*path, name))


def test_every_option_has_help_and_every_command_has_json():
    leaves = dict(_leaf_parsers(build_parser()))
    assert {"minima", "saddles", "path", "status", "climb", "db current", "plot path"} <= set(leaves)
    for name, parser in leaves.items():
        for action in parser._actions:
            assert action.help, f"{name} {action.option_strings or action.dest} has no help"
        assert any("--json" in a.option_strings for a in parser._actions), f"{name} has no --json"


def test_hsm_flags_take_their_help_from_the_params_metadata():
    parser = dict(_leaf_parsers(build_parser()))["explore"]
    flags = {a.dest: a for a in parser._actions}
    for spec in dataclasses.fields(HSMParams):
        action = flags.get(f"hsm_{spec.name}")
        if action is None:
            continue  # not a flag (paper_grad_scale, energy_cap, extra)
        assert action.help.startswith(spec.metadata["help"])
    assert "(default 24)" in flags["hsm_n_strings"].help


@pytest.mark.parametrize("argv, key", [
    (["db", "current"], "schema_version"),
    (["plot", "disconnectivity", "--out", "{tmp}"], "files"),
    (["export", "--format", "csv", "-o", "{tmp}/net.csv"], "files"),
    (["analyze", "pairwise", "--out", "{tmp}", "--no-progress"], "suggested"),
])
def test_json_reports_of_other_commands(paper2d_db, tmp_path, capsys, argv, key):
    doc = run_json(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv], "--db", paper2d_db, "--json")
    assert key in doc


def test_climb_json_goes_to_stdout_and_o_to_a_file(tmp_path, capsys):
    out = tmp_path / "step.json"
    doc = run_json(capsys, "climb", "--system", "paper2d", "--n-strings", "2", "--dist-ext", "0.3", "--json",
                   "-o", out)
    assert doc == json.loads(out.read_text()) and len(doc["strings"]) == 2


def test_init_json(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'new.db'}"
    doc = run_json(capsys, "init", "--db", url, "--json")
    assert doc["url"].endswith("new.db") and doc["schema_version"] >= 3
    open_db(url).dispose()


def test_progress_bars_only_on_a_terminal(monkeypatch):
    from hydra_db.progress import progress_bar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr("sys.stdout", io.StringIO())
    assert progress_bar(3, "x").disable
    monkeypatch.setattr("sys.stdout", Terminal())
    bar = progress_bar(3, "x")
    assert not bar.disable
    bar.close()
    assert progress_bar(3, "x", enabled=False).disable
