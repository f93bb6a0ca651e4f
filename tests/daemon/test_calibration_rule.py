"""The store's half of the rule of docs/calibrations.md, on SQLite and PostgreSQL: per slot the
newest record valid at the run's start; a record not begun yet is not there; a slot whose
begun records all expired is reported expired (the one that expired last), never passed over
for an older record; the history marks what superseded what and the current record."""

from __future__ import annotations

import datetime as dt
import json

from spherelab.daemon.storage import Store

T0 = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)
DAY = dt.timedelta(days=1)


def _add(store: Store, kind: str, name: str, start: dt.datetime,
         until: dt.datetime | None = None, **summary) -> int:
    payload = json.dumps({"name": name}).encode()
    return int(store.add_calibration(kind, name, payload=payload, provenance={"source": "t"},
                                     valid_from=start, valid_until=until,
                                     summary=summary)["id"])


def test_newest_valid_record_per_slot(store: Store) -> None:
    old = _add(store, "srdf", "old", T0 - 100 * DAY)  # open-ended
    short = _add(store, "srdf", "short", T0 - 10 * DAY, T0 - DAY)  # newer but lapsed
    future = _add(store, "srdf", "future", T0 + 5 * DAY)
    got = store.resolve_calibrations(T0)
    assert got["srdf"]["record"]["id"] == old  # the newest *valid* one
    assert store.resolve_calibrations(T0 - 5 * DAY)["srdf"]["record"]["id"] == short
    assert store.resolve_calibrations(T0 + 6 * DAY)["srdf"]["record"]["id"] == future
    assert "srdf" not in store.resolve_calibrations(T0 - 200 * DAY)  # station file's then

    history = {c["name"]: c for c in store.calibration_history("srdf", at=T0)}
    assert [c["name"] for c in store.calibration_history("srdf", at=T0)] == [
        "future", "short", "old"]  # newest first
    assert history["old"]["current"] and not history["short"]["current"]
    assert history["old"]["superseded_by"] == short  # a newer one took its place, then lapsed
    assert history["short"]["superseded_by"] is None  # "future" has not begun
    assert history["short"]["expired"] and not history["old"]["expired"]
    assert {c["slot"] for c in history.values()} == {"srdf"}


def test_all_expired_is_reported_not_passed_over(store: Store) -> None:
    _add(store, "sphere_t_rel", "a", T0 - 300 * DAY, T0 - 100 * DAY)
    last = _add(store, "sphere_t_rel", "b", T0 - 200 * DAY, T0 - 2 * DAY)
    _add(store, "sphere_t_rel", "later", T0 + DAY)  # not begun: does not count
    got = store.resolve_calibrations(T0)["sphere_t_rel"]
    assert "record" not in got and got["expired"]["id"] == last
    assert got["expired"]["valid_until"].startswith((T0 - 2 * DAY).date().isoformat())
    assert not any(c["current"] for c in store.calibration_history("sphere_t_rel", at=T0))


def test_lamp_certificates_are_one_slot_per_lamp(store: Store) -> None:
    a = _add(store, "lamp_certificate", "std_1-2025", T0 - 50 * DAY, lamp="std_1")
    b = _add(store, "lamp_certificate", "std_2-2026", T0 - 5 * DAY, lamp="std_2")
    got = store.resolve_calibrations(T0)
    assert got["standard_lamp.std_1"]["record"]["id"] == a
    assert got["standard_lamp.std_2"]["record"]["id"] == b  # not a newer std_1 certificate
    history = {c["id"]: c for c in store.calibration_history("lamp_certificate", at=T0)}
    assert history[a]["current"] and history[b]["current"]
    assert history[a]["superseded_by"] is None


def test_an_uploaded_spectrometer_certificate_takes_the_station_files_place(
        store: Store, tmp_path) -> None:
    """The station file's [calibrations.spectrometers] record and an uploaded certificate of
    the same instrument share one slot, so the upload stands, as the rule says; under
    different slots both reached the steps and the station file's sorted first."""
    from spherelab.daemon.instruments import _load_calibrations
    from spherelab.daemon.sequencer.records import resolve
    from spherelab.protocols.compute import spectrometer_certificate

    (tmp_path / "cert.json").write_text(json.dumps(
        {"kind": "spectrometer_certificate", "responsivity_rel": [1.0], "from": "station"}))
    station = _load_calibrations(tmp_path, {"spectrometers": {"spectroradiometer": "cert.json"}})
    assert list(station) == ["spectrometer_certificate.spectroradiometer"]
    uploaded = store.add_calibration(
        "spectrometer_certificate", "spectro-2026",
        payload=json.dumps({"responsivity_rel": [2.0], "from": "upload"}).encode(),
        provenance={"source": "t"}, valid_from=T0 - DAY, valid_until=None,
        summary={"instrument": "spectroradiometer"})
    records, used, _ = resolve(store, station, T0)
    spectro = {k: v for k, v in records.items() if "spectrometer" in k}
    assert list(spectro) == ["spectrometer_certificate.spectroradiometer"], list(spectro)
    assert spectrometer_certificate(records)["from"] == "upload"
    assert used["spectrometer_certificate.spectroradiometer"]["id"] == uploaded["id"]
