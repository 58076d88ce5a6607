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

async function inflate(base64) {  // what hplan.report._deflate packed
  const bytes = Uint8Array.from(atob(base64), (c) => c.charCodeAt(0));
  return new Response(new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"))).text();
}

// An episode page's tables of planning steps, packed: unpacked once it has loaded (then body[data-unpacked]).
document.addEventListener("DOMContentLoaded", async () => {
  for (const box of document.querySelectorAll(".packed")) box.innerHTML = await inflate(box.firstElementChild.textContent);
  document.body.dataset.unpacked = "";
});

const unpacked = {};  // run anchor -> its calls, once unpacked
async function calls(anchor) {
  unpacked[anchor] ??= JSON.parse(await inflate(document.getElementById(`calls-${anchor}`).textContent));
  return unpacked[anchor];
}

async function showCalls(button) {
  const box = button.parentElement, data = await calls(box.dataset.run);
  const text = (ids) => ids.map((i) => LINES[i]).join("\n");  // lines.js: the report's lines
  const pre = (title, body) => { const d = document.createElement("div"), p = document.createElement("pre");
    d.textContent = title; p.textContent = body; d.append(p); return d; };
  box.querySelector(".list").replaceChildren(...data.s[box.dataset.step].map(([key, role, messages, replies], i) => {
    const item = document.createElement("details");
    item.className = "call";
    const summary = document.createElement("summary");
    summary.textContent = `call ${i + 1}: ` + (role ?? "not cached") + ` (request ${key}…)`;
    item.append(summary);
    if (!role) { item.append(pre("not cached", "the run's response cache holds no answer under this key")); item.className += " missing"; }
    else {
      for (const [who, parts] of messages || []) item.append(pre(`${who} message`, parts.map((n) => text(data.p[n])).join("\n\n")));
      if (!messages) item.append(pre("prompt", "not recorded: this cache entry was written before hplan stored prompts"));
      replies.forEach((reply) => item.append(pre("reply", text(reply))));
    }
    return item;
  }));
  button.hidden = true;
}
