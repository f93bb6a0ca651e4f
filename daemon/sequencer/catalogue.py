"""The sequencer's side of a dry run: the definition's checks (from the protocol catalogue the
API describes, ``protocols/catalogue.py``) and the station's — every lamp a run names is in
the station's lamp table, valid, wired to a supply the station has, a standard lamp within
its burn hours, and every calibration the protocol needs is among the station's records.
The lamp and calibration inventory (certificates, uploads) is the run service's check."""

from __future__ import annotations

from typing import Any

from spherelab.protocols.catalogue import Catalogue, ValidationReport
from spherelab.protocols.context import DefinitionError, StepContext, StepFailed
from spherelab.protocols.loader import ProtocolDefinition


def station_report(station: Any, lamp_table: dict[str, dict[str, Any]],
                   definition: ProtocolDefinition, parameters: dict[str, Any],
                   calibrations: dict[str, dict[str, Any]] | None = None) -> ValidationReport:
    """The station's checks of a submission whose parameters the definition accepts;
    ``calibrations`` the records a run starting now would use (default the station's)."""
    report = ValidationReport()
    params = definition.resolve_parameters(parameters)
    ctx = StepContext(instruments=None, clock=station.clock, parameters=params,
                      state={}, calibrations=dict(station.calibrations if calibrations is None
                                                  else calibrations),
                      lamp_table=lamp_table, journal=lambda *a, **k: 0,
                      operator=lambda p, m: None, pause_point=lambda: None,
                      alarm=lambda k, m, d: None)
    supplies = {n for n, i in station.instruments.items() if i.kind == "supply"}
    for p in definition.parameters.values():
        if p.lamp_kind is None:
            continue
        value = params[p.name]
        for lamp in value if isinstance(value, list) else [value]:
            try:
                record, channel = ctx.lamp_record(lamp)
                record.validate()
                if channel not in supplies:
                    raise DefinitionError(f"lamp {lamp!r} is wired to {channel!r}, which the "
                                          "station does not have")
                if record.kind == "standard":
                    ctx.check_burn_hours(lamp)
                elif p.lamp_kind == "dut" and f"distribution.{lamp}" not in ctx.calibrations:
                    report.warn(p.name, f"no distribution record for {lamp!r}: ks needs the "
                                "fisheye pipeline")
            except (DefinitionError, StepFailed, ValueError) as exc:
                report.problem(p.name, str(exc))
    # the absolute method's reference photometer: a second photometer instrument the step reads
    photometers = {n for n, i in station.instruments.items() if i.kind == "photometer"}
    try:
        calls = definition.expand(params)
    except (DefinitionError, ValueError):
        calls = []  # the definition's own checks name it
    for call in calls:
        if call.step == "reference_illuminance":
            name = call.params.get("instrument", "reference_photometer")
            if name not in photometers:
                report.problem("instruments", f"no reference photometer {name!r} in the station: "
                               "the absolute method measures Ev at the precision aperture with "
                               f"it; add [instruments.{name}] (the illuminance head's "
                               "picoammeter) to the station file")
            break
    for kind in definition.requires_calibrations:
        if kind not in ctx.calibrations:
            report.problem("calibrations", f"no {kind!r} record; add it to the station's "
                           "[calibrations] or upload it")
    return report


def dry_run(catalogue: Catalogue, station: Any, lamp_table: dict[str, dict[str, Any]],
            protocol: str, parameters: dict[str, Any],
            calibrations: dict[str, dict[str, Any]] | None = None) -> ValidationReport:
    """The definition's checks, then (when they pass) the station's; the estimated lab
    duration while nothing is wrong."""
    report = catalogue.check(protocol, parameters)
    if report.valid:
        report.extend(station_report(station, lamp_table, catalogue[protocol], parameters,
                                     calibrations))
    return report
