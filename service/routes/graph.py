"""The whole network: streamed export (same content as `hydra-db export`) and the minimax route between two minima."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from .. import routing
from ..deps import ReadDep, RunId, SettingsDep, load_run
from ..export_stream import MEDIA_TYPES, stream_graph
from ..schemas import RouteOut
from .common import READ_RESPONSES

router = APIRouter(tags=["graph"], responses=READ_RESPONSES)

MinimumQuery = Annotated[int, Query(ge=1, le=2**62, description="minimum id")]


@router.get("/runs/{run}/graph", response_class=StreamingResponse,
            responses={200: {"content": {t: {} for t in MEDIA_TYPES.values()},
                             "description": "the graph: minima and saddles as nodes, edges minimum -> saddle"}})
def get_graph(read: ReadDep, run: RunId, settings: SettingsDep,
              format: Annotated[Literal["json", "graphml", "gexf"], Query(description="node-link JSON, GraphML or GEXF")] = "json"):
    """Streamed page by page (one short read transaction per page), in bounded memory; the same content as
    `hydra-db export --format FORMAT`."""
    run_id = read(lambda s: load_run(s, run).id)  # 404 before the stream starts
    body = stream_graph(read.db, run_id, format, settings.page_size)
    filename = f"run{run_id}.{format}"
    return StreamingResponse(body, media_type=MEDIA_TYPES[format],
                             headers={"Content-Disposition": f'attachment; filename="{filename}"'})


@router.get("/runs/{run}/route", response_model=RouteOut)
def get_route(read: ReadDep, run: RunId, source: MinimumQuery, target: MinimumQuery) -> RouteOut:
    """The minimax path from `source` to `target`: of all chains of saddles joining them, the one whose
    highest saddle is lowest (a path in the minimum spanning tree of the minimum-saddle graph weighted by
    saddle energy). Returns the minima and saddles crossed with the forward and backward barriers."""
    run_id = read(lambda s: load_run(s, run).id)
    return routing.minimax_route(read.db, run_id, source, target)
