"""One vocabulary of string outcomes: every engine status a climb can end with maps to a stored outcome, and every
stored outcome is one the schema documents (issue 12: an `unjammed` climb used to be stored as `not_converged`)."""

from __future__ import annotations

from hydra_db.engine import Status, climb
from hydra_db.params import HSMParams
from hydra_db.systems import random_disks
from hydra_db.vocabulary import CLIMB_OUTCOMES, AttemptOutcome


def test_every_engine_status_but_converged_has_a_stored_outcome():
    assert set(Status.ALL) - {Status.CONVERGED} == set(CLIMB_OUTCOMES)
    assert set(CLIMB_OUTCOMES.values()) <= set(AttemptOutcome)
    # the statuses that are outcomes of their own keep their name
    for status in (Status.UNJAMMED, Status.NOT_STATIONARY, Status.ZERO_MODES, Status.NOT_LINKED):
        assert CLIMB_OUTCOMES[status] == status


def test_an_unjammed_climb_is_stored_as_unjammed():
    from hydra_db.engine import descend

    system = random_disks(n=16, phi=0.3, seed=0)  # far below jamming: the descent ends without overlaps
    relaxed = descend(system.potential, system.start, HSMParams())
    assert relaxed.status == Status.UNJAMMED
    result = climb(system.potential, relaxed.x, HSMParams(), 0)
    assert result.status == Status.UNJAMMED
    assert CLIMB_OUTCOMES[result.status] == "unjammed"
