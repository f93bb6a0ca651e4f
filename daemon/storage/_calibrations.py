"""Calibration records (immutable; payloads in the file store), which one a run starting at a
given time uses (the rule of docs/calibrations.md), and which runs used them."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

from sqlalchemy import or_, select

from ._base import StoreBase, _check_json, _check_name, as_utc, iso
from .errors import AlreadyExists, IntegrityError, InvalidValue, NotFound
from .models import (
    CALIBRATION_KINDS,
    SHARED_CALIBRATION_KINDS,
    Calibration,
    Run,
    RunCalibration,
    utcnow,
)
from .records import CalibrationRecord

# the kinds a run holds one record of, under the kind's own name; the others hold one per item
# (a standard lamp's certificate, a DUT's distribution, a spectroradiometer's certificate)
SINGLE_RECORD_KINDS = ("srdf", "photometer_s_rel", "sphere_t_rel", "camera_intrinsics",
                       "flat_field", "sphere_geometry", "external_aperture",
                       "reference_photometer")
PER_ITEM_SLOT = {"lamp_certificate": "standard_lamp", "intensity_distribution": "distribution",
                 "spectrometer_certificate": "spectrometer_certificate"}


def record_slot(kind: str, name: str, item: str | None) -> str:
    """The name a run's steps look the record up by (``protocols/compute.py``): the kind for
    the single-record kinds, ``standard_lamp.LAMP``, ``distribution.DUT`` and
    ``spectrometer_certificate.INSTRUMENT`` for the others (the item named in the payload,
    else the record's name)."""
    if kind in PER_ITEM_SLOT:
        return f"{PER_ITEM_SLOT[kind]}.{item or name}"
    return kind


class CalibrationsMixin(StoreBase):
    """Calibration records: add, list, get, payload; record and list their use by runs.

    A record of a sphere or its instruments (``STATION_CALIBRATION_KINDS``) belongs to the
    station that stored it; a lamp's (``SHARED_CALIBRATION_KINDS``) is every station's.  Lists
    and the record a run uses see this station's and the shared ones only."""

    def calibration_owner(self, kind: str) -> str:
        """The station a new record of ``kind`` belongs to ("" = shared by every station)."""
        return "" if kind in SHARED_CALIBRATION_KINDS else self.station

    def _visible(self):  # type: ignore[no-untyped-def]
        return or_(Calibration.station == self.station, Calibration.station == "")

    def add_calibration(
        self,
        kind: str,
        name: str,
        *,
        payload: bytes,
        provenance: dict[str, Any],
        valid_from: dt.datetime,
        valid_until: dt.datetime | None = None,
        summary: dict[str, Any] | None = None,
    ) -> CalibrationRecord:
        if kind not in CALIBRATION_KINDS:
            raise InvalidValue(
                f"kind {kind!r} is unknown; use one of {', '.join(CALIBRATION_KINDS)}"
            )
        _check_name(name, "name")
        _check_json(provenance, "provenance")
        _check_json(summary or {}, "summary")
        if valid_until is not None and as_utc(valid_until) <= as_utc(valid_from):  # type: ignore[operator]
            raise InvalidValue("valid_until must be later than valid_from; check the dates")
        sha = self.files.put(payload)
        owner = self.calibration_owner(kind)
        with self._write() as s:
            if s.scalar(
                select(Calibration.id).where(Calibration.kind == kind, Calibration.name == name,
                                             Calibration.station == owner)
            ):
                raise AlreadyExists(
                    f"a {kind} calibration named {name!r} exists already; calibration records "
                    "are immutable, upload the new one under a new name"
                )
            cal = Calibration(
                kind=kind,
                name=name,
                provenance=provenance,
                valid_from=valid_from,
                valid_until=valid_until,
                payload_sha256=sha,
                summary=summary or {},
                created_at=utcnow(),
                station=owner,
            )
            s.add(cal)
            s.flush()
            out = self._cal_dict(cal)
            self._event(s, "calibration", {"action": "added", "calibration": out.as_dict()},
                        None)
            return out

    def list_calibrations(
        self, kind: str | None = None, *, valid_at: dt.datetime | None = None
    ) -> list[CalibrationRecord]:
        with self._read() as s:
            q = (select(Calibration).where(self._visible())
                 .order_by(Calibration.valid_from.desc(), Calibration.id.desc()))
            if kind is not None:
                q = q.where(Calibration.kind == kind)
            rows = list(s.scalars(q))
        if valid_at is not None:
            at = as_utc(valid_at)
            rows = [
                c
                for c in rows
                if as_utc(c.valid_from) <= at
                and (c.valid_until is None or at < as_utc(c.valid_until))
            ]
        return [self._cal_dict(c) for c in rows]

    def calibration_history(self, kind: str | None = None, *, at: dt.datetime
                            ) -> list[dict[str, Any]]:
        """Every record (of ``kind``), newest first, each with its ``slot``, ``current`` (the
        one a run starting at ``at`` uses), ``superseded_by`` (the id of the next newer record
        of its slot that has begun by ``at``, else None) and ``expired`` (at ``at``)."""
        rows = self._slotted()
        at = as_utc(at)  # type: ignore[assignment]
        current = {r["slot"]: r["id"] for r in self._current(rows, at).values()}
        by_slot: dict[str, list[dict[str, Any]]] = {}
        for r in rows:  # oldest first
            by_slot.setdefault(r["slot"], []).append(r)
        out = []
        for r in rows:
            later = [x for x in by_slot[r["slot"]] if _order(x) > _order(r) and _begun(x, at)]
            out.append({**r["record"], "slot": r["slot"],
                        "current": current.get(r["slot"]) == r["id"],
                        "superseded_by": later[0]["id"] if later else None,
                        "expired": _expired(r, at)})
        out.reverse()
        return [c for c in out if kind is None or c["kind"] == kind]

    def resolve_calibrations(self, at: dt.datetime) -> dict[str, dict[str, Any]]:
        """slot -> what the store says a run starting at ``at`` uses there: ``{"record": …}``
        (the newest record of the slot valid at ``at``), or ``{"expired": …}`` (records of the
        slot have begun but every one has expired: the one that expired last).  Slots the store
        has no begun record of are absent: the station file's record stands there."""
        rows = self._slotted()
        at = as_utc(at)  # type: ignore[assignment]
        out: dict[str, dict[str, Any]] = {
            slot: {"record": r["record"]} for slot, r in self._current(rows, at).items()}
        for r in rows:
            if r["slot"] in out or not _begun(r, at):
                continue
            lapsed = [x for x in rows if x["slot"] == r["slot"] and _begun(x, at)]
            last = max(lapsed, key=lambda x: (x["valid_until"], x["id"]))
            out[r["slot"]] = {"expired": last["record"]}
        return out

    def _slotted(self) -> list[dict[str, Any]]:
        """Every record with its slot and dates, oldest first by (valid_from, id)."""
        with self._read() as s:
            cals = list(s.scalars(select(Calibration).where(self._visible())
                                  .order_by(Calibration.valid_from, Calibration.id)))
        out = []
        for c in cals:
            item = None
            if c.kind == "lamp_certificate":
                item = (c.summary or {}).get("lamp")
            elif c.kind == "spectrometer_certificate":
                item = (c.summary or {}).get("instrument")
            elif c.kind == "intensity_distribution":
                item = (c.summary or {}).get("lamp") or self._payload_item(c.payload_sha256)
            out.append({"id": c.id, "slot": record_slot(c.kind, c.name, item),
                        "valid_from": as_utc(c.valid_from), "valid_until": as_utc(c.valid_until),
                        "record": self._cal_dict(c)})
        return out

    def _payload_item(self, sha: str) -> str | None:
        try:
            lamp = json.loads(self.files.get(sha)).get("lamp")
        except (NotFound, IntegrityError, OSError, ValueError, AttributeError):
            return None  # the record's name stands for the lamp
        return lamp if isinstance(lamp, str) and lamp else None

    @staticmethod
    def _current(rows: list[dict[str, Any]], at: dt.datetime) -> dict[str, dict[str, Any]]:
        best: dict[str, dict[str, Any]] = {}
        for r in rows:  # oldest first: a later valid one replaces an earlier
            if _begun(r, at) and not _expired(r, at):
                best[r["slot"]] = r
        return best

    def get_calibration(self, calibration_id: int) -> CalibrationRecord:
        with self._read() as s:
            cal = s.get(Calibration, calibration_id)
            if cal is None:
                raise NotFound(f"calibration id {calibration_id} does not exist")
            return self._cal_dict(cal)

    def calibration_payload(self, calibration_id: int) -> bytes:
        return self.files.get(self.get_calibration(calibration_id).payload_sha256)

    @staticmethod
    def _cal_dict(c: Calibration) -> CalibrationRecord:
        return CalibrationRecord(
            id=c.id,
            kind=c.kind,
            name=c.name,
            provenance=c.provenance,
            valid_from=iso(c.valid_from),
            valid_until=iso(c.valid_until),
            payload_sha256=c.payload_sha256,
            summary=c.summary,
            created_at=iso(c.created_at),
            station=c.station or None,
        )

    def record_calibration_use(self, run_id: str, calibration_id: int) -> None:
        with self._write() as s:
            if s.get(Run, run_id) is None:
                raise NotFound(f"run {run_id!r} does not exist")
            cal = s.get(Calibration, calibration_id)
            if cal is None:
                raise NotFound(f"calibration id {calibration_id} does not exist")
            if cal.station not in ("", self.station):
                raise InvalidValue(
                    f"calibration id {calibration_id} ({cal.kind} {cal.name!r}) describes station "
                    f"{cal.station!r}'s sphere; a run of station {self.station!r} uses only its "
                    "own records and the shared ones — upload one for this station"
                )
            if s.get(RunCalibration, (run_id, calibration_id)) is None:
                s.add(RunCalibration(run_id=run_id, calibration_id=calibration_id))

    def calibrations_used(self, run_id: str) -> list[CalibrationRecord]:
        with self._read() as s:
            ids = list(
                s.scalars(
                    select(RunCalibration.calibration_id).where(RunCalibration.run_id == run_id)
                )
            )
        return [self.get_calibration(i) for i in sorted(ids)]


def _order(r: dict[str, Any]) -> tuple[dt.datetime, int]:
    return (r["valid_from"], r["id"])


def _begun(r: dict[str, Any], at: dt.datetime) -> bool:
    return bool(r["valid_from"] <= at)


def _expired(r: dict[str, Any], at: dt.datetime) -> bool:
    return r["valid_until"] is not None and bool(r["valid_until"] <= at)
