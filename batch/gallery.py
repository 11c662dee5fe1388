"""``DIR/index.html``: a static gallery of a batch that opens from disk with no server. All
links are relative, so the folder can be moved or copied as it is."""
from __future__ import annotations

import html
import shlex
import sys
from pathlib import Path

from .items import SETTINGS, Settings, flags_of
from .store import ARTIFACT, BLEND, CONTACT_SHEET, GALLERY, VIEWS

BATCH = Path(__file__).resolve().parents[1] / "scripts" / "batch.py"  # the command a rerun is given

# (header, metrics key, format) of the table's metric columns.
COLUMNS = [("seconds", None, "{:.1f}"), ("train s", "train_s", "{:.1f}"), ("threads", "threads", "{}"),
           ("kind", "kind", "{}"), ("style", "style", "{}"),
           ("steps", "steps", "{}"), ("paths kept", "paths_kept", "{}"),
           ("contour recall", "contour_recall", "{:.3f}"), ("precision", "precision", "{:.3f}"),
           ("dash share", "dash_share", "{:.3f}"), ("visibility", "visibility_accuracy", "{:.3f}"),
           ("chamfer px", "chamfer_px_after", "{:.2f}")]
VIEWS_LINKED = 16

STYLE = """body{font:14px system-ui,sans-serif;margin:24px;color:#222}
table{border-collapse:collapse;margin:16px 0}th,td{border:1px solid #ccc;padding:4px 8px;text-align:left}
th{background:#f0f0f0;cursor:pointer;user-select:none}th[data-dir=asc]::after{content:" \\25b2"}
th[data-dir=desc]::after{content:" \\25bc"}tr.failed td{background:#fdecea}td.error{color:#a00;max-width:40em}
td img{height:72px}.views a{margin-right:3px}figure{display:inline-block;margin:8px;vertical-align:top}
figure img{width:480px;border:1px solid #ddd}figcaption{font-size:12px}td.settings{font-size:12px}
td.rerun code{display:block;max-width:28em;font-size:11px;word-break:break-all}#filter{width:24em;padding:4px}"""

# Click a header to sort by it (numbers as numbers, cells without a value last); again to reverse.
SORT_SCRIPT = """document.querySelectorAll("#results th").forEach((th, col) => th.addEventListener("click", () => {
  const body = th.closest("table").tBodies[0], dir = th.dataset.dir === "asc" ? -1 : 1;
  document.querySelectorAll("#results th").forEach(h => delete h.dataset.dir);
  th.dataset.dir = dir > 0 ? "asc" : "desc";
  const key = row => row.cells[col].dataset.v ?? row.cells[col].textContent.trim();
  const rows = [...body.rows].sort((a, b) => {
    const x = key(a), y = key(b);
    if (x === "" || y === "") return (x === "") - (y === "");
    const nx = Number(x), ny = Number(y);
    return dir * (isNaN(nx) || isNaN(ny) ? x.localeCompare(y) : nx - ny);
  });
  body.append(...rows);
}));
// Rows and contact sheets whose text holds every word of the filter, case aside.
document.getElementById("filter").addEventListener("input", event => {
  const words = event.target.value.toLowerCase().split(/\s+/).filter(Boolean);
  const show = el => { el.hidden = !words.every(w => el.textContent.toLowerCase().includes(w)); };
  document.querySelectorAll("#results tbody tr, figure").forEach(show);
});
// Copy selects the command first, so Ctrl-C still copies it where the browser refuses.
document.querySelectorAll("button.copy").forEach(button => button.addEventListener("click", () => {
  getSelection().selectAllChildren(button.previousElementSibling);
  button.textContent = document.execCommand("copy") ? "copied" : "selected: press Ctrl-C";
}));"""


def _cell(value, fmt: str) -> str:
    if value is None:
        return '<td data-v=""></td>'
    try:
        text = fmt.format(value)
    except (TypeError, ValueError):  # a value of another type, from a hand-edited line: shown as it is
        text = str(value)
    return f'<td data-v="{html.escape(str(value))}">{html.escape(text)}</td>'


def _links(slug: str, record: dict) -> str:
    if record["status"] != "done":
        return f'<td class="error">{html.escape(record.get("error", ""))}</td>'
    views = " ".join(f'<a href="{slug}/{VIEWS}/view_{i:02d}.svg">{i}</a>' for i in range(VIEWS_LINKED))
    blend = f' <a href="{slug}/{BLEND}">.blend</a>' if record["metrics"].get("blend") == "written" else ""
    return f'<td class="views">SVG {views} <a href="{slug}/{ARTIFACT}">.npz</a>{blend}</td>'


def rerun_command(record: dict, out: Path) -> str | None:
    """The command that runs this item alone into ``out`` (a done one is then skipped, a failed
    one tried again); None for a line whose settings are not the command's (hand-edited)."""
    try:
        settings = Settings(**record["settings"])
    except (KeyError, TypeError):
        return None
    return shlex.join([sys.executable, str(BATCH), record["item"], "--out", str(out.resolve()), *flags_of(settings)])


def _settings(record: dict) -> str:
    settings = record.get("settings")
    if not isinstance(settings, dict):
        return '<td class="settings"></td>'
    shown = " ".join(f"{name}={settings[name]}" for name in SETTINGS if settings.get(name) is not None)
    return f'<td class="settings">{html.escape(shown)}</td>'


def _rerun(record: dict, out: Path) -> str:
    command = rerun_command(record, out)
    if command is None:
        return '<td class="rerun"></td>'
    return f'<td class="rerun"><code>{html.escape(command)}</code><button class="copy">copy</button></td>'


def _row(slug: str, record: dict, out: Path) -> str:
    metrics = record.get("metrics", {})
    done = record["status"] == "done"
    thumb = f'<a href="{slug}/{CONTACT_SHEET}"><img src="{slug}/{CONTACT_SHEET}" alt=""></a>' if done else ""
    cells = [f'<td data-v="">{thumb}</td>', f"<td>{html.escape(record['item'])}</td>",
             f"<td>{record['status']}</td>",
             *(_cell(record.get("seconds") if key is None else metrics.get(key), fmt) for _, key, fmt in COLUMNS),
             _settings(record), _links(slug, record), _rerun(record, out)]
    return f'<tr class="{record["status"]}">{"".join(cells)}</tr>'


def gallery_html(records: dict[str, dict], out: Path) -> str:
    """The page of ``records`` (the last results.jsonl line of each item, by slug) in ``out``."""
    done = {slug: r for slug, r in records.items() if r["status"] == "done"}
    failed = len(records) - len(done)
    headers = ["", "item", "status", *(name for name, _, _ in COLUMNS), "settings", "files / error", "run it again"]
    figures = "\n".join(f'<figure><a href="{slug}/{CONTACT_SHEET}"><img src="{slug}/{CONTACT_SHEET}" '
                        f'alt="{html.escape(r["item"])}"></a><figcaption>{html.escape(r["item"])}</figcaption></figure>'
                        for slug, r in done.items())
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Dream3DVG batch</title><style>{STYLE}</style></head>
<body><h1>Dream3DVG batch</h1>
<p>{len(records)} items: {len(done)} done, {failed} failed. Click a column header to sort.</p>
<p><input id="filter" type="search" placeholder="filter: words in the item, settings, status or error"></p>
<table id="results"><thead><tr>{"".join(f"<th>{html.escape(h)}</th>" for h in headers)}</tr></thead>
<tbody>
{chr(10).join(_row(slug, r, out) for slug, r in records.items())}
</tbody></table>
<h2>Contact sheets (the 16 test views)</h2>
{figures}
<script>{SORT_SCRIPT}</script>
</body></html>
"""


def write_gallery(store) -> Path:
    """Write ``index.html`` of ``store`` (a ``batch.store.Store``), whole, through a rename."""
    path = store.out / GALLERY
    partial = path.with_suffix(".html.partial")
    partial.write_text(gallery_html(store.latest(), store.out), encoding="utf-8")
    partial.replace(path)
    return path
