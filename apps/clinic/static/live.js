// The live page: the server's event stream (/live/events, Server-Sent Events)
// sends who is streaming now, 4 times a second; the table is rebuilt from it
// with text nodes only (no HTML from the wire).
"use strict";

function cell(row, text, href) {
  const td = row.insertCell();
  if (href) {
    const a = document.createElement("a");
    a.href = href;
    a.textContent = text;
    td.appendChild(a);
  } else {
    td.textContent = text;
  }
  return td;
}

function render(streaming) {
  const body = document.querySelector("#live tbody");
  const rows = [];
  for (const s of streaming) {
    const tr = document.createElement("tr");
    tr.dataset.subject = s.subject;
    cell(tr, s.subject, "/subjects/" + encodeURIComponent(s.subject));
    cell(tr, s.site);
    const td = tr.insertCell();
    for (const [joint, angle] of Object.entries(s.joints)) {
      const span = document.createElement("span");
      span.className = "angle";
      span.dataset.joint = joint;
      span.append(joint.replaceAll("_", " ") + " ");
      const b = document.createElement("b");
      b.textContent = angle.toFixed(1);
      span.appendChild(b);
      td.appendChild(span);
    }
    rows.push(tr);
  }
  if (rows.length === 0) {
    const tr = document.createElement("tr");
    tr.className = "empty";
    const td = cell(tr, "Nobody is streaming.");
    td.colSpan = 3;
    rows.push(tr);
  }
  body.replaceChildren(...rows);
}

const status = document.getElementById("status");
const events = new EventSource("/live/events");
events.onmessage = (e) => {
  render(JSON.parse(e.data));
  status.textContent = "Updated " + new Date().toLocaleTimeString() + ".";
};
events.addEventListener("logout", () => {
  events.close();
  window.location.assign("/login?next=/live");
});
events.onerror = () => {
  status.textContent = "Connection lost; retrying…";
};
