"""Test reports of a run or a campaign, as a self-contained HTML page or a PDF (app.report)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from sqlalchemy import Engine

from app import run_record
from app.api.deps import SessionDep, Viewer
from app.api.errors import AUTHED, CONFLICT, NOT_FOUND, binary_content, conflict, not_found
from app.api.runs import find_run
from app.api.schemas import Id
from app.report import CampaignReport, RunReport, campaign_html, campaign_pdf, run_html, run_pdf
from app.storage import FINAL_STATES, Campaign, Run, read_full_trace, trace_info
from core.metrics import table1_rows
from core.profiles import profile_from_dict

router = APIRouter()
ReportFormat = Literal["html", "pdf"]
FORMAT = Annotated[ReportFormat, Query(description="html (self-contained) or pdf")]
MEDIA = {"html": "text/html; charset=utf-8", "pdf": "application/pdf"}
ANSWERS = AUTHED | NOT_FOUND | CONFLICT | {
    200: {"description": "the report (HTML is text, PDF bytes)", "content": {
        "text/html": {"schema": {"type": "string"}}, **binary_content(["application/pdf"])}}}


def _trace(engine: Engine, run_id: int) -> dict[str, Any] | None:
    try:
        if trace_info(engine, run_id).n_samples == 0:
            return None
    except ValueError:  # no trace stored
        return None
    data = read_full_trace(engine, run_id)
    return {**data.channels, "time": data.time}


def stored_run_report(engine: Engine, run: Run) -> RunReport:
    """The report of a run that has ended, from what is stored."""
    version = run.profile_version
    profile = profile_from_dict(dict(version.spec))
    trace = _trace(engine, run.id)
    events = [{"time": f"{e.run_time:.3f} s" if e.run_time is not None else e.time.isoformat(),
               "kind": e.kind.value, "message": e.message} for e in run.events]
    return RunReport(
        title=f"Run {run.id}: {version.profile.name} v{version.version} on {run.bench.name}",
        verdict=run.verdict, state=run.state.value,
        measurements=(run.metrics or {}).get("measurements") or [],
        table1=table1_rows(trace, profile.stable_window) if trace is not None else [],
        trace=trace, events=events, record=run_record.for_run(run),
        notes=list(run.notes or []), message=run.message, stable_phase=profile.stable_window)


def _answer(body: str | bytes, format: ReportFormat, name: str) -> Response:
    return Response(body, media_type=MEDIA[format],
                    headers={"content-disposition": f'inline; filename="{name}.{format}"'})


@router.get("/runs/{run_id}/report", response_class=Response, tags=["runs"], responses=ANSWERS,
            summary="A run's test report: verdict, measurements, Table 1, plots, record")
def get_run_report(run_id: Id, request: Request, user: Viewer, session: SessionDep,
                   format: FORMAT = "html") -> Response:
    """409 while the run is queued or running (nothing to report yet)."""
    run = find_run(session, run_id)
    if run.state not in FINAL_STATES:
        conflict(f"run {run_id} is {run.state.value}: its report comes when it has ended")
    report = stored_run_report(request.app.state.engine, run)
    body = run_html(report) if format == "html" else run_pdf(report)
    return _answer(body, format, f"run-{run_id}-report")


def campaign_report_of(campaign: Campaign) -> CampaignReport:
    return CampaignReport(
        title=f"Campaign {campaign.id}: {campaign.name}",
        parameters=list(campaign.sweep or {}),
        runs=[{"id": run.id, "parameters": {k: v for k, v in (run.parameters or {}).items()
                                            if k != "hold"},
               "state": run.state.value, "verdict": run.verdict,
               "measurements": (run.metrics or {}).get("measurements") or []}
              for run in campaign.runs])


@router.get("/campaigns/{campaign_id}/report", response_class=Response, tags=["campaigns"],
            responses=ANSWERS,
            summary="A campaign's report: each run's measurements beside the swept parameters")
def get_campaign_report(campaign_id: Id, user: Viewer, session: SessionDep,
                        format: FORMAT = "html") -> Response:
    """Runs that have not ended yet are listed with their state and no measurements."""
    campaign = session.get(Campaign, campaign_id)
    if campaign is None:
        not_found(f"campaign {campaign_id}")
    report = campaign_report_of(campaign)
    body = campaign_html(report) if format == "html" else campaign_pdf(report)
    return _answer(body, format, f"campaign-{campaign_id}-report")
