"""`hydra-db climb` end to end: summary table, the --json document, --start, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hydra_db.cli import main
from hydra_db.engine.scales import gradient_tolerance
from hydra_db.params import HSMParams
from hydra_db.systems import get_system


def test_climb_json_document(tmp_path, capsys):
    out = tmp_path / "step.json"
    rc = main(["climb", "--system", "paper24", "--n-strings", "4", "--seed", "3", "-o", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "status" in table and "saddle" in table and "strings reached linked index-1 saddles" in table
    doc = json.loads(out.read_text())
    assert list(doc) == ["system", "params", "method", "minima", "saddles", "strings"]
    assert doc["method"] == "fast" and doc["params"]["n_strings"] == 4
    assert doc["system"]["kind"] == "soft_disks"
    assert len(doc["strings"]) == 4
    for s in doc["strings"]:
        assert set(s) == {"status", "saddle", "steps", "grad_calls", "wall_s"}
    assert doc["saddles"], "no saddle found"
    tolerance = gradient_tolerance(get_system("paper24").potential, HSMParams())  # refine_tol in force units
    for s in doc["saddles"]:
        assert set(s) == {"energy", "coords", "n_negative", "grad_max", "linked", "minima"}
        assert s["n_negative"] == 1 and s["linked"] is True and s["grad_max"] <= tolerance
        assert s["minima"][0] == 0 and 0 < s["minima"][1] < len(doc["minima"])
        assert np.array(s["coords"]).shape == (24, 2)  # full positions, pinned particle 0 included
    m0 = doc["minima"][0]
    assert m0["energy"] == pytest.approx(0.3776258257, abs=1e-9)
    pinned = get_system("paper24").start.reshape(24, 2)[0]
    assert np.allclose(np.array(m0["coords"])[0], pinned)
    used = {s["saddle"] for s in doc["strings"] if s["saddle"] is not None}
    assert used == set(range(len(doc["saddles"])))


def test_climb_with_start_file_on_muller_brown(tmp_path):
    start = tmp_path / "start.json"
    start.write_text(json.dumps([[0.6, 0.05]]))
    proc = subprocess.run(
        [sys.executable, "-m", "hydra_db", "climb", "--system", "muller-brown", "--start", str(start), "--extend",
         "random", "--dist-ext", "0.1", "--n-strings", "6", "--dt", "2e-5", "--json"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)  # with --json the table goes to stderr and stdout is pure JSON
    assert "status" in proc.stderr
    # the start descended to Mueller-Brown minimum B (0.623, 0.028) (Mueller & Brown 1979)
    assert np.allclose(doc["minima"][0]["coords"], [[0.623, 0.028]], atol=1.5e-3)
    # strings from B find saddle S2 (0.212, 0.293)
    assert any(np.allclose(s["coords"], [[0.212, 0.293]], atol=1.5e-3) for s in doc["saddles"])


def test_climb_rejects_bad_start(tmp_path, capsys):
    start = tmp_path / "start.json"
    start.write_text(json.dumps([[0.1, 0.2, 0.3]]))
    assert main(["climb", "--system", "muller-brown", "--start", str(start)]) == 2
    assert "--start" in capsys.readouterr().err
    assert main(["climb", "--system", "muller-brown", "--n-images", "2"]) == 2
    assert "n_images" in capsys.readouterr().err
