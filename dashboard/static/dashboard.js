/* ConDT Lab dashboard: draws the plotly figures, keeps live pages up to date by polling the
 * API, submits the sweep form to POST /api/sweeps (the API validates; its 422 messages are
 * shown next to the fields) and a results bundle file to POST /api/bundles. No framework, no
 * build step. */
(function () {
  "use strict";

  var PLOTLY_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };
  var ACTIVE = { queued: true, running: true };

  // -- figures ------------------------------------------------------------------------------
  function drawFigure(el, fig) {
    if (!window.Plotly || !fig) return;
    var layout = Object.assign({}, fig.layout || {}, { autosize: true });
    var draw = el.dataset.rendered ? window.Plotly.react : window.Plotly.newPlot;
    draw(el, fig.data || [], layout, PLOTLY_CONFIG);
    el.dataset.rendered = "1";
  }

  function renderFigures(root) {
    (root || document).querySelectorAll("[data-figure]").forEach(function (el) {
      if (el.dataset.rendered) return;
      var script = el.querySelector('script[type="application/json"]');
      if (!script) return;
      try { drawFigure(el, JSON.parse(script.textContent)); } catch (err) { console.error("figure", el.id, err); }
    });
  }

  // -- the API ------------------------------------------------------------------------------
  function token() {
    var input = document.getElementById("api-token");
    var value = input && input.value ? input.value : sessionStorage.getItem("condt-api-token") || "";
    return value.trim();
  }

  function apiFetch(url, options) {
    options = options || {};
    var headers = Object.assign({ Accept: "application/json" }, options.headers || {});
    var t = token();
    if (t) headers.Authorization = "Bearer " + t;
    return fetch(url, Object.assign({}, options, { headers: headers, credentials: "same-origin" }));
  }

  function detailText(body, status) {
    if (!body) return "The server answered " + status + ".";
    var d = body.detail !== undefined ? body.detail : body;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) return d.map(function (e) { return typeof e === "string" ? e : e.msg; }).join("; ");
    return JSON.stringify(d);
  }

  function askForToken(message) {
    var box = document.getElementById("token-box");
    if (box) { box.open = true; }
    var input = document.getElementById("api-token");
    if (input) input.focus();
    return message + " Enter the API token (CONDT_API_TOKEN) and try again.";
  }

  function showActionError(message) {
    var el = document.getElementById("action-error");
    if (!el) { window.alert(message); return; }
    el.textContent = message;
    el.hidden = false;
  }

  // Cancel / retry / remove-bundle buttons (delegated: live regions are re-rendered).
  document.addEventListener("click", function (ev) {
    var button = ev.target.closest("button[data-action]");
    if (!button) return;
    if (button.dataset.confirm && !window.confirm(button.dataset.confirm)) return;
    button.disabled = true;
    var errorBox = document.getElementById("action-error");
    if (errorBox) errorBox.hidden = true;
    apiFetch(button.dataset.action, { method: button.dataset.method || "POST" }).then(function (res) {
      return res.json().catch(function () { return null; }).then(function (body) {
        if (res.ok && button.dataset.reload) { window.location.reload(); return; }
        if (res.ok) { pollNow(); return; }
        var msg = detailText(body, res.status);
        showActionError(res.status === 401 || res.status === 403 ? askForToken(msg) : msg);
        button.disabled = false;
      });
    }).catch(function (err) { showActionError("Request failed: " + err); button.disabled = false; });
  });

  // "Run the best configuration with N seeds": the search's `best` body, submitted as a new sweep.
  document.addEventListener("submit", function (ev) {
    var form = ev.target.closest("#best-form");
    if (!form) return;
    ev.preventDefault();
    var button = form.querySelector("button");
    var seeds = form.querySelector("#best-seeds").value;
    button.disabled = true;
    apiFetch(form.dataset.search + "?seeds=" + encodeURIComponent(seeds)).then(function (res) {
      return res.json().then(function (body) {
        if (!res.ok || !body.best) throw new Error(detailText(body, res.status));
        return apiFetch("/api/sweeps", { method: "POST", headers: { "Content-Type": "application/json" },
                                         body: JSON.stringify(body.best) });
      });
    }).then(function (res) {
      return res.json().catch(function () { return null; }).then(function (body) {
        if (res.status === 201) { window.location.href = "/sweeps/" + body.id; return; }
        var msg = detailText(body, res.status);
        showActionError(res.status === 401 || res.status === 403 ? askForToken(msg) : msg);
        button.disabled = false;
      });
    }).catch(function (err) { showActionError("Could not submit the best configuration: " + err.message); button.disabled = false; });
  });

  // A results bundle: the file itself is the body of POST /api/bundles, with the token of the
  // other writes; the API's message (damaged, truncated, unknown version, ...) is shown as is.
  document.addEventListener("submit", function (ev) {
    var form = ev.target.closest("#bundle-form");
    if (!form) return;
    ev.preventDefault();
    var input = form.querySelector("#bundle-file");
    var button = form.querySelector("#bundle-submit");
    var status = document.getElementById("bundle-status");
    if (!input.files || !input.files.length) return;
    var tokenInput = document.getElementById("api-token");
    if (tokenInput && tokenInput.value) sessionStorage.setItem("condt-api-token", tokenInput.value.trim());
    button.disabled = true;
    status.hidden = false;
    status.classList.remove("bad-text");
    status.textContent = "Importing " + input.files[0].name + "…";
    apiFetch(form.dataset.api, { method: "POST", headers: { "Content-Type": "application/zip" }, body: input.files[0] })
      .then(function (res) {
        return res.json().catch(function () { return null; }).then(function (body) {
          if (res.status === 201 && body) {
            status.textContent = "Imported bundle “" + body.name + "”: " + body.sweeps.length + " sweep(s), " +
              body.runs + " runs, read-only. Reloading…";
            window.location.reload();
            return;
          }
          var msg = detailText(body, res.status);
          status.textContent = res.status === 401 || res.status === 403 ? askForToken(msg) : msg;
          status.classList.add("bad-text");
          button.disabled = false;
        });
      }).catch(function (err) {
        status.textContent = "Could not reach the API: " + err;
        status.classList.add("bad-text");
        button.disabled = false;
      });
  });

  // -- live regions: poll the API's JSON; re-render the server's fragment when it changed -----
  var pollers = [];

  function isActive(data) {
    if (!data) return true;
    if (Array.isArray(data)) return data.some(function (s) { return ACTIVE[s.status]; });
    if (ACTIVE[data.status] || data.active === true) return true;
    return (data.runs || []).some(function (r) { return ACTIVE[r.status]; });
  }

  function replacePreservingFocus(container, html) {
    var focused = document.activeElement && container.contains(document.activeElement) ? document.activeElement.id : null;
    container.innerHTML = html;
    if (focused) { var again = document.getElementById(focused); if (again) again.focus(); }
  }

  function livePoller(container) {
    var last = null, timer = null, busy = false;
    function schedule(ms) { clearTimeout(timer); timer = setTimeout(tick, ms); }
    function tick() {
      if (busy) return;
      if (document.hidden) { schedule(2000); return; }
      busy = true;
      // "no-cache": the browser sends the last answer's ETag (If-None-Match); an unchanged
      // status comes back as a bodiless 304 and fetch hands us the cached text
      apiFetch(container.dataset.poll, { cache: "no-cache" }).then(function (res) {
        if (!res.ok) throw new Error("poll " + res.status);
        return res.text();
      }).then(function (text) {
        var data = null;
        try { data = JSON.parse(text); } catch (e) { /* keep polling */ }
        var changed = last !== null && text !== last;
        last = text;
        var next = isActive(data) ? 1500 : 10000;
        if (!changed) { busy = false; schedule(next); return; }
        return fetch(container.dataset.fragment, { credentials: "same-origin" }).then(function (r) { return r.text(); })
          .then(function (html) { replacePreservingFocus(container, html); renderFigures(container); busy = false; schedule(next); });
      }).catch(function () { busy = false; schedule(5000); });
    }
    tick();
    // After a cancel or retry: re-render at once, whatever the API's answer looks like.
    return { now: function () { last = "\u0000stale"; clearTimeout(timer); if (!busy) tick(); } };
  }

  function runPoller(container) {
    var lastStep = null, lastStatus = null, timer = null;
    function refreshFigures() {
      return fetch(container.dataset.figures, { credentials: "same-origin" }).then(function (r) { return r.json(); })
        .then(function (figs) {
          Object.keys(figs).forEach(function (id) {
            var el = document.getElementById(id);
            if (!el) return;
            var fig = figs[id];
            var hasPoints = (fig.data || []).some(function (t) { return t.x && t.x.length; });
            if (hasPoints) {
              el.classList.remove("is-empty");
              var note = el.parentNode.querySelector(".empty-plot");
              if (note) note.remove();
            }
            drawFigure(el, fig);
          });
        });
    }
    function tick() {
      if (document.hidden) { timer = setTimeout(tick, 3000); return; }
      apiFetch(container.dataset.poll).then(function (res) { return res.json(); }).then(function (run) {
        var status = document.getElementById("run-status");
        if (status && run.status !== lastStatus) {
          status.innerHTML = '<span class="status status-' + run.status + '">' + run.status + "</span>";
        }
        var bar = container.querySelector("progress");
        if (bar) bar.value = run.progress || 0;
        var pct = container.querySelector(".pct");
        if (pct) pct.textContent = Math.round((run.progress || 0) * 100) + " %";
        var step = document.getElementById("run-step");
        if (step) step.textContent = "step " + (run.step || 0) + " / " + (run.total_steps || "?");
        var work = (run.step !== lastStep || run.status !== lastStatus) ? refreshFigures() : Promise.resolve();
        lastStep = run.step; lastStatus = run.status;
        return work.then(function () { timer = setTimeout(tick, ACTIVE[run.status] ? 3000 : 15000); });
      }).catch(function () { timer = setTimeout(tick, 5000); });
    }
    if (container.dataset.terminal !== "true") timer = setTimeout(tick, 1500);
  }

  function pollNow() { pollers.forEach(function (p) { p.now(); }); }

  // -- the sweep form -------------------------------------------------------------------------
  var FIELDS = ["name", "variants", "datasets", "seeds", "fidelity", "config", "overrides", "search"];
  var FIELD_LABELS = { name: "Name", variants: "Variants", datasets: "Datasets", seeds: "Seeds",
                       fidelity: "Fidelity preset", config: "Training budget", overrides: "More overrides",
                       search: "Hyperparameter search" };

  function parseValue(raw) {
    var s = raw.trim();
    if (s === "") return "";
    try { return JSON.parse(s); } catch (e) { return s; }
  }

  function setDotted(obj, key, value) {
    var parts = key.split("."), node = obj;
    for (var i = 0; i < parts.length - 1; i++) {
      if (typeof node[parts[i]] !== "object" || node[parts[i]] === null) node[parts[i]] = {};
      node = node[parts[i]];
    }
    node[parts[parts.length - 1]] = value;
  }

  function parseSeeds(text) {
    return text.split(/[\s,;]+/).filter(Boolean).map(function (t) { return /^-?\d+$/.test(t) ? Number(t) : t; });
  }

  function buildPayload(form) {
    var errors = [];
    var payload = {
      variants: Array.from(form.querySelectorAll('input[name="variants"]:checked')).map(function (i) { return i.value; }),
      datasets: Array.from(form.querySelectorAll('input[name="datasets"]:checked')).map(function (i) { return i.value; }),
      seeds: parseSeeds(form.querySelector("#seeds").value)
    };
    var name = form.querySelector("#name").value.trim();
    if (name) payload.name = name;
    var fidelity = form.querySelector('input[name="fidelity"]:checked');
    if (fidelity) payload.fidelity = fidelity.value;
    var config = {};
    form.querySelectorAll("[data-config-key]").forEach(function (input) {
      if (input.value.trim() !== "") setDotted(config, input.dataset.configKey, parseValue(input.value));
    });
    form.querySelector("#overrides").value.split("\n").forEach(function (line, i) {
      if (!line.trim() || line.trim().startsWith("#")) return;
      var at = line.indexOf("=");
      if (at < 1) {
        errors.push({ field: "overrides", msg: "line " + (i + 1) + ": expected KEY=VALUE (e.g. train.lr=1e-4), got '" + line.trim() + "'" });
        return;
      }
      setDotted(config, line.slice(0, at).trim(), parseValue(line.slice(at + 1)));
    });
    if (Object.keys(config).length) payload.config = config;
    var search = form.querySelector("#search");
    if (search && search.value.trim()) {
      try { payload.search = JSON.parse(search.value); } catch (e) {
        errors.push({ field: "search", msg: "not valid JSON (" + e.message + "); e.g. {\"space\": {\"train.lr\": {\"grid\": [1e-4, 3e-4]}}}" });
      }
    }
    return { payload: payload, errors: errors };
  }

  function clearErrors(form) {
    document.getElementById("form-errors").hidden = true;
    document.getElementById("form-errors-list").innerHTML = "";
    FIELDS.forEach(function (f) {
      var p = document.getElementById("error-" + f);
      if (p) { p.hidden = true; p.textContent = ""; }
      var box = document.getElementById("field-" + f);
      if (box) box.classList.remove("invalid");
    });
    form.querySelectorAll("[aria-invalid]").forEach(function (el) { el.removeAttribute("aria-invalid"); });
  }

  // FastAPI/pydantic 422: {"detail": [{"loc": ["body", "variants", 0], "msg": "...", ...}]};
  // a plain {"detail": "..."} (e.g. a grid over the size limit) goes to the summary.
  function errorsFrom(body, status) {
    var d = body && body.detail !== undefined ? body.detail : body;
    if (!Array.isArray(d)) return [{ field: null, msg: detailText(body, status) }];
    return d.map(function (e) {
      if (typeof e === "string") return { field: null, msg: e };
      var loc = (e.loc || []).slice();
      if (loc[0] === "body") loc.shift();
      var field = typeof loc[0] === "string" && FIELDS.indexOf(loc[0]) >= 0 ? loc[0] : null;
      return { field: field, msg: e.msg, loc: loc.join(".") };
    });
  }

  // The inputs an error is about: a config error names its key ('train.stepz' or
  // "invalid config: train.lr: ..."): that budget field if the form has one, else the overrides.
  function invalidInputs(form, e) {
    if (e.field === "config" || e.field === "overrides") {
      var m = /'([a-z_]+\.[a-z_.]+)'/.exec(e.msg) || /invalid config: ([a-z_]+\.[a-z_.]+)/.exec(e.msg);
      var input = m ? form.querySelector('[data-config-key="' + m[1] + '"]') : null;
      return [input || form.querySelector("#overrides")];
    }
    var box = document.getElementById("field-" + e.field);
    return box ? Array.from(box.querySelectorAll("input, textarea, select")) : [];
  }

  function showErrors(form, errors) {
    var list = document.getElementById("form-errors-list");
    errors.forEach(function (e) {
      var li = document.createElement("li");
      if (e.field) {
        var a = document.createElement("a");
        a.href = "#field-" + e.field;
        a.textContent = FIELD_LABELS[e.field] || e.field;
        li.appendChild(a);
        li.appendChild(document.createTextNode(": " + e.msg));
        var p = document.getElementById("error-" + e.field);
        if (p) {
          p.textContent = p.textContent ? p.textContent + " " + e.msg : e.msg;
          p.hidden = false;
        }
        var box = document.getElementById("field-" + e.field);
        if (box) box.classList.add("invalid");
        invalidInputs(form, e).forEach(function (el) { el.setAttribute("aria-invalid", "true"); });
      } else {
        li.textContent = (e.loc ? e.loc + ": " : "") + e.msg;
      }
      list.appendChild(li);
    });
    var summary = document.getElementById("form-errors");
    summary.hidden = false;
    summary.focus();
  }

  function gridSize(form) {
    var v = form.querySelectorAll('input[name="variants"]:checked').length;
    var d = form.querySelectorAll('input[name="datasets"]:checked').length;
    var s = new Set(parseSeeds(form.querySelector("#seeds").value)).size;
    var out = document.getElementById("grid-size");
    function n(k, word) { return k + " " + word + (k === 1 ? "" : "s"); }
    if (out) out.textContent = n(v, "variant") + " × " + n(d, "dataset") + " × " + n(s, "seed") + " = " + n(v * d * s, "run");
  }

  function applyPreset(form, preset) {
    if (!preset) return;
    form.querySelectorAll('input[name="variants"]').forEach(function (i) { i.checked = preset.variants.indexOf(i.value) >= 0; });
    form.querySelectorAll('input[name="datasets"]').forEach(function (i) { i.checked = preset.datasets.indexOf(i.value) >= 0; });
    form.querySelector("#seeds").value = preset.seeds.join(", ");
    form.querySelectorAll('input[name="fidelity"]').forEach(function (i) { i.checked = i.value === (preset.fidelity || "paper"); });
    form.querySelectorAll("[data-config-key]").forEach(function (i) {
      var v = (preset.budget || {})[i.dataset.configKey];
      i.value = v === undefined || v === null ? "" : v;
    });
    form.querySelector("#overrides").value = (preset.overrides || []).join("\n");
    var search = form.querySelector("#search");
    if (search) search.value = preset.search ? JSON.stringify(preset.search, null, 1) : "";
    if (preset.name) form.querySelector("#name").value = preset.name;
    else if (!form.querySelector("#name").value) form.querySelector("#name").value = preset.label.split(":")[0];
    gridSize(form);
  }

  function duration(s) {
    if (s === null || s === undefined) return "unknown";
    if (s < 90) return Math.round(s) + " s";
    if (s < 5400) return Math.round(s / 60) + " min";
    return (s / 3600).toFixed(1) + " h";
  }

  function describeEstimate(e) {
    var lines = [e.runs + " runs (" + e.runnable + " can start), " + e.total_steps.toLocaleString("en") +
                 " gradient steps, " + e.eval_episodes.toLocaleString("en") + " evaluation episodes."];
    if (e.wall_seconds !== null && e.wall_seconds !== undefined)
      lines.push("Estimated wall time" + (e.provisional ? " (provisional)" : "") + ": " + duration(e.wall_seconds) +
                 " on " + e.slots + " parallel slot" + (e.slots === 1 ? "" : "s") + " (" + e.cpu_hours.toFixed(1) +
                 " CPU-hours).");
    if (e.measuring)
      lines.push("Measuring this machine's step rates (once per kind of run): " + e.kinds_measured + " of " + e.kinds +
                 " kinds measured, " + (e.kinds_provisional || 0) + " priced provisionally" +
                 (e.measure_seconds_left !== null && e.measure_seconds_left !== undefined
                   ? ", about " + duration(e.measure_seconds_left) + " left" : "") + "; estimating again shortly…");
    if (e.queued_ahead) lines.push(e.queued_ahead + " runs of other sweeps are queued or running ahead of it.");
    (e.problems || []).forEach(function (p) { lines.push("Note: " + p); });
    return lines;
  }

  function estimate(form, attempt) {
    var out = document.getElementById("estimate");
    var built = buildPayload(form);
    clearErrors(form);
    if (built.errors.length) { showErrors(form, built.errors); return; }
    out.hidden = false;
    if (!attempt) out.textContent = "Estimating…";
    apiFetch(form.dataset.api + "?dry_run=true", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(built.payload)
    }).then(function (res) {
      return res.json().catch(function () { return null; }).then(function (body) {
        if (!res.ok) {
          out.hidden = true;
          var errors = errorsFrom(body, res.status);
          if (res.status === 401 || res.status === 403) errors = [{ field: null, msg: askForToken(detailText(body, res.status)) }];
          showErrors(form, errors);
          return;
        }
        out.replaceChildren.apply(out, describeEstimate(body).map(function (t) {
          var p = document.createElement("p"); p.textContent = t; return p;
        }));
        if (body.measuring && (attempt || 0) < 300) setTimeout(function () { estimate(form, (attempt || 0) + 1); }, 3000);
      });
    }).catch(function (err) { out.textContent = "Could not reach the API: " + err; });
  }

  function initForm(form) {
    var presets = JSON.parse(document.getElementById("presets-data").textContent || "[]");
    var byId = {};
    presets.forEach(function (p) { byId[p.id] = p; });
    var select = form.querySelector("#preset");
    form.querySelector("#apply-preset").addEventListener("click", function () { applyPreset(form, byId[select.value]); });
    if (form.dataset.initialPreset && byId[form.dataset.initialPreset]) {
      select.value = form.dataset.initialPreset;
      applyPreset(form, byId[form.dataset.initialPreset]);
    }
    var saved = sessionStorage.getItem("condt-api-token");
    var tokenInput = document.getElementById("api-token");
    if (saved && tokenInput) tokenInput.value = saved;
    var estimateButton = form.querySelector("#estimate-sweep");
    if (estimateButton) estimateButton.addEventListener("click", function () { estimate(form, 0); });
    form.addEventListener("change", function () { gridSize(form); });
    form.addEventListener("input", function (ev) { if (ev.target.id === "seeds") gridSize(form); });
    gridSize(form);

    form.addEventListener("submit", function (ev) {
      ev.preventDefault();
      clearErrors(form);
      var built = buildPayload(form);
      if (built.errors.length) { showErrors(form, built.errors); return; }
      var button = form.querySelector("#submit-sweep");
      button.disabled = true;
      button.textContent = "Submitting…";
      if (tokenInput && tokenInput.value) sessionStorage.setItem("condt-api-token", tokenInput.value.trim());
      apiFetch(form.dataset.api, {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(built.payload)
      }).then(function (res) {
        return res.json().catch(function () { return null; }).then(function (body) {
          if (res.ok && body && body.id !== undefined) { window.location.assign("/sweeps/" + body.id); return; }
          var errors = errorsFrom(body, res.status);
          if (res.status === 401 || res.status === 403) errors = [{ field: null, msg: askForToken(detailText(body, res.status)) }];
          showErrors(form, errors);
          button.disabled = false;
          button.textContent = "Submit sweep";
        });
      }).catch(function (err) {
        showErrors(form, [{ field: null, msg: "Could not reach the API: " + err }]);
        button.disabled = false;
        button.textContent = "Submit sweep";
      });
    });
  }

  // -- start --------------------------------------------------------------------------------
  document.addEventListener("DOMContentLoaded", function () {
    renderFigures(document);
    var tokenInput = document.getElementById("api-token");
    if (tokenInput) {
      tokenInput.value = sessionStorage.getItem("condt-api-token") || "";
      tokenInput.addEventListener("change", function () { sessionStorage.setItem("condt-api-token", tokenInput.value.trim()); });
    }
    document.querySelectorAll("#live[data-poll][data-fragment], #search-live[data-poll][data-fragment]").forEach(function (el) { pollers.push(livePoller(el)); });
    document.querySelectorAll("#run-live[data-poll]").forEach(runPoller);
    var form = document.getElementById("sweep-form");
    if (form) initForm(form);
  });
})();
