//! console/app.js: the whole behaviour of lamina's browser console (issue 21).
//!
//! It owns: the single-page app that `GET /` serves (console/index.html is
//! only its shell, console/style.css its look); the sign-in against
//! `/api/v1/session` (an HttpOnly cookie, never seen here); the hash routes
//! #/rig, #/capture, #/jobs[/<id>], #/captures/<id>, #/scans[/<id>]; every
//! request to the public API under `/api/v1/…` (same origin, `fetch` with
//! `credentials: 'same-origin'`, EventSource for the event streams); the
//! followers of job event streams and their reconnection (the `#connection`
//! indicator, `Last-Event-ID` / `?after=` replay, a `GET` of each job once the
//! daemon is back); the slice viewer (synchronised zoom and pan, contrast on
//! a canvas), the depth-profile plot (SVG), and the deep-zoom mosaic viewer.
//!
//! Plain ES module: no framework, no build step, nothing fetched from another
//! origin. Errors of the API (`{"error": code, "message": text}`) are shown
//! next to the control that caused them.

const FINAL = new Set(['done', 'failed', 'cancelled', 'interrupted']);
const ACTIVE = new Set(['running', 'solving']);
const EVENT_KINDS = ['state', 'frame', 'retake', 'solve', 'result', 'calibration_frame', 'tile',
  'scan_progress', 'tile_selection', 'depths', 'medium', 'solved_again', 'return_check', 'stage', 'shutdown'];
/** Event streams open at once (a browser has 6 HTTP/1.1 connections per host). */
const MAX_FOLLOWERS = 3;

// ---------------------------------------------------------------- helpers

const $ = (sel, root = document) => root.querySelector(sel);
const enc = encodeURIComponent;

/** `el('p', {class: 'x', text: 'hi', onclick: f}, child, …)`. */
function el(tag, props = {}, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(props || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k === 'dataset') Object.assign(e.dataset, v);
    else if (k.startsWith('on') && typeof v === 'function') e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? '' : String(v));
  }
  for (const k of kids.flat()) {
    if (k === null || k === undefined || k === false) continue;
    e.append(k instanceof Node ? k : String(k));
  }
  return e;
}

function fmt(v, digits = 2) {
  if (v === null || v === undefined) return '–';
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toFixed(digits);
  return String(v);
}

function duration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return '–';
  s = Math.max(0, Math.round(s));
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
  return h ? `${h} h ${m} min` : m ? `${m} min ${r} s` : `${r} s`;
}

function age(iso) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return '';
  const s = (Date.now() - t) / 1000;
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  if (s < 172800) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} days ago`;
}

/** A job error in any of the API's shapes: `{code, message}` or `{error, message}`. */
function errorText(e) {
  if (!e) return '';
  const code = e.code || e.error || '';
  return code ? `${e.message || ''} (${code})` : (e.message || String(e));
}

/** Shows `err` (an ApiError or text) in `box`; empties and hides it for null. */
function showError(box, err) {
  if (!box) return;
  box.textContent = err ? String(err) : '';
  box.hidden = !err;
}

/** A labelled form control in a `div.field`. */
function field(labelText, control, hint) {
  const hintEl = hint ? el('small', { class: 'hint', id: `${control.id}-hint`, text: hint }) : null;
  if (hintEl) control.setAttribute('aria-describedby', hintEl.id);
  return el('div', { class: 'field' }, el('label', { for: control.id, text: labelText }), control, hintEl);
}

/** Timers, listeners and closers of one page, all ended when it is left. */
class Scope {
  constructor() { this.alive = true; this.closers = []; }
  timeout(fn, ms) {
    const t = setTimeout(() => { if (this.alive) fn(); }, ms);
    this.closers.push(() => clearTimeout(t));
    return t;
  }
  on(target, type, fn, opts) {
    target.addEventListener(type, fn, opts);
    this.closers.push(() => target.removeEventListener(type, fn, opts));
  }
  add(fn) { this.closers.push(fn); }
  close() {
    this.alive = false;
    for (const f of this.closers.splice(0)) { try { f(); } catch { /* closing anyway */ } }
  }
}

// ---------------------------------------------------------------- API

class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
  toString() {
    const where = this.status ? `HTTP ${this.status}` : '';
    const tag = [this.code, where].filter(Boolean).join(', ');
    return tag ? `${this.message} (${tag})` : this.message;
  }
}

async function errorOf(res) {
  let code = '';
  let message = `HTTP ${res.status} ${res.statusText || ''}`.trim();
  try {
    const j = await res.json();
    if (j && j.error) { code = String(j.error); message = j.message || message; }
  } catch { /* not JSON */ }
  return new ApiError(res.status, code, message);
}

/**
 * One request to the API. JSON in and out; `raw: true` returns the Response
 * (for images). A 4xx/5xx throws an ApiError with the API's code and message;
 * a 401 also sends the operator back to the sign-in (unless `noAuthRedirect`).
 */
async function api(path, opts = {}) {
  const init = { method: opts.method || 'GET', credentials: 'same-origin', cache: 'no-store', headers: {} };
  if (!opts.raw) init.headers.accept = 'application/json';
  if (opts.body !== undefined) {
    init.headers['content-type'] = 'application/json';
    init.body = JSON.stringify(opts.body);
  }
  if (opts.signal) init.signal = opts.signal;
  let res;
  try {
    res = await fetch(path, init);
  } catch (e) {
    if (e && e.name === 'AbortError') throw e;
    conn.down();
    throw new ApiError(0, 'unreachable', 'the daemon cannot be reached');
  }
  conn.up();
  if (res.ok) {
    if (opts.raw) return res;
    if (res.status === 204) return null;
    const text = await res.text();
    return text ? JSON.parse(text) : null;
  }
  const err = await errorOf(res);
  if (res.status === 401 && !opts.noAuthRedirect) session.lost(err);
  throw err;
}

/** Whether the daemon answers at all (its health route is open). */
async function reachable() {
  try {
    const r = await fetch('/api/v1/healthz', { credentials: 'same-origin', cache: 'no-store' });
    return r.status < 500 || r.status === 503;
  } catch {
    return false;
  }
}

// ---------------------------------------------------------------- connection

/** The `#connection` indicator: "connected", or "reconnecting…" while the daemon is away. */
const conn = {
  ok: true,
  timer: null,
  listeners: new Set(),
  show() {
    const e = $('#connection');
    if (!e) return;
    e.textContent = this.ok ? 'connected' : 'reconnecting… (the daemon does not answer)';
    e.classList.toggle('ok', this.ok);
    e.classList.toggle('down', !this.ok);
  },
  up() {
    if (this.ok) return;
    this.ok = true;
    clearTimeout(this.timer);
    this.timer = null;
    this.show();
    for (const f of [...this.listeners]) { try { f(); } catch (e) { console.error(e); } }
  },
  down() {
    if (!this.ok) return;
    this.ok = false;
    this.show();
    this.poll();
  },
  poll() {
    clearTimeout(this.timer);
    this.timer = setTimeout(async () => {
      if (await reachable()) this.up(); else this.poll();
    }, 1500);
  },
};

/**
 * Follows one job's event stream. EventSource reconnects by itself (with
 * `Last-Event-ID`); when the browser gives up (CLOSED) the follower opens it
 * again with `?after=<last id>`. A stream that ends while the daemon is up
 * (the job settled) calls `onQuiet`, for the owner to `GET` the job.
 */
class Follower {
  constructor(url, onEvent, onQuiet) {
    this.url = url;
    this.onEvent = onEvent;
    this.onQuiet = onQuiet;
    this.lastId = null;
    this.closed = false;
    this.es = null;
    this.open();
  }
  open() {
    if (this.closed) return;
    const url = this.lastId ? `${this.url}${this.url.includes('?') ? '&' : '?'}after=${enc(this.lastId)}` : this.url;
    const es = new EventSource(url);
    this.es = es;
    es.onopen = () => conn.up();
    for (const kind of EVENT_KINDS) {
      es.addEventListener(kind, (ev) => {
        if (ev.lastEventId) this.lastId = ev.lastEventId;
        let data = {};
        try { data = JSON.parse(ev.data); } catch { /* keep {} */ }
        if (kind === 'shutdown') conn.down();
        this.onEvent(kind, data);
        if (kind === 'state' && FINAL.has(data.state)) this.close();
      });
    }
    es.onerror = () => this.failed(es);
  }
  async failed(es) {
    if (this.closed || es !== this.es) return;
    const up = await reachable();
    if (this.closed || es !== this.es) return;
    if (up) {
      conn.up();
      if (this.onQuiet) this.onQuiet();
    } else {
      conn.down();
    }
    if (es.readyState === EventSource.CLOSED) setTimeout(() => this.reopen(), 2000);
  }
  reopen() {
    if (!this.closed && (!this.es || this.es.readyState === EventSource.CLOSED)) this.open();
  }
  get dead() { return this.closed || (this.es && this.es.readyState === EventSource.CLOSED); }
  close() {
    this.closed = true;
    if (this.es) this.es.close();
  }
}

// ---------------------------------------------------------------- session

const session = {
  required: false,
  signedIn: true,
  supported: true,
  async check() {
    try {
      const s = await api('/api/v1/session', { noAuthRedirect: true });
      this.required = !!s.token_required;
      this.signedIn = !!s.signed_in;
    } catch (e) {
      if (e.status === 404 || e.status === 405) {
        // A daemon without the session route: nothing to sign in to.
        this.supported = false;
        this.required = false;
        this.signedIn = true;
      } else {
        throw e;
      }
    }
  },
  lost(err) {
    if (!this.supported) return;
    this.required = true;
    this.signedIn = false;
    showSignIn(err && err.code === 'wrong_token' ? null : 'Please sign in again.');
  },
};

function showSignIn(note) {
  closePage();
  $('#nav').hidden = true;
  $('#sign-out').hidden = true;
  $('#main').hidden = true;
  $('#signin').hidden = false;
  showError($('#sign-in-error'), note || null);
  $('#token').focus();
}

function hideSignIn() {
  $('#signin').hidden = true;
  $('#main').hidden = false;
  $('#nav').hidden = false;
  $('#sign-out').hidden = !(session.supported && session.required);
}

async function signIn(ev) {
  ev.preventDefault();
  const box = $('#sign-in-error');
  const button = $('#sign-in');
  showError(box, null);
  button.disabled = true;
  try {
    await api('/api/v1/session', { method: 'POST', body: { token: $('#token').value.trim() }, noAuthRedirect: true });
    session.signedIn = true;
    $('#token').value = '';
    route();
  } catch (e) {
    showError(box, e);
  } finally {
    button.disabled = false;
  }
}

async function signOut() {
  try {
    await api('/api/v1/session', { method: 'DELETE', noAuthRedirect: true });
  } catch (e) {
    console.warn('sign out', e);
  }
  session.signedIn = false;
  await session.check().catch(() => {});
  if (session.required && !session.signedIn) showSignIn(); else route();
}

// ---------------------------------------------------------------- router

let page = null;

function closePage() {
  if (page) page.close();
  page = null;
}

function route() {
  if (session.required && !session.signedIn) { showSignIn(); return; }
  hideSignIn();
  closePage();
  const parts = (location.hash.replace(/^#\/?/, '') || 'jobs').split('/').filter(Boolean).map(decodeURIComponent);
  const main = $('#main');
  main.replaceChildren();
  const section = parts[0] || 'jobs';
  for (const a of document.querySelectorAll('#nav a')) {
    const on = a.id === `nav-${section}` || (section === 'captures' && a.id === 'nav-jobs');
    if (on) a.setAttribute('aria-current', 'page'); else a.removeAttribute('aria-current');
  }
  const scope = new Scope();
  let reconnect = null;
  const ctx = { scope, main, onReconnect: (f) => { reconnect = f; } };
  switch (section) {
    case 'rig': rigPage(ctx); break;
    case 'capture': capturePage(ctx); break;
    case 'captures': if (parts[1]) resultPage(ctx, parts[1]); else jobsPage(ctx, null); break;
    case 'scans': if (parts[1]) scanPage(ctx, parts[1]); else scansPage(ctx); break;
    default: jobsPage(ctx, parts[1] || null);
  }
  page = { close: () => scope.close(), reconnect: () => reconnect && reconnect() };
  document.title = `lamina · ${section}`;
}

conn.listeners.add(() => { if (page) page.reconnect(); });

// ---------------------------------------------------------------- jobs

function jobProgress(j) {
  const p = j.progress || {};
  if (j.state === 'done') return [1, 'done'];
  if (j.state === 'solving' && p.stage_total) return [p.stage_done / p.stage_total, `solving: ${p.stage || ''} ${p.stage_done}/${p.stage_total}`];
  if (j.state === 'solving') return [null, `solving${p.stage ? ': ' + p.stage : ''}`];
  // A scan counts its tiles where a capture counts frames.
  const unit = j.kind === 'scan' ? 'tiles' : 'frames';
  if (p.frames_total) return [p.frames_done / p.frames_total, `${p.frames_done} of ${p.frames_total} ${unit}`];
  return [j.state === 'queued' ? 0 : null, ''];
}

/** The job list (#/jobs), each job followed by its event stream while it is not settled. */
function jobsPage({ scope, main, onReconnect }, focusId) {
  const rows = new Map();
  const list = el('ul', { class: 'jobs', id: 'jobs', 'aria-label': 'Jobs, newest first' });
  const err = el('p', { class: 'error', role: 'alert', id: 'jobs-error', hidden: true });
  const empty = el('p', { class: 'muted', text: 'No jobs yet.', hidden: true });
  main.append(el('h1', { text: 'Jobs' }),
    el('p', {}, el('a', { href: '#/capture', text: 'New capture' }), ' · ', el('a', { href: '#/scans', text: 'New scan' })),
    err, empty, list);
  let focused = false;

  function setState(r, state, error) {
    if (!state) return;
    r.state = state;
    r.row.dataset.state = state;
    r.stateEl.textContent = state;
    r.stateEl.className = `job-state badge state-${state}`;
    r.cancel.hidden = FINAL.has(state);
    if (state === 'done') setProgress(r, 1, r.kind === 'scan' ? r.ptext.textContent : 'done');
    if (error !== undefined) r.msg.textContent = errorText(error);
    if (r.kind === 'capture') r.open.hidden = state !== 'done';
  }

  function setProgress(r, frac, text) {
    if (frac === null || frac === undefined || !Number.isFinite(frac)) r.bar.removeAttribute('value');
    else r.bar.value = Math.max(0, Math.min(1, frac));
    if (text !== undefined) r.ptext.textContent = text;
  }

  function makeRow(j) {
    const r = { id: j.id, kind: j.kind || 'capture', state: null, follower: null };
    r.stateEl = el('span', { class: 'job-state badge' });
    r.bar = el('progress', { max: 1, value: 0, 'aria-label': `progress of job ${j.id}` });
    r.ptext = el('span', { class: 'progress-text' });
    r.msg = el('p', { class: 'job-error' });
    r.actionErr = el('p', { class: 'error', role: 'alert', hidden: true });
    r.cancel = el('button', { type: 'button', class: 'cancel', text: 'Cancel', 'aria-label': `Cancel job ${j.id}` });
    r.cancel.addEventListener('click', async () => {
      showError(r.actionErr, null);
      r.cancel.disabled = true;
      try {
        const path = r.kind === 'scan' ? `/api/v1/scans/${enc(r.id)}/cancel` : `/api/v1/jobs/${enc(r.id)}/cancel`;
        const j2 = await api(path, { method: 'POST' });
        if (j2 && j2.state) setState(r, j2.state);
      } catch (e) {
        showError(r.actionErr, e);
      } finally {
        r.cancel.disabled = false;
      }
    });
    const href = r.kind === 'scan' ? `#/scans/${enc(j.id)}` : r.kind === 'capture' ? `#/captures/${enc(j.id)}` : null;
    r.open = href ? el('a', { class: 'job-open', href, text: r.kind === 'scan' ? 'Open scan' : 'Open result' }) : el('span');
    r.title = el('span', { class: 'job-title' });
    r.row = el('li', { class: 'job', dataset: { jobId: j.id, kind: r.kind } },
      el('div', { class: 'job-head' }, el('span', { class: 'kind', text: r.kind }), r.title, r.stateEl),
      el('div', { class: 'job-progress' }, r.bar, r.ptext),
      el('div', { class: 'job-actions' }, r.open, r.cancel),
      r.msg, r.actionErr);
    return r;
  }

  function fromJob(r, j) {
    r.job = j;
    r.title.textContent = `${j.label ? j.label + ' · ' : ''}${j.id}`;
    r.title.title = `created ${j.created_at || ''}`;
    if (!r.follower || r.follower.dead || FINAL.has(j.state)) {
      const [frac, text] = jobProgress(j);
      setProgress(r, frac, text);
    }
    setState(r, j.state, j.error || null);
  }

  function onEvent(r, kind, d) {
    switch (kind) {
      case 'state': setState(r, d.state, d.error || null); break;
      case 'frame': setProgress(r, d.of ? d.k / d.of : null, `frame ${d.k} of ${d.of}`); break;
      case 'solve': setProgress(r, d.total ? d.done / d.total : null, `solving: ${d.stage} ${d.done}/${d.total}`); break;
      case 'calibration_frame': setProgress(r, d.of ? d.k / d.of : null, `pattern ${d.k} of ${d.of}`); break;
      case 'scan_progress':
        setProgress(r, d.tiles_total ? d.tiles_done / d.tiles_total : null,
          `${d.tiles_done} of ${d.tiles_total} tiles${d.eta_s != null ? ', ETA ' + duration(d.eta_s) : ''}`);
        break;
      case 'retake': r.msg.textContent = `re-take ${d.retakes}: ${d.reason}`; break;
      case 'result': if (r.kind === 'capture') setProgress(r, 1, d.solved ? `solved: T = ${(d.depths || []).map((t) => fmt(t)).join(', ')}` : 'frames stored'); break;
      default: break;
    }
  }

  async function refreshOne(r) {
    try {
      const j = await api(`/api/v1/jobs/${enc(r.id)}`);
      if (scope.alive) { fromJob(r, j); manage(); }
    } catch (e) {
      if (scope.alive) showError(r.actionErr, e);
    }
  }

  /** Streams for the settling jobs, running ones first, at most MAX_FOLLOWERS. */
  function manage() {
    const rank = (s) => (ACTIVE.has(s) ? 0 : s === 'paused' ? 1 : 2);
    const want = [...rows.values()].filter((r) => !FINAL.has(r.state))
      .sort((a, b) => rank(a.state) - rank(b.state)).slice(0, MAX_FOLLOWERS);
    for (const r of rows.values()) {
      if (!want.includes(r) && r.follower) { r.follower.close(); r.follower = null; }
    }
    for (const r of want) {
      if (r.follower && !r.follower.closed) { if (r.follower.dead) r.follower.reopen(); continue; }
      const url = (r.job && r.job.links && r.job.links.events) || `/api/v1/jobs/${enc(r.id)}/events`;
      const last = r.follower ? r.follower.lastId : null;
      r.follower = new Follower(url, (k, d) => onEvent(r, k, d), () => refreshOne(r));
      if (last) r.follower.lastId = last;
    }
  }

  async function refresh() {
    try {
      const res = await api('/api/v1/jobs?limit=100');
      if (!scope.alive) return;
      showError(err, null);
      const jobs = res.jobs || [];
      empty.hidden = jobs.length > 0;
      let prev = null;
      for (const j of jobs) {
        let r = rows.get(j.id);
        if (!r) { r = makeRow(j); rows.set(j.id, r); }
        fromJob(r, j);
        if (prev) { if (prev.row.nextSibling !== r.row) prev.row.after(r.row); } else if (list.firstChild !== r.row) list.prepend(r.row);
        prev = r;
      }
      manage();
      if (focusId && !focused && rows.has(focusId)) {
        focused = true;
        const row = rows.get(focusId).row;
        row.classList.add('focus');
        row.scrollIntoView({ block: 'nearest' });
      }
    } catch (e) {
      if (scope.alive) showError(err, e);
    }
  }

  function loop() { refresh().finally(() => scope.timeout(loop, 3000)); }
  loop();
  onReconnect(() => {
    refresh();
    for (const r of rows.values()) if (!FINAL.has(r.state)) refreshOne(r);
  });
  scope.add(() => { for (const r of rows.values()) if (r.follower) r.follower.close(); });
}

// ---------------------------------------------------------------- forms

/** Parses "3-20", "3,4,5" or "5 15" into numbers. */
function numberList(text, name, integer) {
  const out = [];
  for (const part of text.split(/[\s,;]+/).filter(Boolean)) {
    const m = integer && part.match(/^(\d+)\s*-\s*(\d+)$/);
    if (m) {
      const a = Number(m[1]), b = Number(m[2]);
      if (b < a || b - a > 1000) throw new Error(`${name}: '${part}' is not a range low-high`);
      for (let i = a; i <= b; i++) out.push(i);
      continue;
    }
    const v = Number(part);
    if (!Number.isFinite(v) || (integer && !Number.isInteger(v))) {
      throw new Error(`${name}: '${part}' is not ${integer ? 'a whole number' : 'a number'}`);
    }
    out.push(v);
  }
  return out;
}

/**
 * A form from field specs `[key, label, type, extra, hint]`; types: text,
 * int, num, ints (list), nums (list), select (extra = options), tri
 * (daemon default / yes / no). Empty fields are left out of the body.
 */
function buildFields(prefix, specs) {
  const inputs = [];
  const nodes = specs.map(([key, label, type, extra, hint]) => {
    const id = `${prefix}${key.replace(/\./g, '-')}`;
    let input;
    if (type === 'select' || type === 'tri') {
      const opts = type === 'tri' ? [['', 'daemon default'], ['true', 'yes'], ['false', 'no']]
        : extra.map((o) => (Array.isArray(o) ? o : [o, o || 'daemon default']));
      input = el('select', { id, name: key }, opts.map(([v, t]) => el('option', { value: v, text: t })));
    } else {
      const numeric = type === 'int' || type === 'num';
      input = el('input', { id, name: key, type: numeric ? 'number' : 'text', step: type === 'num' ? 'any' : numeric ? '1' : null,
        placeholder: extra || null, inputmode: type === 'ints' || type === 'nums' ? 'decimal' : null, spellcheck: 'false' });
    }
    inputs.push([key, type, input, label]);
    return field(label, input, hint);
  });
  function read() {
    const body = {};
    for (const [key, type, input, label] of inputs) {
      const raw = input.value.trim();
      if (raw === '') continue;
      let v;
      switch (type) {
        case 'int': v = Number(raw); if (!Number.isInteger(v)) throw new Error(`${label}: '${raw}' is not a whole number`); break;
        case 'num': v = Number(raw); if (!Number.isFinite(v)) throw new Error(`${label}: '${raw}' is not a number`); break;
        case 'ints': v = numberList(raw, label, true); break;
        case 'nums': v = numberList(raw, label, false); break;
        case 'tri': v = raw === 'true'; break;
        default: v = raw;
      }
      const path = key.split('.');
      let o = body;
      for (const p of path.slice(0, -1)) o = (o[p] = o[p] || {});
      o[path[path.length - 1]] = v;
    }
    return body;
  }
  return { nodes, read };
}

/** #/capture: the form of `POST /api/v1/captures`. */
function capturePage({ main }) {
  const capture = buildFields('', [
    ['label', 'Label', 'text', 'e.g. panel 3, upper left', 'shown in listings (up to 200 characters)'],
    ['pitches', 'Pitches (px)', 'ints', '3-20', 'checker pitches: a range 3-20 or a list 3,4,5,6,8'],
    ['phases', 'Phases per pitch', 'int', '3'],
    ['exposure_us', 'Exposure (µs)', 'int', ''],
    ['gain', 'Gain (linear)', 'num', ''],
    ['dark_frame', 'Dark frame first', 'tri'],
    ['flat_frame', 'Flat frame first', 'tri'],
    ['allow_uncalibrated', 'Capture without an alignment', 'tri'],
    ['drift_check', 'Drift check first', 'tri'],
  ]);
  const solve = buildFields('', [
    ['solve.depths', 'Depths T', 'nums', 'e.g. 5,15', 'empty: selected automatically (slow); given: a fast solve'],
    ['solve.method', 'Method', 'select', ['', 'model', 'hfi']],
    ['solve.select', 'Depth selection', 'select', ['', 'model', 'paper']],
    ['solve.lambda', 'λ of the selection (0–1)', 'num', ''],
    ['solve.thickness', 'Thickness map', 'tri'],
    ['solve.skip', 'Skip the solve (frames only)', 'tri'],
  ]);
  // The depths box is the one a test and an operator reach first: id `depths`.
  const depthsInput = solve.nodes[0].querySelector('input');
  depthsInput.id = 'depths';
  solve.nodes[0].querySelector('label').setAttribute('for', 'depths');
  const err = el('p', { id: 'capture-error', class: 'error', role: 'alert', hidden: true });
  const submit = el('button', { id: 'start-capture', type: 'submit', text: 'Start capture' });
  const form = el('form', { id: 'capture-form', novalidate: true },
    el('fieldset', {}, el('legend', { text: 'Capture' }), capture.nodes),
    el('fieldset', {}, el('legend', { text: 'Solve' }), solve.nodes),
    el('p', { class: 'muted', text: 'Empty fields take the daemon\'s defaults.' }),
    submit, err);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    showError(err, null);
    let body;
    try {
      body = { ...capture.read(), ...solve.read() };
    } catch (e) {
      showError(err, e.message);
      return;
    }
    await create(submit, err, '/api/v1/captures', body, '#/jobs/');
  });
  main.append(el('h1', { text: 'New capture' }), form);
}

// ---------------------------------------------------------------- rig

/**
 * POSTs a form's `body` to `route` (a capture or a scan), then goes to the
 * new job's page at `page<id>`; the API's error is shown in `err`. The submit
 * button is disabled meanwhile.
 */
async function create(submit, err, route, body, page) {
  submit.disabled = true;
  try {
    const created = await api(route, { method: 'POST', body });
    location.hash = `${page}${enc(created.id)}`;
  } catch (e) {
    showError(err, e);
  } finally {
    submit.disabled = false;
  }
}

/** #/rig: devices, calibrations, the live preview and the projector's test patterns. */
function rigPage({ scope, main, onReconnect }) {
  const devBox = el('div', { id: 'devices', 'aria-live': 'polite' }, el('p', { class: 'muted', text: 'Loading devices…' }));
  const calBox = el('div', { id: 'calibrations' }, el('p', { class: 'muted', text: 'Loading calibrations…' }));
  const img = el('img', { id: 'preview', alt: 'Live camera preview', width: 480, hidden: true });
  const noPicture = el('div', { class: 'no-picture', text: 'no picture yet' });
  const pstatus = el('p', { id: 'preview-status', class: 'muted', role: 'status', text: 'starting the preview…' });
  const exposure = el('input', { id: 'preview-exposure', type: 'number', min: 1, max: 1000000, step: 1, placeholder: 'the capture default' });
  const saturation = el('p', { id: 'preview-saturation', class: 'muted', role: 'status' });
  const pitch = el('input', { id: 'pattern-pitch', type: 'number', min: 1, step: 1, value: 8 });
  const patErr = el('p', { id: 'pattern-error', class: 'error', role: 'alert', hidden: true });
  const patOk = el('p', { id: 'pattern-status', class: 'muted', role: 'status' });
  const patButton = (kind, text) => el('button', { id: `pattern-${kind}`, type: 'button', text, onclick: () => pattern(kind) });
  main.append(el('h1', { text: 'Rig' }),
    el('div', { class: 'columns' },
      el('section', { 'aria-labelledby': 'h-preview' }, el('h2', { id: 'h-preview', text: 'Camera preview' }),
        el('div', { class: 'preview' }, img, noPicture), pstatus, saturation,
        field('Preview exposure (µs)', exposure)),
      el('section', { 'aria-labelledby': 'h-pattern' }, el('h2', { id: 'h-pattern', text: 'Projector test pattern' }),
        el('div', { class: 'row' }, patButton('white', 'White'), patButton('black', 'Black'), patButton('checker', 'Checker')),
        field('Checker pitch (px)', pitch), patOk, patErr)),
    el('section', { 'aria-labelledby': 'h-devices' }, el('h2', { id: 'h-devices', text: 'Devices' }), devBox),
    el('section', { 'aria-labelledby': 'h-cal' }, el('h2', { id: 'h-cal', text: 'Calibrations' }), calBox));

  async function pattern(kind) {
    showError(patErr, null);
    patOk.textContent = '';
    const body = { kind };
    if (kind === 'checker') {
      const p = Number(pitch.value);
      if (!Number.isInteger(p) || p < 1) { showError(patErr, 'Checker pitch: a whole number of pixels, 1 or more'); return; }
      body.pitch = p;
    }
    try {
      const r = await api('/api/v1/projector/pattern', { method: 'POST', body });
      patOk.textContent = `showing ${(r && r.kind) || kind}${r && r.pitch ? ', pitch ' + r.pitch + ' px' : ''}`;
    } catch (e) {
      showError(patErr, isBusy(e) ? `rig busy: ${e}` : e);
    }
  }

  async function loadDevices() {
    try {
      const d = await api('/api/v1/devices');
      const table = el('table', { class: 'table' },
        el('caption', { text: `${d.rig} rig, projector ${d.resolution ? d.resolution.join(' × ') : '?'} px` }),
        el('thead', {}, el('tr', {}, ['role', 'backend', 'id', 'vendor', 'model', 'serial', 'held by'].map((h) => el('th', { scope: 'col', text: h })))),
        el('tbody', {}, (d.devices || []).map((v) => el('tr', { dataset: { role: v.role } },
          [v.role, v.backend, v.id, v.vendor, v.model, v.serial, v.leased_by || 'free'].map((c) => el('td', { text: fmt(c) }))))));
      const disc = el('details', {}, el('summary', { text: `Discovery (${(d.discovered || []).length} backends and roles)` }),
        el('ul', { class: 'plain' }, (d.discovered || []).map((x) => el('li', {}, el('code', { text: summarise(x) })))));
      devBox.replaceChildren(table, disc);
    } catch (e) {
      devBox.replaceChildren(el('p', { class: 'error', role: 'alert', text: String(e) }));
    }
  }

  async function loadCalibrations() {
    try {
      const c = await api('/api/v1/calibrations');
      const head = el('p', {}, `Alignment ${c.alignment_required ? 'required' : 'not required'} on this rig; `,
        el('strong', { text: c.alignment_current ? 'a current alignment is loaded' : 'no current alignment' }), '.');
      const rowsOf = (c.calibrations || []).map((a) => {
        if (a.usable === false) {
          return el('tr', { class: 'unusable' }, el('td', { text: a.dir || '?' }), el('td', { text: 'unusable' }), el('td', { text: '' }),
            el('td', { text: '' }), el('td', { text: errorText(a.error) }));
        }
        const res = a.alignment && a.alignment.residuals;
        const detail = res ? `RMS ${fmt(res.rms_px, 3)} px, median ${fmt(res.median_px, 3)}, p95 ${fmt(res.p95_px, 3)}, max ${fmt(res.max_px, 3)} (${res.inliers}/${res.points} inliers)`
          : a.drift ? `drift ${fmt(a.drift.drift_px, 3)} px of ${fmt(a.drift.threshold_px, 2)}${a.drift.exceeded ? ' — exceeded' : ''}`
            : a.field ? summarise(a.field) : a.response ? summarise(a.response) : '';
        return el('tr', { class: a.current ? 'current' : '' }, el('td', { text: a.id }), el('td', { text: a.kind }),
          el('td', { text: a.current ? 'current' : '' }), el('td', { text: age(a.created), title: a.created }), el('td', { text: detail }));
      });
      const table = rowsOf.length ? el('table', { class: 'table' },
        el('thead', {}, el('tr', {}, ['id', 'kind', 'state', 'age', 'residuals / figures'].map((h) => el('th', { scope: 'col', text: h })))),
        el('tbody', {}, rowsOf)) : el('p', { class: 'muted', text: 'No calibration stored.' });
      calBox.replaceChildren(head, table);
    } catch (e) {
      calBox.replaceChildren(el('p', { class: 'error', role: 'alert', text: String(e) }));
    }
  }

  let url = null;
  scope.add(() => { if (url) URL.revokeObjectURL(url); });
  async function preview() {
    if (!scope.alive) return;
    if (document.visibilityState !== 'visible') { scope.timeout(preview, 1000); return; }
    let next = 1000;
    try {
      const e = Number(exposure.value);
      const query = exposure.value !== '' && Number.isInteger(e) && e >= 1 ? `?exposure_us=${e}` : '';
      const res = await api(`/api/v1/camera/preview.png${query}`, { raw: true });
      const blob = await res.blob();
      const clipped = Number(res.headers.get('x-saturated-fraction'));
      const at = res.headers.get('x-exposure-us');
      if (clipped > 0) {
        saturation.textContent = `${(clipped * 100).toFixed(1)} % of the pixels are clipped at ${at} µs: shorten the exposure`;
        saturation.className = 'busy';
      } else {
        saturation.textContent = `no pixel clipped at ${at} µs`;
        saturation.className = 'muted';
      }
      if (!scope.alive) return;
      const u = URL.createObjectURL(blob);
      img.src = u;
      img.hidden = false;
      noPicture.hidden = true;
      if (url) URL.revokeObjectURL(url);
      url = u;
      pstatus.textContent = `live · ${new Date().toLocaleTimeString()}`;
      pstatus.className = 'muted';
    } catch (e) {
      if (!scope.alive) return;
      if (isBusy(e)) {
        pstatus.textContent = `rig busy (a capture, calibration or scan holds the camera); showing the last picture`;
        pstatus.className = 'busy';
      } else {
        pstatus.textContent = `no preview: ${e}`;
        pstatus.className = 'error';
        next = e.status === 404 ? 10000 : 3000;
      }
    }
    scope.timeout(preview, next);
  }
  scope.on(document, 'visibilitychange', () => { /* the loop checks visibility itself */ });
  loadDevices();
  loadCalibrations();
  preview();
  onReconnect(() => { loadDevices(); loadCalibrations(); });
}

/** A job holds the rig: the daemon answers 409 `device_busy` (the brief said `rig_busy`: both taken). */
function isBusy(e) {
  return e && (e.code === 'device_busy' || e.code === 'rig_busy');
}

/** A short one-line text of a JSON value (for objects whose shape varies). */
function summarise(v) {
  if (v === null || typeof v !== 'object') return fmt(v);
  return Object.entries(v).filter(([, x]) => x !== null && x !== undefined)
    .map(([k, x]) => `${k}: ${typeof x === 'object' ? JSON.stringify(x) : fmt(x, 3)}`).join(', ');
}

// ---------------------------------------------------------------- pan and zoom

/**
 * Pointer (mouse, pen, touch incl. pinch), wheel and keyboard pan/zoom on
 * `target`. `h.pan(dx, dy)` in CSS px, `h.zoom(factor, x, y)` about a point in
 * CSS px of the target, `h.reset()`.
 */
function panZoom(target, h) {
  const pts = new Map();
  let pinch = null;
  const at = (e) => { const r = target.getBoundingClientRect(); return { x: e.clientX - r.left, y: e.clientY - r.top }; };
  target.style.touchAction = 'none';
  target.addEventListener('pointerdown', (e) => {
    target.setPointerCapture(e.pointerId);
    pts.set(e.pointerId, at(e));
    pinch = null;
  });
  target.addEventListener('pointermove', (e) => {
    if (!pts.has(e.pointerId)) return;
    const p = at(e);
    if (pts.size === 1) {
      const q = pts.get(e.pointerId);
      h.pan(p.x - q.x, p.y - q.y);
      pts.set(e.pointerId, p);
    } else {
      pts.set(e.pointerId, p);
      const [a, b] = [...pts.values()];
      const dist = Math.hypot(a.x - b.x, a.y - b.y);
      const mid = { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
      if (pinch && pinch.dist > 0) {
        h.pan(mid.x - pinch.mid.x, mid.y - pinch.mid.y);
        h.zoom(dist / pinch.dist, mid.x, mid.y);
      }
      pinch = { dist, mid };
    }
  });
  const up = (e) => { pts.delete(e.pointerId); pinch = null; };
  target.addEventListener('pointerup', up);
  target.addEventListener('pointercancel', up);
  target.addEventListener('wheel', (e) => {
    e.preventDefault();
    const p = at(e);
    const dy = e.deltaMode === 1 ? e.deltaY * 16 : e.deltaY;
    h.zoom(Math.exp(-dy * 0.0015), p.x, p.y);
  }, { passive: false });
  target.addEventListener('dblclick', (e) => { const p = at(e); h.zoom(2, p.x, p.y); });
  target.addEventListener('keydown', (e) => {
    const r = target.getBoundingClientRect();
    const cx = r.width / 2, cy = r.height / 2, step = 40;
    const k = e.key;
    if (k === '+' || k === '=') h.zoom(1.25, cx, cy);
    else if (k === '-' || k === '_') h.zoom(0.8, cx, cy);
    else if (k === 'ArrowLeft') h.pan(step, 0);
    else if (k === 'ArrowRight') h.pan(-step, 0);
    else if (k === 'ArrowUp') h.pan(0, step);
    else if (k === 'ArrowDown') h.pan(0, -step);
    else if (k === '0' || k === 'Home') h.reset();
    else return;
    e.preventDefault();
  });
}

/** Sizes a canvas's backing store to its CSS box; returns [cssWidth, cssHeight, dpr]. */
function fitCanvas(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth)), hh = Math.max(1, Math.round(canvas.clientHeight));
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(hh * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(hh * dpr);
  }
  return [w, hh, dpr];
}

// ---------------------------------------------------------------- capture result

/** #/captures/<id>: slices, depth slider, contrast, depth profile, thickness, settings, downloads. */
function resultPage({ scope, main, onReconnect }, id) {
  const base = `/api/v1/captures/${enc(id)}`;
  const head = el('div', { id: 'result-status' }, el('p', { class: 'muted', text: 'Loading…' }));
  main.append(el('h1', {}, 'Capture ', el('code', { text: id })), head);
  let built = false;

  async function load() {
    if (built) return;
    let c;
    try {
      c = await api(base);
    } catch (e) {
      if (!scope.alive) return;
      head.replaceChildren(el('p', { class: 'error', role: 'alert', text: String(e) }));
      if (e.status === 0) scope.timeout(load, 3000);
      return;
    }
    if (!scope.alive) return;
    if (c.state !== 'done' || c.error) {
      head.replaceChildren(el('p', {}, 'State: ', el('span', { class: `badge state-${c.state}`, text: c.state }),
        c.error ? ` — ${errorText(c.error)}` : ' — the results appear here once it is done. ',
        el('a', { href: `#/jobs/${enc(id)}`, text: 'Follow it in Jobs' })));
      if (!FINAL.has(c.state)) scope.timeout(load, 2000);
      return;
    }
    built = true;
    build(c);
  }

  function build(c) {
    const result = c.result || {};
    const depths = result.depths || [];
    const n = Math.max(depths.length, Math.floor(((c.links && c.links.slices) || []).length / 2));
    head.replaceChildren(el('dl', { class: 'facts' },
      el('dt', { text: 'label' }), el('dd', { text: c.label || '–' }),
      el('dt', { text: 'state' }), el('dd', {}, el('span', { class: 'badge state-done', text: c.state })),
      el('dt', { text: 'depths T' }), el('dd', { text: depths.map((t) => fmt(t)).join(', ') || '–' }),
      el('dt', { text: 'solve time' }), el('dd', { text: result.seconds != null ? `${fmt(result.seconds, 1)} s` : '–' }),
      el('dt', { text: 'finished' }), el('dd', { text: c.finished_at || '–' }),
      (result.truth_zncc || []).length ? [el('dt', { text: 'ZNCC vs truth' }),
        el('dd', { text: result.truth_zncc.map((z) => `T ${fmt(z.truth_depth)} → ${fmt(z.zncc, 3)}`).join('; ') })] : null));
    if (!n) {
      main.append(el('p', { class: 'muted', text: 'This capture has no slices (its solve was skipped).' }));
    } else {
      main.append(sliceViewer(scope, base, depths, n));
    }
    const profile = el('section', { id: 'depth-profile', 'aria-labelledby': 'h-profile' },
      el('h2', { id: 'h-profile', text: 'Depth profile' }), el('p', { class: 'muted', text: 'Loading…' }));
    const thick = el('section', { id: 'thickness', 'aria-labelledby': 'h-thick' },
      el('h2', { id: 'h-thick', text: 'Thickness map' }), el('p', { class: 'muted', text: 'Loading…' }));
    main.append(el('div', { class: 'columns' }, profile, thick), downloads(base, id, depths, n, c), settings(c));
    const links = c.links || {};
    // The status links what exists: `depth_profile` (null when the depths were
    // given) and `thickness` ([png, tiff], empty when the solve did not ask).
    if (links.depth_profile === null) noProfile(profile, depths); else loadProfile(profile, depths);
    if (Array.isArray(links.thickness) && links.thickness.length === 0) noThickness(thick); else loadThickness(thick);
  }

  function noProfile(box, depths) {
    box.replaceChildren(box.firstChild, el('p', { class: 'muted',
      text: `No depth profile: the depths were given (T = ${depths.map((t) => fmt(t)).join(', ')}), not selected.` }));
  }

  function noThickness(box) {
    box.replaceChildren(box.firstChild, el('p', { class: 'muted', id: 'thickness-note',
      text: 'This capture did not ask for a thickness map (solve option “Thickness map”).' }));
  }

  async function loadProfile(box, depths) {
    try {
      const p = await api(`${base}/depth-profile`);
      box.replaceChildren(box.firstChild, profilePlot(p), el('p', { class: 'muted',
        text: `score: ${p.score_name || '?'}; selected (${p.method || '?'}): T = ${(p.selected || []).map((t) => fmt(t)).join(', ')}` }));
    } catch (e) {
      const text = e.status === 404 ? `No depth profile: the depths were given (T = ${depths.map((t) => fmt(t)).join(', ')}), not selected.` : String(e);
      box.replaceChildren(box.firstChild, el('p', { class: e.status === 404 ? 'muted' : 'error', text }));
    }
  }

  async function loadThickness(box) {
    try {
      const res = await api(`${base}/thickness.png`, { raw: true });
      const u = URL.createObjectURL(await res.blob());
      scope.add(() => URL.revokeObjectURL(u));
      box.replaceChildren(box.firstChild, el('img', { src: u, alt: 'Relative thickness map (viridis, with its colour bar)', class: 'thickness' }),
        el('p', {}, 'Download: ', el('a', { id: 'download-thickness-png', href: `${base}/thickness.png`, download: `${id}-thickness.png`, text: 'PNG (viridis)' }),
          ' · ', el('a', { id: 'download-thickness-tiff', href: `${base}/thickness.tiff`, download: `${id}-thickness.tiff`, text: 'TIFF (32-bit float)' })));
    } catch (e) {
      // `no_thickness` as the brief has it; the daemon answers a plain 404 `not_found`.
      if (e.code === 'no_thickness' || e.status === 404) { noThickness(box); return; }
      box.replaceChildren(box.firstChild, el('p', { class: 'error', id: 'thickness-note', text: `No thickness map: ${e}` }));
    }
  }

  load();
  onReconnect(load);
}

function downloads(base, id, depths, n, c) {
  const items = [];
  for (let i = 0; i < n; i++) {
    const t = depths[i] != null ? ` (T = ${fmt(depths[i])})` : '';
    items.push(el('li', {}, `slice ${i}${t}: `,
      el('a', { id: `download-slice-${i}`, href: `${base}/slices/${i}.tiff`, download: `${id}-slice-${i}.tiff`, text: 'TIFF (32-bit float)' }), ' · ',
      el('a', { id: `download-slice-${i}-png`, href: `${base}/slices/${i}.png`, download: `${id}-slice-${i}.png`, text: 'PNG preview' })));
  }
  if (n && (!c.links || c.links.stack !== null)) {
    items.push(el('li', {}, el('a', { id: 'download-stack', href: `${base}/slices.ome.tiff`, download: `${id}-slices.ome.tiff`, text: 'every slice as one OME-TIFF stack' })));
  }
  return el('section', { 'aria-labelledby': 'h-dl' }, el('h2', { id: 'h-dl', text: 'Downloads' }),
    items.length ? el('ul', { class: 'plain' }, items) : el('p', { class: 'muted', text: 'Nothing to download.' }));
}

function settings(c) {
  const rowsOf = (root) => {
    const rows = [];
    const walk = (prefix, v) => {
      if (v && typeof v === 'object' && !Array.isArray(v)) {
        for (const [k, x] of Object.entries(v)) walk(prefix ? `${prefix}.${k}` : k, x);
      } else {
        rows.push(el('tr', {}, el('th', { scope: 'row', text: prefix }), el('td', { text: Array.isArray(v) ? v.map((x) => (typeof x === 'object' ? JSON.stringify(x) : fmt(x, 4))).join(', ') : fmt(v, 4) })));
      }
    };
    walk('', root);
    return rows;
  };
  const table = (rows) => el('table', { class: 'table settings' }, el('tbody', {}, rows));
  const requested = rowsOf(c.request || {});
  const box = el('div', {}, el('p', { class: 'muted', text: 'Loading the manifest…' }));
  const section = el('section', { id: 'settings', 'aria-labelledby': 'h-settings' }, el('h2', { id: 'h-settings', text: 'Settings' }),
    el('h3', { text: 'Requested' }),
    requested.length ? table(requested) : el('p', { class: 'muted', text: 'The daemon\'s defaults (an empty request).' }),
    el('h3', { text: 'Recorded in manifest.json' }), box);
  const link = c.links && c.links.manifest;
  if (!link) {
    box.replaceChildren(el('p', { class: 'muted', text: 'No manifest (the capture did not finish its frames).' }));
    return section;
  }
  (async () => {
    try {
      const m = await api(link);
      const md = m.metadata || {};
      // What was resolved and recorded: settings, camera, medium, calibration, devices, software; not the per-frame lists.
      const summary = {
        format: m.format, grid_px: `${m.width} × ${m.height}`, frames: (m.frames || []).length,
        settings: md.settings, camera: m.camera, camera_mode: md.camera_mode, medium: m.medium,
        calibration: m.calibration, mm_per_px: md.mm_per_px, retakes: md.retakes, software: md.software,
        devices: ((md.rig && md.rig.devices) || []).map((d) => `${d.role}: ${d.vendor || ''} ${d.model || ''} (${d.backend} ${d.id})`),
      };
      box.replaceChildren(table(rowsOf(summary)),
        el('p', {}, el('a', { href: link, download: `${c.id}-manifest.json`, text: 'manifest.json' }), ' (every frame\'s counter and timestamps)'));
    } catch (e) {
      box.replaceChildren(el('p', { class: 'error', role: 'alert', text: `manifest: ${e}` }));
    }
  })();
  return section;
}

/** The slices side by side plus the selected one large, one view (zoom, pan, contrast) for all. */
function sliceViewer(scope, base, depths, n) {
  const slider = el('input', { id: 'depth-slider', type: 'range', min: 0, max: Math.max(0, n - 1), step: 1, value: 0,
    'aria-describedby': 'depth-value' });
  const depthOut = el('output', { id: 'depth-value', for: 'depth-slider' });
  const cmin = el('input', { id: 'contrast-min', type: 'range', min: 0, max: 255, step: 1, value: 0 });
  const cmax = el('input', { id: 'contrast-max', type: 'range', min: 0, max: 255, step: 1, value: 255 });
  const gamma = el('input', { id: 'contrast-gamma', type: 'range', min: 0.2, max: 3, step: 0.05, value: 1 });
  const gammaOut = el('output', { for: 'contrast-gamma', text: '1.00' });
  const resetB = el('button', { type: 'button', id: 'view-reset', text: 'Reset view' });
  const mainCanvas = el('canvas', { id: 'slice-main', class: 'slice-main', tabindex: 0, role: 'img',
    'aria-label': 'Selected slice: drag to pan, wheel or pinch to zoom, keys + − and arrows, 0 to reset' });
  const strip = el('div', { class: 'slice-strip', role: 'list' });
  const slots = [];
  for (let i = 0; i < n; i++) {
    const canvas = el('canvas', { class: 'slice-thumb', tabindex: 0, role: 'img', 'aria-label': `slice ${i}` });
    const cap = el('span', { class: 'slice-cap', text: `${i}: T = ${depths[i] != null ? fmt(depths[i]) : '?'}` });
    const wrap = el('div', { class: 'slice', role: 'listitem', dataset: { slice: i } }, canvas, cap);
    canvas.addEventListener('click', () => select(i));
    slots.push({ canvas, wrap, src: null, done: null, error: null });
    strip.append(wrap);
  }
  const view = { zoom: 1, cx: null, cy: null };
  let iw = 0, ih = 0, sel = 0;

  function lut() {
    const lo = Number(cmin.value), hi = Math.max(lo + 1, Number(cmax.value)), g = Number(gamma.value);
    const t = new Uint8ClampedArray(256);
    for (let v = 0; v < 256; v++) {
      const x = Math.min(1, Math.max(0, (v - lo) / (hi - lo)));
      t[v] = Math.round(255 * Math.pow(x, 1 / g));
    }
    return t;
  }
  function process(slot, table) {
    if (!slot.src) return;
    const { data, width, height } = slot.src;
    const out = new ImageData(width, height);
    const o = out.data;
    for (let k = 0; k < data.length; k += 4) {
      o[k] = table[data[k]]; o[k + 1] = table[data[k + 1]]; o[k + 2] = table[data[k + 2]]; o[k + 3] = 255;
    }
    if (!slot.done) { slot.done = document.createElement('canvas'); slot.done.width = width; slot.done.height = height; }
    slot.done.getContext('2d').putImageData(out, 0, 0);
  }
  function reprocess() {
    gammaOut.textContent = Number(gamma.value).toFixed(2);
    const t = lut();
    for (const s of slots) process(s, t);
    draw();
  }
  function paint(canvas, slot) {
    const [w, h, dpr] = fitCanvas(canvas);
    const ctx = canvas.getContext('2d');
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = '#111';
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!slot || !slot.done || !iw) {
      ctx.fillStyle = '#aaa';
      ctx.font = `${12 * dpr}px sans-serif`;
      ctx.fillText(slot && slot.error ? slot.error : 'loading…', 8 * dpr, 20 * dpr);
      return;
    }
    const s = Math.min(w / iw, h / ih) * view.zoom;
    ctx.imageSmoothingEnabled = s * dpr < 2;
    ctx.setTransform(s * dpr, 0, 0, s * dpr, (w / 2 - view.cx * s) * dpr, (h / 2 - view.cy * s) * dpr);
    ctx.drawImage(slot.done, 0, 0);
  }
  let queued = false;
  function draw() {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => {
      queued = false;
      if (!scope.alive) return;
      paint(mainCanvas, slots[sel]);
      slots.forEach((s) => paint(s.canvas, s));
    });
  }
  function scaleOf(canvas) { return Math.min(canvas.clientWidth / (iw || 1), canvas.clientHeight / (ih || 1)) * view.zoom; }
  function handlers(canvas) {
    return {
      pan(dx, dy) { if (!iw) return; const s = scaleOf(canvas); view.cx -= dx / s; view.cy -= dy / s; draw(); },
      zoom(f, x, y) {
        if (!iw) return;
        const s = scaleOf(canvas);
        const px = view.cx + (x - canvas.clientWidth / 2) / s, py = view.cy + (y - canvas.clientHeight / 2) / s;
        view.zoom = Math.min(64, Math.max(0.25, view.zoom * f));
        const s2 = scaleOf(canvas);
        view.cx = px - (x - canvas.clientWidth / 2) / s2;
        view.cy = py - (y - canvas.clientHeight / 2) / s2;
        draw();
      },
      reset() { view.zoom = 1; view.cx = iw / 2; view.cy = ih / 2; draw(); },
    };
  }
  panZoom(mainCanvas, handlers(mainCanvas));
  slots.forEach((s) => panZoom(s.canvas, handlers(s.canvas)));
  resetB.addEventListener('click', () => handlers(mainCanvas).reset());

  function select(i) {
    sel = Math.max(0, Math.min(n - 1, i));
    slider.value = String(sel);
    depthOut.textContent = `slice ${sel}: T = ${depths[sel] != null ? fmt(depths[sel]) : '?'}`;
    slots.forEach((s, k) => { s.wrap.classList.toggle('selected', k === sel); s.wrap.setAttribute('aria-current', k === sel ? 'true' : 'false'); });
    mainCanvas.setAttribute('aria-label', `Slice ${sel} at optical depth T = ${depths[sel] != null ? fmt(depths[sel]) : '?'}: drag to pan, wheel or pinch to zoom, keys + − and arrows, 0 to reset`);
    draw();
  }
  slider.addEventListener('input', () => select(Number(slider.value)));
  for (const c of [cmin, cmax, gamma]) c.addEventListener('input', reprocess);
  scope.on(window, 'resize', draw);

  async function loadSlice(i) {
    const slot = slots[i];
    try {
      const res = await api(`${base}/slices/${i}.png`, { raw: true });
      const bmp = await createImageBitmap(await res.blob());
      const c = document.createElement('canvas');
      c.width = bmp.width; c.height = bmp.height;
      const ctx = c.getContext('2d', { willReadFrequently: true });
      ctx.drawImage(bmp, 0, 0);
      slot.src = ctx.getImageData(0, 0, bmp.width, bmp.height);
      if (!iw) { iw = bmp.width; ih = bmp.height; view.cx = iw / 2; view.cy = ih / 2; }
      process(slot, lut());
      slot.wrap.dataset.loaded = 'true';
    } catch (e) {
      slot.error = String(e);
    }
    draw();
  }
  for (let i = 0; i < n; i++) loadSlice(i);
  select(0);

  return el('section', { id: 'slices', 'aria-labelledby': 'h-slices' }, el('h2', { id: 'h-slices', text: 'Slices' }),
    el('div', { class: 'controls' },
      el('div', { class: 'field' }, el('label', { for: 'depth-slider', text: 'Depth (slice)' }), slider, depthOut),
      el('div', { class: 'field' }, el('label', { for: 'contrast-min', text: 'Black level' }), cmin),
      el('div', { class: 'field' }, el('label', { for: 'contrast-max', text: 'White level' }), cmax),
      el('div', { class: 'field' }, el('label', { for: 'contrast-gamma', text: 'Gamma' }), gamma, gammaOut),
      resetB),
    el('div', { class: 'slice-view' }, mainCanvas),
    strip,
    el('p', { class: 'muted', text: 'The 8-bit previews, contrast applied here; the TIFFs below hold the float values.' }));
}

/** The depth profile as an SVG line plot with each selected depth marked. */
function profilePlot(p) {
  const NS = 'http://www.w3.org/2000/svg';
  const s = (tag, attrs = {}, text) => {
    const e = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
    if (text !== undefined) e.textContent = text;
    return e;
  };
  const xs = p.candidates || [], ys = (p.score || []).map((v) => (v === null ? NaN : v));
  const W = 520, H = 260, L = 56, R = 12, T = 12, B = 40;
  const svg = s('svg', { viewBox: `0 0 ${W} ${H}`, class: 'plot', role: 'img', 'aria-label': `Depth profile: ${p.score_name || 'score'} over T; selected T = ${(p.selected || []).join(', ')}` });
  const finite = (a) => a.filter((v) => Number.isFinite(v));
  const fx = finite(xs), fy = finite(ys);
  if (!fx.length || !fy.length) { svg.append(s('text', { x: 10, y: 20 }, 'no scores')); return svg; }
  const x0 = Math.min(...fx), x1 = Math.max(...fx) === x0 ? x0 + 1 : Math.max(...fx);
  let y0 = Math.min(...fy), y1 = Math.max(...fy);
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const X = (v) => L + ((v - x0) / (x1 - x0)) * (W - L - R);
  const Y = (v) => H - B - ((v - y0) / (y1 - y0)) * (H - T - B);
  svg.append(s('rect', { x: L, y: T, width: W - L - R, height: H - T - B, class: 'frame' }));
  for (let k = 0; k <= 4; k++) {
    const xv = x0 + ((x1 - x0) * k) / 4, yv = y0 + ((y1 - y0) * k) / 4;
    svg.append(s('text', { x: X(xv), y: H - B + 16, 'text-anchor': 'middle', class: 'tick' }, fmt(xv, 1)));
    svg.append(s('text', { x: L - 6, y: Y(yv) + 4, 'text-anchor': 'end', class: 'tick' }, yv.toPrecision(3)));
  }
  svg.append(s('text', { x: (L + W - R) / 2, y: H - 6, 'text-anchor': 'middle', class: 'axis' }, 'optical depth T'));
  svg.append(s('text', { x: 12, y: (T + H - B) / 2, 'text-anchor': 'middle', class: 'axis', transform: `rotate(-90 12 ${(T + H - B) / 2})` }, (p.score_name || '').length <= 22 ? p.score_name : 'score'));
  let d = '';
  xs.forEach((xv, k) => {
    const yv = ys[k];
    if (!Number.isFinite(xv) || !Number.isFinite(yv)) { d += ' '; return; }
    d += `${d.endsWith(' ') || !d ? 'M' : 'L'}${X(xv).toFixed(1)},${Y(yv).toFixed(1)}`;
  });
  svg.append(s('path', { d: d.replace(/ +/g, ' ').replace(/ M/g, 'M').trim() || 'M0,0', class: 'line' }));
  for (const t of p.selected || []) {
    if (!Number.isFinite(t)) continue;
    svg.append(s('line', { x1: X(t), x2: X(t), y1: T, y2: H - B, class: 'selected' }));
    svg.append(s('text', { x: X(t) + 3, y: T + 12, class: 'sel-label' }, `T=${fmt(t)}`));
  }
  return svg;
}

// ---------------------------------------------------------------- scans

/** #/scans: the list and the start-scan form. */
function scansPage({ scope, main, onReconnect }) {
  const listBox = el('div', { id: 'scans' }, el('p', { class: 'muted', text: 'Loading…' }));
  const f = buildFields('scan-', [
    ['region_mm.x0', 'Region x from (mm)', 'num', '2'],
    ['region_mm.x1', 'Region x to (mm)', 'num', '14'],
    ['region_mm.y0', 'Region y from (mm)', 'num', '2'],
    ['region_mm.y1', 'Region y to (mm)', 'num', '14'],
    ['overlap', 'Overlap (0–0.9)', 'num', '0.15'],
    ['label', 'Label', 'text', ''],
    ['solve.depths', 'Depths T', 'nums', 'e.g. 5,15', 'empty: selected on sample tiles'],
    ['solve.method', 'Method', 'select', ['', 'model', 'hfi']],
    ['select_tiles', 'Sample tiles for the selection', 'int', '1'],
    ['thickness', 'Thickness mosaic', 'tri'],
    ['capture.pitches', 'Pitches (px)', 'ints', '3-20'],
    ['capture.phases', 'Phases per pitch', 'int', '3'],
    ['capture.exposure_us', 'Exposure (µs)', 'int', ''],
  ]);
  // Short ids for the region and depths: scan-x0 … scan-y1, scan-depths.
  const rename = { 'scan-region_mm-x0': 'scan-x0', 'scan-region_mm-x1': 'scan-x1', 'scan-region_mm-y0': 'scan-y0',
    'scan-region_mm-y1': 'scan-y1', 'scan-solve-depths': 'scan-depths' };
  for (const node of f.nodes) {
    const input = node.querySelector('input,select');
    if (rename[input.id]) {
      const hint = node.querySelector('.hint');
      input.id = rename[input.id];
      node.querySelector('label').setAttribute('for', input.id);
      if (hint) { hint.id = `${input.id}-hint`; input.setAttribute('aria-describedby', hint.id); }
    }
  }
  const err = el('p', { id: 'scan-error', class: 'error', role: 'alert', hidden: true });
  const submit = el('button', { id: 'start-scan', type: 'submit', text: 'Start scan' });
  const form = el('form', { id: 'scan-form', novalidate: true },
    el('fieldset', {}, el('legend', { text: 'New scan' }), f.nodes),
    el('p', { class: 'muted', text: 'The region is in the stage\'s frame; the daemon plans a serpentine grid of tiles over it.' }),
    submit, err);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    showError(err, null);
    let body;
    try {
      body = f.read();
      const r = body.region_mm || {};
      for (const k of ['x0', 'x1', 'y0', 'y1']) if (r[k] === undefined) throw new Error(`the region needs all four coordinates (${k} is empty)`);
      body.region_mm = { x: [r.x0, r.x1], y: [r.y0, r.y1] };
    } catch (e) {
      showError(err, e.message);
      return;
    }
    await create(submit, err, '/api/v1/scans', body, '#/scans/');
  });
  main.append(el('h1', { text: 'Scans' }), el('div', { class: 'columns' },
    el('section', { 'aria-labelledby': 'h-scanlist' }, el('h2', { id: 'h-scanlist', text: 'Scans' }), listBox), form));

  async function load() {
    try {
      const scans = await api('/api/v1/scans');
      if (!scope.alive) return;
      listBox.replaceChildren(scans.length ? el('ul', { class: 'plain scans' }, scans.map((s) => el('li', { dataset: { scanId: s.id } },
        el('a', { href: `#/scans/${enc(s.id)}`, text: `${s.label ? s.label + ' · ' : ''}${s.id}` }), ' ',
        el('span', { class: `badge state-${s.state}`, text: s.state }),
        ` ${s.tiles_done}/${s.tiles_total} tiles, grid ${(s.grid || []).join(' × ')}`)))
        : el('p', { class: 'muted', text: 'No scans yet.' }));
    } catch (e) {
      if (scope.alive) listBox.replaceChildren(el('p', { class: 'error', role: 'alert', text: String(e) }));
    }
    scope.timeout(load, 5000);
  }
  load();
  onReconnect(() => {});
}

/** #/scans/<id>: the tile grid, pause/resume/cancel, the ETA, and the mosaics once done. */
function scanPage({ scope, main, onReconnect }, id) {
  const base = `/api/v1/scans/${enc(id)}`;
  const head = el('div', { id: 'scan-status', 'aria-live': 'polite' }, el('p', { class: 'muted', text: 'Loading…' }));
  const grid = el('div', { id: 'tile-grid', class: 'tile-grid', role: 'list', 'aria-label': 'Tiles by state' });
  const legend = el('p', { class: 'legend' }, ['pending', 'moving', 'capturing', 'captured', 'solved', 'failed'].map((s) =>
    el('span', { class: 'legend-item' }, el('span', { class: `swatch tile-${s}` }), s)));
  const actErr = el('p', { id: 'scan-action-error', class: 'error', role: 'alert', hidden: true });
  const act = (what, text) => {
    const b = el('button', { id: `scan-${what}`, type: 'button', text });
    b.addEventListener('click', async () => {
      showError(actErr, null);
      b.disabled = true;
      try {
        const s = await api(`${base}/${what}`, { method: 'POST' });
        if (s) status(s);
      } catch (e) {
        showError(actErr, e);
      } finally {
        b.disabled = false;
      }
    });
    return b;
  };
  const pauseB = act('pause', 'Pause'), resumeB = act('resume', 'Resume'), cancelB = act('cancel', 'Cancel');
  const mosaicBox = el('section', { id: 'mosaics', 'aria-labelledby': 'h-mosaics' }, el('h2', { id: 'h-mosaics', text: 'Mosaics' }),
    el('p', { class: 'muted', text: 'The mosaics are stitched once every tile is solved.' }));
  main.append(el('h1', {}, 'Scan ', el('code', { text: id })), head,
    el('div', { class: 'row' }, pauseB, resumeB, cancelB), actErr,
    el('section', { 'aria-labelledby': 'h-tiles' }, el('h2', { id: 'h-tiles', text: 'Tiles' }), legend, grid),
    mosaicBox);

  const cells = new Map();
  let scan = null, follower = null, mosaicsShown = false, eta = null;

  // Built once and updated in place (a poll never replaces the elements).
  const stateEl = el('span', { id: 'scan-state', class: 'badge' });
  const labelEl = el('dd');
  const tilesEl = el('dd', { id: 'scan-tiles-done' });
  const etaEl = el('dd', { id: 'scan-eta' });
  const reasonEl = el('p', { id: 'scan-paused-reason', class: 'busy', hidden: true });
  const errorEl = el('p', { id: 'scan-failure', class: 'error', hidden: true });
  const loadErr = el('p', { class: 'error', role: 'alert', hidden: true });
  const facts = el('dl', { class: 'facts' }, el('dt', { text: 'state' }), el('dd', {}, stateEl),
    el('dt', { text: 'label' }), labelEl, el('dt', { text: 'tiles' }), tilesEl, el('dt', { text: 'ETA' }), etaEl);

  function status(s) {
    scan = s;
    if (!facts.isConnected) head.replaceChildren(facts, reasonEl, errorEl, loadErr);
    if (s.eta_s != null) eta = s.eta_s;
    if (s.state !== 'running') eta = null;
    stateEl.textContent = s.state;
    stateEl.className = `badge state-${s.state}`;
    labelEl.textContent = s.label || '–';
    tilesEl.textContent = `${s.tiles_done} of ${s.tiles_total} done, grid ${(s.grid || []).join(' × ')}`;
    etaEl.textContent = eta != null ? duration(eta) : s.state === 'running' ? 'estimating…' : '–';
    reasonEl.textContent = s.paused_reason ? `paused: ${errorText(s.paused_reason)}` : '';
    reasonEl.hidden = !s.paused_reason;
    errorEl.textContent = s.error ? errorText(s.error) : '';
    errorEl.hidden = !s.error;
    pauseB.disabled = !['queued', 'running'].includes(s.state);
    resumeB.disabled = !['paused', 'interrupted'].includes(s.state);
    cancelB.disabled = FINAL.has(s.state);
    if (s.state === 'done' && !mosaicsShown) { mosaicsShown = true; showMosaics(); }
  }

  function tiles(list) {
    const cols = (scan && scan.grid && scan.grid[0]) || Math.max(1, ...list.map((t) => t.grid[0] + 1));
    grid.style.gridTemplateColumns = `repeat(${cols}, minmax(2.5rem, 6rem))`;
    for (const t of list) {
      let c = cells.get(t.index);
      if (!c) {
        c = el('div', { class: 'tile', role: 'listitem', tabindex: 0, dataset: { tile: `${t.grid[0]},${t.grid[1]}`, index: t.index } });
        c.style.gridColumn = String(t.grid[0] + 1);
        c.style.gridRow = String(t.grid[1] + 1);
        cells.set(t.index, c);
        grid.append(c);
      }
      tileState(c, t.state, t);
    }
  }
  function tileState(c, state, t) {
    c.dataset.state = state;
    c.className = `tile tile-${state}`;
    c.textContent = `${c.dataset.index}`;
    const where = t && t.grid ? `column ${t.grid[0]}, row ${t.grid[1]}` : c.dataset.tile;
    c.title = `tile ${c.dataset.index} (${where}): ${state}${t && t.attempts ? `, ${t.attempts} attempt(s)` : ''}`;
    c.setAttribute('aria-label', c.title);
  }

  async function load() {
    try {
      const [s, t] = await Promise.all([api(base), api(`${base}/tiles`)]);
      if (!scope.alive) return;
      showError(loadErr, null);
      status(s);
      tiles(t);
      if (!FINAL.has(s.state) && (!follower || follower.dead)) {
        if (follower) follower.reopen();
        else follower = new Follower(`${base}/events`, onEvent, () => load());
      }
    } catch (e) {
      if (scope.alive) { showError(loadErr, e); if (!scan) head.replaceChildren(loadErr); }
    }
  }
  function onEvent(kind, d) {
    if (kind === 'tile') {
      const c = cells.get(d.index);
      if (c) tileState(c, d.state, null); else load();
    } else if (kind === 'scan_progress') {
      eta = d.eta_s;
      etaEl.textContent = eta != null ? duration(eta) : '–';
      if (scan) tilesEl.textContent = `${d.tiles_done} of ${d.tiles_total} done, grid ${(scan.grid || []).join(' × ')}`;
    } else if (kind === 'state') {
      load();
    }
  }
  function loop() { load().finally(() => { if (!scan || !FINAL.has(scan.state) || !mosaicsShown) scope.timeout(loop, 4000); }); }
  loop();
  onReconnect(load);
  scope.add(() => { if (follower) follower.close(); });

  async function showMosaics() {
    try {
      const list = await api(`${base}/mosaics`);
      if (!scope.alive) return;
      if (!list.length) { mosaicBox.replaceChildren(mosaicBox.firstChild, el('p', { class: 'muted', text: 'This scan has no mosaics.' })); return; }
      const pick = el('select', { id: 'mosaic-select' }, list.map((m) => el('option', { value: m.index,
        text: `${m.index}: ${m.name}${m.depth_t != null ? ' (T = ' + fmt(m.depth_t) + ')' : ''} · ${m.size_px ? m.size_px.join(' × ') : '?'} px` })));
      const dl = el('p', { id: 'mosaic-downloads' });
      const viewerBox = el('div', { class: 'mosaic-box' });
      const show = () => {
        const m = list.find((x) => String(x.index) === pick.value) || list[0];
        dl.replaceChildren(el('a', { href: `${base}/mosaics/${m.index}.ome.tiff`, download: `${id}-mosaic-${m.index}.ome.tiff`, text: 'pyramidal OME-TIFF' }),
          ' · ', el('a', { href: `${base}/mosaics/${m.index}.png`, download: `${id}-mosaic-${m.index}.png`, text: 'PNG preview' }));
        if (viewer) viewer.close();
        viewer = mosaicViewer(scope, viewerBox, base, m);
      };
      let viewer = null;
      pick.addEventListener('change', show);
      mosaicBox.replaceChildren(mosaicBox.firstChild, field('Mosaic', pick), viewerBox, dl);
      show();
    } catch (e) {
      mosaicsShown = false;
      if (scope.alive) mosaicBox.replaceChildren(mosaicBox.firstChild, el('p', { class: 'error', role: 'alert', text: String(e) }));
    }
  }
}

/**
 * The deep-zoom viewer of one mosaic: its pyramid's tiles on a canvas, the
 * level chosen by the zoom, coarser levels drawn under finer ones while those
 * load; a scale bar in mm when the pixel size is known. Without a pyramid
 * route it shows the PNG preview as a one-tile, one-level pyramid.
 */
function mosaicViewer(scope, box, base, m) {
  const canvas = el('canvas', { id: 'mosaic-viewer', class: 'mosaic', tabindex: 0, role: 'img',
    'aria-label': `Mosaic ${m.index} (${m.name}): drag to pan, wheel or pinch to zoom, keys + − and arrows, 0 to reset`, dataset: { tilesLoaded: 0 } });
  const bar = el('div', { class: 'scale-bar', hidden: true }, el('span', { class: 'scale-line' }), el('span', { class: 'scale-text' }));
  const info = el('p', { class: 'muted', id: 'mosaic-info', role: 'status' });
  box.replaceChildren(el('div', { class: 'mosaic-wrap' }, canvas, bar), info);
  const cache = new Map();
  let pyr = null, tileUrl = null, alive = true, loaded = 0, failed = 0;
  const view = { scale: 1, ox: 0, oy: 0 };

  function fit() {
    const L0 = pyr.levels[0];
    const w = canvas.clientWidth, h = canvas.clientHeight;
    view.scale = Math.min(w / L0.width, h / L0.height);
    view.ox = (L0.width - w / view.scale) / 2;
    view.oy = (L0.height - h / view.scale) / 2;
  }
  function tile(level, c, r) {
    const key = `${level}/${c}/${r}`;
    let t = cache.get(key);
    if (t) return t;
    t = { img: new Image(), ok: false, bad: false };
    t.img.onload = () => { t.ok = true; loaded++; canvas.dataset.tilesLoaded = String(loaded); draw(); };
    t.img.onerror = () => { t.bad = true; failed++; info.textContent = `${failed} tile(s) failed to load`; };
    t.img.src = tileUrl(level, c, r);
    cache.set(key, t);
    if (cache.size > 600) {
      for (const [k, v] of cache) { if (cache.size <= 500) break; if (v !== t) { cache.delete(k); } }
    }
    return t;
  }
  let queued = false;
  function draw() {
    if (queued || !pyr) return;
    queued = true;
    requestAnimationFrame(() => {
      queued = false;
      if (!alive || !scope.alive) return;
      const [w, h, dpr] = fitCanvas(canvas);
      const ctx = canvas.getContext('2d');
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.fillStyle = '#111';
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      const n = pyr.levels.length;
      const want = Math.max(0, Math.min(n - 1, Math.floor(Math.log2(1 / (view.scale * dpr)))));
      const tp = pyr.tile_px;
      ctx.imageSmoothingEnabled = view.scale * dpr < 2;
      // Nothing is drawn outside the mosaic, whatever size a tile comes in.
      const L0 = pyr.levels[0];
      ctx.save();
      ctx.beginPath();
      ctx.rect(-view.ox * view.scale * dpr, -view.oy * view.scale * dpr, L0.width * view.scale * dpr, L0.height * view.scale * dpr);
      ctx.clip();
      // Coarse to fine: finer tiles cover coarser ones as they arrive.
      for (let level = n - 1; level >= want; level--) {
        const f = 2 ** level; // level-0 px per level px
        const L = pyr.levels[level];
        const c0 = Math.max(0, Math.floor(view.ox / (tp * f))), r0 = Math.max(0, Math.floor(view.oy / (tp * f)));
        const c1 = Math.min(L.columns - 1, Math.floor((view.ox + w / view.scale) / (tp * f)));
        const r1 = Math.min(L.rows - 1, Math.floor((view.oy + h / view.scale) / (tp * f)));
        for (let r = r0; r <= r1; r++) {
          for (let c = c0; c <= c1; c++) {
            const key = `${level}/${c}/${r}`;
            // The coarsest level is always asked for: something shows at once.
            const t = level === want || level === n - 1 ? tile(level, c, r) : cache.get(key);
            if (!t || !t.ok) continue;
            const x = (c * tp * f - view.ox) * view.scale, y = (r * tp * f - view.oy) * view.scale;
            ctx.drawImage(t.img, x * dpr, y * dpr, t.img.naturalWidth * f * view.scale * dpr, t.img.naturalHeight * f * view.scale * dpr);
          }
        }
      }
      ctx.restore();
      canvas.dataset.level = String(want);
      scaleBar();
    });
  }
  function scaleBar() {
    const mm = pyr.pixel_size_mm;
    if (!mm) { bar.hidden = true; return; }
    const mmPerCss = mm / view.scale;
    const target = 120 * mmPerCss;
    const mag = 10 ** Math.floor(Math.log10(target));
    const nice = [1, 2, 5, 10].map((k) => k * mag).reduce((a, b) => (Math.abs(b - target) < Math.abs(a - target) ? b : a));
    bar.hidden = false;
    bar.querySelector('.scale-line').style.width = `${nice / mmPerCss}px`;
    bar.querySelector('.scale-text').textContent = nice >= 1 ? `${fmt(nice, 0)} mm` : `${fmt(nice * 1000, 0)} µm`;
  }
  panZoom(canvas, {
    pan(dx, dy) { if (!pyr) return; view.ox -= dx / view.scale; view.oy -= dy / view.scale; draw(); },
    zoom(f, x, y) {
      if (!pyr) return;
      const px = view.ox + x / view.scale, py = view.oy + y / view.scale;
      const L0 = pyr.levels[0];
      // A quarter of the fit, or far enough out for the coarsest level to be drawn.
      const fitScale = Math.min(canvas.clientWidth / L0.width, canvas.clientHeight / L0.height);
      const minScale = Math.min(fitScale / 4, 1 / 2 ** (pyr.levels.length - 1) / (window.devicePixelRatio || 1));
      view.scale = Math.min(32, Math.max(minScale, view.scale * f));
      view.ox = px - x / view.scale;
      view.oy = py - y / view.scale;
      draw();
    },
    reset() { if (pyr) { fit(); draw(); } },
  });
  const onResize = () => draw();
  window.addEventListener('resize', onResize);

  (async () => {
    try {
      pyr = await api(`${base}/mosaics/${m.index}/pyramid`);
      tileUrl = (l, c, r) => `${base}/mosaics/${m.index}/tiles/${l}/${c}/${r}.png`;
      info.textContent = `${pyr.levels.length} level${pyr.levels.length === 1 ? '' : 's'}, ${pyr.levels[0].width} × ${pyr.levels[0].height} px${pyr.pixel_size_mm ? `, ${fmt(pyr.pixel_size_mm * 1000, 1)} µm per px` : ''}`;
    } catch (e) {
      if (!alive) return;
      if (!m.size_px) { info.textContent = `no pyramid: ${e}`; return; }
      // No pyramid (an older daemon, or one it cannot read): the PNG preview as a single tile.
      const [w, h] = m.size_px;
      pyr = { tile_px: Math.max(w, h), levels: [{ width: w, height: h, columns: 1, rows: 1 }], pixel_size_mm: null };
      tileUrl = () => `${base}/mosaics/${m.index}.png`;
      info.textContent = `no deep-zoom pyramid (${e}); showing the PNG preview, ${w} × ${h} px`;
    }
    if (!alive) return;
    fit();
    draw();
  })();

  return { close() { alive = false; window.removeEventListener('resize', onResize); cache.clear(); } };
}

// ---------------------------------------------------------------- start

async function boot() {
  conn.show();
  $('#sign-in-form').addEventListener('submit', signIn);
  $('#sign-out').addEventListener('click', signOut);
  window.addEventListener('hashchange', () => route());
  for (;;) {
    try {
      await session.check();
      break;
    } catch (e) {
      $('#main').replaceChildren(el('p', { class: 'error', role: 'alert', text: `Cannot reach the daemon: ${e}. Retrying…` }));
      await new Promise((r) => setTimeout(r, 2000));
    }
  }
  route();
}

boot();
