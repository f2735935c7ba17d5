"""Exceptions raised for invalid input or an unusable database, with the CLI exit status each one means.
Numerical failures are statuses on result objects, never exceptions.

Exit statuses of ``hydra-db`` (README, "Exit codes"): 0 ok; 1 a runtime failure (the database cannot be
opened or holds no run yet, its schema is not this version's); 2 a usage error (a bad value, named with
what is allowed); 75 temporarily unavailable (EX_TEMPFAIL: the database is busy or stayed unreachable past
``--db-retry-s``; try again later). A class states its status in ``exit_status``.
"""

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_TEMPFAIL = 75


class HydraInputError(ValueError):
    """Invalid user input: the message names what was wrong and what is allowed."""

    exit_status = EXIT_USAGE


class HydraRuntimeError(RuntimeError):
    """Valid input, but the work cannot be done against what is there, e.g. a database that holds no run yet."""

    exit_status = EXIT_FAILURE


class DatabaseUnreachable(HydraInputError):
    """The database URL is well formed but no connection could be made (server down, wrong host, wrong
    password). A HydraInputError for the callers that report a bad ``--db`` (the service answers 422), a
    runtime failure for the CLI."""

    exit_status = EXIT_FAILURE


class DatabaseBusy(HydraInputError):
    """The database refuses the work for now (e.g. tasks leased by live workers); the same call may succeed
    later."""

    exit_status = EXIT_TEMPFAIL
