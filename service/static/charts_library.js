// sdp-service dashboard charts of the library views: the continual success matrix, each stage's
// success curve during training, and the expert pool's growth and use (see charts.js).
(function (charts) {
  "use strict";
  var u = charts.util, INK = u.INK, MUTED = u.MUTED, RED = u.RED, GREY = u.GREY;
  var chart = u.chart, pct = u.pct, ci = u.ci, stageColor = u.stageColor, stageLabel = u.stageLabel, stageScale = u.stageScale;

  // -- continual -----------------------------------------------------------------------------------
  function matrix(view) {
    var cw = 132, ch = 58, cells = [];
    var rows = view.rows.map(function (r) {
      return stageLabel(r.index, r.stage.kind, r.tasks) + "|job " + r.stage.job_id.slice(0, 8) + " · " + r.stage.created_at.slice(0, 16).replace("T", " ");
    });
    view.rows.forEach(function (r, i) {
      r.cells.forEach(function (c) {
        var state = c.version === null ? "not learned" : c.success_rate !== null ? "measured" :
          c.evaluable === false ? "not evaluable" : "not evaluated";
        cells.push({
          row: rows[i], stage: stageLabel(r.index, r.stage.kind, r.tasks), task: c.task, version: c.version, state: state,
          rate: c.success_rate, episodes: c.episodes, ci: ci(c.ci95), evaluation: c.evaluation_id, fell: c.fell,
          delta: c.delta === null ? null : Math.round(100 * c.delta), later: c.evaluated_later ? "yes (the same version)" : "no",
          isNew: r.tasks.indexOf(c.task) >= 0, dark: c.success_rate !== null && c.success_rate > 0.6,
          main: state === "measured" ? pct(c.success_rate) + (c.evaluated_later ? "*" : "") : state === "not learned" ? "not learned yet" :
            "v" + c.version + ": " + state,
          sub: state === "not evaluable" ? "no simulator" : state === "measured" ? "n=" + c.episodes + " · [" + ci(c.ci95).replace("–", ", ") + "]" : "",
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
          { name: "noeval", transform: [{ filter: "datum.state === 'not evaluable'" }],
            mark: { type: "rect", fill: "#f3f4f6", stroke: "#b4bcc6", width: cw - 4, height: ch - 4 } },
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
          { name: "unmeasured", transform: [{ filter: "!(" + measured + ")" }], mark: text({ fontSize: 10 }),
            encoding: { text: { field: "main" }, color: { condition: { test: "datum.state === 'not learned'", value: GREY }, value: MUTED } } },
          { name: "nosim", transform: [{ filter: "datum.state === 'not evaluable'" }], mark: text({ fontSize: 9, dy: 13 }),
            encoding: { text: { field: "sub" }, color: { value: MUTED } } },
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
              x: Object.assign({ axis: { title: null, labelAngle: 0, labelOverlap: true, orient: "top", labelColor: MUTED } }, x),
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
                  x: Object.assign({ title: "expert id (as in /experts)", axis: { labelAngle: 0, labelOverlap: true } }, x),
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

  charts.matrix = matrix;
  charts.curves = curves;
  charts.growth = growth;
  charts.membership = membership;
})(window.sdpCharts);
