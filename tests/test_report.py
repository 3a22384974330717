"""RUN/report.html: one self-contained page (findings, fixes, remaining-error sentences and
every figure of the run, embedded) that parses, escapes what it shows, references nothing
outside itself, and renders in a real browser (headless Chromium screenshot).

The run is real (simulate -> run -> eval on a 3 s slalom); the diagnosis is written by hand
so that this test does not depend on the diagnosis' own calibration, and it carries the
strings that must be escaped (<, &, quotes) and every optional key of a finding."""
import base64
import html
import json
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main as vio_main
from vio.datasets.timefmt import td_words
from vio.eval.report import write_report

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
TAB_BLUE = np.array([31, 119, 180]) / 255.0   # matplotlib's first line colour; the page's CSS never uses it
SHOT_W, SHOT_H = 1200, 3000
VOID = {"meta", "img", "br", "hr", "link", "input"}


def _diagnosis(run: Path) -> dict:
    """A diagnosis with one finding per status, tricky text, and a figure in RUN/diagnosis/."""
    import matplotlib.pyplot as plt
    ddir = run / "diagnosis"
    ddir.mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1, 2], [0, 1, 0], color="tab:blue", lw=4)
    fig.savefig(ddir / "time_offset.png")
    plt.close(fig)
    fixed = "vio run '/data/a b&c/seq' --out '/data/a b&c/run_time_offset' --td online"
    return {
        "findings": [
            {"effect": "time_offset", "status": "present", "confidence": 0.97, "modelled": False,
             "evidence": 'td was fixed at +0.00 ms but the data say -12 ms; slope "12 ms" <script>alert(1)</script> & more',
             "fix": fixed, "plot": str(ddir / "time_offset.png"),
             "size": "-12.0 ms", "sigma": "0.3 ms", "detectable": "0.8 ms or more"},
            {"effect": "rolling_shutter", "status": "not testable", "confidence": 0.0, "modelled": False,
             "evidence": "line time +1.2 +- 1.8 us (0.7 sigma) <b>not bold</b>",
             "fix": "vio run /data/seq --out /data/run_rolling_shutter --td online --model rolling_shutter",
             "plot": None, "needs": "about 36 s of this motion (3.1x this run)"},
            {"effect": "exposure", "confidence": 0.01, "modelled": True,   # no optional keys at all
             "evidence": "k = +0.02 +- 0.03", "fix": None, "plot": "/elsewhere/missing.png"},
        ],
        "clean": False, "models": [], "td_mode": "fixed", "td_words": "td = +0.00 ms (camera and IMU stamps agree)",
        "confidence_threshold": 0.5,
        "structure": {"findings": ["Most of the remaining error (62 %) is along the direction of travel & grows with speed.",
                                   "The residual map shows no pattern over the image (chi2 < dof)."]},
    }


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    from vio.pipeline import run_sequence
    from vio.datasets.sim import simulate
    from vio.eval.cli_eval import evaluate_run
    work = tmp_path_factory.mktemp("report")
    seq, run = work / "seq", work / "run"
    simulate(route="slalom", speed=3.4, duration=3.0, seed=0, still_start_s=0.8,
             effects=["time_offset:td_ms=-12"]).write(seq)
    run_sequence(str(seq), str(run), td_mode="online", progress=False, output={"mcap": False, "progress": False})
    evaluate_run(run, segment_s=0.5)
    diag = _diagnosis(run)
    (run / "diagnosis.json").write_text(json.dumps(diag))
    return run, diag, write_report(run)


class _Page(HTMLParser):
    """Tags, attributes and text of a page, with a check that every element is closed in order."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.errors, self.tags, self.imgs = [], [], [], []
        self.text, self.code = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.imgs.append(dict(attrs))
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)
        if self.stack and self.stack[-1] == "code":
            self.code.append(data)


def _parse(page: str) -> _Page:
    p = _Page()
    p.feed(page)
    p.close()
    assert not p.errors and not p.stack, (p.errors, p.stack)
    return p


def test_report_has_every_finding_fix_and_figure_and_nothing_external(report_run):
    run, diag, out = report_run
    assert out == run / "report.html"
    page = out.read_text(encoding="utf-8")
    p = _parse(page)
    text = "".join(p.text)

    summary = json.loads((run / "summary.json").read_text())
    assert td_words(summary["td_final_s"], summary["td_sigma_s"]) in text
    ev = json.loads((run / "eval.json").read_text())
    assert f"{ev['ate_rmse_m'] * 1e3:.1f} mm" in text
    assert f"slope {ev['error_vs_speed']['slope_s'] * 1e3:.2f}" in text

    for f in diag["findings"]:
        assert f["effect"] in text and html.escape(f["evidence"]) in page and f["evidence"] in text
        if f["fix"] and f.get("status") == "present":
            assert html.escape(f["fix"]) in page and f["fix"] in p.code   # a copyable <code> block of its own
        elif f["fix"]:   # a fix for an effect the data cannot test would mislead: not offered
            assert f["fix"] not in p.code and "cannot be tested here" in text
    for key in ("size", "sigma", "detectable", "needs"):
        assert diag["findings"][0 if key != "needs" else 1][key] in text
    for s in diag["structure"]["findings"]:
        assert s in text
    assert "script" not in p.tags and "<b>not bold</b>" not in page   # shown as text, not markup

    pngs = sorted(run.glob("*.png")) + sorted((run / "diagnosis").glob("*.png"))
    assert {"td_over_time.png", "error_vs_speed.png", "time_offset.png"} <= {q.name for q in pngs}
    srcs = [i["src"] for i in p.imgs]
    assert len(srcs) == len(pngs)
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    embedded = {base64.b64decode(s.split(",", 1)[1]) for s in srcs}
    for q in pngs:
        assert q.read_bytes() in embedded, q
    low = page.lower()
    for ref in ("http://", "https://", 'src="file', "file://", "<script", "<link", "url(", "@import"):
        assert ref not in low, ref


def test_report_without_eval_or_diagnosis_names_what_is_missing(report_run, tmp_path, capsys):
    run, _, _ = report_run
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "summary.json", bare)
    assert vio_main(["report", str(bare)]) == 0
    assert str(bare / "report.html") in capsys.readouterr().out
    text = "".join(_parse((bare / "report.html").read_text()).text)
    assert "No eval.json" in text and "No diagnosis.json" in text and "No figures" in text
    assert vio_main(["report", str(tmp_path / "nothing")]) == 1
    assert "no summary.json" in capsys.readouterr().err


def _browser() -> str | None:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def test_report_renders_in_headless_chromium(request, tmp_path):
    import matplotlib.image as mpimg
    exe = _browser()
    if exe is None:
        msg = f"no headless browser found ({', '.join(BROWSERS)}); on Debian: apt-get install -y chromium"
        if os.environ.get("VIO_REQUIRE_BROWSER", "0") not in ("", "0"):
            pytest.fail("VIO_REQUIRE_BROWSER is set but " + msg)
        pytest.skip(msg)
    _, _, out = request.getfixturevalue("report_run")   # built only when there is a browser
    shot = tmp_path / "shot.png"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
           "--force-device-scale-factor=1", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
           f"--window-size={SHOT_W},{SHOT_H}", out.as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert shot.is_file(), f"no screenshot (rc {r.returncode}): {r.stderr[-2000:]}"
    img = mpimg.imread(shot)[..., :3]
    assert img.shape == (SHOT_H, SHOT_W, 3)
    assert img.std() > 0.05, "the screenshot is blank"
    # the figures were decoded and drawn: matplotlib's line colour is on the page (text alone has none)
    blue = np.all(np.abs(img - TAB_BLUE) < 0.06, axis=-1)
    assert blue.sum() > 500, f"{blue.sum()} pixels of the plots' line colour: the embedded figures did not render"
