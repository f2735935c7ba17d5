"""/runs/{run}/saturation and /runs/{run}/barriers, checked against the stored rows read independently."""

from __future__ import annotations

import numpy as np
import pytest
from svc_support import all_rows

from hydra_db.store.models import Edge, StringAttempt


@pytest.mark.parametrize("run_name", ["paper2d", "paper24"])
def test_saturation_counts_distinct_saddles_against_strings(client, runs, store_db, run_name):
    rid = runs[run_name]
    attempts = sorted(all_rows(store_db, StringAttempt, rid), key=lambda a: a.id)
    body = client.get(f"/runs/{rid}/saturation", params={"points": 10_000, "max_minima": 1000}).json()
    assert body["strings"] == len(attempts) > 0
    seen, expected = set(), []
    for a in attempts:
        if a.saddle_id is not None:
            seen.add(a.saddle_id)
        expected.append(len(seen))
    assert body["run"]["saddles"] == expected and body["run"]["strings"] == list(range(1, len(attempts) + 1))
    assert body["distinct_saddles"] == len(seen)
    by_minimum: dict[int, list] = {}
    for a in attempts:
        by_minimum.setdefault(a.minimum_id, []).append(a)
    assert body["total_minima"] == len(by_minimum) == len(body["minima"])
    for curve in body["minima"]:
        own = sorted(by_minimum[curve["minimum_id"]], key=lambda a: a.string_index)
        assert curve["saddles"][-1] == len({a.saddle_id for a in own if a.saddle_id is not None})
        assert all(b >= a for a, b in zip(curve["saddles"], curve["saddles"][1:]))  # a count never falls
    k = 1  # the mean at K=1 is the fraction of minima whose first string reached a saddle
    firsts = [min(v, key=lambda a: a.string_index).saddle_id is not None for v in by_minimum.values()]
    assert body["mean"]["saddles"][k - 1] == pytest.approx(np.mean(firsts))
    assert body["mean_minima"][0] == len(by_minimum)


def test_saturation_thins_the_run_curve_but_keeps_its_ends(client, runs):
    rid = runs["paper2d"]
    full = client.get(f"/runs/{rid}/saturation", params={"points": 10_000}).json()
    thin = client.get(f"/runs/{rid}/saturation", params={"points": 5, "max_minima": 1}).json()
    assert len(thin["run"]["strings"]) <= 5 and len(thin["minima"]) == 1
    assert thin["run"]["strings"][0] == 1 and thin["run"]["strings"][-1] == full["strings"]
    assert thin["run"]["saddles"][-1] == full["run"]["saddles"][-1]


def test_barrier_histogram_counts_every_edge(client, runs, store_db):
    rid = runs["paper2d"]
    barriers = np.array([e.barrier for e in all_rows(store_db, Edge, rid)])
    body = client.get(f"/runs/{rid}/barriers", params={"bins": 7}).json()
    assert body["unit"] == "ε" and body["n"] == len(barriers) == sum(body["counts"])
    assert len(body["counts"]) == 7 and len(body["bin_edges"]) == 8
    assert body["bin_edges"][0] == body["min"] == barriers.min() and body["bin_edges"][-1] == body["max"] == barriers.max()
    assert body["median"] == pytest.approx(float(np.median(barriers)))


@pytest.mark.parametrize("path, params, name", [
    ("saturation", {"points": 1}, "points"), ("saturation", {"max_minima": 0}, "max_minima"),
    ("barriers", {"bins": 0}, "bins"), ("barriers", {"bins": "many"}, "bins"),
])
def test_bad_parameters_are_422_naming_them(client, runs, path, params, name):
    r = client.get(f"/runs/{runs['paper2d']}/{path}", params=params)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == name


def test_unknown_run_is_404(client):
    assert client.get("/runs/999/saturation").status_code == 404
    assert client.get("/runs/999/barriers").status_code == 404
