// sdp-service dashboard charts: one function per chart, from the JSON of a `GET /dashboard/api/...`
// view (and the chart container's data-* attributes) to a Vega-Lite spec. Drawing, axes, legends and
// tooltips are Vega-Lite's (service/static/vega*.min.js, vendored by scripts/vendor_js.sh); these
// files only reshape the views into flat rows and say what each chart shows. This one: the shared
// style and the charts of tasks, expert usage, skills over time and jobs; charts_library.js: the
// continual view and the expert pool.
(function () {
  "use strict";
  var INK = "#1f2933", MUTED = "#5f6b7a", GRID = "#e3e7ec", RED = "#d62728", GREY = "#9aa5b1";
  var FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, sans-serif';
  // Tableau 10: one colour per stage, the same stage in the same colour on every chart
  var TABLEAU = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac"];
  var HIGHLIGHT = 8; // experts drawn in colour over an episode; the other candidates are thin grey lines
  var CONFIG = {
    font: FONT,
    view: { stroke: null },
    axis: { labelColor: MUTED, titleColor: INK, gridColor: GRID, labelFontSize: 11, titleFontSize: 12, titleFontWeight: "normal" },
    legend: { labelColor: INK, labelFontSize: 11, titleColor: MUTED, titleFontSize: 11, titleFontWeight: "normal", labelLimit: 320, titleLimit: 420 },
    title: { anchor: "start", color: INK, fontSize: 15, fontWeight: 600, subtitleColor: MUTED, subtitleFontSize: 12, offset: 12 },
  };

  function stageColor(index) { return index > 0 ? TABLEAU[(index - 1) % TABLEAU.length] : GREY; }
  function pct(x, digits) { return x === null || x === undefined ? "–" : (100 * x).toFixed(digits || 0) + "%"; }
  function ci(c) { return c ? pct(c[0]) + "–" + pct(c[1]) : "–"; }
  function stageLabel(index, kind, tasks) { return index + " · " + kind + " (" + tasks.join(", ") + ")"; }

  function wrap(text, width) {
    // a subtitle in lines that fit `width` px (about 6.5 px a character at 12 px)
    var per = Math.max(Math.floor(width / 6.5), 30), lines = [];
    text.split(" ").forEach(function (w) {
      if (lines.length && lines[lines.length - 1].length + 1 + w.length <= per) lines[lines.length - 1] += " " + w;
      else lines.push(w);
    });
    return lines;
  }

  function chart(title, subtitle, width, body) {
    var out = { title: { text: title, subtitle: subtitle ? wrap(subtitle, Math.max(width, 640)) : undefined }, config: CONFIG };
    Object.keys(body).forEach(function (k) { out[k] = body[k]; });
    return out;
  }

  function stageScale(labels) {
    // stage i + 1 -> its colour; `labels` are the stages' names in stage order
    return { domain: labels, range: labels.map(function (_, i) { return stageColor(i + 1); }) };
  }

  // -- tasks ---------------------------------------------------------------------------------------
  function success(view) {
    var rows = view.tasks.map(function (t) {
      var e = t.evaluations[0];
      return {
        label: t.name + " v" + t.version, task: t.name, version: t.version, evaluated: !!e,
        rate: e ? e.success_rate : null, lo: e ? e.ci95[0] : null, hi: e ? e.ci95[1] : null,
        episodes: e ? e.episodes : null, ci: e ? ci(e.ci95) : "–", evaluation: e ? e.id : null,
        note: e ? pct(e.success_rate) + "  n=" + e.episodes : t.evaluable === false ? "not evaluable (no simulator)" : "not evaluated yet",
      };
    });
    var y = { field: "label", type: "nominal", sort: null, title: null, axis: { labelFontSize: 12, labelColor: INK } };
    var tip = [
      { field: "task" }, { field: "version" }, { field: "rate", title: "success rate", format: ".1%" },
      { field: "episodes", title: "episodes" }, { field: "ci", title: "95% CI" }, { field: "evaluation", title: "evaluation" },
    ];
    return chart(
      "Success rate in simulation, served version of each task",
      "latest evaluation; dot: success rate, whisker: 95% Wilson interval, n: evaluated episodes", 560, {
        width: 520, height: 30 * rows.length, data: { name: "tasks", values: rows },
        encoding: { y: y },
        layer: [
          { transform: [{ filter: "datum.evaluated" }], mark: { type: "errorbar", ticks: true, color: INK, thickness: 2 },
            encoding: { x: { field: "lo", type: "quantitative", scale: { domain: [0, 1] }, title: "success rate",
              axis: { format: ".0%", values: [0, 0.25, 0.5, 0.75, 1], grid: true } }, x2: { field: "hi" } } },
          { name: "success", transform: [{ filter: "datum.evaluated" }],
            mark: { type: "point", filled: true, size: 110, color: "#238b45", stroke: "#fff", strokeWidth: 1, opacity: 1 },
            encoding: { x: { field: "rate", type: "quantitative" }, tooltip: tip } },
          { mark: { type: "text", align: "left", dx: 8, fontSize: 11 },
            encoding: { x: { datum: 1 }, text: { field: "note" }, color: { condition: { test: "datum.evaluated", value: INK }, value: MUTED },
              tooltip: tip } },
        ],
      });
  }

  // -- expert usage --------------------------------------------------------------------------------
  function usageStages(view) {
    return view.stage_labels.map(function (l) { return "stage " + l; });
  }

  function heatmap(view) {
    var stages = usageStages(view), n = Math.max(view.experts.length, 1);
    var cw = Math.min(44, Math.max(8, 860 / n)), ch = view.rows.length <= 12 ? 30 : 20;
    var vmax = 0, cells = [];
    view.rows.forEach(function (r) { r.cells.forEach(function (c) { vmax = Math.max(vmax, c.frequency); }); });
    vmax = vmax || 1;
    var rowLabels = view.rows.map(function (r) { return r.task + " v" + r.version; });
    view.rows.forEach(function (r) {
      var freq = {};
      r.cells.forEach(function (c) { freq[c.expert] = c.frequency; });
      view.experts.forEach(function (e) {
        var f = e.id in freq ? freq[e.id] : null;
        cells.push({
          row: r.task + " v" + r.version, task: r.task, version: r.version, expert: e.id, frequency: f, selectable: f !== null,
          label: f !== null && f >= 0.005 && cw >= 26 && ch >= 20 ? (100 * f).toFixed(0) : "",
          dark: f !== null && f / vmax > 0.55, status: f === null ? "cannot select (not one of its candidates)" : "a candidate",
        });
      });
    });
    var experts = view.experts.map(function (e) {
      return { expert: e.id, stage: stages[e.stage_index - 1] || "unknown stage", kind: e.stage, job: e.job_id.slice(0, 8) };
    });
    var x = { field: "expert", type: "ordinal", sort: null, scale: { domain: view.experts.map(function (e) { return e.id; }) } };
    var width = cw * n;
    var tip = [
      { field: "task" }, { field: "version" }, { field: "expert" },
      { field: "frequency", title: "share of top-" + view.top_k + " picks", format: ".1%" }, { field: "status" },
    ];
    return chart(
      "Expert selection frequency by task — MoE layer " + view.layer,
      "colour: share of each task's top-" + view.top_k + " router picks that went to each expert, in % (each row sums " +
      "to 100%); rows: tasks at their served version; grey: not selectable", width, {
        data: { name: "cells", values: cells },
        spacing: 4,
        resolve: { scale: { color: "independent" }, legend: { color: "independent" } },
        vconcat: [
          { name: "strip", width: width, height: 10, data: { name: "experts", values: experts },
            mark: { type: "rect", stroke: "#fff", strokeWidth: 1 },
            encoding: {
              x: Object.assign({ axis: { orient: "top", title: null, labelAngle: 0, labelOverlap: true, labelColor: MUTED, ticks: false, domain: false } }, x),
              y: { datum: "stage", type: "nominal", title: null, axis: { labelColor: MUTED } },
              color: { field: "stage", type: "nominal", scale: stageScale(stages), title: "made by stage:", legend: { orient: "top", direction: "horizontal", columns: 4 } },
              tooltip: [{ field: "expert" }, { field: "stage", title: "made by" }, { field: "kind", title: "stage kind" }, { field: "job" }],
            } },
          { name: "heat", width: width, height: ch * view.rows.length,
            encoding: {
              x: Object.assign({ title: "expert id (as in /experts)", axis: { labelAngle: 0, labelOverlap: true, ticks: false, domain: false } }, x),
              y: { field: "row", type: "nominal", sort: rowLabels, title: null, axis: { labelFontSize: 12, labelColor: INK, ticks: false, domain: false } },
              tooltip: tip,
            },
            layer: [
              { name: "na", transform: [{ filter: "!datum.selectable" }], mark: { type: "rect", stroke: "#fff", strokeWidth: 1 },
                encoding: { fill: { datum: "cannot select (not a candidate of that router)", type: "nominal", scale: { range: ["#dde1e6"] },
                  legend: { title: null, orient: "bottom" } } } },
              { name: "cell", transform: [{ filter: "datum.selectable" }], mark: { type: "rect", stroke: "#fff", strokeWidth: 1 },
                encoding: { color: { field: "frequency", type: "quantitative", scale: { scheme: "blues", domain: [0, vmax] },
                  title: "selection frequency (% of the task's picks)", legend: { orient: "bottom", format: ".0%", direction: "horizontal", gradientLength: 220 } } } },
              { mark: { type: "text", fontSize: cw >= 36 ? 11 : 9 },
                encoding: { text: { field: "label" }, color: { condition: { test: "datum.dark", value: "#fff" }, value: INK } } },
            ] },
        ],
      });
  }

  function histogram(view, dataset) {
    var row = view.rows.filter(function (r) { return r.task === dataset.task; })[0];
    if (!row) return null;
    var stages = usageStages(view), stageOf = {};
    view.experts.forEach(function (e) { stageOf[e.id] = stages[e.stage_index - 1] || "unknown stage"; });
    var n = Math.max(row.cells.length, 1), bw = Math.min(40, Math.max(4, 440 / n));
    var width = Math.max(bw * n, 340);
    var bars = row.cells.map(function (c) { return { expert: c.expert, frequency: c.frequency, stage: stageOf[c.expert] }; });
    return chart(row.task + " v" + row.version + " — layer " + view.layer,
      n + " candidate experts, top-" + view.top_k + "; dashed: a uniform router (1/" + n + ")", width, {
        width: width, height: 150,
        layer: [
          { name: "bars", data: { name: "bars", values: bars }, mark: { type: "bar" },
            encoding: {
              x: { field: "expert", type: "ordinal", sort: null, title: "expert id", axis: { labelAngle: 0, labelOverlap: true } },
              y: { field: "frequency", type: "quantitative", title: "share of picks", axis: { format: ".3~%" } },
              color: { field: "stage", type: "nominal", scale: stageScale(stages.concat(["unknown stage"])), legend: null },
              tooltip: [{ field: "expert" }, { field: "stage", title: "made by" }, { field: "frequency", title: "share of picks", format: ".1%" }],
            } },
          { data: { values: [{ uniform: 1 / n }] }, mark: { type: "rule", color: MUTED, strokeDash: [4, 3] },
            encoding: { y: { field: "uniform", type: "quantitative" }, tooltip: [{ field: "uniform", title: "uniform router (1/C)", format: ".1%" }] } },
        ],
      });
  }

  // -- skills over time ----------------------------------------------------------------------------
  function skills(view) {
    var ev = view.evaluation, series = view.series, steps = view.steps;
    if (!ev || !steps.length) return null;
    var order = series.slice().sort(function (a, b) { return b.mean - a.mean || a.expert - b.expert; });
    var shown = Math.min(HIGHLIGHT, series.length), label = {}, labels = [];
    order.slice(0, shown).forEach(function (s) {
      var st = view.expert_stage[s.expert] || 0, made = view.stage_labels[st - 1];
      label[s.expert] = "expert " + s.expert + (made ? " · stage " + made : "");
      labels.push(label[s.expert]);
    });
    var others = series.length - shown, other = others + " other candidate" + (others === 1 ? "" : "s");
    var points = [];
    steps.forEach(function (step, i) {
      var picked = series.slice().sort(function (a, b) { return b.scores[i] - a.scores[i]; }).slice(0, view.top_k)
        .map(function (s) { return s.expert; });
      series.forEach(function (s) {
        points.push({
          step: step, expert: s.expert, score: s.scores[i], picked: picked.indexOf(s.expert) >= 0,
          highlight: s.expert in label, group: label[s.expert] || other, mean: s.mean,
        });
      });
    });
    var outcome = view.episode_success === null ? "outcome not recorded"
      : (view.episode_success ? "success" : "failure") + (view.episode_steps !== null ? " after " + view.episode_steps + " env steps" : "");
    var domain = labels.concat(others ? [other] : []);
    var color = {
      field: "group", type: "nominal", title: "experts (top " + shown + " by mean score)",
      scale: { domain: domain, range: labels.map(function (_, i) { return TABLEAU[i % TABLEAU.length]; }).concat(others ? ["#c3c9d1"] : []) },
      legend: { orient: "right", symbolType: "stroke", symbolStrokeWidth: 3 },
    };
    var picks = "in the top-" + view.top_k + " at that call";
    // the y axis spans the scores shown (router scores often sit near 1/C: from 0 they look flat)
    var low = 1, peak = 0;
    series.forEach(function (s) { s.scores.forEach(function (v) { low = Math.min(low, v); peak = Math.max(peak, v); }); });
    var span = Math.max(peak - low, 1e-3);
    return chart(
      "Expert scores over an episode — task " + ev.task + " v" + ev.version + ", MoE layer " + view.layer,
      "evaluation #" + ev.id + ", traced episode: " + outcome + ". Router softmax score of each of the " + series.length +
      " candidate experts at every policy call (final denoising step, token of the first executed action); dots: the top-" +
      view.top_k + " experts the router picked", 1000, {
        width: 720, height: 280, data: { name: "scores", values: points },
        encoding: {
          x: { field: "step", type: "quantitative", title: "env time step" },
          y: { field: "score", type: "quantitative", title: "router score (probability)",
            scale: { domain: [Math.max(low - 0.08 * span, 0), Math.min(peak + 0.08 * span, 1)], nice: true, zero: false } },
        },
        layer: (others ? [{ transform: [{ filter: "!datum.highlight" }], mark: { type: "line", strokeWidth: 1 },
          encoding: { detail: { field: "expert" }, color: color } }] : []).concat([
          { name: "series", transform: [{ filter: "datum.highlight" }], mark: { type: "line", strokeWidth: 2 }, encoding: { detail: { field: "expert" }, color: color } },
          { name: "picked", transform: [{ filter: "datum.highlight && datum.picked" }], mark: { type: "point", filled: true, size: 22, opacity: 1 },
            encoding: { color: color, shape: { datum: picks, type: "nominal", scale: { range: ["circle"] }, legend: { title: null, symbolFillColor: MUTED, symbolStrokeColor: MUTED } } } },
          Object.assign({ name: "hover", mark: { type: "point", filled: true, size: 70, opacity: 0 },
            encoding: { tooltip: [
              { field: "expert" }, { field: "step", title: "env step" }, { field: "score", title: "router score", format: ".3f" },
              { field: "picked", title: picks }, { field: "mean", title: "mean score", format: ".3f" },
            ] } }, view.frames.length ? { params: [{ name: FRAME_STEP,
              select: { type: "point", on: "pointerover", nearest: true, fields: ["step"], clear: false } }] } : {}),
        ]),
      });
  }

  // a camera task's trace: the frame beside the chart follows the step under the pointer (the
  // point selection FRAME_STEP); a step whose frame was not kept shows the nearest earlier one
  var FRAME_STEP = "frame_step";
  function skillsFrame(el, view, vegaView) {
    var fig = el.closest("section").querySelector("figure.frame"), img = fig && fig.querySelector("img[data-frame]");
    if (!img || !view.frames.length) return;
    var index = {};
    view.steps.forEach(function (s, i) { index[s] = i; });
    vegaView.addSignalListener(FRAME_STEP, function (_, value) {
      var step = value && value.step;
      if (Array.isArray(step)) step = step[0];
      if (!(step in index)) return;
      var i = index[step], j = i;
      while (j > 0 && !view.frames[j]) j--;
      if (!view.frames[j]) return;
      img.src = "data:image/png;base64," + view.frames[j];
      img.dataset.step = String(step);
      img.alt = (view.frame_camera || "camera") + " at env step " + step;
      fig.querySelector("figcaption b").textContent = String(step) + (j !== i ? " (frame of step " + view.steps[j] + ")" : "");
    });
  }

  // -- jobs ----------------------------------------------------------------------------------------
  function loss(view, dataset) {
    var job = view.jobs.filter(function (j) { return j.id === dataset.job; })[0];
    if (!job) return null;
    var pts = job.history, title = "training loss — " + job.task + " (" + job.kind + ")";
    var body = { width: 360, height: 120, title: { text: title, fontSize: 12 }, config: CONFIG };
    if (!pts.length) {
      body.data = { values: [{ text: "no loss reported yet" }] };
      body.mark = { type: "text", color: MUTED, fontSize: 12 };
      body.encoding = { text: { field: "text" } };
      return body;
    }
    var lo = Infinity, hi = 0, last = pts[pts.length - 1];
    pts.forEach(function (p) { lo = Math.min(lo, Math.max(p.loss, 1e-9)); hi = Math.max(hi, p.loss); });
    var log = lo > 0 && hi / lo > 20;
    var values = pts.map(function (p) { return { step: p.step, loss: Math.max(p.loss, 1e-9) }; });
    body.data = { name: "loss", values: values };
    body.encoding = {
      x: { field: "step", type: "quantitative", title: "optimizer step", scale: { domain: [0, Math.max(job.total_steps || 0, last.step, 1)] } },
      y: { field: "loss", type: "quantitative", title: "loss" + (log ? " (log)" : ""), scale: log ? { type: "log" } : { zero: true } },
    };
    body.layer = [
      { name: "series", mark: { type: "line", color: TABLEAU[0], strokeWidth: 1.75 } },
      { name: "hover", mark: { type: "point", filled: true, size: 50, opacity: 0 },
        encoding: { tooltip: [{ field: "step", title: "optimizer step" }, { field: "loss", format: ".4g" }] } },
    ];
    return body;
  }

  window.sdpCharts = {
    success: success, heatmap: heatmap, histogram: histogram, skills: skills, loss: loss,
    // after a chart is drawn: chart name -> function (container, view JSON, Vega view)
    after: { skills: skillsFrame },
    // for charts_library.js
    util: {
      INK: INK, MUTED: MUTED, RED: RED, GREY: GREY, TABLEAU: TABLEAU, CONFIG: CONFIG,
      chart: chart, pct: pct, ci: ci, stageColor: stageColor, stageLabel: stageLabel, stageScale: stageScale,
    },
  };
})();
