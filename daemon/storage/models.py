"""The database schema (SQLAlchemy 2 declarative).  Decision 0004 explains the choices.

The heart is the run journal: the sequencer appends every reading, step start/end and computed
value as one row, committed before its next action, so a crash leaves a journal that says
exactly how far a run got.  ``events`` is the ordered log the SSE endpoint replays
(Last-Event-ID); it is written in the same transaction as the change it announces.

Changing a table here means a new Alembic revision in ``daemon/migrations/versions``.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# SQLite only auto-increments an INTEGER PRIMARY KEY; BigInteger elsewhere.
BigIntPK = BigInteger().with_variant(Integer(), "sqlite")

RUN_STATES = (
    "queued",
    "running",
    "paused",
    "awaiting_operator",
    "completed",
    "failed",
    "aborted",
    "interrupted",
    # a run brought in from another installation's export: history, never executed here
    "imported",
)
TERMINAL_STATES = frozenset({"completed", "failed", "aborted", "imported"})

ROLES = ("viewer", "operator", "admin")

CALIBRATION_KINDS = (
    "srdf",
    "photometer_s_rel",
    "sphere_t_rel",
    "camera_intrinsics",
    "flat_field",
    "lamp_certificate",
    "spectrometer_certificate",  # maker's responsivity of a spectroradiometer (station file)
    "intensity_distribution",  # a lamp's relative distribution (goniophotometer), for ks
    "sphere_geometry",  # the sphere's drawing: radius, baffles, holder, ports (fisheye method)
    "external_aperture",  # absolute method: aperture area (certificate), ka and β (characterised)
    "reference_photometer",  # absolute method: the illuminance head's certificate (A/lx, s_rel)
)

JOURNAL_KINDS = ("reading", "computed", "note")

# Stations (revision 0004): records of a sphere and its instruments belong to the station that
# holds them; a standard lamp's own records travel with the lamp and are shared by every station
STATION_CALIBRATION_KINDS = (
    "srdf",
    "photometer_s_rel",
    "sphere_t_rel",
    "camera_intrinsics",
    "flat_field",
    "spectrometer_certificate",
    "sphere_geometry",  # not a store kind yet (the station file's record); a station's if it is
    "external_aperture",
    "reference_photometer",
)
SHARED_CALIBRATION_KINDS = ("lamp_certificate", "intensity_distribution")
# the owner of a sphere's calibration record that came in an imported run: no station id can
# be it (ids never start with "~"), so no run here ever uses it
IMPORTED_STATION = "~imported"
# the station id a database that is not shared uses when the station file names none
DEFAULT_STATION_ID = "default"
# a station id in the station file, and in every row that carries it
STATION_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, list[Any]: JSON}


class Token(Base):
    __tablename__ = "tokens"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    # sha256 hex of the token; the token itself is never stored (decision 0004)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    role: Mapped[str] = mapped_column(String(16))
    name: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # revision 0003: refused after this time (None only for a record written by hand)
    expires_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # revision 0004: the station whose API takes it; None: every station's
    station: Mapped[str | None] = mapped_column(String(64), nullable=True)


class Station(Base):
    """One daemon's lease on its station id: refreshed every heartbeat; a second daemon
    claiming the id while the lease is fresh is refused (revision 0004)."""

    __tablename__ = "stations"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    host: Mapped[str] = mapped_column(String(255), default="")
    pid: Mapped[int] = mapped_column(Integer, default=0)
    # a random id of the claiming process: a pid alone repeats across hosts and restarts
    instance: Mapped[str] = mapped_column(String(36), default="")
    started: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    heartbeat_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    lease_s: Mapped[float] = mapped_column(Float, default=30.0)
    running_run_id: Mapped[str | None] = mapped_column(String(36), nullable=True)
    # set when the daemon stops cleanly: the id is free at once
    stopped_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Lamp(Base):
    """Standard-lamp inventory (and auxiliary lamps): certificate, limits and burn hours."""

    __tablename__ = "lamps"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    kind: Mapped[str] = mapped_column(String(16), default="standard")  # standard | auxiliary
    certificate_id: Mapped[str] = mapped_column(String(200), default="")
    certificate_flux_lm: Mapped[float | None] = mapped_column(Float, nullable=True)
    certificate_flux_u_k2_lm: Mapped[float | None] = mapped_column(Float, nullable=True)
    certificate_current_a: Mapped[float | None] = mapped_column(Float, nullable=True)
    certificate_voltage_v: Mapped[float | None] = mapped_column(Float, nullable=True)
    # as certified, the lamp controller's convention: "+" = centre contact positive
    polarity: Mapped[str] = mapped_column(String(16), default="+")
    max_current_a: Mapped[float | None] = mapped_column(Float, nullable=True)
    ramp_rate_a_per_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    burn_hours: Mapped[float] = mapped_column(Float, default=0.0)
    max_burn_hours: Mapped[float | None] = mapped_column(Float, nullable=True)
    valid_from: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    valid_until: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    extra: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # revision 0004: the shared inventory's lease — a standard lamp is checked out by one
    # station's run at a time (taken under a row lock; released at the run's end; a holder
    # whose station's heartbeat lapsed, or whose run is over, loses it)
    held_by_station: Mapped[str | None] = mapped_column(String(64), nullable=True)
    held_by_run: Mapped[str | None] = mapped_column(String(36), nullable=True)
    held_since: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Calibration(Base):
    __tablename__ = "calibrations"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    name: Mapped[str] = mapped_column(String(200))
    provenance: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    valid_from: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    valid_until: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    payload_sha256: Mapped[str] = mapped_column(String(64))
    summary: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # revision 0004: the station whose sphere the record describes; "" for a shared record
    # (STATION_CALIBRATION_KINDS / SHARED_CALIBRATION_KINDS)
    station: Mapped[str] = mapped_column(String(64), default="", index=True)
    __table_args__ = (
        UniqueConstraint("station", "kind", "name", name="uq_calibrations_station_kind_name"),
    )


class Run(Base):
    __tablename__ = "runs"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    protocol: Mapped[str] = mapped_column(String(100))
    parameters: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(20), index=True)
    # the state to go back to on resume (paused remembers where it was)
    resume_state: Mapped[str | None] = mapped_column(String(20), nullable=True)
    step: Mapped[str | None] = mapped_column(String(200), nullable=True)
    step_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    awaiting_prompt: Mapped[str | None] = mapped_column(Text, nullable=True)
    awaiting_mount: Mapped[str | None] = mapped_column(String(200), nullable=True)
    failure_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    # the last journal seq handed out; bumped with UPDATE … RETURNING so seq allocation is
    # atomic on SQLite and PostgreSQL alike
    last_seq: Mapped[int] = mapped_column(BigInteger, default=0)
    submitted_by: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # revision 0004: the station that queues, runs and controls it
    station: Mapped[str] = mapped_column(String(64), default=DEFAULT_STATION_ID, index=True)


class JournalEntry(Base):
    """One reading, computed value or note of a run, in the order it happened."""

    __tablename__ = "journal"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)
    lab_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    wall_time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    kind: Mapped[str] = mapped_column(String(16))
    step: Mapped[str | None] = mapped_column(String(200), nullable=True)
    instrument: Mapped[str | None] = mapped_column(String(100), nullable=True)
    quantity: Mapped[str] = mapped_column(String(100))
    value: Mapped[float | None] = mapped_column(Float, nullable=True)
    unit: Mapped[str] = mapped_column(String(32), default="")
    extra: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    station: Mapped[str] = mapped_column(String(64), default=DEFAULT_STATION_ID)  # revision 0004
    __table_args__ = (UniqueConstraint("run_id", "seq", name="uq_journal_run_seq"),)


class StepEvent(Base):
    __tablename__ = "step_events"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step_index: Mapped[int] = mapped_column(Integer)
    step: Mapped[str] = mapped_column(String(200))
    phase: Mapped[str] = mapped_column(String(8))  # start | end
    status: Mapped[str | None] = mapped_column(String(16), nullable=True)  # ok | failed | skipped
    lab_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    wall_time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class Result(Base):
    __tablename__ = "results"
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class RunCalibration(Base):
    """Which calibration records a run used (for the export and for traceability)."""

    __tablename__ = "run_calibrations"
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    calibration_id: Mapped[int] = mapped_column(ForeignKey("calibrations.id"), primary_key=True)


class RunFile(Base):
    """Files (images, large arrays) of a run in the content-addressed store."""

    __tablename__ = "run_files"
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    media_type: Mapped[str] = mapped_column(String(100), default="application/octet-stream")
    station: Mapped[str] = mapped_column(String(64), default=DEFAULT_STATION_ID)  # revision 0004


class Event(Base):
    __tablename__ = "events"
    id: Mapped[int] = mapped_column(BigIntPK, primary_key=True, autoincrement=True)
    type: Mapped[str] = mapped_column(String(32))
    run_id: Mapped[str | None] = mapped_column(String(36), nullable=True)
    wall_time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    data: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # revision 0004: the station whose daemon wrote it
    station: Mapped[str] = mapped_column(String(64), default=DEFAULT_STATION_ID)
    __table_args__ = (
        Index("ix_events_run_id", "run_id"),
        Index("ix_events_type_id", "type", "id"),  # revision 0002: SSE type filters
    )
