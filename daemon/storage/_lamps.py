"""The lamp inventory: certificates, limits, burn hours — shared by every station of the
database — and the lease by which one station's run has a standard lamp checked out."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from sqlalchemy import select, update

from ._base import StoreBase, _check_json, _check_name, as_utc, iso
from .errors import AlreadyExists, InvalidValue, LampHeld, NotFound
from .models import Lamp, Run, Station, utcnow
from .records import LampRecord

# a holder's run in one of these still needs its lamp (queued: it checked the lamp out and is
# about to start); any other state, and the lease is over
_HOLDING_STATES = ("queued", "running", "paused", "awaiting_operator")


class LampsMixin(StoreBase):
    """Lamps: add, list, get, count burn hours; check a standard lamp out and in."""

    LAMP_FIELDS = (
        "kind",
        "certificate_id",
        "certificate_flux_lm",
        "certificate_flux_u_k2_lm",
        "certificate_current_a",
        "certificate_voltage_v",
        "polarity",
        "max_current_a",
        "ramp_rate_a_per_s",
        "burn_hours",
        "max_burn_hours",
        "valid_from",
        "valid_until",
        "extra",
    )

    def add_lamp(self, name: str, **fields: Any) -> LampRecord:
        _check_name(name, "name")
        unknown = set(fields) - set(self.LAMP_FIELDS)
        if unknown:
            raise InvalidValue(
                f"unknown lamp field(s) {sorted(unknown)}; known: {', '.join(self.LAMP_FIELDS)}"
            )
        _check_json(fields.get("extra", {}), "extra")
        with self._write() as s:
            if s.scalar(select(Lamp.id).where(Lamp.name == name)) is not None:
                raise AlreadyExists(f"lamp {name!r} is already in the inventory; pick another name")
            lamp = Lamp(name=name, created_at=utcnow(), **fields)
            s.add(lamp)
            s.flush()
            out = self._lamp_dict(lamp)
            self._event(s, "lamp", {"action": "added", "lamp": out.as_dict()}, None)
            return out

    def list_lamps(self) -> list[LampRecord]:
        with self._read() as s:
            return [self._lamp_dict(x) for x in s.scalars(select(Lamp).order_by(Lamp.name))]

    def get_lamp(self, name: str) -> LampRecord:
        with self._read() as s:
            lamp = s.scalar(select(Lamp).where(Lamp.name == name))
            if lamp is None:
                raise NotFound(f"lamp {name!r} is not in the inventory; add it with POST /lamps")
            return self._lamp_dict(lamp)

    def add_burn_hours(self, name: str, hours: float) -> LampRecord:
        """Add to the lamp's burn hours under its row lock: stations burning one lamp (one
        after another) add up, never overwrite each other."""
        if not (isinstance(hours, int | float) and math.isfinite(hours) and hours >= 0):
            raise InvalidValue(f"hours {hours!r} must be a finite number ≥ 0")
        with self._write() as s:
            lamp = s.scalar(select(Lamp).where(Lamp.name == name).with_for_update())
            if lamp is None:
                raise NotFound(f"lamp {name!r} is not in the inventory; add it with POST /lamps")
            lamp.burn_hours = float(lamp.burn_hours) + float(hours)
            return self._lamp_dict(lamp)

    # ---------------------------------------------------------------- the lease
    def checkout_lamp(self, name: str, run_id: str) -> LampRecord:
        """Check lamp ``name`` out for this station's run ``run_id`` (SELECT … FOR UPDATE on
        its row, so two stations asking at once get it one at a time).  Raises
        :class:`LampHeld`, naming the holder, while another run has it and still needs it — its
        run in flight and its station's heartbeat fresh; a holder whose run is over or whose
        station's daemon is gone (its lease lapsed) loses the lamp to this run."""
        with self._write() as s:
            lamp = s.scalar(select(Lamp).where(Lamp.name == name).with_for_update())
            if lamp is None:
                raise NotFound(f"lamp {name!r} is not in the inventory; add it with POST /lamps")
            mine = lamp.held_by_station == self.station and lamp.held_by_run == run_id
            if lamp.held_by_station is not None and not mine:
                if self._holder_live(s, lamp):
                    raise LampHeld(name, lamp.held_by_station, lamp.held_by_run,
                                   iso(lamp.held_since))
                previous = {"station": lamp.held_by_station, "run": lamp.held_by_run}
            else:
                previous = None
            if not mine:
                lamp.held_by_station = self.station
                lamp.held_by_run = run_id
                lamp.held_since = utcnow()
                data: dict[str, Any] = {"action": "checked_out", "lamp": name,
                                        "station": self.station, "run": run_id}
                if previous:
                    data["recovered_from"] = previous
                self._event(s, "lamp", data, run_id)
            return self._lamp_dict(lamp)

    def release_lamps(self, run_id: str) -> list[str]:
        """Check in every lamp this station's run ``run_id`` has out; returns their names.

        One conditional UPDATE: a lamp another run has checked out since (its holder's run
        over) is not this run's to release.  A read and then an update by primary key would
        clear that new holder's lease where the database takes no row lock (SQLite reads
        outside the write transaction)."""
        with self._write() as s:
            names = list(s.execute(
                update(Lamp)
                .where(Lamp.held_by_station == self.station, Lamp.held_by_run == run_id)
                .values(held_by_station=None, held_by_run=None, held_since=None)
                .returning(Lamp.name)
                .execution_options(synchronize_session=False)).scalars())
            for name in names:
                self._event(s, "lamp", {"action": "released", "lamp": name,
                                        "station": self.station, "run": run_id}, run_id)
            return names

    def lamp_holder(self, name: str) -> dict[str, Any] | None:
        """Who has ``name`` checked out and still needs it ({station, run, since}), else None."""
        with self._read() as s:
            lamp = s.scalar(select(Lamp).where(Lamp.name == name))
            if lamp is None or lamp.held_by_station is None or not self._holder_live(s, lamp):
                return None
            return {"station": lamp.held_by_station, "run": lamp.held_by_run,
                    "since": iso(lamp.held_since)}

    def _holder_live(self, s: Any, lamp: Lamp) -> bool:
        run = s.get(Run, lamp.held_by_run) if lamp.held_by_run else None
        if run is None or run.state not in _HOLDING_STATES:
            return False
        if lamp.held_by_station == self.station:
            return True  # our own other run: this daemon knows it is alive
        st = s.get(Station, lamp.held_by_station)
        if st is None:
            return True  # a station that never heartbeats (no lease to lapse): its run says
        return st.stopped_at is None and station_fresh(st, utcnow())

    def _lamp_dict(self, x: Lamp) -> LampRecord:
        out: dict[str, Any] = {"id": x.id, "name": x.name}
        for f in self.LAMP_FIELDS:
            v = getattr(x, f)
            out[f] = iso(v) if isinstance(v, dt.datetime) else v
        out["created_at"] = iso(x.created_at)
        held = None
        if x.held_by_station is not None:
            held = {"station": x.held_by_station, "run": x.held_by_run,
                    "since": iso(x.held_since)}
        return LampRecord(**out, held_by=held)


def station_fresh(st: Station, now: dt.datetime) -> bool:
    """The station's heartbeat is younger than its lease."""
    beat = as_utc(st.heartbeat_at)
    return beat is not None and (now - beat).total_seconds() < float(st.lease_s)
