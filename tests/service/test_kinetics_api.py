"""GET /runs/{id}/kinetics: the CLI's numbers, clean 422s for bad input, recomputed when the network grows."""

from __future__ import annotations

import json

import pytest


def _ends(store_db, run_id):
    from hydra_db.store.harmonic import read_network

    minima, _ = read_network(store_db, run_id)
    order = sorted(minima, key=lambda m: m.energy)
    return order[0].id, order[-1].id


def test_kinetics_route_gives_the_cli_numbers(client, runs, store_db, db_url, capsys):
    from hydra_db.cli import main

    rid = runs["paper2d"]
    a, b = _ends(store_db, rid)
    r = client.get(f"/runs/{rid}/kinetics", params={"temperature": 0.5, "from": str(a), "to": str(b), "model": "overdamped"})
    assert r.status_code == 200, r.text
    got = r.json()
    assert main(["kinetics", "--db", db_url, "--run", str(rid), "--temperature", "0.5", "--from", str(a), "--to", str(b),
                 "--model", "overdamped", "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    version = got.pop("network_version")
    assert got == cli
    assert version[0] == cli["n_minima_stored"]


@pytest.mark.parametrize("params, name", [
    ({"temperature": 0}, "temperature"), ({"temperature": -2}, "temperature"), ({"temperature": "nan"}, "temperature"),
    ({"from": ","}, "from"), ({"to": "1,x"}, "to"), ({"model": "fast"}, "model"),
])
def test_malformed_kinetics_requests_are_422_naming_the_parameter(client, runs, store_db, params, name):
    """Refused by the schema itself (so a request the schema admits is one the service parses)."""
    rid = runs["paper2d"]
    a, b = _ends(store_db, rid)
    r = client.get(f"/runs/{rid}/kinetics", params={"temperature": 0.5, "from": str(a), "to": str(b), **params})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", name]


def test_what_the_network_cannot_answer_is_404_or_409_with_the_cli_message(client, runs, store_db):
    rid = runs["paper2d"]
    a, b = _ends(store_db, rid)
    r = client.get(f"/runs/{rid}/kinetics", params={"temperature": 0.5, "from": str(a), "to": "999999"})
    assert r.status_code == 404 and r.json()["detail"].startswith("to: 999999 is not a minimum of this run")
    r = client.get(f"/runs/{rid}/kinetics", params={"temperature": 1, "from": f"{a}, {b}", "to": str(a)})
    assert r.status_code == 409 and "overlap" in r.json()["detail"]
    assert client.get("/runs/9999/kinetics", params={"temperature": 1, "from": "1", "to": "2"}).status_code == 404


def test_kinetics_is_recomputed_when_the_network_grows(runs, store_db, db_copy):
    """A new minimum joined to the start by a new saddle (as a worker would commit them) changes the answer at
    once: it is a trap 0.5 below the start behind a barrier of 0.3, so the passage takes longer."""
    from fastapi.testclient import TestClient

    from hydra_db.store import open_db
    from hydra_db.store.models import Edge, Minimum, Saddle
    from hydra_db_service import ServiceSettings, create_app

    rid = runs["paper2d"]
    a, b = _ends(store_db, rid)
    query = {"temperature": 0.5, "from": str(a), "to": str(b)}
    with TestClient(create_app(ServiceSettings(db_url=db_copy))) as c:
        first = c.get(f"/runs/{rid}/kinetics", params=query).json()
        assert c.get(f"/runs/{rid}/kinetics", params=query).json() == first  # cached: same version
        db = open_db(db_copy)
        try:
            def grow(s):
                src = s.get(Minimum, a)
                m = Minimum(run_id=rid, energy=src.energy - 0.5, coords=src.coords, n_particles=1, dim=2, content_key=77,
                            contact_hash="x", ln_prod_eig=src.ln_prod_eig, n_zero=0)
                sad = Saddle(run_id=rid, energy=src.energy + 0.3, coords=src.coords, n_particles=1, dim=2, contact_hash="y",
                             ln_prod_eig=src.ln_prod_eig - 1.0, unstable_eig=-2.0, n_zero=0, descent_state="done")
                s.add_all([m, sad])
                s.flush()
                s.add_all([Edge(run_id=rid, minimum_id=a, saddle_id=sad.id, barrier=0.3),
                           Edge(run_id=rid, minimum_id=m.id, saddle_id=sad.id, barrier=0.8)])
                return m.id
            new_id = db.write(grow)
        finally:
            db.dispose()
        second = c.get(f"/runs/{rid}/kinetics", params=query).json()
    assert second["n_minima"] == first["n_minima"] + 1 and str(new_id) in second["committor"]
    assert second["network_version"][0] == first["network_version"][0] + 1
    assert second["mfpt"] > 1.01 * first["mfpt"]
