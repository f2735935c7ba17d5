"""A real stored run for the analysis tests: paper2d explored by the queue worker into a fresh SQLite file."""

from __future__ import annotations

import pytest

from hydra_db.params import HSMParams

# paper2d with the paper's Table 1 parameters, except dist_ext: its basins are ~0.6 across (Fig. 2), and
# 0.3 keeps the initial strings well inside them.
PAPER2D_PARAMS = dict(n_strings=12, dist_ext=0.3)


def build_run(url: str, system_name: str = "paper2d", max_minima: int = 4, seed: int = 0, **params) -> int:
    """Create the run (explore.prepare_run) and work it to completion with one in-process worker."""
    from hydra_db.explore import prepare_run
    from hydra_db.store.db import open_db
    from hydra_db.systems import get_system
    from hydra_db.worker import run_worker

    system = get_system(system_name)
    db = open_db(url, create=True)
    try:
        run_id = prepare_run(db, system, HSMParams(**{**PAPER2D_PARAMS, **params}), seed=seed, max_minima=max_minima)
    finally:
        db.dispose()
    summary = run_worker(url, run_id, poll_s=0.01, idle_timeout_s=30)
    assert summary.stopped_by == "finished", summary
    return run_id


@pytest.fixture(scope="session")
def paper2d_db(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('analysis_db') / 'paper2d.db'}"
    build_run(url)
    return url
