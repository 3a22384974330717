"""`vio report RUN`: one page to read a run, RUN/report.html.

The page holds, in this order: a header (the run, its sequence, models and td in words, and
ATE, RPE and the error-vs-speed fit when RUN/eval.json exists); the ranked findings of
RUN/diagnosis.json with their evidence and the `vio run` command that adds each missing
model; the diagnosis' sentences about where the remaining error is; then every PNG of RUN/
and RUN/diagnosis/ with a caption (td over time with its held and clock-step spans, td
against exposure, error against speed, the residual maps, ...).

The file is self-contained: the figures are embedded as base64 data URIs and the style sheet
is inline; there is no script and no reference to the network or to other files, so it can
be mailed or attached to an issue on its own. Built with the standard library (html.escape
and string building); every text taken from the run is escaped. `vio eval RUN` and
`vio diagnose RUN` write the inputs; the page names the ones that are missing or stale.
This module only reads the run's files and writes report.html.
"""
from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from html import escape
from pathlib import Path

from vio.errors import VioError
from vio.datasets.timefmt import td_words

REPORT_NAME = "report.html"
DIAG_DIR = "diagnosis"
DEFAULT_THRESHOLD = 0.5
TD_SIGN = "Sign convention: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms)."

# captions of the figures `vio eval` writes (any other PNG is captioned by its file name)
EVAL_CAPTIONS = {
    "trajectory.png": "Trajectory against the ground truth, top view.",
    "error_over_time.png": "Position error over time.",
    "error_vs_speed.png": "Position error against speed, one point per segment: the slope is a time offset (ms), "
                          "the intercept a static error (mm).",
    "td_over_time.png": "td over time with its ±1 sigma band; grey spans: td held (too little excitation to "
                        "estimate it); red dotted lines: clock steps detected (td re-opened).",
    "td_vs_exposure.png": "td against the exposure time of each frame (grey: frames not in the fit).",
}

STYLE = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1150px;
       padding: 0 16px; color: #222; background: #fff; line-height: 1.4; }
h1 { font-size: 22px; margin-bottom: 4px; } h2 { font-size: 18px; border-bottom: 1px solid #ccc; margin-top: 28px; }
table { border-collapse: collapse; width: 100%; font-size: 14px; }
th, td { border: 1px solid #ccc; padding: 5px 7px; vertical-align: top; text-align: left; }
th { background: #eee; }
table.header th { width: 160px; background: #f3f3f3; }
tr.missing td { background: #fff1e6; }
.status { display: inline-block; padding: 1px 6px; border-radius: 3px; font-size: 12px; white-space: nowrap; }
.status-present { background: #c0392b; color: #fff; } .status-absent { background: #2e8b57; color: #fff; }
.status-not-testable { background: #888; color: #fff; } .status-other { background: #ddd; }
.extra { color: #555; font-size: 13px; margin-top: 3px; }
pre.cmd { margin: 0; padding: 5px 7px; background: #f4f4f4; border: 1px solid #ddd; white-space: pre-wrap;
          overflow-wrap: anywhere; user-select: all; font-size: 12.5px; }
td.fix { width: 36%; } tr.finding pre.cmd { color: #666; }
.note { background: #fff8dc; border: 1px solid #e6d9a2; padding: 6px 10px; margin: 8px 0; }
.verdict { font-size: 16px; margin: 10px 0; }
figure { margin: 18px 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 14px; color: #333; } .path { color: #777; font-family: monospace; }
"""


def _e(x) -> str:
    return escape(str(x), quote=True)


def read_json(p: Path) -> dict | None:
    """A run's JSON file (summary, eval, diagnosis): None when absent, one sentence when broken."""
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise VioError(f"{p}: not valid JSON ({err})") from None


def _f(x, scale: float = 1.0, fmt: str = ".2f", unit: str = "") -> str:
    """A number scaled and formatted, '-' when missing."""
    if x is None:
        return "-"
    try:
        return f"{float(x) * scale:{fmt}}{unit}"
    except (TypeError, ValueError):
        return _e(x)


def _stale(newer: Path, older: Path) -> bool:
    """older (a result) was written before newer (its input)."""
    return newer.is_file() and older.is_file() and older.stat().st_mtime < newer.stat().st_mtime


# ------------------------------------------------------------------ figures
@dataclass
class Figure:
    path: Path      # resolved PNG
    caption: str
    label: str      # the path shown (relative to RUN when inside it)
    id: str         # the anchor the findings table links to


def _finding_plot(run_dir: Path, plot) -> Path | None:
    """A finding's plot path, or the same file name in RUN/diagnosis/ (a moved run)."""
    if not plot or not isinstance(plot, (str, Path)):
        return None
    p = Path(plot)
    for cand in (p, run_dir / p, run_dir / DIAG_DIR / p.name):
        if cand.is_file():
            return cand.resolve()
    return None


def collect_figures(run_dir: Path, ev: dict | None, diag: dict | None) -> list[Figure]:
    """Every PNG of RUN/ (eval's figures first, in eval.json's order) and of RUN/diagnosis/
    (in finding rank order), plus finding plots stored elsewhere, each once."""
    findings = (diag or {}).get("findings") or []
    by_plot = {}
    for rank, f in enumerate(findings, 1):
        p = _finding_plot(run_dir, f.get("plot"))
        if p is not None and p not in by_plot:
            by_plot[p] = (rank, f)
    order = [run_dir / n for n in (ev or {}).get("figures") or []]
    order += sorted(run_dir.glob("*.png")) + list(by_plot) + sorted((run_dir / DIAG_DIR).glob("*.png"))
    figs, seen = [], set()
    for p in order:
        if not p.is_file() or p.resolve() in seen:
            continue
        p = p.resolve()
        seen.add(p)
        try:
            label = str(p.relative_to(run_dir))
        except ValueError:
            label = str(p)
        if p in by_plot:
            rank, f = by_plot[p]
            status = f" ({f['status']})" if f.get("status") else ""
            caption = f"Evidence for finding {rank}, {f.get('effect')}{status}: {f.get('evidence', '')}"
        else:
            caption = EVAL_CAPTIONS.get(p.name) if p.parent == run_dir else None
            caption = caption or p.stem.replace("_", " ") + "."
        figs.append(Figure(p, caption, label, f"fig-{len(figs) + 1}"))
    return figs


def _figure_html(fig: Figure, n: int) -> str:
    data = base64.b64encode(fig.path.read_bytes()).decode("ascii")
    return (f'<figure id="{fig.id}"><img src="data:image/png;base64,{data}" alt="{_e(fig.label)}">'
            f'<figcaption><b>Figure {n}.</b> {_e(fig.caption)} <span class="path">{_e(fig.label)}</span>'
            f'</figcaption></figure>')


# ------------------------------------------------------------------ sections
def _rows(pairs) -> str:
    return "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in pairs if v is not None)


def _header(run_dir: Path, summary: dict, ev: dict | None) -> str:
    sc = summary.get("status_counts") or {}
    counts = ", ".join(f"{_e(k)} {_e(v)}" for k, v in sc.items())
    frames = (f"{_e(summary.get('frames', '-'))}" + (f" ({counts})" if counts else "")
              + f", {_f(summary.get('duration_s'), fmt='.1f')} s of data, realtime factor "
              f"{_f(summary.get('realtime_factor'))}")
    init = summary.get("td_init_s")
    pairs = [
        ("run", _e(run_dir)),
        ("sequence", _e(summary.get("sequence", "-"))),
        ("model", f"td {_e(summary.get('td_mode', '-'))}; models: {_e(', '.join(summary.get('models') or []) or 'none')}"),
        ("td", _e(td_words(summary.get("td_final_s"), summary.get("td_sigma_s")))
         + ("" if init is None else f" <span class='extra'>(initial value {_e(td_words(init))}, set by: "
                                    f"{_e(summary.get('td_init_from', '-'))})</span>")),
        ("frames", frames),
    ]
    steps = summary.get("clock_steps") or []
    if steps:
        pairs.append(("clock steps", f"{len(steps)} detected"))
    if ev:
        pairs += _eval_rows(ev)
    return f'<table class="header">{_rows(pairs)}</table>'


def _eval_rows(ev: dict) -> list:
    out = [("ATE RMSE", f"{_f(ev.get('ate_rmse_m'), 1e3, '.1f')} mm ({_e(str(ev.get('ate_alignment', '-')).upper())} "
                        f"alignment; SE3 {_f(ev.get('ate_se3_rmse_m'), 1e3, '.1f')}, 4-DoF "
                        f"{_f(ev.get('ate_4dof_rmse_m'), 1e3, '.1f')}, Sim3 {_f(ev.get('ate_sim3_rmse_m'), 1e3, '.1f')} mm)")]
    per = ((ev.get("rpe") or {}).get("per_length") or {}).values()
    rpe = [f"{_f(r.get('length_m'))} m: {_f(r.get('trans_mean_m'), 1e3, '.1f')} mm ({_f(r.get('trans_pct_mean'))} %), "
           f"{_f(r.get('rot_mean_deg'), fmt='.3f')} deg" for r in per if r.get("n")]
    if rpe:
        out.append(("RPE (mean)", "<br>".join(rpe)))
    evs = ev.get("error_vs_speed") or {}
    if evs.get("slope_s") is not None:
        out.append(("error vs speed",
                    f"slope {_f(evs['slope_s'], 1e3)} ± {_f(evs.get('slope_stderr_s'), 1e3)} ms (a time offset), "
                    f"intercept {_f(evs.get('intercept_m'), 1e3, '.1f')} ± {_f(evs.get('intercept_stderr_m'), 1e3, '.1f')} mm "
                    f"(a static error); r² {_f(evs.get('r2'), fmt='.3f')}, {_e(evs.get('n_segments', '-'))} segments "
                    f"of {_f(evs.get('segment_s'), fmt='g')} s"))
    elif evs:
        out.append(("error vs speed", f"no fit ({_e(evs.get('reason', 'unknown reason'))})"))
    td = ev.get("td") or {}
    if td.get("held_fraction") is not None:
        out.append(("td held", f"{_f(td['held_fraction'], 100, '.0f')} % of frames in "
                               f"{len(td.get('held_intervals_s') or [])} spans"))
    vx = td.get("vs_exposure") or {}
    if vx.get("slope") is not None:
        out.append(("td vs exposure", f"slope {_f(vx['slope'], fmt='+.3f')} ms per ms, rho {_f(vx.get('rho'), fmt='+.2f')}, "
                                      f"n = {_e(vx.get('n', '-'))}"))
    return out


def _status(f: dict) -> str:
    s = f.get("status")
    if not s:
        return ""
    cls = {"present": "present", "absent": "absent", "not testable": "not-testable"}.get(s, "other")
    return f'<span class="status status-{cls}">{_e(s)}</span>'


def _is_missing(f: dict, threshold: float) -> bool:
    """A finding the run does not model and the data show (status present, or above the threshold)."""
    if f.get("modelled"):
        return False
    try:
        return f.get("status") == "present" or float(f.get("confidence") or 0.0) > threshold
    except (TypeError, ValueError):
        return False


def _finding_row(rank: int, f: dict, threshold: float, fig: Figure | None) -> str:
    conf = f.get("confidence")
    missing = _is_missing(f, threshold)
    extra = [(k, f.get(k)) for k in ("size", "sigma", "detectable", "needs") if f.get(k) not in (None, "")]
    if f.get("plot_error"):
        extra.append(("figure failed", f["plot_error"]))
    evidence = _e(f.get("evidence", "")) + "".join(f'<div class="extra"><b>{_e(k)}:</b> {_e(v)}</div>' for k, v in extra)
    if fig is not None:
        evidence += f'<div class="extra"><a href="#{fig.id}">figure: {_e(fig.label)}</a></div>'
    if f.get("fix") and missing:
        fix = f'<pre class="cmd"><code>{_e(f["fix"])}</code></pre>'
    elif f.get("modelled"):
        fix = "modelled in this run"
    else:   # absent or not testable: a fix command would only mislead
        fix = {"absent": "not needed", "not testable": "cannot be tested here"}.get(f.get("status"), "-")
    return (f'<tr class="{"missing" if missing else "finding"}"><td>{rank}</td><td>{_e(f.get("effect", "?"))}</td>'
            f'<td>{_status(f)}</td><td>{_f(conf)}</td><td>{evidence}</td><td class="fix">{fix}</td></tr>')


def _findings(run_dir: Path, diag: dict, figs: list[Figure]) -> str:
    threshold = float(diag.get("confidence_threshold", DEFAULT_THRESHOLD))
    findings = diag.get("findings") or []
    fig_of = {fig.path: fig for fig in figs}
    rows = [_finding_row(rank, f, threshold, fig_of.get(_finding_plot(run_dir, f.get("plot"))))
            for rank, f in enumerate(findings, 1)]
    missing = [f for f in findings if _is_missing(f, threshold)]
    clean = bool(diag.get("clean", not missing))
    if clean:
        verdict = f"Clean: no missing effect above confidence {threshold:g}."
    elif not missing:
        verdict = "The diagnosis is not clean; see the findings below."
    else:
        top = missing[0]
        verdict = f"Most likely missing: <b>{_e(top.get('effect'))}</b> (confidence {_f(top.get('confidence'))})."
        if top.get("fix"):
            verdict += f' Try:<pre class="cmd"><code>{_e(top["fix"])}</code></pre>'
    probes = _probes(diag)
    table = ("<table><tr><th>rank</th><th>effect</th><th>status</th><th>confidence</th><th>evidence</th>"
             f"<th>fix (the run with the missing model)</th></tr>{''.join(rows)}</table>" if rows
             else "<p>No finding could be tested on this run.</p>")
    return f'<div class="verdict">{verdict}</div>{table}{probes}'


def _probes(diag: dict) -> str:
    """The probe runs the diagnosis made ('probes': {key: {...}} or the older 'probe': {...})."""
    probes = diag.get("probes")
    if not isinstance(probes, dict):
        probes = {"probe": diag["probe"]} if isinstance(diag.get("probe"), dict) else {}
    items = []
    for key, p in probes.items():
        if not isinstance(p, dict):
            continue
        what = f"error: {p['error']}" if p.get("error") else \
            f"td online, models: {', '.join(p.get('models') or []) or 'none'}"
        items.append(f"<li>{_e(key)}: {_e(what)} <span class='path'>{_e(p.get('dir', ''))}</span></li>")
    return f'<p class="extra">Probe runs of the diagnosis:</p><ul class="extra">{"".join(items)}</ul>' if items else ""


def _structure(diag: dict | None) -> str:
    st = (diag or {}).get("structure")
    sentences = st.get("findings") if isinstance(st, dict) else None
    if not sentences:
        return ""
    items = "".join(f"<li>{_e(s)}</li>" for s in sentences)
    return f"<h2>Where the remaining error is</h2><ul>{items}</ul>"


# ------------------------------------------------------------------ the page
def render(run_dir: Path, summary: dict, ev: dict | None, diag: dict | None, notes: list[str]) -> str:
    """The report page as one HTML string (notes: sentences about missing or stale inputs)."""
    run_dir = Path(run_dir).resolve()
    figs = collect_figures(run_dir, ev, diag)
    parts = [f"<h1>VIO run report: {_e(run_dir.name)}</h1>", f'<p class="extra">{_e(TD_SIGN)}</p>']
    parts += [f'<div class="note">{_e(n)}</div>' for n in notes]
    parts.append(_header(run_dir, summary, ev))
    parts.append("<h2>Findings, ranked</h2>")
    parts.append(_findings(run_dir, diag, figs) if diag else "<p>No diagnosis.</p>")
    parts.append(_structure(diag))
    parts.append("<h2>Figures</h2>")
    parts += [_figure_html(fig, n) for n, fig in enumerate(figs, 1)] or ["<p>No figures in this run.</p>"]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_e('vio report: ' + run_dir.name)}</title><style>{STYLE}</style></head>"
            f"<body>{''.join(parts)}</body></html>\n")


def write_report(run_dir: Path, diag: dict | None = None) -> Path:
    """Write RUN/report.html from RUN/summary.json, RUN/eval.json (if any) and the diagnosis
    (diag, else RUN/diagnosis.json if any); returns its path."""
    run_dir = Path(run_dir).resolve()
    summary = read_json(run_dir / "summary.json")
    if summary is None:
        raise VioError(f"{run_dir}: no summary.json (is this a run directory written by `vio run`?)")
    notes = []
    if not summary.get("complete", True):
        notes.append("The run did not finish (summary.json says complete: false): its numbers cover part of the sequence.")
    ev = read_json(run_dir / "eval.json")
    if ev is None:
        notes.append(f"No eval.json: `vio eval {run_dir}` adds ATE, RPE, error against speed and their figures.")
    elif _stale(run_dir / "trajectory.tum", run_dir / "eval.json"):
        notes.append(f"eval.json is older than trajectory.tum: run `vio eval {run_dir}` again.")
    if diag is None:
        diag = read_json(run_dir / "diagnosis.json")
        if diag is None:
            notes.append(f"No diagnosis.json: `vio diagnose {run_dir}` ranks the timing effects this run's model misses.")
        elif _stale(run_dir / "summary.json", run_dir / "diagnosis.json"):
            notes.append(f"diagnosis.json is older than the run: run `vio diagnose {run_dir}` again.")
    out = run_dir / REPORT_NAME
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(render(run_dir, summary, ev, diag, notes), encoding="utf-8")
    tmp.replace(out)
    return out


# ------------------------------------------------------------------ CLI
def add_arguments(p) -> None:
    p.add_argument("run", help="run directory written by `vio run` (and, optionally, `vio eval` and `vio diagnose`)")


def main(args) -> int:
    out = write_report(Path(args.run))
    print(f"wrote {out}")
    return 0
