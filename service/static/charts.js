// sdp-service dashboard charts: one function per chart, from the JSON of a `GET /dashboard/api/...`
// view (and the chart container's data-* attributes) to a Vega-Lite spec. Drawing, axes, legends and
// tooltips are Vega-Lite's (service/static/vega*.min.js, vendored by scripts/vendor_js.sh); this file
// only reshapes the views into flat rows and says what each chart shows.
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
        note: e ? pct(e.success_rate) + "  n=" + e.episodes : "not evaluated yet",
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
              x: Object.assign({ axis: { orient: "top", title: null, labelAngle: 0, labelColor: MUTED, ticks: false, domain: false } }, x),
              y: { datum: "stage", type: "nominal", title: null, axis: { labelColor: MUTED } },
              color: { field: "stage", type: "nominal", scale: stageScale(stages), title: "made by stage:", legend: { orient: "top", direction: "horizontal", columns: 4 } },
              tooltip: [{ field: "expert" }, { field: "stage", title: "made by" }, { field: "kind", title: "stage kind" }, { field: "job" }],
            } },
          { name: "heat", width: width, height: ch * view.rows.length,
            encoding: {
              x: Object.assign({ title: "expert id (as in /experts)", axis: { labelAngle: 0, ticks: false, domain: false } }, x),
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
              x: { field: "expert", type: "ordinal", sort: null, title: "expert id", axis: { labelAngle: 0 } },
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
          { name: "hover", mark: { type: "point", filled: true, size: 70, opacity: 0 },
            encoding: { tooltip: [
              { field: "expert" }, { field: "step", title: "env step" }, { field: "score", title: "router score", format: ".3f" },
              { field: "picked", title: picks }, { field: "mean", title: "mean score", format: ".3f" },
            ] } },
        ]),
      });
  }

  // -- continual -----------------------------------------------------------------------------------
  function matrix(view) {
    var cw = 132, ch = 58, cells = [];
    var rows = view.rows.map(function (r) {
      return stageLabel(r.index, r.stage.kind, r.tasks) + "|job " + r.stage.job_id.slice(0, 8) + " · " + r.stage.created_at.slice(0, 16).replace("T", " ");
    });
    view.rows.forEach(function (r, i) {
      r.cells.forEach(function (c) {
        var state = c.version === null ? "not learned" : c.success_rate === null ? "not evaluated" : "measured";
        cells.push({
          row: rows[i], stage: stageLabel(r.index, r.stage.kind, r.tasks), task: c.task, version: c.version, state: state,
          rate: c.success_rate, episodes: c.episodes, ci: ci(c.ci95), evaluation: c.evaluation_id, fell: c.fell,
          delta: c.delta === null ? null : Math.round(100 * c.delta), later: c.evaluated_later ? "yes (the same version)" : "no",
          isNew: r.tasks.indexOf(c.task) >= 0, dark: c.success_rate !== null && c.success_rate > 0.6,
          main: state === "measured" ? pct(c.success_rate) + (c.evaluated_later ? "*" : "") : state === "not learned" ? "not learned yet" : "v" + c.version + ": not evaluated",
          sub: state === "measured" ? "n=" + c.episodes + " · [" + ci(c.ci95).replace("–", ", ") + "]" : "",
          badge: c.fell && c.delta !== null ? "▼" + Math.abs(Math.round(100 * c.delta)) : "",
        });
      });
    });
    var measured = "datum.state === 'measured'";
    var text = function (extra) { return Object.assign({ type: "text", baseline: "middle" }, extra); };
    return chart(
      "Success rate of every task after each stage (continual-learning matrix)",
      "row i: the registry after stage i; column j: task j's version at that point; cell: latest evaluation before the next " +
      "stage — success rate, episodes n, 95% CI", cw * view.tasks.length + 260, {
        width: cw * view.tasks.length, height: ch * rows.length, data: { name: "cells", values: cells },
        encoding: {
          x: { field: "task", type: "nominal", sort: view.tasks, title: "task →",
            axis: { orient: "top", labelAngle: 0, labelFontSize: 13, labelFontWeight: 600, labelColor: INK, ticks: false, domain: false, titleColor: MUTED, titleFontSize: 11 } },
          y: { field: "row", type: "nominal", sort: rows, title: "after stage ↓",
            axis: { labelExpr: "split(datum.value, '|')", labelFontSize: 12, labelColor: INK, ticks: false, domain: false, labelLimit: 300, titleColor: MUTED, titleFontSize: 11 } },
          tooltip: [
            { field: "task" }, { field: "version" }, { field: "stage", title: "after stage" }, { field: "state" },
            { field: "rate", title: "success rate", format: ".1%" }, { field: "episodes" }, { field: "ci", title: "95% CI" },
            { field: "delta", title: "points vs the row above" }, { field: "later", title: "measured after a later stage" },
            { field: "evaluation" },
          ],
        },
        layer: [
          { transform: [{ filter: "datum.state === 'not learned'" }], mark: { type: "rect", fill: "#f3f4f6", width: cw - 4, height: ch - 4 } },
          { transform: [{ filter: "datum.state === 'not evaluated'" }],
            mark: { type: "rect", fill: "#fff", stroke: "#b4bcc6", strokeDash: [4, 3], width: cw - 4, height: ch - 4 } },
          { name: "cell", transform: [{ filter: measured }], mark: { type: "rect", width: cw - 4, height: ch - 4 },
            encoding: {
              color: { field: "rate", type: "quantitative", scale: { scheme: "greens", domain: [0, 1] }, title: "success rate",
                legend: { orient: "bottom", format: ".0%", direction: "horizontal", gradientLength: 200 } },
              stroke: { condition: { test: "datum.fell", value: RED }, value: null },
              strokeWidth: { condition: { test: "datum.fell", value: 3 }, value: 0 },
            } },
          { transform: [{ filter: measured }], mark: text({ fontSize: 16, fontWeight: 600, dy: -7 }),
            encoding: { text: { field: "main" }, color: { condition: { test: "datum.dark", value: "#fff" }, value: INK } } },
          { transform: [{ filter: measured }], mark: text({ fontSize: 10, dy: 12 }),
            encoding: { text: { field: "sub" }, color: { condition: { test: "datum.dark", value: "#fff" }, value: INK } } },
          { transform: [{ filter: "!(" + measured + ")" }], mark: text({ fontSize: 10 }),
            encoding: { text: { field: "main" }, color: { condition: { test: "datum.state === 'not learned'", value: GREY }, value: MUTED } } },
          { transform: [{ filter: "datum.badge" }], mark: { type: "rect", fill: "#fff", cornerRadius: 8, width: 40, height: 16, xOffset: cw / 2 - 28, yOffset: -ch / 2 + 14 } },
          { name: "fell", transform: [{ filter: "datum.badge" }], mark: text({ fontSize: 11, fontWeight: 700, color: RED, xOffset: cw / 2 - 28, yOffset: -ch / 2 + 14 }),
            encoding: { text: { field: "badge" } } },
          { transform: [{ filter: "datum.isNew" }], mark: text({ fontSize: 9, fontWeight: 600, align: "left", xOffset: -cw / 2 + 8, yOffset: -ch / 2 + 12 }),
            encoding: { text: { value: "new" }, color: { condition: { test: "datum.dark", value: "#fff" }, value: MUTED } } },
        ],
      });
  }

  function curves(view) {
    if (!view.curves || !view.curves.length) return null;
    var names = [], colors = [], points = [];
    view.curves.forEach(function (c) {
      var name = "stage " + c.stage_index + " · " + c.task + (c.version !== null ? " v" + c.version : "");
      names.push(name);
      colors.push(stageColor(c.stage_index));
      c.points.forEach(function (p) {
        points.push({
          curve: name, task: c.task, stage: c.stage_index, job: c.job_id.slice(0, 8), step: p.step, rate: p.success_rate,
          lo: p.ci95[0], hi: p.ci95[1], ci: ci(p.ci95), episodes: p.episodes, total: c.total_steps,
        });
      });
    });
    var color = { field: "curve", type: "nominal", title: "stage · task", scale: { domain: names, range: colors },
      legend: { orient: "right", symbolType: "stroke", symbolStrokeWidth: 3, symbolOpacity: 1 } };
    var y = { type: "quantitative", scale: { domain: [0, 1] } };
    return chart(
      "Success during training — each stage's own task",
      "evaluated every eval_every steps of its learn job, on the same seeds at every point; line: success rate; band: 95% " +
      "Wilson interval; step 0: before training", 760, {
        width: 560, height: 240, data: { name: "curves", values: points },
        encoding: { x: { field: "step", type: "quantitative", title: "training step" }, color: color },
        layer: [
          { name: "band", mark: { type: "area", opacity: 0.18 },
            encoding: { y: Object.assign({ field: "lo" }, y), y2: { field: "hi" } } },
          { mark: { type: "line", strokeWidth: 2 }, encoding: { y: Object.assign({ field: "rate" }, y) } },
          { name: "point", mark: { type: "point", filled: true, size: 46, opacity: 1 },
            encoding: {
              y: Object.assign({ field: "rate", title: "success rate", axis: { format: ".0%" } }, y),
              tooltip: [
                { field: "task" }, { field: "stage" }, { field: "step", title: "training step" }, { field: "total", title: "of steps" },
                { field: "rate", title: "success rate", format: ".1%" }, { field: "episodes" }, { field: "ci", title: "95% CI" },
                { field: "job" },
              ],
            } },
        ],
      });
  }

  // -- expert pool ---------------------------------------------------------------------------------
  function poolStages(view) {
    return view.stages.map(function (x) { return stageLabel(x.index, x.stage.kind, x.tasks); });
  }

  function growth(view) {
    var labels = poolStages(view), parts = [], totals = [];
    view.stages.forEach(function (x) {
      var name = "stage " + x.index + "|" + x.stage.kind + "|" + ("+" + x.new_experts + " · " + x.tasks.join(", ")).slice(0, 22), total = 0;
      x.pool.forEach(function (count, k) {
        if (count) parts.push({ after: name, stage: labels[x.index - 1], made: labels[k], count: count, order: k });
        total += count;
      });
      totals.push({ after: name, total: total });
    });
    var x = { field: "after", type: "nominal", sort: null, title: null, axis: { labelAngle: 0, labelExpr: "split(datum.value, '|')", labelColor: INK } };
    return chart(
      "Expert pool after each stage — MoE layer " + view.layer,
      "experts per layer on the live trunk, stacked by the stage that made them", 640, {
        width: Math.max(92 * view.stages.length, 240), height: 200,
        layer: [
          { name: "bar", data: { name: "parts", values: parts }, mark: { type: "bar", stroke: "#fff", width: { band: 0.7 } },
            encoding: {
              x: x, y: { field: "count", type: "quantitative", stack: true, title: "experts in the layer", axis: { format: "d" } },
              color: { field: "made", type: "nominal", title: "made by stage:", scale: stageScale(labels) },
              order: { field: "order" },
              tooltip: [{ field: "stage", title: "after stage" }, { field: "made", title: "made by stage" }, { field: "count", title: "experts" }],
            } },
          { data: { name: "totals", values: totals }, mark: { type: "text", dy: -8, fontSize: 12, fontWeight: 600, color: INK },
            encoding: { x: x, y: { field: "total", type: "quantitative" }, text: { field: "total" } } },
        ],
      });
  }

  function membership(view) {
    var labels = poolStages(view), n = Math.max(view.experts.length, 1);
    var cw = Math.min(28, Math.max(9, 820 / n)), width = cw * n, RARE = "rarely selected: a pruning candidate";
    var dots = [], bars = [];
    view.experts.forEach(function (e) {
      var made = labels[e.stage_index - 1] || "unknown stage";
      view.tasks.forEach(function (t) {
        var f = (view.frequency[t] || {})[e.id];
        if (f === undefined) return;
        dots.push({ task: t, expert: e.id, frequency: f, picked: f > 0, made: made,
          what: f > 0 ? "picks it: " + pct(f, 1) + " of its picks" : "may select it but never does" });
      });
      bars.push({ expert: e.id, usage: e.usage, share: e.share, can: e.candidate_of.length, does: e.selected_by.length,
        rare: e.rare, colour: e.rare ? RARE : made, made: made });
    });
    var x = { field: "expert", type: "ordinal", sort: null, scale: { domain: view.experts.map(function (e) { return e.id; }) } };
    var unknown = view.experts.some(function (e) { return !labels[e.stage_index - 1]; });
    var colours = stageScale(labels.concat(unknown ? ["unknown stage"] : []));
    colours = { domain: colours.domain.concat([RARE]), range: colours.range.concat([RED]) };
    var y = { type: "quantitative" };
    return chart(
      "Who can select each expert, and who does — MoE layer " + view.layer,
      "dot: picked by that task's router (area ∝ frequency); ring: a candidate never picked; blank: cannot select. Bars: usage " +
      "vs a uniform router (1/C), mean over the routers that can pick it; red: under ½× (< 1/(2·C)), rarely selected", width + 200, {
        spacing: 10,
        vconcat: [
          { name: "who", width: width, height: 22 * view.tasks.length, data: { name: "dots", values: dots },
            encoding: {
              x: Object.assign({ axis: { title: null, labelAngle: 0, orient: "top", labelColor: MUTED } }, x),
              y: { field: "task", type: "nominal", sort: view.tasks, title: null, axis: { grid: true, labelFontSize: 12, labelColor: INK } },
              tooltip: [{ field: "task" }, { field: "expert" }, { field: "what", title: "its router" }, { field: "made", title: "expert made by" }],
            },
            layer: [
              { name: "dot", transform: [{ filter: "datum.picked" }], mark: { type: "circle", opacity: 1 },
                encoding: { color: { field: "made", type: "nominal", scale: colours, title: "bar/dot colour: the stage that made the expert" },
                  size: { field: "frequency", type: "quantitative", scale: { range: [8, Math.pow(Math.min(cw, 22) - 3, 2)] }, legend: null } } },
              { name: "ring", transform: [{ filter: "!datum.picked" }], mark: { type: "point", size: 30, color: MUTED, strokeWidth: 1 } },
            ] },
          { name: "usage", width: width, height: 110, data: { name: "bars", values: bars },
            layer: [
              { name: "bar", mark: { type: "bar", width: { band: 0.7 } },
                encoding: {
                  x: Object.assign({ title: "expert id (as in /experts)", axis: { labelAngle: 0 } }, x),
                  y: Object.assign({ field: "usage", title: "usage (×uniform)", axis: { labelExpr: "format(datum.value, '.2~') + '×'" } }, y),
                  color: { field: "colour", type: "nominal", scale: colours, title: "bar/dot colour: the stage that made the expert" },
                  tooltip: [
                    { field: "expert" }, { field: "usage", title: "usage (× a uniform router's share)", format: ".2f" },
                    { field: "can", title: "routers that can select it" }, { field: "does", title: "routers that do" },
                    { field: "share", title: "share of all picks", format: ".2%" }, { field: "rare", title: "rarely selected" }, { field: "made", title: "made by" },
                  ],
                } },
              { data: { values: [{ y: 1, text: "uniform (1/C)" }] }, mark: { type: "rule", color: MUTED, strokeDash: [2, 3] },
                encoding: { y: Object.assign({ field: "y" }, y) } },
              { data: { values: [{ y: view.rare_threshold, text: "rare: below ½×" }] }, mark: { type: "rule", color: RED, strokeDash: [5, 3] },
                encoding: { y: Object.assign({ field: "y" }, y) } },
              { data: { values: [{ y: 1, text: "uniform (1/C)", c: MUTED }, { y: view.rare_threshold, text: "rare: below ½×", c: RED }] },
                mark: { type: "text", align: "left", dx: 4, fontSize: 10 },
                encoding: { x: { value: width }, y: Object.assign({ field: "y" }, y), text: { field: "text" }, color: { field: "c", type: "nominal", scale: null } } },
            ] },
        ],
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
    success: success, heatmap: heatmap, histogram: histogram, skills: skills, matrix: matrix, curves: curves,
    growth: growth, membership: membership, loss: loss,
  };
})();
