// sdp-service dashboard: draws each view's charts (Vega-Lite through vega-embed, specs in charts*.js)
// from the view's JSON (`GET /dashboard/api/{view}`), swaps server-rendered fragments (tables, notes,
// chart containers) when a selector changes, and polls the jobs endpoint every second to move progress
// bars without a reload.
(function () {
  "use strict";
  var POLL_MS = 1000;
  var CURVE_REFRESH_MS = 5000; // loss curves are re-drawn at most this often while jobs run
  var VIEWS = ["tasks", "usage", "skills", "continual", "pool", "jobs"];
  var EMBED = { mode: "vega-lite", renderer: "svg", actions: false, tooltip: { theme: "light" } };
  var generation = {}; // view -> number of its latest load: an older answer is dropped

  function section(view) { return document.querySelector('section[data-view="' + view + '"]'); }

  function errorText(what, status, body) {
    var detail = "";
    try {
      var j = JSON.parse(body);
      detail = j.detail;
      if (typeof detail !== "string") detail = JSON.stringify(detail);
      if (j.field) detail += " (field: " + j.field + ")";
    } catch (e) {
      detail = body ? body.slice(0, 300) : "";
    }
    return "Could not load " + what + ": HTTP " + status + (detail ? " — " + detail : "");
  }

  function showError(el, message) {
    el.innerHTML = "";
    var box = document.createElement("div");
    box.className = "error";
    box.setAttribute("role", "alert");
    box.textContent = message;
    el.appendChild(box);
  }

  function params(view) {
    var out = new URLSearchParams();
    section(view).querySelectorAll("select[data-param]").forEach(function (s) { out.set(s.dataset.param, s.value); });
    return out.toString();
  }

  function title(sec) { return sec.querySelector("h2").textContent.toLowerCase(); }

  function fetchChecked(url, what, parse) {
    return fetch(url).then(function (r) {
      return r.text().then(function (t) {
        if (!r.ok) throw new Error(errorText(what, r.status, t));
        return parse ? JSON.parse(t) : t;
      });
    });
  }

  function message(e, what) {
    return e.message.indexOf("Could not") === 0 ? e.message : "Could not load " + what + ": " + e.message;
  }

  function release(sec) {
    sec.querySelectorAll("[data-chart]").forEach(function (el) { if (el.vegaResult) el.vegaResult.finalize(); });
  }

  function embed(el, data) {
    // one chart: its spec from charts*.js, drawn by vega-embed; a failure stays in its container
    return Promise.resolve()
      .then(function () {
        var spec = window.sdpCharts[el.dataset.chart](data, el.dataset);
        if (!spec) { el.textContent = ""; return null; }
        return vegaEmbed(el, spec, EMBED).then(function (result) {
          el.vegaResult = result;
          var after = window.sdpCharts.after[el.dataset.chart];
          if (after) after(el, data, result.view);
          el.dataset.rendered = "true";
        });
      })
      .catch(function (e) { showError(el, "Could not draw the " + el.dataset.chart + " chart: " + e.message); });
  }

  function draw(view, gen) {
    // the view's charts, from its JSON (one request for all of them)
    var sec = section(view);
    var els = sec ? sec.querySelectorAll("[data-chart]") : [];
    if (!els.length) return Promise.resolve();
    var q = params(view);
    return fetchChecked("/dashboard/api/" + view + (q ? "?" + q : ""), title(sec) + " charts", true)
      .then(function (data) {
        if (generation[view] !== gen) return null;
        return Promise.all(Array.prototype.map.call(els, function (el) { return embed(el, data); }));
      })
      .catch(function (e) {
        if (generation[view] === gen) els.forEach(function (el) { showError(el, message(e, title(sec) + " charts")); });
      });
  }

  function load(view) {
    var sec = section(view);
    if (!sec) return Promise.resolve();
    var body = sec.querySelector(".body");
    var gen = (generation[view] || 0) + 1;
    generation[view] = gen;
    body.classList.add("loading");
    var q = params(view);
    return fetchChecked("/dashboard/views/" + view + (q ? "?" + q : ""), title(sec))
      .then(function (t) {
        if (generation[view] !== gen) return;
        release(sec);
        body.innerHTML = t;
        sec.dataset.loadedAt = String(Date.now());
        return draw(view, gen);
      })
      .catch(function (e) { if (generation[view] === gen) showError(body, message(e, title(sec))); })
      .finally(function () { body.classList.remove("loading"); });
  }

  function refreshOverview() {
    fetch("/dashboard/views/overview").then(function (r) { return r.ok ? r.text() : null; }).then(function (t) {
      if (t !== null) document.getElementById("overview").innerHTML = t;
    }).catch(function () {});
  }

  function refreshAll() {
    // the first task of an empty registry brings the layer selectors: those come with the page
    if (!document.querySelector("select[data-view]")) { window.location.reload(); return; }
    ["tasks", "usage", "skills", "continual", "pool"].forEach(load);
    refreshOverview();
  }

  document.addEventListener("change", function (ev) {
    var s = ev.target;
    if (s && s.matches && s.matches("select[data-view]")) load(s.dataset.view);
  });

  // -- live jobs ---------------------------------------------------------------------------------
  var lastCurves = 0;
  var statuses = {};

  function updateCard(card, job) {
    var pct = 100 * (job.fraction || 0);
    var bar = card.querySelector(".progress");
    bar.setAttribute("aria-valuenow", pct.toFixed(1));
    bar.querySelector(".fill").style.width = pct.toFixed(1) + "%";
    bar.querySelector(".pct").textContent = Math.round(pct) + "%";
    if (job.step !== null && job.total_steps) {
      card.querySelector(".steps").textContent = "step " + job.step + " / " + job.total_steps;
    }
    if (job.loss !== null) card.querySelector(".loss").textContent = String(parseFloat(Number(job.loss).toPrecision(4)));
    var eta = card.querySelector(".eta");
    if (job.eta_s !== null && eta) {
      var s = Math.max(0, Math.round(job.eta_s));
      eta.textContent = Math.floor(s / 60) + "m " + String(s % 60).padStart(2, "0") + "s";
    }
  }

  function poll() {
    var banner = document.getElementById("poll-error");
    fetch("/dashboard/api/jobs?history=false")
      .then(function (r) {
        return r.text().then(function (t) {
          if (!r.ok) throw new Error(errorText("jobs", r.status, t));
          return JSON.parse(t);
        });
      })
      .then(function (data) {
        banner.hidden = true;
        var sec = section("jobs");
        var structural = false, grew = false, finished = false;
        var cards = sec.querySelectorAll(".job[data-job]");
        if (cards.length !== data.jobs.length) structural = true;
        data.jobs.forEach(function (job) {
          var card = sec.querySelector('.job[data-job="' + job.id + '"]');
          if (!card || card.dataset.status !== job.status) structural = true;
          if (statuses[job.id] && statuses[job.id] !== job.status && job.status === "succeeded") finished = true;
          statuses[job.id] = job.status;
          if (card) {
            updateCard(card, job);
            if (card.dataset.step !== String(job.step === null ? "" : job.step)) grew = true;
          }
        });
        if (structural || (grew && Date.now() - lastCurves > CURVE_REFRESH_MS)) {
          lastCurves = Date.now();
          load("jobs");
        }
        if (structural) refreshOverview();
        if (finished) refreshAll();
      })
      .catch(function (e) {
        banner.hidden = false;
        banner.textContent = (e.message.indexOf("Could not") === 0 ? e.message : "Lost contact with the server: " + e.message) +
          ". Retrying every second.";
      })
      .finally(function () { window.setTimeout(poll, POLL_MS); });
  }

  window.sdpDashboard = { load: load, refreshAll: refreshAll };
  VIEWS.forEach(function (view) { generation[view] = 1; draw(view, 1); });
  window.setTimeout(poll, POLL_MS);
})();
