"""A CAN run's bus log: the BLF file its worker recorded (drivers/can/bus_log.py), for CANalyzer,
SavvyCAN, asammdf or python-can and cantools with the bench's DBC."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from sqlalchemy import select

from app.api.deps import SessionDep, Viewer
from app.api.errors import AUTHED, NOT_FOUND, not_found
from app.api.runs import find_run
from app.api.schemas import Id
from app.storage import CanLogChunk

router = APIRouter(tags=["runs"])
BLF = "application/octet-stream"


@router.get(
    "/runs/{run_id}/canlog",
    summary="The run's CAN bus traffic as a BLF file (CAN runs only)",
    responses=AUTHED | NOT_FOUND | {
        200: {"description": "the BLF file",
              "content": {BLF: {"schema": {"type": "string", "format": "binary"}}}}},
    response_class=Response,
)
def get_can_log(run_id: Id, user: Viewer, session: SessionDep) -> Response:
    """404 for an unknown run and for a run without a bus log (not a CAN run, one stored
    before logs were kept, or one whose worker was lost before it sent the log)."""
    find_run(session, run_id)
    pieces = session.scalars(select(CanLogChunk.data).where(CanLogChunk.run_id == run_id)
                             .order_by(CanLogChunk.seq)).all()
    if not pieces:
        not_found(f"CAN log of run {run_id}")
    return Response(b"".join(pieces), media_type=BLF, headers={
        "Content-Disposition": f'attachment; filename="run-{run_id}.blf"'})
