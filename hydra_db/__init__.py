"""hydra-db: the Hydra String Method with a database of minima, saddles and minimum-energy paths."""

__version__ = "0.1.0"


def open(url=None):  # noqa: A001 - `hydra_db.open(url)`, as the Python API is documented
    """Open a stored exploration read-only: a :class:`hydra_db.api.Network` (see docs/python-api.md).
    ``url``: a SQLAlchemy URL; default ``$HYDRA_DB_URL``."""
    from .api import open as open_network

    return open_network(url)
