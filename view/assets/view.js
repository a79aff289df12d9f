// The live page of mv-view: polls /api/state once per second and refetches the series,
// the waveform, the ROI state and the frame only when their version in the state changed.
// Everything comes from this server (the Content-Security-Policy allows nothing else).
(function () {
  'use strict';

  const POLL_MS = 1000;
  // whole cycles only on the cycle axes
  const CYCLE_INCRS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000,
    1e5, 2e5, 5e5, 1e6, 2e6, 5e6, 1e7];
  const $ = (id) => document.getElementById(id);
  const dpr = () => window.devicePixelRatio || 1;
  const num = (v) => typeof v === 'number' && isFinite(v);

  const seen = { series: -1, waveform: -1, frame: null, rois: null };
  const data = { state: null, series: null, waveform: null, rois: null };
  const charts = { wave: null, pp: null, phase: null };
  // what the draw hooks and range functions read: set before each setData
  const extra = { waveYr: [-1, 1], waveSe: null, ppW: null, ppAlarms: [], phW: null, phAlarms: [] };

  async function getJSON(path) {
    const r = await fetch(path, { cache: 'no-store' });
    if (!r.ok) throw new Error(path + ': HTTP ' + r.status);
    return r.json();
  }

  function median(a) {
    const v = (a || []).filter(num).sort((x, y) => x - y);
    return v.length ? v[Math.floor(v.length / 2)] : null;
  }

  function fmt(v, digits, unit) {
    return num(v) ? v.toFixed(digits) + (unit || '') : '\u2013';
  }

  // ---- the numbers --------------------------------------------------------------------

  function showState(s) {
    const badge = $('end-state');
    badge.textContent = s.end_state;
    badge.className = 'badge ' + (s.end_state === 'running' ? 'running'
      : s.end_state === 'complete' ? 'complete'
        : /^(failed|peer_died)/.test(s.end_state) ? 'bad' : '');
    $('run').textContent = 'run ' + s.run_id + ' \u00b7 ' + s.phases + ' phases';

    const pp = $('latest-pp');
    // the test hook: the exact number of /api/state, as JSON wrote it
    pp.dataset.deg = num(s.pp_deg) ? String(s.pp_deg) : '';
    pp.dataset.cycle = s.cycle == null ? '' : String(s.cycle);
    pp.textContent = fmt(s.pp_deg, 5, '\u00b0');
    $('latest-pp-se').textContent = num(s.pp_se_deg)
      ? 'cycle ' + s.cycle + ', \u00b1' + (s.pp_se_deg * 1000).toFixed(3) + ' mdeg' : '';
    $('phase').textContent = fmt(s.phase_deg, 3, '\u00b0');
    $('phase-se').textContent = num(s.phase_se_deg)
      ? '\u00b1' + s.phase_se_deg.toFixed(3) + '\u00b0 (1 SE)' : '';

    const w = s.window && s.window.harmonics && s.window.harmonics[0];
    $('window-pp').textContent = w ? fmt(w.pp_deg, 5, '\u00b0') : '\u2013';
    $('window-sub').textContent = w
      ? '\u00b1' + fmt(w.pp_se_deg * 1000, 3, ' mdeg') + ', ' + s.window.cycles + ' cycles' : '';

    $('angle').textContent = fmt(s.angle_deg, 4, '\u00b0');
    $('angle-sub').textContent = num(s.angle_se_deg)
      ? '\u00b1' + (s.angle_se_deg * 1000).toFixed(2) + ' mdeg' : 'not measured';
    $('frames').textContent = String(s.frames);
    $('frames-sub').textContent = s.ok + ' ok' + (s.not_ok ? ', ' + s.not_ok + ' not measured' : '');
    $('fps').textContent = fmt(s.frames_per_s, 1);
    $('fps-sub').textContent = 'mean ' + fmt(s.mean_frames_per_s, 1);
    $('lost').textContent = String(s.lost);
    $('lost-sub').textContent = s.view_missed > 0
      ? s.view_missed + ' results missed by the view' : 'before the estimator';
    $('latency').textContent = num(s.latency_ms)
      ? (s.latency_ms < 10 ? s.latency_ms.toFixed(2) : s.latency_ms.toFixed(0)) + ' ms'
      : '\u2013';

    const alarms = s.alarms || [];
    $('alarm-count').textContent = String(alarms.length);
    const last = alarms[alarms.length - 1];
    $('alarm-last').textContent = last
      ? 'last: cycle ' + last.cycle + ', ' + last.quantity + ' ' + last.direction : 'none';
    const list = $('alarms');
    list.textContent = '';
    for (const a of alarms.slice(-20)) {
      const li = document.createElement('li');
      li.textContent = 'cycle ' + a.cycle + ': ' + a.quantity + ' (harmonic ' + a.harmonic
        + ') ' + a.direction + ' by ' + fmt(a.size, 5) + ' (z = ' + fmt(a.z, 1)
        + ', baseline ' + fmt(a.baseline, 5) + ')';
      list.appendChild(li);
    }
  }

  // ---- chart helpers ------------------------------------------------------------------

  function clipToPlot(u, ctx) {
    ctx.beginPath();
    ctx.rect(u.bbox.left, u.bbox.top, u.bbox.width, u.bbox.height);
    ctx.clip();
  }

  // vertical +-1 SE bars with caps at the points of series 1
  function drawErrorBars(u, se, color) {
    const xs = u.data[0], ys = u.data[1];
    if (!se || !xs) return;
    const ctx = u.ctx, cap = 4 * dpr();
    ctx.save();
    clipToPlot(u, ctx);
    ctx.strokeStyle = color;
    ctx.lineWidth = 1.5 * dpr();
    ctx.beginPath();
    for (let i = 0; i < xs.length; i++) {
      if (!num(ys[i]) || !num(se[i])) continue;
      const x = u.valToPos(xs[i], 'x', true);
      const y0 = u.valToPos(ys[i] - se[i], 'y', true);
      const y1 = u.valToPos(ys[i] + se[i], 'y', true);
      ctx.moveTo(x, y0); ctx.lineTo(x, y1);
      ctx.moveTo(x - cap, y0); ctx.lineTo(x + cap, y0);
      ctx.moveTo(x - cap, y1); ctx.lineTo(x + cap, y1);
    }
    ctx.stroke();
    ctx.restore();
  }

  function drawHLine(u, y, color, label) {
    if (!num(y)) return;
    const ctx = u.ctx, py = u.valToPos(y, 'y', true);
    ctx.save();
    clipToPlot(u, ctx);
    ctx.strokeStyle = color;
    ctx.lineWidth = 1.5 * dpr();
    ctx.setLineDash([6 * dpr(), 4 * dpr()]);
    ctx.beginPath();
    ctx.moveTo(u.bbox.left, py);
    ctx.lineTo(u.bbox.left + u.bbox.width, py);
    ctx.stroke();
    if (label) {
      ctx.setLineDash([]);
      ctx.fillStyle = color;
      ctx.font = (11 * dpr()) + 'px system-ui, sans-serif';
      ctx.textAlign = 'right';
      ctx.fillText(label, u.bbox.left + u.bbox.width - 4 * dpr(), py - 4 * dpr());
    }
    ctx.restore();
  }

  function drawAlarms(u, cycles) {
    if (!cycles.length) return;
    const ctx = u.ctx;
    ctx.save();
    clipToPlot(u, ctx);
    ctx.strokeStyle = '#c62828';
    ctx.lineWidth = 2 * dpr();
    ctx.beginPath();
    for (const c of cycles) {
      const x = u.valToPos(c, 'x', true);
      ctx.moveTo(x, u.bbox.top);
      ctx.lineTo(x, u.bbox.top + u.bbox.height);
    }
    ctx.stroke();
    ctx.restore();
  }

  function chartWidth(el) {
    return Math.max(200, el.clientWidth);
  }

  // a range over the finite values of the arrays, padded; a flat set gets +-pad0
  function rangeOf(arrays, pad0) {
    let lo = Infinity, hi = -Infinity;
    for (const a of arrays) for (const v of a || []) if (num(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (!isFinite(lo)) return [-1, 1];
    const pad = hi > lo ? 0.08 * (hi - lo) : pad0;
    return [lo - pad, hi + pad];
  }

  // ---- latest cycle: angle vs phase ---------------------------------------------------

  function showWaveform(w) {
    const el = $('wave');
    $('wave-title').textContent = w.cycle == null
      ? (w.phases > 1 ? '(no completed cycle yet)' : '(phases = 1: a non-periodic recording has no cycles)')
      : 'cycle ' + w.cycle + ', median SE ' + fmt(median(w.angle_se_deg) * 1000, 2, ' mdeg')
        + ', window mean of ' + w.window_cycles + ' cycles dashed';
    const n = w.phases;
    const xs = Array.from({ length: n }, (_, i) => i);
    const ang = w.angle_deg.length ? w.angle_deg : xs.map(() => null);
    const mean = w.window_mean_deg.length ? w.window_mean_deg : xs.map(() => null);
    const se = w.angle_se_deg;
    const lo = ang.map((v, i) => num(v) && num(se[i]) ? v - se[i] : v);
    const hi = ang.map((v, i) => num(v) && num(se[i]) ? v + se[i] : v);
    const yr = rangeOf([lo, hi, mean], 1e-3);
    const d = [xs, ang, mean];
    extra.waveYr = yr;
    extra.waveSe = se;
    if (!charts.wave) {
      charts.wave = new uPlot({
        width: chartWidth(el), height: 290,
        scales: {
          x: { time: false, range: () => [-0.5, n - 0.5] },
          y: { range: () => extra.waveYr },
        },
        axes: [
          { label: 'strobe phase', incrs: [1, 2, 4, 8, 16] },
          { label: 'angle (deg)', size: 70 },
        ],
        series: [
          { label: 'phase' },
          { label: 'last cycle', stroke: '#1f6feb', width: 1.5, points: { show: true, size: 6, fill: '#1f6feb' } },
          { label: 'window mean', stroke: '#e65100', width: 1.5, dash: [6, 4], points: { show: false } },
        ],
        hooks: { draw: [(u) => drawErrorBars(u, extra.waveSe, '#1f6feb')] },
      }, d, el);
    } else {
      charts.wave.setData(d);
    }
  }

  // ---- p-p and phase per cycle --------------------------------------------------------

  function showSeries(s) {
    const xs = s.cycle;
    // p-p in mdeg about its mean over the run (the change, not the value, is what one reads)
    let sum = 0, cnt = 0;
    s.pp_deg.forEach((v, i) => { if (num(v)) { sum += v * s.n[i]; cnt += s.n[i]; } });
    const mean = cnt ? sum / cnt : null;
    const rel = (v) => num(v) && num(mean) ? (v - mean) * 1000 : null;
    const pp = s.pp_deg.map(rel);
    const ppHi = s.pp_deg.map((v, i) => num(v) && num(s.pp_se_deg[i]) ? rel(v) + s.pp_se_deg[i] * 1000 : null);
    const ppLo = s.pp_deg.map((v, i) => num(v) && num(s.pp_se_deg[i]) ? rel(v) - s.pp_se_deg[i] * 1000 : null);
    const w = s.window && s.window.harmonics && s.window.harmonics[0];
    const wpp = w && num(w.pp_deg) ? rel(w.pp_deg) : null;
    $('pp-title').textContent = 'p-p per cycle (harmonic 1): mdeg about the mean '
      + (num(mean) ? mean.toFixed(5) + '\u00b0' : '\u2013')
      + (s.bin_cycles > 1 ? ' \u00b7 each point the mean of ' + s.bin_cycles + ' cycles' : '');
    $('pp-note').textContent = (s.bin_cycles > 1
      ? 'Band: \u00b11 SE of one cycle (rms over the point\u2019s cycles). '
      : 'Band: \u00b11 SE of each cycle. ')
      + 'Dashed: the running-window value. Red lines: alarms. '
      + s.cycles_total + ' cycles.';
    // these charts show harmonic 1; the list under the page has every alarm
    const h1 = (q) => (s.alarms || []).filter((a) => a.quantity === q && a.harmonic === 1)
      .map((a) => a.cycle);
    const alarmsPP = h1('pp');
    const alarmsPh = h1('phase');
    const showPts = xs.length <= 120;

    const dpp = [xs, pp, ppHi, ppLo];
    extra.ppW = wpp;
    extra.ppAlarms = alarmsPP;
    const el = $('pp');
    if (!charts.pp) {
      charts.pp = new uPlot({
        width: chartWidth(el), height: 230,
        legend: { show: false },
        scales: { x: { time: false } },
        axes: [{ label: 'cycle', incrs: CYCLE_INCRS }, { label: '\u0394 p-p (mdeg)', size: 60 }],
        series: [
          { label: 'cycle' },
          { label: '\u0394 p-p', stroke: '#1f6feb', width: 1.5, points: { show: showPts, size: 4 } },
          { label: '+1 SE', stroke: 'rgba(31,111,235,0.25)', width: 1, points: { show: false } },
          { label: '\u22121 SE', stroke: 'rgba(31,111,235,0.25)', width: 1, points: { show: false } },
        ],
        bands: [{ series: [2, 3], fill: 'rgba(31,111,235,0.15)' }],
        hooks: {
          draw: [(u) => {
            drawHLine(u, extra.ppW, '#e65100', 'window');
            drawAlarms(u, extra.ppAlarms);
          }],
        },
      }, dpp, el);
    } else {
      charts.pp.setData(dpp);
    }

    const ph = s.phase_deg;
    const phHi = ph.map((v, i) => num(v) && num(s.phase_se_deg[i]) ? v + s.phase_se_deg[i] : null);
    const phLo = ph.map((v, i) => num(v) && num(s.phase_se_deg[i]) ? v - s.phase_se_deg[i] : null);
    const dph = [xs, ph, phHi, phLo];
    extra.phW = w && num(w.phase_deg) ? w.phase_deg : null;
    extra.phAlarms = alarmsPh;
    const el2 = $('phasechart');
    if (!charts.phase) {
      charts.phase = new uPlot({
        width: chartWidth(el2), height: 230,
        legend: { show: false },
        scales: { x: { time: false } },
        axes: [{ label: 'cycle', incrs: CYCLE_INCRS }, { label: 'phase (deg)', size: 60 }],
        series: [
          { label: 'cycle' },
          { label: 'phase', stroke: '#2e7d32', width: 1.5, points: { show: showPts, size: 4 } },
          { label: '+1 SE', stroke: 'rgba(46,125,50,0.25)', width: 1, points: { show: false } },
          { label: '\u22121 SE', stroke: 'rgba(46,125,50,0.25)', width: 1, points: { show: false } },
        ],
        bands: [{ series: [2, 3], fill: 'rgba(46,125,50,0.15)' }],
        hooks: {
          draw: [(u) => {
            drawHLine(u, extra.phW, '#e65100', 'window');
            drawAlarms(u, extra.phAlarms);
          }],
        },
      }, dph, el2);
    } else {
      charts.phase.setData(dph);
    }
  }

  // ---- ROIs over the latest frame -----------------------------------------------------

  function niceCeil(v) {
    const e = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 5, 10]) if (m * e >= v) return m * e;
    return 10 * e;
  }

  // green (0) -> amber -> red (the top of the scale)
  function ramp(t) {
    t = Math.max(0, Math.min(1, t));
    const stops = [[46, 125, 50], [249, 168, 37], [198, 40, 40]];
    const k = t < 0.5 ? 0 : 1, f = t < 0.5 ? t * 2 : (t - 0.5) * 2;
    const c = stops[k].map((a, i) => Math.round(a + (stops[k + 1][i] - a) * f));
    return 'rgb(' + c.join(',') + ')';
  }

  function drawRamp() {
    const c = $('ramp'), ctx = c.getContext('2d');
    for (let x = 0; x < c.width; x++) {
      ctx.fillStyle = ramp(x / (c.width - 1));
      ctx.fillRect(x, 0, 1, c.height);
    }
  }

  // the frame as large as the card allows, at most FRAME_MAX_H tall, aspect kept
  const FRAME_MAX_H = 300;
  function layoutFrame() {
    const img = $('frame');
    if (!img.naturalWidth) return;
    const avail = $('framewrap').clientWidth;
    const k = Math.min(avail / img.naturalWidth, FRAME_MAX_H / img.naturalHeight);
    img.style.width = Math.floor(img.naturalWidth * k) + 'px';
    img.style.height = Math.floor(img.naturalHeight * k) + 'px';
  }

  function showRois() {
    const img = $('frame'), canvas = $('rois'), r = data.rois;
    const w = img.clientWidth, h = img.clientHeight;
    canvas.width = Math.round(w * dpr());
    canvas.height = Math.round(h * dpr());
    canvas.style.width = w + 'px';
    canvas.style.height = h + 'px';
    const ctx = canvas.getContext('2d');
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!r || !r.rois || !w || !r.width) return;
    const k = (w / r.width) * dpr();
    let top = 0;
    for (const q of r.rois) if (num(q.residual_px)) top = Math.max(top, q.residual_px);
    const hi = niceCeil(Math.max(top, 1e-4));
    $('ramp-hi').textContent = hi.toPrecision(1) + ' px';
    ctx.lineWidth = 1.5 * dpr();
    for (const q of r.rois) {
      const measured = num(q.residual_px);
      const color = measured ? ramp(q.residual_px / hi) : 'rgb(150,150,150)';
      ctx.setLineDash(q.used ? [] : [4 * dpr(), 3 * dpr()]);
      ctx.strokeStyle = color;
      ctx.fillStyle = color;
      ctx.globalAlpha = 0.3;
      ctx.fillRect(q.x * k, q.y * k, q.w * k, q.h * k);
      ctx.globalAlpha = 1;
      ctx.strokeRect(q.x * k + 1, q.y * k + 1, q.w * k - 2, q.h * k - 2);
    }
    const used = r.rois.filter((q) => q.used).length;
    $('frame-title').textContent = 'frame ' + r.sequence + ' \u00b7 ' + used + ' of '
      + r.rois.length + ' ROIs used \u00b7 angle ' + fmt(r.angle_deg, 4, '\u00b0');
  }

  // ---- polling ------------------------------------------------------------------------

  async function poll() {
    try {
      const s = await getJSON('/api/state');
      data.state = s;
      showState(s);
      if (s.series_version !== seen.series) {
        data.series = await getJSON('/api/series');
        seen.series = s.series_version;
        showSeries(data.series);
      }
      if (s.waveform_version !== seen.waveform) {
        data.waveform = await getJSON('/api/waveform');
        seen.waveform = s.waveform_version;
        showWaveform(data.waveform);
      }
      if (s.roi_seq !== seen.rois && s.roi_seq != null) {
        data.rois = await getJSON('/api/rois');
        seen.rois = s.roi_seq;
        showRois();
      }
      if (s.frame_seq !== seen.frame && s.frame_seq != null) {
        seen.frame = s.frame_seq;
        $('frame').src = '/frame.png?seq=' + s.frame_seq;
      }
      $('conn').textContent = '';
    } catch (e) {
      $('conn').textContent = 'no answer from mv-view (' + e.message + '); showing the last state';
    } finally {
      setTimeout(poll, POLL_MS);
    }
  }

  function resize() {
    for (const [key, id] of [['wave', 'wave'], ['pp', 'pp'], ['phase', 'phasechart']]) {
      const c = charts[key];
      if (c) c.setSize({ width: chartWidth($(id)), height: c.height });
    }
    layoutFrame();
    showRois();
  }

  window.addEventListener('DOMContentLoaded', () => {
    drawRamp();
    $('frame').addEventListener('load', () => {
      $('noframe').style.display = 'none';
      layoutFrame();
      showRois();
    });
    window.addEventListener('resize', resize);
    poll();
  });
})();
