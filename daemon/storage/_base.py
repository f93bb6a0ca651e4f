"""What every part of the repository shares: sessions, the serialised write transaction that
publishes events, the listeners woken after a commit, and the value checks.

Writes are serialised (a lock on SQLite, an advisory transaction lock on PostgreSQL) so that
event ids become visible in id order — the SSE endpoint relies on that to never skip an event.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import re
import threading
from collections.abc import Callable, Iterator
from typing import Any

from sqlalchemy import Connection, Engine, insert, text
from sqlalchemy.orm import Session, sessionmaker

from . import crash_hook
from ._journal import _PG_WRITE_LOCK, JournalWriter
from .errors import InvalidValue
from .files import FileStore
from .models import DEFAULT_STATION_ID, STATION_ID_PATTERN, Event, utcnow


def as_utc(value: dt.datetime | None) -> dt.datetime | None:
    """SQLite hands back naive datetimes; every time we store is UTC."""
    if value is None:
        return None
    return value if value.tzinfo else value.replace(tzinfo=dt.UTC)


def iso(value: dt.datetime | None) -> str | None:
    v = as_utc(value)
    return v.isoformat().replace("+00:00", "Z") if v else None


def _check_json(value: Any, argument: str) -> Any:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InvalidValue(
            f"{argument} must be JSON-serialisable without NaN/Infinity ({exc}); "
            "store numbers as finite floats and arrays as lists or files"
        ) from None
    return value


def _check_name(value: Any, argument: str, *, max_len: int = 200) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > max_len:
        raise InvalidValue(f"{argument} must be a non-empty string of at most {max_len} characters")
    return value


def _check_station_id(value: Any) -> str:
    if not isinstance(value, str) or not re.match(STATION_ID_PATTERN, value):
        raise InvalidValue(
            f"station id {value!r} must be 1-64 letters, digits, '_', '.' or '-' "
            '(the station file\'s [station] id = "…")'
        )
    return value


def _parse_iso(value: str | None) -> dt.datetime | None:
    if value is None:
        return None
    return dt.datetime.fromisoformat(value.replace("Z", "+00:00"))


class StoreBase:
    """The plumbing under :class:`~.repository.Store`; each aggregate's methods are a mixin over
    it (``_tokens``, ``_lamps``, ``_calibrations``, ``_runs``, ``_run_files``, ``_events``)."""

    def __init__(self, engine: Engine, files: FileStore, *, station: str = DEFAULT_STATION_ID):
        self.engine = engine
        self.files = files
        # the station this store writes as: its runs, journal, events, files and records carry
        # it; it changes only its own runs (docs/deployment.md, several stations)
        self.station = _check_station_id(station)
        self._sessions = sessionmaker(engine, expire_on_commit=False)
        self._write_lock = threading.Lock()
        self._is_sqlite = engine.dialect.name == "sqlite"
        self._listeners: list[Callable[[int], None]] = []
        # the readings' hot path: compiled Core statements on a connection of its own
        self._journal = JournalWriter(engine, self._write_lock, self._notify,
                                      station=self.station)
        # crash-consistency testing only; nothing is installed unless its variable is set
        crash_hook.install_from_environment(engine)

    # ---------------------------------------------------------------- plumbing
    @contextlib.contextmanager
    def _read(self) -> Iterator[Session]:
        with self._sessions() as session:
            yield session

    @contextlib.contextmanager
    def _core_read(self) -> Iterator[Connection]:
        """A connection for the reads the API makes on every request (a run, a token): a Core
        select on it costs a third of an ORM session's CPU, and in the daemon that CPU holds
        the interpreter the sequencer's sampling thread waits for (bench/bench_api.py)."""
        with self.engine.connect() as conn:
            yield conn

    @contextlib.contextmanager
    def _write(self) -> Iterator[Session]:
        last_event: list[int] = []
        with self._write_lock, self._sessions() as session, session.begin():
            if not self._is_sqlite:
                session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_WRITE_LOCK})
            session.info["events"] = last_event
            yield session
        # committed: wake the SSE streams (outside the lock, after the data is visible)
        if last_event:
            self._notify(last_event[-1])

    def write_lock_held(self) -> bool:
        """Whether a writer of this store holds its write lock now, so a reading appended
        this moment would wait for it (the sequencer's real-time sampling then waits as a
        normal thread, decision 0019)."""
        return self._write_lock.locked()

    def _notify(self, last_event_id: int) -> None:
        for listener in list(self._listeners):
            with contextlib.suppress(Exception):
                listener(last_event_id)

    def _event(self, session: Session, type_: str, data: dict[str, Any], run_id: str | None) -> int:
        # Core insert: no ORM identity bookkeeping on the hot path of every journal write
        event_id = session.execute(
            insert(Event)
            .values(type=type_, run_id=run_id, data=data, wall_time=utcnow(),
                    station=self.station)
            .returning(Event.id)
        ).scalar_one()
        session.info["events"].append(event_id)
        return int(event_id)

    def add_listener(self, callback: Callable[[int], None]) -> None:
        """``callback(last_event_id)`` after every commit that published events (any thread)."""
        self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[int], None]) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(callback)

    def ping(self) -> None:
        with self._read() as s:
            s.execute(text("SELECT 1"))
