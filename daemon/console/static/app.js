// The operator's console: sign-in, station, queue and runs, a run live, results, inventory.
// Plain DOM: every value from the API is inserted as text (never as HTML).

import * as api from "./api.js";
import { fmt, lineChart } from "./charts.js";

const $ = (sel, root = document) => root.querySelector(sel);
const CONTROL_ROLES = ["operator", "admin"];
const IN_FLIGHT = ["running", "paused", "awaiting_operator"];
const TERMINAL = ["completed", "failed", "aborted", "interrupted", "imported"];
let cleanup = [];

// --------------------------------------------------------------------------- DOM helpers
function h(tag, attrs = {}, ...kids) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  for (const kid of kids.flat()) {
    if (kid === null || kid === undefined || kid === false) continue;
    el.append(kid instanceof Node ? kid : document.createTextNode(String(kid)));
  }
  return el;
}

function say(text) { $("#live").textContent = text; }
const canControl = () => CONTROL_ROLES.includes(api.role());
const badge = (state) => h("span", { class: `badge s-${state}`, "data-state": state }, state.replace("_", " "));

function labTime(s) {
  if (s === null || s === undefined || !Number.isFinite(Number(s))) return "–";
  s = Number(s);
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(1)} min`;
  return `${(s / 3600).toFixed(2)} h`;
}

function ago(wall) {
  if (!wall) return "–";
  const t = typeof wall === "number" ? wall * 1000 : Date.parse(wall);
  const d = (Date.now() - t) / 1000;
  return d < 60 ? `${Math.max(0, d).toFixed(0)} s ago` : `${(d / 60).toFixed(0)} min ago`;
}

function progress(run) {
  const i = run.step_index;
  const total = run.steps_total;
  if (i === null || i === undefined) return run.step || "–";
  return total ? `${i + 1} of ${total}: ${run.step}` : `${i + 1}: ${run.step}`;
}

function remaining(run) {
  const r = run.estimated_remaining_lab_s;
  return r === undefined ? "not reported" : r === null ? "–" : labTime(r);
}

function errorBox(e) {
  return h("p", { class: "error", role: "alert" }, e instanceof api.ApiError ? `${e.status}: ${e.message}` : String(e));
}

// downloads carry the token in the Authorization header, so links are fetched, not followed
async function download(ev) {
  ev.preventDefault();
  const a = ev.currentTarget;
  try {
    const r = await fetch(a.getAttribute("href"), { headers: { Authorization: `Bearer ${api.token()}` } });
    if (!r.ok) {
      let p = null;
      try { p = await r.json(); } catch { p = null; }
      throw new api.ApiError(r.status, p);
    }
    const blob = await r.blob();
    const url = URL.createObjectURL(blob);
    const tmp = h("a", { href: url, download: a.dataset.filename || "" });
    if (a.dataset.open) tmp.target = "_blank";
    document.body.append(tmp);
    tmp.click();
    tmp.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
    say(`downloaded ${a.textContent}`);
  } catch (e) {
    say(`${a.textContent}: ${e.message}`);
    a.after(errorBox(e));
  }
}

const fileLink = (href, text, filename, open = false) =>
  h("a", { href, class: "file", "data-filename": filename, "data-open": open ? "1" : null, onclick: download }, text);

// --------------------------------------------------------------------------- sign-in
async function signIn(ev) {
  ev.preventDefault();
  const input = $("#token");
  const tok = input.value.trim();
  const err = $("#signin-error");
  err.textContent = "";
  try {
    const me = await api.call("GET", "/console/whoami", undefined, tok);
    api.setToken(tok);
    api.setRole(me.role);
    input.value = "";
    if (!location.hash || location.hash === "#/" || location.hash === "#") location.hash = "#/station";
    else render();
  } catch (e) {
    err.textContent = e.status === 401 ? `Token refused: ${e.message}` : `Sign-in failed: ${e.message}`;
    input.setAttribute("aria-invalid", "true");
    input.focus();
  }
}

function signOut() {
  api.clearToken();
  location.hash = "";
  render();
}

function showShell(signedIn) {
  $("#signin").hidden = signedIn;
  $("#nav").hidden = !signedIn;
  $("#signout").hidden = !signedIn;
  $("#who").textContent = signedIn ? `signed in as ${api.role()}` : "";
  document.body.dataset.role = signedIn ? api.role() : "";
  for (const a of document.querySelectorAll("#nav a")) {
    const here = location.hash.startsWith(`#/${a.dataset.page}`) ||
      (a.dataset.page === "runs" && /^#\/(run|result)\//.test(location.hash));
    if (here) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
}

// --------------------------------------------------------------------------- router
async function render() {
  for (const fn of cleanup) fn();
  cleanup = [];
  const view = $("#view");
  view.replaceChildren();
  if (!api.token()) {
    showShell(false);
    $("#token").focus();
    return;
  }
  showShell(true);
  const [page, id] = location.hash.replace(/^#\/?/, "").split("/");
  const pages = { station: stationPage, runs: runsPage, run: runPage, result: resultPage, inventory: inventoryPage };
  const fn = pages[page] || stationPage;
  try {
    await fn(view, id ? decodeURIComponent(id) : undefined);
  } catch (e) {
    if (e.status === 401) { api.clearToken(); render(); $("#signin-error").textContent = `Signed out: ${e.message}`; return; }
    view.append(errorBox(e));
  }
  const h1 = view.querySelector("h1");
  if (h1) { h1.tabIndex = -1; h1.focus({ preventScroll: true }); }
}

function every(ms, fn) {
  const t = setInterval(fn, ms);
  cleanup.push(() => clearInterval(t));
}

// --------------------------------------------------------------------------- station
function readingText(last) {
  if (!last) return "none yet";
  const f = last.fields;
  const keys = Object.keys(f).filter((k) => !/time|timestamp|firmware|status|\.n$/.test(k));
  const pick = ["current_a", "statistics.mean_a", "voltage_v", "power_w", "output_on",
    "temperature_c", "humidity_pct", "value"].filter((k) => k in f);
  let shown = (pick.length ? pick : keys).slice(0, 4);
  if (!shown.length) shown = Object.keys(f).slice(0, 4); // only sizes (a frame, a spectrum)
  return `${last.method}: ` + shown.map((k) => `${k} = ${typeof f[k] === "number" ? fmt(f[k]) : f[k]}`).join(", ");
}

async function stationPage(view) {
  const box = h("div", { class: "station" });
  view.append(h("h1", {}, "Station"), box);
  const draw = async () => {
    let s;
    try { s = await api.get("/console/station"); } catch (e) { box.replaceChildren(errorBox(e)); return; }
    const amb = s.ambient;
    const lit = s.lamps_lit || [];
    box.replaceChildren(
      h("p", { class: "station-name" }, s.station ? `Station ${s.station}` : "No station file loaded"),
      h("div", { class: "cards" },
        h("section", { class: "card", "aria-labelledby": "amb-h" },
          h("h2", { id: "amb-h" }, "Ambient"),
          amb ? h("p", { class: "big", id: "ambient" }, `${fmt(amb.temperature_c)} °C`,
            amb.humidity_pct !== null && amb.humidity_pct !== undefined ? `, ${fmt(amb.humidity_pct)} % RH` : "")
            : h("p", { id: "ambient" }, "no climate reading yet (read by the sequencer during runs)"),
          amb ? h("p", { class: "muted" }, `from ${amb.instrument}, ${ago(amb.wall_time)}`) : null),
        h("section", { class: "card", "aria-labelledby": "lit-h" },
          h("h2", { id: "lit-h" }, "Lamps lit"),
          lit.length ? h("ul", { id: "lamps-lit" }, lit.map((l) => h("li", {},
            `${l.lamp || "unknown lamp"} on ${l.channel}`,
            l.current_a !== undefined ? ` — ${fmt(l.current_a)} A` : "",
            l.run_id ? " (run " : "", l.run_id ? h("a", { href: `#/run/${l.run_id}` }, l.run_id) : "", l.run_id ? ")" : "")))
            : h("p", { id: "lamps-lit" }, "none"))),
      h("table", { class: "grid", id: "instruments" },
        h("caption", {}, "Instruments (latest reading: what the sequencer last read; the console never reads an instrument itself)"),
        h("thead", {}, h("tr", {}, ["Instrument", "Kind", "Connection", "Attempts", "Retries", "Resyncs", "Reopens", "Failures", "Latest reading", "When"].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, s.instruments.map((i) => {
          const hl = i.health || {};
          return h("tr", { "data-instrument": i.name },
            h("th", { scope: "row" }, i.name), h("td", {}, i.kind || "–"),
            h("td", {}, h("span", { class: `conn c-${i.connection}` }, i.connection)),
            ["attempts", "retries", "resyncs", "reopens", "failures"].map((c) =>
              h("td", { class: c === "failures" && hl[c] ? "num warn" : "num", title: c === "failures" && hl.last_error ? hl.last_error : null }, hl[c] ?? "–")),
            h("td", { class: "reading" }, readingText(i.last)),
            h("td", {}, i.last ? ago(i.last.wall_time) : "–"));
        }))));
  };
  await draw();
  every(3000, draw);
}

// --------------------------------------------------------------------------- queue, runs, submit
async function runsPage(view) {
  const table = h("div", { id: "runs" });
  view.append(h("h1", {}, "Queue and runs"), table);
  const draw = async () => {
    let page;
    try { page = await api.get("/runs?limit=50"); } catch (e) { table.replaceChildren(errorBox(e)); return; }
    const items = page.items;
    table.replaceChildren(h("table", { class: "grid" },
      h("caption", {}, "Newest first; state, current step and remaining lab time update live"),
      h("thead", {}, h("tr", {}, ["Run", "Protocol", "State", "Step", "Remaining (lab)", "Submitted"].map((c) => h("th", { scope: "col" }, c)))),
      h("tbody", {}, items.length ? items.map((r) => h("tr", { "data-run": r.id },
        h("th", { scope: "row" }, h("a", { href: `#/run/${r.id}` }, r.id)),
        h("td", {}, r.protocol), h("td", {}, badge(r.state)), h("td", {}, progress(r)),
        h("td", {}, remaining(r)), h("td", {}, `${r.created_at.slice(0, 19).replace("T", " ")} by ${r.submitted_by || "?"}`)))
        : h("tr", {}, h("td", { colspan: 6 }, "no runs yet")))));
  };
  await draw();
  let pending = null;
  const reader = new api.EventReader({ types: "run_state,step" }, () => {
    if (!pending) pending = setTimeout(() => { pending = null; draw(); }, 300);
  });
  cleanup.push(() => reader.close());
  every(15000, draw); // remaining lab time moves on between events
  if (canControl()) view.append(await submitForm());
}

function fieldFor(name, spec) {
  const id = `p-${name}`;
  const err = h("p", { class: "field-error", id: `${id}-err`, "data-error-for": name });
  const hint = h("p", { class: "hint", id: `${id}-hint` }, `${spec.description || ""} (${spec.type}${spec.required ? ", required" : ""})`);
  let input;
  const dflt = spec.default;
  if (spec.type === "boolean") {
    input = h("input", { id, name, type: "checkbox", checked: dflt === true });
  } else if (spec.type === "number" || spec.type === "integer") {
    input = h("input", { id, name, type: "number", step: spec.type === "integer" ? "1" : "any", value: dflt ?? null, required: spec.required });
  } else {
    input = h("input", { id, name, type: "text", value: Array.isArray(dflt) ? dflt.join(", ") : dflt ?? null, required: spec.required,
      placeholder: spec.type === "string_list" ? "comma-separated" : null });
  }
  input.setAttribute("aria-describedby", `${id}-hint ${id}-err`);
  input.dataset.type = spec.type;
  return h("div", { class: spec.type === "boolean" ? "field check" : "field" },
    h("label", { for: id }, name), input, hint, err);
}

function valueOf(input) {
  const t = input.dataset.type;
  const raw = input.value.trim();
  if (t === "boolean") return input.checked;
  if (raw === "") return undefined;
  if (t === "string_list") return raw.split(",").map((x) => x.trim()).filter(Boolean);
  if (t === "number" || t === "integer") return Number(raw);
  return raw;
}

async function submitForm() {
  const protocols = await api.get("/protocols");
  const sel = h("select", { id: "protocol", name: "protocol" }, protocols.map((p) => h("option", { value: p.name }, p.name)));
  const fields = h("div", { id: "fields" });
  const summary = h("div", { id: "dry-run", role: "status", "aria-live": "polite" });
  const submit = h("button", { type: "submit", id: "submit-run" }, "Submit run");
  const check = h("button", { type: "button", id: "check-run", class: "secondary" }, "Check (dry run)");
  const desc = h("p", { class: "hint", id: "protocol-desc" });
  const form = h("form", { id: "submit-form", novalidate: true, "aria-labelledby": "submit-h" },
    h("h2", { id: "submit-h" }, "Submit a protocol"),
    h("div", { class: "field" }, h("label", { for: "protocol" }, "Protocol"), sel, desc),
    fields, summary, h("div", { class: "buttons" }, check, submit));
  let timer = null;
  const current = () => protocols.find((p) => p.name === sel.value);
  const body = () => {
    const parameters = {};
    for (const input of fields.querySelectorAll("input")) {
      const v = valueOf(input);
      const spec = current().parameters[input.name];
      if (v === undefined) continue;
      if (input.dataset.type === "boolean" && v === false && spec.default === undefined) continue;
      parameters[input.name] = v;
    }
    return { protocol: sel.value, parameters };
  };
  const build = () => {
    const p = current();
    desc.textContent = p.description || "";
    fields.replaceChildren(...Object.entries(p.parameters).map(([n, s]) => fieldFor(n, s)));
    summary.replaceChildren();
  };
  let asked = 0;
  const dryRun = async () => {
    const mine = ++asked; // only the newest dry run's answer is shown (typing starts others)
    let rep;
    try { rep = await api.post("/protocols/validate", body()); } catch (e) {
      if (mine === asked) summary.replaceChildren(errorBox(e));
      return null;
    }
    if (mine !== asked) return rep;
    for (const e of fields.querySelectorAll(".field-error")) e.textContent = "";
    for (const i of fields.querySelectorAll("input")) i.removeAttribute("aria-invalid");
    const general = [];
    const place = (list, cls) => {
      for (const p of list) {
        const err = fields.querySelector(`[data-error-for="${CSS.escape(p.parameter)}"]`);
        if (err) {
          err.append(h("span", { class: cls }, p.message), " ");
          if (cls === "problem") fields.querySelector(`#p-${CSS.escape(p.parameter)}`).setAttribute("aria-invalid", "true");
        } else general.push(h("li", { class: cls }, `${p.parameter}: ${p.message}`));
      }
    };
    place(rep.problems, "problem");
    place(rep.warnings, "warning");
    summary.replaceChildren(
      h("p", { class: rep.valid ? "ok" : "error" }, rep.valid
        ? `Dry run passed${rep.estimated_lab_duration_s ? `; about ${labTime(rep.estimated_lab_duration_s)} of lab time` : ""}.`
        : `Dry run found ${rep.problems.length} problem(s); fix the marked fields.`),
      ...(general.length ? [h("ul", {}, general)] : []));
    return rep;
  };
  sel.addEventListener("change", build);
  fields.addEventListener("input", () => { clearTimeout(timer); timer = setTimeout(dryRun, 500); });
  check.addEventListener("click", dryRun);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearTimeout(timer);
    const rep = await dryRun();
    if (!rep || !rep.valid) { const bad = fields.querySelector("[aria-invalid]"); if (bad) bad.focus(); return; }
    try {
      const made = await api.post("/runs", body());
      say(`run ${made.id} submitted`);
      location.hash = `#/run/${made.id}`;
    } catch (e) { summary.replaceChildren(errorBox(e)); }
  });
  const pick = protocols.find((p) => p.name === "substitution");
  if (pick) sel.value = pick.name;
  build();
  return form;
}

// --------------------------------------------------------------------------- one run, live
function spreadSeries(points, windowS) {
  // ptp/mean of the bursts within the trailing window_s, as the stabilise step computes it
  // (the step judges it once a whole window has passed; before that it is the spread so far)
  const out = [];
  for (let i = 0; i < points.length; i++) {
    const t = points[i][0];
    const win = points.filter((p) => p[0] >= t - windowS - 1e-9 && p[0] <= t).map((p) => p[1]);
    if (win.length < 3) continue;
    const mean = win.reduce((a, b) => a + b, 0) / win.length;
    out.push([t, (Math.max(...win) - Math.min(...win)) / Math.abs(mean)]);
  }
  return out;
}

async function runPage(view, id) {
  let run = await api.get(`/runs/${encodeURIComponent(id)}`);
  const state = h("span", { id: "run-state", "aria-live": "polite" });
  const step = h("dd", { id: "run-step" });
  const rem = h("dd", { id: "run-remaining" });
  const prompt = h("section", { id: "prompt", class: "prompt", "aria-live": "assertive", hidden: true });
  const controls = h("div", { id: "controls", class: "buttons" });
  const refused = h("div", { id: "control-error" });
  const steps = h("ol", { id: "steps", class: "steps" });
  const alarms = h("ul", { id: "alarms", class: "alarms" });
  const resultBox = h("p", { id: "result-link" });
  const photo = h("canvas", { id: "chart-photocurrent", class: "chart", role: "img", "aria-label": "photocurrent chart" });
  const spread = h("canvas", { id: "chart-spread", class: "chart", role: "img", "aria-label": "stabilisation spread chart" });
  const streamState = h("span", { id: "stream-state", class: "muted" });
  view.append(
    h("h1", {}, `Run ${run.id}`),
    h("dl", { class: "facts" },
      h("dt", {}, "Protocol"), h("dd", {}, run.protocol),
      h("dt", {}, "State"), h("dd", {}, state),
      h("dt", {}, "Step"), step,
      h("dt", {}, "Remaining lab time"), rem,
      h("dt", {}, "Live"), h("dd", {}, streamState)),
    prompt, controls, refused, resultBox,
    h("div", { class: "two" },
      h("section", { "aria-labelledby": "steps-h" }, h("h2", { id: "steps-h" }, "Steps"), steps),
      h("section", { "aria-labelledby": "charts-h" },
        h("h2", { id: "charts-h" }, "Photocurrent"), photo,
        h("h2", {}, "Stabilisation spread against its limit"), spread,
        h("h2", { id: "alarms-h" }, "Alarms"), alarms)));

  const stepRows = new Map();
  const photoPts = new Map(); // quantity -> [[lab_s, A]]
  const stab = new Map(); // step name -> {points, window_s, limit_rel}
  const stepDetail = new Map();
  let alarmCount = 0;

  const act = async (action, bodyOf = () => undefined) => {
    try {
      run = await api.post(`/runs/${encodeURIComponent(id)}/${action}`, bodyOf());
      say(`${action}: run is ${run.state}`);
      refused.replaceChildren();
      drawRun();
    } catch (e) { say(`${action} refused: ${e.message}`); refused.replaceChildren(errorBox(e)); }
  };
  const drawRun = () => {
    state.replaceChildren(badge(run.state));
    step.textContent = progress(run);
    rem.textContent = remaining(run);
    const aw = run.awaiting;
    const asking = run.state === "awaiting_operator" && aw ? `${aw.prompt}\u0000${aw.mount}` : "";
    // rebuilt only when the question changes: a redraw must not take the focus off Confirm
    if (asking !== prompt.dataset.asking) {
      prompt.dataset.asking = asking;
      if (asking) {
        prompt.hidden = false;
        prompt.replaceChildren(h("h2", {}, "The run asks"), h("p", { class: "big", id: "prompt-text" }, aw.prompt),
          aw.mount ? h("p", {}, "Object to mount: ", h("strong", { id: "prompt-mount" }, aw.mount)) : null,
          canControl() ? h("button", { type: "button", id: "confirm", onclick: () => act("confirm", () => ({ answer: aw.mount ? { mounted: aw.mount } : {} })) },
            aw.mount ? `Confirm: ${aw.mount} is mounted` : "Confirm") : h("p", { class: "muted" }, "An operator confirms this step."));
      } else { prompt.hidden = true; prompt.replaceChildren(); }
    }
    if (canControl()) {
      // built once (a half-typed abort reason survives redraws); only their states change
      if (!controls.firstChild) {
        const reason = h("input", { id: "abort-reason", type: "text", name: "reason", placeholder: "why (kept in the journal)" });
        controls.append(
          h("button", { type: "button", id: "pause", onclick: () => act("pause") }, "Pause"),
          h("button", { type: "button", id: "resume", onclick: () => act("resume") }, "Resume"),
          h("label", { for: "abort-reason", class: "inline" }, "Abort reason"), reason,
          h("button", { type: "button", id: "abort", class: "danger",
            onclick: () => act("abort", () => (reason.value.trim() ? { reason: reason.value.trim() } : undefined)) }, "Abort"));
      }
      const inFlight = IN_FLIGHT.includes(run.state) || run.state === "queued";
      $("#pause", controls).disabled = !["running", "awaiting_operator"].includes(run.state);
      $("#resume", controls).disabled = run.state !== "paused";
      $("#abort", controls).disabled = !inFlight;
    }
    if (run.state === "completed" || run.state === "imported") {
      resultBox.replaceChildren(h("a", { href: `#/result/${run.id}`, id: "open-result", class: "button-link" }, "Open the result"));
    } else if (TERMINAL.includes(run.state)) {
      resultBox.replaceChildren(h("span", { class: "error" }, `Run ended ${run.state}${run.failure_reason ? `: ${run.failure_reason}` : ""}`));
    }
    if (TERMINAL.includes(run.state)) {
      // a step cut off by the run's end has no end event of its own
      for (const li of steps.querySelectorAll("li.st-running")) {
        li.className = "st-cut";
        const st = li.querySelector(".step-status");
        if (st) st.textContent = `not finished (run ${run.state})`;
      }
    }
  };
  let frame = 0;
  const drawCharts = () => {
    if (frame) return;
    frame = requestAnimationFrame(() => {
      frame = 0;
      lineChart(photo, [...photoPts].map(([q, pts]) => ({ label: q, points: pts })),
        { title: "Photocurrent against lab time", xLabel: "lab time (s)", yLabel: "A" });
      const series = [];
      let limit = null;
      for (const [name, s] of stab) {
        series.push({ label: `${name} spread`, points: spreadSeries(s.points, s.window_s) });
        if (s.limit_rel !== null) limit = { ...s };
      }
      if (limit && series.some((s) => s.points.length)) {
        const xs = series.flatMap((s) => s.points.map((p) => p[0]));
        series.push({ label: `limit ${fmt(limit.limit_rel)}`, points: [[Math.min(...xs), limit.limit_rel], [Math.max(...xs), limit.limit_rel]], dashed: true, color: "#b3261e" });
      }
      lineChart(spread, series, { title: "Stabilisation spread (ptp/mean) against its limit", xLabel: "lab time (s)", yLabel: "relative spread", yMin: 0 });
    });
  };
  const onStep = (d) => {
    let li = stepRows.get(d.step_index);
    if (!li) {
      li = h("li", { "data-step": d.step });
      stepRows.set(d.step_index, li);
      const after = [...stepRows.keys()].filter((k) => k > d.step_index).sort((a, b) => a - b)[0];
      if (after !== undefined) steps.insertBefore(li, stepRows.get(after)); else steps.append(li);
    }
    if (d.phase === "start") stepDetail.set(d.step, d.detail || {});
    const status = d.phase === "start" ? "running" : d.status;
    li.className = `st-${status}`;
    li.replaceChildren(h("span", { class: "step-name" }, d.step), " ", h("span", { class: "step-status" }, status),
      d.lab_time_s !== null && d.lab_time_s !== undefined ? h("span", { class: "muted" }, ` at ${labTime(d.lab_time_s)}`) : "");
    if (d.phase === "start") {
      run = { ...run, step: d.step, step_index: d.step_index };
      drawRun();
    }
  };
  const onReading = (d) => {
    if (d.kind === "note" && String(d.quantity).startsWith("alarm.")) return; // the alarm event says it
    if (d.unit === "A" && d.kind === "reading" && (d.instrument || "").includes("photometer") && d.lab_time_s !== null) {
      if (!photoPts.has(d.quantity)) photoPts.set(d.quantity, []);
      photoPts.get(d.quantity).push([d.lab_time_s, d.value]);
      if (d.quantity === "stabilisation_photocurrent" && d.step) {
        if (!stab.has(d.step)) {
          const det = stepDetail.get(d.step) || {};
          stab.set(d.step, { points: [], window_s: Number(det.window_s ?? 900), limit_rel: det.limit_rel !== undefined ? Number(det.limit_rel) : null });
        }
        stab.get(d.step).points.push([d.lab_time_s, d.value]);
      }
      drawCharts();
    }
  };
  const onAlarm = (d) => {
    alarmCount += 1;
    alarms.append(h("li", { class: "alarm" }, h("strong", {}, d.kind), `: ${d.message}`));
    say(`alarm ${d.kind}: ${d.message}`);
  };
  drawRun();
  drawCharts();
  alarms.append(h("li", { class: "muted", id: "no-alarms" }, "none"));
  const reader = new api.EventReader({ run_id: id, types: "run_state,step,reading,alarm,result", since: 0 }, (type, ev) => {
    const d = ev.data || {};
    if (type === "run_state" && d.run) { run = { ...run, ...d.run }; drawRun(); say(`run ${id} is ${run.state}`); }
    else if (type === "step") onStep(d);
    else if (type === "reading") onReading(d);
    else if (type === "alarm") { $("#no-alarms")?.remove(); onAlarm(d); }
    else if (type === "result") { run = { ...run }; drawRun(); }
  }, (st, msg) => { streamState.textContent = st === "open" ? "following events" : `${st}${msg ? `: ${msg}` : ""}`; });
  cleanup.push(() => reader.close());
  // the progress fields (remaining lab time) move between events: refresh them now and then
  every(10000, async () => {
    try { run = { ...run, ...(await api.get(`/runs/${encodeURIComponent(id)}`)) }; drawRun(); } catch { /* the stream says */ }
  });
  void alarmCount;
}

// --------------------------------------------------------------------------- results
const num = (v, digits = 4) => (typeof v === "number" ? Number(v.toPrecision(digits)).toString() : v ?? "–");

function arrays(obj) {
  // [x, y] number arrays of a spectrum export, whatever its field names
  const keys = Object.keys(obj || {}).filter((k) => Array.isArray(obj[k]) && obj[k].length && typeof obj[k][0] === "number");
  const x = keys.find((k) => /wavelength/.test(k)) || keys[0];
  const y = keys.find((k) => k !== x && /flux|w_per_nm|spectral|values?$|power/.test(k)) || keys.find((k) => k !== x);
  return x && y ? [obj[x].map((v, i) => [v, obj[y][i]]), x, y] : null;
}

async function plotSpectrum(runId, dut, canvas, note, fromResult) {
  let s = null;
  try {
    s = await api.get(`/runs/${encodeURIComponent(runId)}/duts/${encodeURIComponent(dut)}/spectrum?format=json`);
  } catch (e) {
    if (e.status !== 404 || !fromResult) {
      note.textContent = `spectrum: ${e.message}`;
      lineChart(canvas, [], { title: `Spectrum of ${dut}` });
      return;
    }
    // a daemon without the spectrum export: the result carries the same calibrated spectrum
    s = fromResult;
    note.textContent = "spectral radiant flux from the run's result";
  }
  const got = arrays(s.spectrum || s);
  if (!got) { note.textContent = "the spectrum has no arrays to plot"; return; }
  lineChart(canvas, [{ label: `${dut} (W/nm)`, points: got[0] }], { title: `Spectrum of ${dut}`, xLabel: "wavelength (nm)", yLabel: "W/nm" });
}

async function plotDistribution(runId, dut, canvas, note) {
  try {
    const d = await api.get(`/runs/${encodeURIComponent(runId)}/duts/${encodeURIComponent(dut)}/distribution?format=json`);
    const theta = d.theta_deg || d.gamma_deg || d.vertical_angles_deg;
    const phi = d.phi_deg || d.c_deg || d.horizontal_angles_deg || [0];
    const I = d.intensity_cd || d.intensity || d.candela;
    if (!theta || !I) { note.textContent = "the distribution export has no θ/intensity arrays to plot"; return; }
    const rows = Array.isArray(I[0]) ? I : [I];
    // intensity[i][j] at theta[i], phi[j] (CONTRACTS); a few C-planes
    const cols = Array.isArray(I[0]) ? I[0].length : 1;
    const planes = [...new Set([0, Math.floor(cols / 4), Math.floor(cols / 2)])].filter((j) => j < cols);
    lineChart(canvas, planes.map((j) => ({ label: `φ = ${num(phi[j] ?? 0, 3)}°`, points: theta.map((t, i) => [t, rows[i]?.[j] ?? rows[0][i]]) })),
      { title: `Intensity distribution of ${dut}`, xLabel: "θ (deg)", yLabel: d.unit || "cd" });
  } catch (e) {
    note.textContent = e.status === 404 ? `no distribution export for ${dut} on this daemon (${e.message})` : `distribution: ${e.message}`;
    lineChart(canvas, [], { title: `Distribution of ${dut}` });
  }
}

async function resultPage(view, id) {
  const res = await api.get(`/runs/${encodeURIComponent(id)}/result`);
  const base = `${api.API}/runs/${encodeURIComponent(id)}`;
  const duts = Object.entries(res.duts || {});
  view.append(
    h("h1", {}, `Result of run ${id}`),
    h("p", {}, h("a", { href: `#/run/${id}` }, "Back to the run"), ` · protocol ${res.protocol}`),
    h("p", { class: "links", id: "result-files" }, "Files: ",
      fileLink(`${base}/report?format=html`, "Report (HTML)", `spherelab-${id}.html`, true), " · ",
      fileLink(`${base}/report?format=pdf`, "Report (PDF)", `spherelab-${id}.pdf`), " · ",
      fileLink(`${base}/readings?format=csv&limit=10000`, "Readings (CSV)", `spherelab-${id}-readings.csv`), " · ",
      fileLink(`${base}/result`, "Result (JSON)", `spherelab-${id}-result.json`)),
    h("table", { class: "grid", id: "dut-results" },
      h("caption", {}, "Per DUT: luminous flux with its expanded uncertainty (k = 2) and the correction factors"),
      h("thead", {}, h("tr", {}, ["DUT", "Φ (lm)", "U, k=2 (lm)", "U rel (%)", "ηv (lm/W)", "ks", "F", "αv", "cv", "CCT (K)"].map((c) => h("th", { scope: "col" }, c)))),
      h("tbody", {}, duts.length ? duts.map(([name, d]) => {
        const U = d.uncertainty?.U_k2_lm;
        return h("tr", { "data-dut": name }, h("th", { scope: "row" }, name), h("td", { class: "num" }, num(d.flux_lm, 5)),
          h("td", { class: "num" }, num(U, 3)), h("td", { class: "num" }, typeof U === "number" && d.flux_lm ? num((100 * U) / d.flux_lm, 3) : "–"),
          h("td", { class: "num" }, num(d.efficacy_lm_per_w)), h("td", { class: "num" }, num(d.ks, 5)), h("td", { class: "num" }, num(d.F, 5)),
          h("td", { class: "num" }, num(d.alpha_v, 5)), h("td", { class: "num" }, num(d.cv, 5)), h("td", { class: "num" }, num(d.cct_k, 5)));
      }) : h("tr", {}, h("td", { colspan: 10 }, "this result has no DUTs")))));
  for (const [name] of duts) {
    const sc = h("canvas", { class: "chart", role: "img", id: `spectrum-${name}` });
    const dc = h("canvas", { class: "chart", role: "img", id: `distribution-${name}` });
    const sn = h("p", { class: "muted" });
    const dn = h("p", { class: "muted" });
    const dbase = `${base}/duts/${encodeURIComponent(name)}`;
    view.append(h("section", { class: "dut", "aria-labelledby": `h-${name}` },
      h("h2", { id: `h-${name}` }, name),
      h("p", { class: "links" }, "Photometric files: ", fileLink(`${dbase}/distribution?format=ies`, "IES LM-63", `${name}.ies`), " · ",
        fileLink(`${dbase}/distribution?format=ldt`, "EULUMDAT", `${name}.ldt`), " · ",
        fileLink(`${dbase}/spectrum?format=csv`, "Spectrum (CSV)", `${name}-spectrum.csv`)),
      h("div", { class: "two" }, h("div", {}, h("h3", {}, "Spectrum"), sc, sn), h("div", {}, h("h3", {}, "Intensity distribution"), dc, dn))));
    plotSpectrum(id, name, sc, sn, res.duts[name].spectral_radiant_flux);
    plotDistribution(id, name, dc, dn);
  }
}

// --------------------------------------------------------------------------- inventory
async function inventoryPage(view) {
  const me = await api.get("/console/whoami");
  const kinds = me.calibration_kinds || [];
  const lamps = await api.get("/lamps");
  const now = Date.now();
  const calRows = [];
  for (const kind of kinds) {
    let recs = [];
    try { recs = await api.get(`/calibrations/${kind}`); } catch (e) { calRows.push(h("tr", {}, h("td", { colspan: 6 }, `${kind}: ${e.message}`))); continue; }
    for (const c of recs) {
      const status = (c.expired ? "expired" : c.superseded_by ? `superseded by ${c.superseded_by}` : c.current ? "current" : "valid")
        + (c.source === "station" ? " (station file)" : "");
      calRows.push(h("tr", { class: c.expired ? "expired" : "", "data-calibration": c.id ?? `station:${c.name}` },
        h("td", {}, kind), h("th", { scope: "row" }, c.name), h("td", {}, c.slot || "–"),
        h("td", {}, (c.valid_from || "").slice(0, 10)), h("td", {}, c.valid_until ? c.valid_until.slice(0, 10) : "open"),
        h("td", {}, h("span", { class: `validity v-${c.expired ? "expired" : c.current ? "current" : "other"}` }, status))));
    }
  }
  view.append(
    h("h1", {}, "Calibrations and lamps"),
    h("section", { "aria-labelledby": "lamps-h" }, h("h2", { id: "lamps-h" }, "Lamp inventory"),
      h("table", { class: "grid", id: "lamps" },
        h("caption", {}, "Burn hours against each lamp's limit"),
        h("thead", {}, h("tr", {}, ["Lamp", "Kind", "Certificate", "Burn hours", "Limit (h)", "Used", "Valid until"].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, lamps.length ? lamps.map((l) => {
          const frac = l.max_burn_hours ? l.burn_hours / l.max_burn_hours : null;
          const expired = l.valid_until && Date.parse(l.valid_until) < now;
          return h("tr", { "data-lamp": l.name, class: frac !== null && frac >= 1 ? "expired" : "" },
            h("th", { scope: "row" }, l.name), h("td", {}, l.kind), h("td", {}, l.certificate_id || "–"),
            h("td", { class: "num" }, num(l.burn_hours, 4)), h("td", { class: "num" }, l.max_burn_hours ?? "none"),
            h("td", {}, frac === null ? "–" : h("meter", { min: 0, max: 1, low: 0.75, high: 0.9, optimum: 0, value: Math.min(frac, 1), "aria-label": `${l.name} burn hours used` }),
              frac === null ? "" : ` ${(100 * frac).toFixed(1)} %${frac >= 1 ? " — over its limit" : ""}`),
            h("td", {}, l.valid_until ? `${l.valid_until.slice(0, 10)}${expired ? " (expired)" : ""}` : "open"));
        }) : h("tr", {}, h("td", { colspan: 7 }, "no lamps in the inventory (POST /lamps, admin)"))))),
    h("section", { "aria-labelledby": "cal-h" }, h("h2", { id: "cal-h" }, "Calibration records"),
      h("table", { class: "grid", id: "calibrations" },
        h("caption", {}, "Every record with its validity; expired ones are marked"),
        h("thead", {}, h("tr", {}, ["Kind", "Name", "Slot", "Valid from", "Valid until", "Status"].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, calRows.length ? calRows : h("tr", {}, h("td", { colspan: 6 }, "no calibration records stored"))))));
}

// --------------------------------------------------------------------------- start
$("#signin-form").addEventListener("submit", signIn);
$("#signout").addEventListener("click", signOut);
window.addEventListener("hashchange", render);
if (api.token()) {
  // a stored token may have been revoked since: ask again before showing anything
  api.get("/console/whoami").then((me) => { api.setRole(me.role); render(); }, () => { api.clearToken(); render(); });
} else render();
