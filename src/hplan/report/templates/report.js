// hplan report: the episode browser's filters (index.html) and the calls of a planning step (episode pages).
function filterEpisodes() {
  const value = (id) => document.getElementById(id).value;
  const [split, type, run, outcome, category] = ["f-split", "f-type", "f-run", "f-outcome", "f-category"].map(value);
  const runs = run === "" ? [...Array(Number(document.getElementById("episodes").dataset.runs)).keys()] : [run];
  let shown = 0;
  for (const row of document.querySelectorAll("#episodes tbody tr")) {
    const tags = row.dataset.tags.split(" ");
    const ok = (!split || row.dataset.split === split) && (!type || row.dataset.type === type) &&
      runs.some((k) => (!outcome || tags.includes(`${k}:${outcome}`)) && (!category || tags.includes(`${k}:${category}`)));
    row.hidden = !ok;
    shown += ok;
  }
  document.getElementById("shown").textContent = shown;
}

const unpacked = {};  // run anchor -> its calls, once unpacked
async function calls(anchor) {
  if (!unpacked[anchor]) {
    const bytes = Uint8Array.from(atob(document.getElementById(`calls-${anchor}`).textContent), (c) => c.charCodeAt(0));
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
    unpacked[anchor] = JSON.parse(await new Response(stream).text());
  }
  return unpacked[anchor];
}

async function showCalls(button) {
  const box = button.parentElement, data = await calls(box.dataset.run);
  const pre = (title, text) => { const d = document.createElement("div"), p = document.createElement("pre");
    d.textContent = title; p.textContent = text; d.append(p); return d; };
  box.querySelector(".list").replaceChildren(...data.s[box.dataset.step].map((key, i) => {
    const call = data.x[key], item = document.createElement("details");
    item.className = "call";
    const summary = document.createElement("summary");
    summary.textContent = `call ${i + 1}: ` + (call ? call.role : "not cached") + ` (request ${key.slice(0, 12)}…)`;
    item.append(summary);
    if (!call) { item.append(pre("not cached", "the run's response cache holds no answer under this key")); item.className += " missing"; }
    else {
      for (const [role, parts] of call.m || []) item.append(pre(`${role} message`, parts.map((n) => data.p[n]).join("\n\n")));
      if (!call.m) item.append(pre("prompt", "not recorded: this cache entry was written before hplan stored prompts"));
      call.r.forEach((reply) => item.append(pre("reply", reply)));
    }
    return item;
  }));
  button.hidden = true;
}
