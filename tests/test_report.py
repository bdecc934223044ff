"""`allsource report`: the run record, the HTML page, and the page in a real
headless Chromium (no console error, every figure drawn, the plotted error
equal to estimate minus truth computed here)."""

import json
import os
import shutil

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from allsource.cli import app
from allsource.trajectory_io import read_solutions_csv, read_tum
from allsource.measurement import read_log

runner = CliRunner()


def _ok(args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def selection_run(tmp_path_factory):
    """60 s of the demo with a 3-sensor budget, run with live selection."""
    d = tmp_path_factory.mktemp("report")
    _ok(["simulate", "demo", "--duration", 60, "--seed", 5, "--out", d / "sim"])
    rig = yaml.safe_load((d / "sim" / "rig.yaml").read_text())
    rig["selection"] = {"window_s": 15.0, "budget": {"max_sensors": 3}}
    (d / "rig.yaml").write_text(yaml.safe_dump(rig))
    _ok(["run", d / "rig.yaml", d / "sim" / "measurements.parquet", "--out", d / "run", "--select"])
    out = _ok(["report", d / "run", "--truth", d / "sim" / "truth.tum"])
    assert "report.html" in out
    return d


@pytest.mark.slow
def test_run_record_counts_and_selection_tree(selection_run):
    d = selection_run
    rec = json.loads((d / "run" / "run.json").read_text())
    ms = read_log(d / "sim" / "measurements.parquet")
    for sid in {m.sensor_id for m in ms}:
        assert rec["per_sensor"][sid]["received"] == sum(m.sensor_id == sid for m in ms)
    t = read_solutions_csv(d / "run" / "solutions.csv")[0]
    assert len(rec["updates"]["cpu_ms"]) == len(t) == 60
    np.testing.assert_allclose(rec["updates"]["t"], t, atol=1e-9)
    assert all(c >= 0 for c in rec["updates"]["cpu_ms"])
    sel = rec["selections"][0]
    assert sel["t"] == pytest.approx(15.0) and sel["trigger"] == ["start"]
    tree = sel["tree"]
    assert tree["ranking"][0] == "imu" and len(tree["levels"]) == len(tree["ranking"])
    chosen = [n for lv in tree["levels"] for n in lv if n["chosen"]]
    # the budget is 3 sensors: the chosen node is on level 3, and it has the
    # largest index of level 3's nodes (indices within 1 % tie, the lower drift wins)
    assert len(chosen) == 1 and len(chosen[0]["sensors"]) == 3 and chosen[0]["sensors"] == sel["chosen"]
    lv3 = [n for n in tree["levels"][2] if n["ok"]]
    assert len(lv3) >= 2 and chosen[0]["index"] >= 0.99 * max(n["index"] for n in lv3)
    assert all(not n["within_budget"] for lv in tree["levels"][3:] for n in lv)


@pytest.mark.slow
def test_report_page_holds_every_figure(selection_run):
    page = (selection_run / "run" / "report.html").read_text()
    for key in ("trajectory", "error", "nees", "sensors", "latency", "tree0"):
        assert f'data-report-figure="{key}"' in page
    # self-contained: plotly.js is inside, nothing is loaded from elsewhere
    assert "<script src" not in page and "<link" not in page and len(page) > 3_000_000


@pytest.mark.slow
def test_report_without_truth_or_record(tmp_path, selection_run):
    run = tmp_path / "run"
    shutil.copytree(selection_run / "run", run)
    (run / "run.json").unlink()
    (run / "report.html").unlink()
    _ok(["report", run])
    page = (run / "report.html").read_text()
    assert 'data-report-figure="trajectory"' in page and 'data-report-figure="error"' not in page
    assert "no ground truth" in page and "no run.json" in page


@pytest.mark.parametrize("make, words", [
    (lambda d: d / "nothing", "not a folder"),
    (lambda d: d, "no solutions.csv"),
    (lambda d: (d / "solutions.csv").write_text("a,b\n1,2\n") and d, "missing columns"),
])
def test_report_errors_are_one_line(tmp_path, make, words):
    r = runner.invoke(app, ["report", str(make(tmp_path))])
    assert r.exit_code == 2 and words in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def _chromium() -> str | None:
    for c in (os.environ.get("ALLSOURCE_CHROMIUM"), shutil.which("chromium"), shutil.which("chromium-browser"),
              shutil.which("google-chrome")):
        if c:
            return c
    return None


@pytest.mark.slow
def test_report_in_headless_chromium(selection_run, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (Debian: apt-get install chromium; or set ALLSOURCE_CHROMIUM)")
    d = selection_run
    page_path = (d / "run" / "report.html").resolve()
    errors = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(page_path.as_uri())
            keys = json.loads(page.locator("body").get_attribute("data-figures"))
            assert keys == ["trajectory", "error", "nees", "sensors", "latency", "tree0"]
            page.wait_for_function(f"document.querySelectorAll('.js-plotly-plot .main-svg').length >= {len(keys)}",
                                   timeout=30000)
            drawn = page.evaluate("""() => Array.from(document.querySelectorAll('[data-report-figure]')).map(d => {
                const gd = d.querySelector('.js-plotly-plot');
                return [d.dataset.reportFigure, gd ? gd._fullData.length : 0,
                        d.querySelectorAll('path.js-line, path.point, g.trace.bars path').length];})""")
            east = page.evaluate("() => { const gd = document.getElementById('fig-error');"
                                 " const tr = gd._fullData.filter(t => t.name === 'online error')[0];"
                                 " return [Array.from(tr.x), Array.from(tr.y)]; }")
            # the observability index's colour bar: plain numbers, no SI prefix (no "μ")
            colorbar = page.evaluate("() => Array.from(document.querySelectorAll('#fig-tree0 .colorbar text'))"
                                     ".map(x => x.textContent)")
            robust = page.evaluate("() => document.getElementById('fig-error').layout.yaxis.range.slice()")
            page.locator("#fig-error .updatemenu-button").nth(1).click()   # "y: full range"
            page.wait_for_timeout(500)
            full = page.evaluate("() => document.getElementById('fig-error')._fullLayout.yaxis.range.slice()")
            page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        finally:
            browser.close()
    assert errors == []
    for key, traces, marks in drawn:
        assert traces >= 1 and marks >= 1, (key, traces, marks)
    # the plotted east error is the online estimate minus the truth, computed independently
    t, p, *_ = read_solutions_csv(d / "run" / "solutions.csv")
    tt, pt, _ = read_tum(d / "sim" / "truth.tum")
    e = p[:, 0] - np.interp(t, tt, pt[:, 0])
    inside = (t >= tt[0]) & (t <= tt[-1])
    np.testing.assert_allclose(east[0], t[inside], atol=1e-9)
    np.testing.assert_allclose(east[1], e[inside], atol=1e-9)
    assert (tmp_path / "report.png").stat().st_size > 50_000
    ticks = [x for x in colorbar if x != "observability index"]
    assert len(ticks) >= 3 and all(float(x.replace("−", "-")) > 0 for x in ticks), colorbar   # no "46.7m", "μ"
    sig3 = 3 * np.sqrt(read_solutions_csv(d / "run" / "solutions.csv")[4][inside, 0, 0])
    reach = max(np.abs(e[inside]).max(), sig3.max())
    assert robust[1] <= reach * 1.2 and full[1] >= reach > 0, (robust, full, reach)   # full: all of it


def test_report_and_plots_of_a_short_run(tmp_path):
    """10 s of the demo, no selection: the page holds the run's figures (no tree), and
    `plot` draws the trajectory and the error with its bounds."""
    _ok(["simulate", "demo", "--duration", 10, "--sensors", "imu,gps,baro", "--out", tmp_path / "sim"])
    out = _ok(["run", tmp_path / "sim" / "rig.yaml", tmp_path / "sim" / "measurements.parquet",
               "--out", tmp_path / "run"])
    assert "s wall" in out and "update wall time p50" in out     # the console's time basis ...
    _ok(["report", tmp_path / "run", "--truth", tmp_path / "sim" / "truth.tum"])
    page = (tmp_path / "run" / "report.html").read_text()
    for key in ("trajectory", "error", "nees", "sensors", "latency"):
        assert f'data-report-figure="{key}"' in page
    assert 'data-report-figure="tree0"' not in page
    # ... is the report's; a title that says what ran on what; no empty header row
    assert "update wall time p50 / p99 / max (ms)" in page and "CPU p50" not in page
    assert "<h1>allsource run: demo on measurements.parquet</h1>" in page and "<th></th>" not in page
    _ok(["plot", tmp_path / "run" / "solutions.txt", "--ref", tmp_path / "sim" / "truth.tum", "--out", tmp_path / "p"])
    for name in ("trajectory.png", "position_error.png"):
        assert (tmp_path / "p" / name).read_bytes()[:4] == b"\x89PNG"


def test_error_panels_take_a_robust_y_range_with_the_full_one_a_button_away(tmp_path):
    """A bag-like run: the prior's 25 m bound for the first 10 s (a tenth of the run), then 0.2 m
    errors in a 0.6 m bound. The panels span the errors, not the first seconds; the full
    range is a button."""
    pytest.importorskip("plotly")
    from allsource.evaluation.html_report import ERROR_PCT, RunFiles, fig_error, fig_trajectory, robust_limits
    from allsource.evaluation.metrics import Reference
    t = np.arange(0.0, 100.0, 0.5)
    rng = np.random.default_rng(4)
    e = rng.normal(0, 0.2, (len(t), 3))
    sig = np.where(t[:, None] < 10.0, 25.0 / 3, 0.2) * np.ones((1, 3))
    C = np.einsum("ni,ij->nij", sig ** 2, np.eye(3))
    truth = np.c_[t, 0.1 * t, 0 * t]
    rf = RunFiles(t, truth + e, C, (t, truth + 0.5 * e), None, Reference(t, truth))
    lims = robust_limits(e, 3 * sig)
    assert all(0.6 <= x <= 1.0 for x in lims), lims      # 3 sigma 0.6 m, the errors 0.2 m: not 25 m
    fig = fig_error(rf)
    ranges = [fig.layout[f"yaxis{'' if i == 0 else i + 1}"].range for i in range(3)]
    assert [tuple(r) for r in ranges] == [(-x, x) for x in lims]
    robust, full = fig.layout.updatemenus[0].buttons
    assert robust.label == f"y: {ERROR_PCT:g} % of the errors" and robust.args[0]["yaxis.range"] == list(ranges[0])
    assert full.label == "y: full range" and full.args[0] == {"yaxis.autorange": True, "yaxis2.autorange": True,
                                                             "yaxis3.autorange": True}
    assert [fig.layout[f"yaxis{'' if i == 0 else i + 1}"].title.text for i in range(3)] == [
        "east (m)", "north (m)", "up (m)"]
    # truth, smoothed and online differ in dash or marker, not in colour alone
    styles = [(tr.line.dash, tr.mode, tr.marker.symbol) for tr in fig_trajectory(rf).data if tr.name != "start"]
    assert len(styles) == 3 and len(set(styles)) == 3 and len({d for d, _, _ in styles}) == 3


def test_tree_colour_bar_has_no_si_prefix():
    """An observability index of 1e-4 is dimensionless: its colour bar says 1e-4, never
    plotly's default "100μ"."""
    pytest.importorskip("plotly")
    from allsource.evaluation.html_report import fig_tree

    def node(sensors, parents, index, chosen=False):
        return {"sensors": sensors, "parents": parents, "index": index, "within_budget": True, "chosen": chosen,
                "drift_mps": 0.01, "power_w": 1.0, "compute": 1.0, "error": None, "ok": True}
    sel = {"t": 15.0, "trigger": [], "chosen": ["imu", "gps"], "tree": {"summary": "", "levels": [
        [node(["imu"], [], 1e-4)],
        [node(["imu", "gps"], [["imu"]], 3e-4, True), node(["imu", "baro"], [["imu"]], 2e-4)]]}}
    bars = [tr.marker.colorbar for tr in fig_tree(sel).data if tr.marker is not None and tr.marker.colorbar.title.text]
    assert len(bars) == 1 and bars[0].exponentformat == "e" and bars[0].title.text == "observability index"
