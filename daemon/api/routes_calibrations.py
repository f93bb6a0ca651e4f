"""Calibration records: list, read and upload per kind (the payload checks live in
:mod:`.calibrations`)."""

import datetime as dt
import json
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from pydantic import Field

from ..reports.imports import FILE_KINDS, MEDIA_TYPES, FileImportError, payload_from_file
from ..sequencer.recompute import recompute
from ..sequencer.records import canonical, record_source, sha256, station_kind
from ..storage import CALIBRATION_KINDS, SHARED_CALIBRATION_KINDS
from .calibrations import CalibrationInvalid, validate_payload
from .deps import API, INT64_MAX, Admin, Kind, Operator, RunId, ServiceDep, StoreDep, Viewer
from .models import CalibrationDetail, CalibrationIn, CalibrationOut, RunResult, Strict
from .problems import Problem
from .problems import problem_responses as R

router = APIRouter(prefix=API, tags=["inventory"])


def _kind(kind: str) -> str:
    if kind not in CALIBRATION_KINDS:
        raise Problem(
            404,
            "not-found",
            "No such calibration kind",
            f"{kind!r} is not a calibration kind; use one of {', '.join(CALIBRATION_KINDS)}",
        )
    return kind


@router.get(
    "/calibrations/{kind}",
    response_model=list[CalibrationOut],
    responses=R(401, 403, 404),
)
def list_calibrations(
    kind: Kind, _: Viewer, store: StoreDep, service: ServiceDep,
    valid_now: Annotated[bool, Query()] = False
) -> list[dict[str, Any]]:
    """Every record of the kind, newest first, superseded ones too: each with ``slot`` (what a
    run looks it up by), ``source`` (``upload``, ``run:ID``, or ``station`` for a record the
    station file names, which has no id), ``superseded_by`` (the newer record that took its
    place), ``expired`` and ``current`` (the one a run starting now uses; docs/calibrations.md).
    The station file's records come last.  ``valid_now`` keeps only records within their
    validity now."""
    now = dt.datetime.now(dt.UTC)
    rows = [{**c, "source": record_source(c)}
            for c in store.calibration_history(_kind(kind), at=now)]
    if valid_now:
        valid = {c["id"] for c in store.list_calibrations(kind, valid_at=now)}
        rows = [c for c in rows if c["id"] in valid]
    station = getattr(getattr(service.executor, "station", None), "calibrations", None)
    if isinstance(station, dict):
        rows.extend(_station_rows(kind, station, store, now, valid_now))
    return rows


def _station_rows(kind: str, records: dict[str, dict[str, Any]], store: Any,
                  now: dt.datetime, valid_now: bool) -> list[dict[str, Any]]:
    """The station file's records of ``kind`` as the listing shows them: current where the
    store has no record begun in their slot (the rule runs follow), else superseded by the
    store's."""
    resolved = store.resolve_calibrations(now)
    out = []
    for slot, rec in records.items():
        if station_kind(slot, rec) != kind:
            continue
        until = rec.get("valid_until")
        expired = bool(until) and _after(now, str(until))
        if valid_now and (expired or _after(str(rec.get("valid_from") or ""), now)):
            continue
        newer = resolved.get(slot, {})
        holder = newer.get("record") or newer.get("expired")
        out.append({
            "id": None, "kind": kind, "name": slot, "slot": slot, "source": "station",
            "provenance": rec.get("provenance") or {"source": "station file"},
            "valid_from": str(rec.get("valid_from") or ""), "valid_until": until,
            "payload_sha256": sha256(canonical(rec)), "summary": {}, "created_at": None,
            "station": None if kind in SHARED_CALIBRATION_KINDS else store.station,
            "current": holder is None,
            "superseded_by": holder["id"] if holder else None, "expired": expired,
        })
    return out


def _after(a: dt.datetime | str, b: dt.datetime | str) -> bool:
    """a > b for ISO 8601 strings or datetimes; a string that does not parse is never after."""
    def t(x: dt.datetime | str) -> dt.datetime | None:
        if isinstance(x, dt.datetime):
            return x
        try:
            v = dt.datetime.fromisoformat(x.replace("Z", "+00:00"))
        except ValueError:
            return None
        return v if v.tzinfo else v.replace(tzinfo=dt.UTC)
    ta, tb = t(a), t(b)
    return ta is not None and tb is not None and ta > tb


@router.get(
    "/calibrations/{kind}/{calibration_id}",
    response_model=CalibrationDetail,
    responses=R(401, 403, 404),
)
def get_calibration(
    kind: Kind,
    calibration_id: Annotated[int, Path(ge=1, le=INT64_MAX)],
    _: Viewer,
    store: StoreDep,
) -> dict[str, Any]:
    rec = store.get_calibration(calibration_id)
    if rec["kind"] != _kind(kind):
        raise Problem(
            404,
            "not-found",
            "Not found",
            f"calibration {calibration_id} is a {rec['kind']}, not a {kind}",
        )
    return {**rec, "payload": json.loads(store.calibration_payload(calibration_id))}


IMPORT_PARAMETERS = {
    "name": "record name (default: the file name)",
    "source": "provenance.source (default: 'imported file NAME')",
    "filename": "the file's name (its suffix .ies/.ldt/.csv says the format)",
    "format": "ies, ldt or csv (default: from filename, else the content)",
    "valid_from": "ISO 8601 (default: now)",
    "valid_until": "ISO 8601 (default: open)",
    "lamp": "lamp_certificate: the standard lamp the file is for",
    "current_a": "lamp_certificate: certified current, A",
    "flux_lm": "lamp_certificate: certified flux, lm (default: the file's, if absolute)",
    "u_k2_lm": "lamp_certificate: expanded uncertainty of the flux (k = 2), lm",
    "voltage_v": "lamp_certificate: certified voltage, V",
    "value_column": "csv: the value column's header name or index",
}


class _FileImport(Exception):
    """Raised on the route when the file made no record (after authentication)."""

    def __init__(self, error: FileImportError):
        self.error = error


class FileOrJsonRoute(APIRoute):
    """``POST /calibrations/{kind}`` takes the JSON record, or a photometric/spectral file
    (``text/plain``, ``text/csv``, ``application/octet-stream``): the file is read
    (``reports.imports``) into the JSON record, which then takes the upload's own path —
    authentication, the payload checks per kind, storage.  A file that cannot be read is
    reported after authentication, as a 422 naming the line and field."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
            if ctype not in MEDIA_TYPES:
                return await handler(request)
            data = await request.body()
            q = dict(request.query_params)
            kind = request.path_params.get("kind", "")
            filename = q.get("filename") or None
            try:
                payload = payload_from_file(kind, data, q.get("format"), filename, q)
                failed = None
            except FileImportError as exc:
                payload, failed = {}, exc
            except ValueError as exc:  # PhotometricFileError: names line and field
                payload = {}
                failed = FileImportError(str(exc), getattr(exc, "field", "file"),
                                         getattr(exc, "line", None))
            fmt = payload.get("source_format") or q.get("format") or "file"
            source = q.get("source") or f"imported file {filename or ''}".strip()
            doc = {
                "name": q.get("name") or (filename or f"{kind}-import").rsplit("/", 1)[-1],
                "provenance": {"source": source, "method": f"file import ({fmt})"},
                "valid_from": q.get("valid_from") or dt.datetime.now(dt.UTC).isoformat(),
                "payload": payload,
            }
            if q.get("valid_until"):
                doc["valid_until"] = q["valid_until"]
            body = json.dumps(doc).encode()
            request.scope["spherelab.file_import_error"] = failed
            headers = [(k, v) for k, v in request.scope["headers"]
                       if k not in (b"content-type", b"content-length")]
            headers += [(b"content-type", b"application/json"),
                        (b"content-length", str(len(body)).encode())]
            scope = {**request.scope, "headers": headers}

            async def receive() -> dict[str, Any]:
                return {"type": "http.request", "body": body, "more_body": False}

            return await handler(Request(scope, receive))

        return route


files_router = APIRouter(prefix=API, tags=["inventory"], route_class=FileOrJsonRoute)


@files_router.post(
    "/calibrations/{kind}",
    status_code=201,
    response_model=CalibrationOut,
    responses=R(401, 403, 404, 409, 413, 422),
    openapi_extra={
        "requestBody": {"content": {
            m: {"schema": {"type": "string", "format": "binary"}}
            for m in ("text/plain", "text/csv", "application/octet-stream")}},
        "parameters": [{"name": n, "in": "query", "required": False,
                        "description": f"file uploads only: {d}",
                        "schema": {"type": "string", "maxLength": 500}}
                       for n, d in IMPORT_PARAMETERS.items()],
    },
)
def add_calibration(kind: Kind, body: CalibrationIn, _: Admin, store: StoreDep,
                    request: Request) -> dict[str, Any]:
    """Upload a record: the JSON record, or a file — IES LM-63 (2002, 2019) or EULUMDAT
    (.ldt) as ``intensity_distribution`` or ``lamp_certificate`` (the standard lamp's
    relative intensity; ``lamp``, ``current_a``, ``u_k2_lm`` as query parameters), a spectral
    CSV as ``photometer_s_rel``, ``sphere_t_rel`` or ``spectrometer_certificate`` — with the
    query parameters listed (name, validity, source).  The payload is checked per kind
    (shapes, grids, units, ranges) and stored in the content-addressed file store; the record
    is immutable."""
    kind = _kind(kind)
    failed = request.scope.get("spherelab.file_import_error")
    if failed is not None:
        where = f"line {failed.line}" if failed.line is not None else failed.field
        raise Problem(
            422,
            "invalid-calibration-file",
            "Invalid calibration file",
            str(failed),
            invalid_params=[{"name": failed.field, "reason": str(failed),
                             **({"line": failed.line} if failed.line is not None else {})}],
            where=where,
            file_kinds={k: list(v) for k, v in FILE_KINDS.items()},
        )
    if "run" in (body.provenance.model_extra or {}):
        raise Problem(
            422,
            "invalid-calibration",
            "Invalid calibration record",
            "provenance.run is set by the daemon on the records a run produces; an upload "
            "cannot claim it — name the run in provenance.source instead",
            invalid_params=[{"name": "provenance.run", "reason": "reserved for the daemon"}],
        )
    try:
        summary = validate_payload(kind, body.payload)
    except CalibrationInvalid as exc:
        raise Problem(
            422,
            "invalid-calibration",
            "Invalid calibration record",
            str(exc),
            invalid_params=[{"name": n, "reason": r} for n, r in exc.problems],
        ) from None
    payload = json.dumps(body.payload, sort_keys=True, separators=(",", ":")).encode()
    return store.add_calibration(
        kind,
        body.name,
        payload=payload,
        provenance=body.provenance.model_dump(exclude_none=True),
        valid_from=body.valid_from,
        valid_until=body.valid_until,
        summary=summary,
    )


class RecomputeIn(Strict):
    records: dict[str, Annotated[int, Field(ge=1, le=INT64_MAX)]] = Field(
        description="record id per slot (srdf, standard_lamp.std_1, …) or kind",
        examples=[{"srdf": 7}],
    )


@router.post(
    "/runs/{run_id}/recompute",
    response_model=RunResult,
    responses=R(401, 403, 404, 422),
    tags=["runs"],
)
def recompute_run(run_id: RunId, body: RecomputeIn, _: Operator, store: StoreDep
                  ) -> JSONResponse:
    """Recompute a completed run's result from its journal with other calibration records
    (the others as the run journaled them), without the instruments: a new result version;
    the previous ones stay readable with ``GET /runs/{id}/result?version=N``."""
    result = recompute(store, run_id, dict(body.records))
    return JSONResponse(jsonable_encoder({"id": run_id, **result}))
