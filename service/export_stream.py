"""The run's graph over HTTP: the pieces ``hydra_db.store.export`` writes (node-link JSON, GraphML or GEXF,
in bounded memory, one short read transaction per page), joined into ~64 kB chunks. ``hydra-db export``
writes the same pieces to a file, so the download and the file are byte for byte the same."""

from __future__ import annotations

from typing import Iterator

from hydra_db.store import export as store_export

MEDIA_TYPES = {"json": "application/json", "graphml": "application/graphml+xml", "gexf": "application/gexf+xml"}
STREAM_FORMATS = store_export.STREAM_FORMATS
CHUNK_CHARS = 1 << 16


def _buffered(pieces: Iterator[str]) -> Iterator[bytes]:
    """Join small pieces into ~64 kB chunks: fewer, larger writes to the socket."""
    buf: list[str] = []
    size = 0
    for piece in pieces:
        buf.append(piece)
        size += len(piece)
        if size >= CHUNK_CHARS:
            yield "".join(buf).encode()
            buf, size = [], 0
    if buf:
        yield "".join(buf).encode()


def stream_graph(db, run_id: int, fmt: str, page: int) -> Iterator[bytes]:
    """The graph of run ``run_id`` in ``fmt`` as byte chunks (an unknown run or format raises at once)."""
    return _buffered(store_export.graph_pieces(db, run_id, fmt, page))
