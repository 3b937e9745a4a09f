// Reload the curves and the counters while the run trains.
const run = document.currentScript.dataset.run;
setInterval(async () => {
  try {
    const r = await fetch("/ops/runs/" + encodeURIComponent(run) + "/metrics.json", { cache: "no-store" });
    if (!r.ok) return;
    const v = await r.json();
    document.getElementById("record-count").textContent = v.records.length;
    document.getElementById("run-state").textContent = v.run.finished ? "finished" : "training";
    for (const img of document.querySelectorAll("img.curve")) img.src = img.dataset.base + "?t=" + Date.now();
  } catch (e) {}
}, 5000);
