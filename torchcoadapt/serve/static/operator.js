// The operator's page: participants, their trials, theta and last contact; a live theta plot.
(function () {
  "use strict";
  const token = new URLSearchParams(location.search).get("token") || "";
  const headers = { Authorization: "Bearer " + token };
  const $ = (id) => document.getElementById(id);
  const colours = ["#e1463c", "#4ea1e8", "#7ccf6b", "#e8c34e", "#c07be8", "#4ee8d3", "#e87bb4", "#a0a0a0"];

  function cell(tr, text) {
    const td = document.createElement("td");
    td.textContent = text;
    tr.appendChild(td);
    return td;
  }

  function plot(curves, optimum, trials) {
    const c = $("plot"), ctx = c.getContext("2d");
    ctx.fillStyle = "#0c0c12";
    ctx.fillRect(0, 0, c.width, c.height);
    let lo = Math.min(optimum, 0) - 2, hi = Math.max(optimum, 0) + 2;
    for (const pts of Object.values(curves)) for (const p of pts) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }
    const X = (k) => 40 + ((c.width - 50) * k) / Math.max(1, trials);
    const Y = (v) => c.height - 20 - ((c.height - 30) * (v - lo)) / (hi - lo);
    ctx.strokeStyle = "#555";
    ctx.setLineDash([5, 5]);
    ctx.beginPath(); ctx.moveTo(X(0), Y(optimum)); ctx.lineTo(X(trials), Y(optimum)); ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = "#9696a5";
    ctx.fillText(hi.toFixed(1), 2, Y(hi) + 10);
    ctx.fillText(lo.toFixed(1), 2, Y(lo));
    Object.values(curves).forEach((pts, i) => {
      ctx.strokeStyle = colours[i % colours.length];
      ctx.beginPath();
      pts.forEach((p, j) => (j ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
      ctx.stroke();
    });
  }

  async function refresh() {
    try {
      const [a, b] = await Promise.all([
        fetch("/api/operator/participants", { headers, cache: "no-store" }),
        fetch("/api/operator/theta", { headers, cache: "no-store" }),
      ]);
      if (a.status !== 200) { $("summary").textContent = (await a.json()).error; return; }
      const data = await a.json(), theta = (await b.json()).theta;
      const rows = $("rows");
      rows.textContent = "";
      const now = Date.now() / 1000;
      for (const p of data.participants) {
        const tr = document.createElement("tr");
        cell(tr, p.number);
        cell(tr, p.id);
        cell(tr, p.trials + " / " + data.trials);
        const pts = theta[p.id] || [];
        cell(tr, p.block === undefined ? "" : p.block);
        cell(tr, p.updates);
        cell(tr, p.theta_deg.toFixed(3));
        cell(tr, Math.round(now - p.last_contact) + " s ago");
        cell(tr, p.completed ? "yes" : "");
        const a2 = document.createElement("a");
        a2.href = "/api/operator/export/" + encodeURIComponent(p.id) + "?token=" + encodeURIComponent(token);
        a2.textContent = "session.jsonl";
        cell(tr, "").appendChild(a2);
        rows.appendChild(tr);
        void pts;
      }
      $("summary").textContent = data.participants.length + " participants; optimum " + data.optimum_deg + " deg";
      plot(theta, data.optimum_deg, data.trials);
    } catch (e) {
      $("summary").textContent = "cannot reach the server";
    }
  }
  refresh();
  setInterval(refresh, 2000);
})();
