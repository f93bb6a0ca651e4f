"""Request and response bodies of the REST API (pydantic; they make the OpenAPI schema)."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

RunState = Literal[
    "queued",
    "running",
    "paused",
    "awaiting_operator",
    "completed",
    "failed",
    "aborted",
    "interrupted",
    "imported",
]
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,199}$"


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RunSubmit(Strict):
    protocol: str = Field(min_length=1, max_length=100, examples=["substitution"])
    parameters: dict[str, Any] = Field(
        default_factory=dict,
        examples=[{"standard_lamp": "std_lamp_1", "duts": ["led_isotropic", "led_spot"]}],
    )
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "protocol": "substitution",
                    "parameters": {"standard_lamp": "std_lamp_1", "duts": ["led_isotropic"]},
                }
            ]
        },
    )


class RunCreated(BaseModel):
    id: str = Field(examples=["0f9b5c1e-2d7a-4c55-9d0e-6f1a2b3c4d5e"])


class Awaiting(BaseModel):
    prompt: str = Field(examples=["Mount the standard lamp std_lamp_1 and close the sphere"])
    mount: str | None = Field(examples=["std_lamp_1"])


class RunOut(BaseModel):
    id: str
    protocol: str
    parameters: dict[str, Any]
    state: RunState
    step: str | None = Field(description="the current (last started) step's name")
    step_index: int | None = Field(description="its index in the run's steps, from 0")
    steps_total: int | None = Field(
        None, description="steps the run has (its protocol expanded with its parameters)")
    estimated_remaining_lab_s: float | None = Field(
        None, description="estimated lab time still ahead, s: the steps not started at "
        "their estimates, the running one at what is left of its estimate; 0 once completed, "
        "null when it cannot be told (failed, aborted, unknown protocol)")
    awaiting: Awaiting | None
    resume_state: str | None = None
    failure_reason: str | None = None
    readings: int = Field(description="journal entries so far")
    submitted_by: str = ""
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    updated_at: str
    station: str = Field("default", description="the station that runs and controls it; "
                         "another station's daemon only reads it")


class RunList(BaseModel):
    items: list[RunOut]
    limit: int
    offset: int


class AbortBody(Strict):
    reason: str | None = Field(default=None, max_length=2000, examples=["DUT flickers"])


class ConfirmBody(Strict):
    answer: dict[str, Any] = Field(default_factory=dict, examples=[{"mounted": "std_lamp_1"}])


class ValidationProblem(BaseModel):
    parameter: str
    message: str


class ValidationReport(BaseModel):
    valid: bool
    problems: list[ValidationProblem]
    warnings: list[ValidationProblem]
    estimated_lab_duration_s: float | None


class ProtocolOut(BaseModel):
    name: str
    description: str
    parameters: dict[str, Any]
    requires_calibrations: list[str]
    produces_calibrations: list[str] = Field(
        default_factory=list, description="the record kinds a run of this protocol measures")


class Reading(BaseModel):
    seq: int
    lab_time_s: float | None
    wall_time: str
    kind: str
    step: str | None
    instrument: str | None
    quantity: str
    value: float | None
    unit: str
    extra: dict[str, Any]


class ReadingsPage(BaseModel):
    items: list[Reading]
    next_after_seq: int | None = Field(
        description="pass as after_seq for the next page; null when this page is the last"
    )


class LampIn(Strict):
    name: str = Field(pattern=NAME_PATTERN, examples=["std_lamp_1"])
    kind: Literal["standard", "auxiliary"] = "standard"
    certificate_id: str = Field(default="", max_length=200, examples=["PTB-2026-0412"])
    certificate_flux_lm: float | None = Field(default=None, gt=0, examples=[1523.4])
    certificate_flux_u_k2_lm: float | None = Field(default=None, ge=0, examples=[12.1])
    certificate_current_a: float | None = Field(default=None, gt=0, examples=[4.25])
    certificate_voltage_v: float | None = Field(default=None, gt=0, examples=[29.8])
    polarity: Literal["+", "-"] = Field(
        default="+", description='as certified: "+" = centre contact positive'
    )
    max_current_a: float | None = Field(default=None, gt=0, examples=[4.4])
    ramp_rate_a_per_s: float | None = Field(default=None, gt=0, examples=[0.05])
    burn_hours: float = Field(default=0.0, ge=0, examples=[12.5])
    max_burn_hours: float | None = Field(default=None, gt=0, examples=[50.0])
    valid_from: dt.datetime | None = None
    valid_until: dt.datetime | None = None
    extra: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> LampIn:
        if (
            self.max_current_a is not None
            and self.certificate_current_a is not None
            and self.max_current_a < self.certificate_current_a
        ):
            raise ValueError(
                "max_current_a is below certificate_current_a; the lamp could "
                "never reach its certified operating point"
            )
        if self.valid_from and self.valid_until and _utc(self.valid_until) <= _utc(self.valid_from):
            raise ValueError("valid_until must be later than valid_from")
        if self.max_burn_hours is not None and self.burn_hours > self.max_burn_hours:
            raise ValueError("burn_hours exceeds max_burn_hours; the lamp is past its life")
        return self


class TokenOut(BaseModel):
    id: int
    role: str
    name: str
    created_at: str
    expires_at: str | None
    revoked_at: str | None
    station: str | None = Field(None, description="the station whose API takes it; null: "
                                "every station's")


class LampHolder(BaseModel):
    station: str
    run: str | None
    since: str | None


class StationOut(BaseModel):
    """A station of the shared database (``GET /stations``)."""

    id: str
    host: str
    pid: int
    started: str
    heartbeat: str = Field(description="the daemon's last heartbeat (ISO 8601)")
    lease_s: float = Field(description="how long a heartbeat holds the station id")
    alive: bool = Field(description="the heartbeat is younger than the lease")
    running: str | None = Field(description="the id of the run it is running, or null")
    stopped_at: str | None = None


class LampOut(BaseModel):
    id: int
    name: str
    kind: str
    certificate_id: str
    certificate_flux_lm: float | None
    certificate_flux_u_k2_lm: float | None
    certificate_current_a: float | None
    certificate_voltage_v: float | None
    polarity: str
    max_current_a: float | None
    ramp_rate_a_per_s: float | None
    burn_hours: float
    max_burn_hours: float | None
    valid_from: str | None
    valid_until: str | None
    extra: dict[str, Any]
    created_at: str
    held_by: LampHolder | None = Field(None, description="the station and run that have the "
                                       "lamp checked out; null when it is free")


class Provenance(BaseModel):
    model_config = ConfigDict(extra="allow")
    source: str = Field(
        min_length=1,
        max_length=500,
        examples=["goniophotometer scan 2026-11-30, lab notebook p. 41"],
    )
    operator: str | None = Field(default=None, max_length=200)
    instrument: str | None = Field(default=None, max_length=200)
    certificate: str | None = Field(default=None, max_length=200)
    method: str | None = Field(default=None, max_length=500)


class CalibrationIn(Strict):
    name: str = Field(pattern=NAME_PATTERN, examples=["photometer-2026-12"])
    provenance: Provenance
    valid_from: dt.datetime
    valid_until: dt.datetime | None = None
    payload: dict[str, Any] = Field(
        examples=[
            {
                "wavelength_nm": [380, 480, 580, 680, 780],
                "values": [0.01, 0.2, 0.9, 0.1, 0.001],
                "unit": "relative",
            }
        ]
    )

    @field_validator("valid_from", "valid_until")
    @classmethod
    def _aware(cls, v: dt.datetime | None) -> dt.datetime | None:
        return None if v is None else _utc(v)

    @model_validator(mode="after")
    def _dates(self) -> CalibrationIn:
        if self.valid_until is not None and self.valid_until <= self.valid_from:
            raise ValueError("valid_until must be later than valid_from")
        return self


class CalibrationOut(BaseModel):
    id: int | None = Field(description="null for a record the station file names (it is not "
                           "in the store; upload it to give it an id)")
    kind: str
    name: str
    provenance: dict[str, Any]
    valid_from: str
    valid_until: str | None
    payload_sha256: str
    summary: dict[str, Any]
    created_at: str | None
    source: str | None = Field(None, description="upload, run:ID (made by that run) or "
                               "station (named in the station file); in the listing")
    station: str | None = Field(None, description="the station whose sphere it describes; "
                                "null: shared by every station (a lamp's record)")
    # in the listing (docs/calibrations.md): the name a run looks the record up by, the
    # newer record that took its place, and whether a run starting now uses it
    slot: str | None = None
    superseded_by: int | None = None
    current: bool | None = None
    expired: bool | None = None


class CalibrationDetail(CalibrationOut):
    payload: dict[str, Any]


class Stored(BaseModel):
    """A part of a stored result: the documented fields, and any others kept as stored."""

    model_config = ConfigDict(extra="allow")


class Uncertainty(Stored):
    """A DUT's GUM budget (``photometry.uncertainty``, first order with correlations) and its
    Monte Carlo; ``components[]`` and ``correlations[]`` as the budget writes them."""

    flux_lm: float | None = Field(None, description="Φ the budget was evaluated at, lm")
    cv: float | None = Field(None, description="combined correction ks·αv·F at which Φ was "
                             "evaluated")
    u_c_lm: float | None = Field(None, description="combined standard uncertainty u_c(Φ), lm")
    u_c_relative: float | None = Field(None, description="u_c(Φ)/Φ, relative (1 = 100 %)")
    coverage_factor: float | None = Field(None, description="k of U_lm")
    U_lm: float | None = Field(None, description="expanded uncertainty k·u_c(Φ) (+ bias_lm of "
                               "corrections not applied), lm")
    U_relative: float | None = Field(None, description="U_lm/Φ, relative")
    U_k2_lm: float | None = Field(None, description="expanded uncertainty of Φ at k = 2 "
                                  "(+ bias_lm of corrections not applied), lm")
    effective_dof: float | None = Field(
        None, description="effective degrees of freedom (Welch–Satterthwaite)")
    independent_inputs: bool | None = Field(
        None, description="whether the inputs were taken as uncorrelated")
    components: list[dict[str, Any]] | None = Field(
        None,
        description="name (ks, F, alpha_v, i_dut, i_std, flux_std, …), value, u, u_relative, "
        "evaluation (A/B), sensitivity, contribution, share_percent, kind (input, relative, "
        "bias), sources [{name, u_relative}], method",
    )
    correlations: list[dict[str, Any]] | None = Field(
        None, description="correlated input pairs: a, b, r, term_lm2 (2·c_a·c_b·u_a·u_b·r, "
        "its term in u_c²), why")
    bias_lm: float | None = Field(
        None, description="Σ|b|·Φ of the corrections not applied, added to U_lm linearly, lm")
    monte_carlo: dict[str, Any] | None = Field(
        None, description="GUM Supplement 1 propagation beside the budget: trials, seed, "
        "mean_lm, u_lm, interval_95_lm [low, high], U_k2_lm, endpoint_difference_lm, "
        "tolerance_rel, disagrees (the two differ by more than 10 % of U)")
    warnings: list[str] | None = Field(
        None, description="inputs that fell back to a documented default; a correction that "
        "should have been applied")
    shared_with_other_duts: dict[str, Any] | None = Field(
        None, description="u_relative and inputs of the part of u_c/Φ every DUT of the run "
        "shares (the standard lamp's calibration of the sphere): r_ab = s_a·s_b/(u_a·u_b)")


class CriSpecialIndices(Stored):
    """CIE 13.3-1995 special colour rendering indices R1–R14 (test colour samples
    TCS01–TCS14), colour-science's ``colour_rendering_index``; dimensionless, 100 = the
    reference illuminant."""

    R1: float = Field(description="TCS01 light greyish red")
    R2: float = Field(description="TCS02 dark greyish yellow")
    R3: float = Field(description="TCS03 strong yellow green")
    R4: float = Field(description="TCS04 moderate yellowish green")
    R5: float = Field(description="TCS05 light bluish green")
    R6: float = Field(description="TCS06 light blue")
    R7: float = Field(description="TCS07 light violet")
    R8: float = Field(description="TCS08 light reddish purple")
    R9: float = Field(description="TCS09 strong red")
    R10: float = Field(description="TCS10 strong yellow")
    R11: float = Field(description="TCS11 strong green")
    R12: float = Field(description="TCS12 strong blue")
    R13: float = Field(description="TCS13 light yellowish pink (skin)")
    R14: float = Field(description="TCS14 moderate olive green (leaf)")


class TM30(Stored):
    """ANSI/IES TM-30-18 colour rendition of the exported spectrum (colour-science's
    ``colour_fidelity_index_ANSIIESTM3018``, 380–780 nm, CIE 1964 10° observer). The per-bin
    lists hold hue bins h1…h16 in order (bin j: reference hue angle 22.5°·(j−1)…22.5°·j)."""

    method: str = Field(description='"ANSI/IES TM-30-18"')
    rf: float = Field(description="fidelity index Rf, 0–100")
    rg: float = Field(description="gamut index Rg, 100 = the reference illuminant's gamut")
    rf_hj: list[float] = Field(description="local colour fidelity Rf,hj per hue bin, 0–100",
                               min_length=16, max_length=16)
    rcs_hj: list[float] = Field(
        description="local chroma shift Rcs,hj per hue bin, percent (negative: desaturated)",
        min_length=16, max_length=16)
    rhs_hj: list[float] = Field(
        description="local hue shift Rhs,hj per hue bin, dimensionless (≈ rad)",
        min_length=16, max_length=16)
    cct_k: float = Field(description="CCT by which TM-30 chose its reference illuminant, K")


class SpectralRadiantFlux(Stored):
    """The DUT's calibrated spectral radiant flux Φe(λ) on 1 nm. The spectroradiometer is
    calibrated against a relative spectrum, so its shape is the spectroradiometer's and its
    level is set by ``scaling`` (Km·∫V(λ)·Φe(λ)dλ = ``flux_lm``)."""

    wavelength_nm: list[float] = Field(description="wavelengths, nm (whole nm, 360–830)")
    values: list[float] = Field(description="Φe(λ) at each wavelength, W/nm")
    unit: Literal["W/nm"] = Field(description="unit of values")
    absolute_scale: Literal["scaled_to_flux_lm"] = Field(
        description="how the absolute level was set: scaled_to_flux_lm — the relative "
        "spectrum scaled so that its luminous flux (2.1) equals the reported flux_lm")
    scaling: str = Field(description="the scaling, in words")
    km_lm_per_w: float = Field(description="Km used in the scaling, lm/W")
    scale_factor: float = Field(description="W/nm per unit of the relative spectrum")
    source: str = Field(description="run-state key of the spectrum (spectra.dut.NAME, or "
                        "duts.NAME.relative_spectrum for a spectrum measured elsewhere)")


class SupplyReadback(Stored):
    voltage_v: float | None = Field(None, description="supply voltage readback, V")
    current_a: float | None = Field(None, description="supply current readback, A")
    power_w: float | None = Field(None, description="V·I of this readback, W")


class StabilisationTrace(Stored):
    """Every point the stabilisation rule looked at, in order."""

    lab_time_s: list[float] = Field(description="lab clock at each point, s")
    photocurrent_a: list[float] = Field(
        description="photometer photocurrent at each point (mean of one burst, not "
        "dark-corrected), A")
    power_w: list[float] = Field(description="supply V·I at each point, W")


class StabilisationRule(Stored):
    """The rule: stable when, at least ``window_s`` after the start and over the points of the
    last ``window_s`` (at least ``min_points``), the peak-to-peak spread over the mean of the
    photocurrent is ≤ ``limit_rel`` and that of the power ≤ ``power_limit_rel`` (IES
    LM-79-19 / CIE S 025: ``ptp_over_mean_in_window``); the default rule
    (``ptp_and_drift_rate_in_window``) also needs the photocurrent's least-squares slope over
    the window, relative to its mean, within ``drift_limit_rel_per_h`` per hour."""

    name: str = Field(description='"ptp_and_drift_rate_in_window" (the default) or '
                      '"ptp_over_mean_in_window" (LM-79 alone)')
    drift_limit_rel_per_h: float | None = Field(
        None, description="drift-rate limit of the photocurrent, relative per hour (default "
        "rule only)")
    window_s: float = Field(description="window, lab s")
    limit_rel: float = Field(description="photocurrent spread limit, relative")
    power_limit_rel: float = Field(description="power spread limit, relative")
    min_points: int = Field(description="points needed in the window")
    interval_s: float = Field(description="time between points, lab s")
    max_s: float = Field(description="time after which the step gave up, lab s")
    n: int = Field(description="photometer readings per point")
    on_timeout: str = Field(description="fail or proceed (flagged) after max_s")


class Stabilisation(Stored):
    duration_s: float | None = Field(None, description="time from the first point to stable, s")
    final_spread_rel: float | None = Field(
        None, description="photocurrent spread over the last window, relative")
    final_power_spread_rel: float | None = Field(
        None, description="power spread over the last window, relative")
    final_drift_rel_per_h: float | None = Field(
        None, description="photocurrent drift rate over the last window (least-squares slope "
        "over the mean), relative per hour")
    points: int | None = Field(None, description="number of points taken")
    stable: bool | None = Field(None, description="the rule passed (false: proceeded "
                                "flagged after max_s)")
    trace: StabilisationTrace | None = None
    rule: StabilisationRule | None = None


class RecordRef(Stored):
    """A calibration record a correction used, with whatever identifies it."""

    record: str = Field(description="record name (srdf, standard_lamp.NAME, …)")
    kind: str | None = Field(None, description="the record's kind")
    id: int | str | None = Field(None, description="database id, when it came from the store")
    payload_sha256: str | None = None
    valid_from: str | None = None
    valid_until: str | None = None
    provenance: dict[str, Any] | None = Field(None, description="the record's provenance")


class MeasurementRef(Stored):
    """A measurement of this run a correction used, by its run-state key."""

    state_key: str = Field(description="key in the run state (aux.NAME, spectra.dut.NAME, …)")
    kind: str | None = None
    lab_time_s: float | None = Field(None, description="lab time of the readings, s")
    integration_time_us: float | None = Field(None, description="spectrum integration time, µs")
    scans: int | None = Field(None, description="spectra averaged")
    reference_image_sha256: str | None = Field(
        None, description="the fisheye reference image's stored file")
    distribution_sha256: str | None = Field(
        None, description="the fisheye-recovered intensity distribution's stored file (the "
        "DUT's distribution export and report read it)")


class CorrectionSource(Stored):
    applied: bool = Field(description="whether the correction was applied (else taken as 1)")
    method: str | None = Field(None, description="how ks was found: fisheye or distribution "
                               "record")
    records: list[RecordRef] = Field(default_factory=list)
    measurements: list[MeasurementRef] = Field(default_factory=list)
    parameters: list[str] | None = Field(None, description="run parameters it came from")
    calibration_source: dict[str, Any] | None = Field(
        None, description="the spectral calibration source (standard lamp or Planckian)")


class CorrectionSources(Stored):
    """Per correction (and the reference flux) what it came from."""

    flux_std: CorrectionSource | None = Field(None, description="Φ_std: the standard lamp")
    flux_ref: CorrectionSource | None = Field(
        None, description="Φ_ref = Ev·A (3.10): the reference photometer's Ev readings, its "
        "certificate and the aperture's record")
    i_ref: CorrectionSource | None = Field(
        None, description="the sphere photometer's readings of the reference flux")
    ka_beta: CorrectionSource | None = Field(None, description="ka and β of (3.11): the "
                                             "external_aperture record")
    F_ref: CorrectionSource | None = Field(
        None, description="F_ref (3.8): the reference photometer's s_rel and the reference "
        "source's measured spectrum")
    ks: CorrectionSource | None = None
    F: CorrectionSource | None = None
    alpha_v: CorrectionSource | None = None


class DutResult(BaseModel):
    """One DUT's result. Which fields are there depends on the method (substitution, absolute;
    a self-absorption reference carries only ``alpha_v``); others are kept as stored."""

    model_config = ConfigDict(extra="allow")
    dut: str | None = None
    method: str | None = Field(None, description="absolute for the absolute method; absent "
                               "for substitution")
    standard_lamp: str | None = Field(None, description="the substitution's standard lamp")
    flux_lm: float | None = Field(None, description="Φ, lm (3.3)")
    efficacy_lm_per_w: float | None = Field(None, description="ηv, lm/W (2.2)")
    ks: float | None = Field(None, description="spatial correction (3.5) or (3.12)")
    ks_source: str | None = Field(None, description="fisheye or distribution record")
    F: float | None = Field(None, description="spectral mismatch correction (3.8)")
    alpha_v: float | None = Field(None, description="self-absorption correction (3.9)")
    cv: float | None = Field(None, description="combined correction ks·αv·F (3.4)")
    corrections: list[str] | None = Field(None, description="corrections applied")
    i_dut_a: float | None = Field(None, description="dark-corrected mean DUT photocurrent, A")
    i_std_a: float | None = Field(None, description="dark-corrected mean standard-lamp "
                                  "photocurrent, A")
    flux_std_lm: float | None = Field(None, description="Φ_std from the certificate, lm")
    flux_ref_lm: float | None = Field(None, description="Φ_ref = Ev·A (3.10), lm")
    reference_illuminance_lx: float | None = Field(
        None, description="Ev at the precision aperture, measured with the reference "
        "photometer, lx (3.10)")
    aperture_area_m2: float | None = Field(None, description="A of (3.10), from the "
                                           "external_aperture record, m²")
    F_ref: float | None = Field(None, description="reference source's spectral mismatch")
    ka: float | None = Field(None, description="aperture correction (3.11)")
    beta: float | None = Field(None, description="β of (3.11)")
    srdf_ext: float | None = Field(None, description="K_ext of (3.12): the SRDF's mean over "
                                   "the reference beam's first-reflection area (by default "
                                   "the footprint the external_aperture record's geometry "
                                   "gives; at its centre when first_hit_radius_deg is 0)")
    srdf_ext_point: float | None = Field(None, description="the SRDF at the first hit's centre "
                                         "alone (beside K_ext, for comparison)")
    first_hit_radius_deg: float | None = Field(None, description="angular radius of the first-"
                                               "reflection area K_ext is averaged over")
    first_hit_radius_u_deg: float | None = Field(None, description="its standard uncertainty "
                                                 "(from the set-up's geometry; 0 when given)")
    reference: str | None = Field(None, description="self-absorption reference object")
    power_w: float | None = Field(None, description="mean electrical power P = V·I over the "
                                  "supply readbacks, W")
    voltage_v: float | None = Field(None, description="mean supply voltage readback, V")
    current_a: float | None = Field(None, description="mean supply current readback, A")
    supply_readbacks: list[SupplyReadback] | None = Field(
        None, description="the supply readbacks journaled with the DUT's readings")
    cct_k: float | None = Field(None, description="correlated colour temperature, K")
    duv: float | None = Field(None, description="distance from the Planckian locus in CIE "
                              "1960 uv (Ohno 2013), signed (positive: above)")
    chromaticity_xy: list[float] | None = Field(None, description="CIE 1931 x, y",
                                                min_length=2, max_length=2)
    chromaticity_uv_prime: list[float] | None = Field(
        None, description="CIE 1976 UCS u′, v′", min_length=2, max_length=2)
    ra: float | None = Field(None, description="CIE general colour rendering index Ra")
    r9: float | None = Field(None, description="CIE special colour rendering index R9")
    ri: CriSpecialIndices | None = Field(None, description="CIE R1–R14")
    tm30: TM30 | None = None
    spectral_radiant_flux: SpectralRadiantFlux | None = None
    ambient_temperature_c: float | None = Field(
        None, description="climate sensor's temperature during the DUT's readings, °C "
        "(null without a climate sensor)")
    stabilisation: Stabilisation | None = Field(
        None, description="the DUT's stabilisation: trace, rule and outcome")
    correction_sources: CorrectionSources | None = None
    uncertainty: Uncertainty | None = None
    flags: list[dict[str, Any]] | None = Field(None, description="warnings raised for this DUT")
    lab_time_s: float | None = Field(None, description="lab time the result was computed, s")
    provenance: dict[str, Any] | None = Field(
        None, description="calibrations: {kind: {id, name, payload_sha256, source, …}}"
    )


class RunResult(BaseModel):
    """``GET /runs/{id}/result``: what the run's steps computed, as stored. Fields not listed
    here (other protocols, imported runs) are returned too."""

    model_config = ConfigDict(extra="allow")
    id: str
    protocol: str | None = None
    parameters: dict[str, Any] | None = None
    duts: dict[str, DutResult] | None = Field(None, description="per DUT, by name")
    calibration: dict[str, Any] | None = Field(
        None, description="the sphere's calibration constant and its uncertainty"
    )
    calibration_check: dict[str, Any] | None = None
    series: dict[str, list[dict[str, Any]]] | None = Field(
        None, description="per DUT, the time series of a stability run: per point lab_time_s "
        "(when computed), readings_started_lab_time_s (when its readings began, on the "
        "schedule), flux_lm, U_k2_lm"
    )
    srdf_import: dict[str, Any] | None = None
    flags: list[dict[str, Any]] | None = Field(None, description="warnings raised by steps")
    finished_lab_time_s: float | None = None


class Health(BaseModel):
    status: Literal["ok", "degraded", "stopping"]
    database: Literal["ok", "unreachable"]
    version: str
    reason: str | None = None  # why degraded (storage refusing writes), else None


def _utc(v: dt.datetime) -> dt.datetime:
    return v if v.tzinfo else v.replace(tzinfo=dt.UTC)
