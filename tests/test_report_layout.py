"""The report of an unfinished two-variant study as a person reads it and prints it: runs
stopped before their last iteration marked, every invocation's time counted, a legend entry for
every plotted method and no unlabelled line, no text under 9 pt, and in headless Chromium at
800 and 1280 px no table or figure wider than its place; a PDF beside the HTML."""

import json
import os
import shutil
import subprocess

import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report import figures
from dipa_cli.report.document import write_report

STOPPED = "pick_place_bc_n_objects-2_pace-fast_seed-0"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """dipa and bc at N = 1 and 2, two iterations; bc at N = 2 stopped after iteration 1 (its
    last evaluation and the invocation's timing gone, as when the study is killed)."""
    out = tmp_path_factory.mktemp("layout") / "study"
    run_experiment(RunConfig(task="pick_place", methods=["dipa", "bc"], out=out, iterations=2, episodes=2,
                             seeds=1, task_grid={"n_objects": [1, 2], "pace": ["fast"]}, test_episodes=2,
                             train={"epochs": 5, "patience": 5}, workers=1))
    shutil.rmtree(out / STOPPED / "dipa" / "evaluations" / "iter-002")
    (out / "timing.json").write_text("[]")
    return out


def test_incomplete_runs_are_marked_and_every_invocation_is_timed(study, tmp_path):
    paths = write_report(study, tmp_path / "report")
    tables = json.loads((paths["tables"] / "tables.json").read_text())
    runs = {(row[0], row[1]): row[2] for row in tables["summary"]["rows"]}
    assert runs[("bc", "N = 2, threshold XL, fast pace")] == "1, 1 incomplete† (k = 1 of 2)"
    assert all(cell == "1" for key, cell in runs.items() if key != ("bc", "N = 2, threshold XL, fast pace"))
    md = paths["markdown"].read_text()
    assert "† Incomplete: 1 run of 4 stopped before the last iteration" in md
    recorded = sum(sum(json.loads(p.read_text()).values()) for p in study.glob("*/dipa/timing.json"))
    assert f"from the runs' step records: {recorded:.0f} s" in md
    assert "in invocations stopped before their end" in md
    assert "(1 runs" not in md and "1 run(s)" not in md


def test_every_plotted_method_has_a_legend_entry_no_line_is_unlabelled_and_no_text_is_small(study, tmp_path,
                                                                                             monkeypatch):
    drawn = {}
    save = figures._save

    def keep(fig, path):
        drawn[path.name] = [(ax, ax.get_lines()) for ax in fig.axes], [
            t.get_text() for legend in fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
            for t in legend.get_texts()], [t for t in fig.findobj(lambda o: hasattr(o, "get_fontsize"))
                                           if hasattr(t, "get_text") and t.get_text().strip() and t.get_visible()]
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    write_report(study, tmp_path / "report")
    assert {"success_vs_iteration.png", "sigma_vs_iteration.png", "success_by_n.png"} <= set(drawn)
    for name, (axes, legend, texts) in drawn.items():
        for ax, lines in axes:
            for line in lines:
                if (line.get_alpha() or 1) < 0.5:  # a run's thin line under its method's mean
                    continue
                if line.get_linestyle() == "None" and line.get_marker() in ("_", "|"):  # an error bar's cap
                    continue
                assert not line.get_label().startswith("_"), (name, "an unlabelled line")
                assert line.get_label() in legend, (name, line.get_label(), legend)
        small = [(t.get_text(), t.get_fontsize()) for t in texts if t.get_fontsize() < 9]
        assert small == [], (name, small)
    methods = {line.get_label().split(" ")[0] for ax, lines in drawn["success_vs_iteration.png"][0] for line in lines
               if (line.get_alpha() or 1) >= 0.5}
    assert methods == {"dipa", "bc"}
    assert any("incomplete†" in entry for entry in drawn["success_vs_iteration.png"][1])


OVERFLOW = """<script>
window.addEventListener('load', () => {
  const over = [...document.querySelectorAll('.wide, img, table, h2, p')].filter(
    e => e.scrollWidth > e.clientWidth + 1 || e.getBoundingClientRect().right > window.innerWidth + 1);
  document.title = 'CHECK ' + JSON.stringify({
    over: over.map(e => e.tagName + ' ' + (e.previousElementSibling || {}).textContent),
    tables: document.querySelectorAll('table').length, images: document.images.length,
    page: document.documentElement.scrollWidth, window: window.innerWidth});
});
</script>"""


def chromium(*args, timeout=180):
    common = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    return subprocess.run(common + list(args), capture_output=True, text=True, timeout=timeout)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium")
@pytest.mark.parametrize("width", [800, 1280])
def test_no_table_or_figure_overflows_its_place_in_a_browser(study, tmp_path, width):
    page = write_report(study, tmp_path / "report")["html"]
    checked = tmp_path / "checked.html"
    checked.write_text(page.read_text().replace("</body>", OVERFLOW + "</body>"))
    dom = chromium(f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={width},900",
                   "--virtual-time-budget=10000", "--dump-dom", checked.as_uri()).stdout
    result = json.loads(dom.split("<title>CHECK ", 1)[1].split("</title>", 1)[0].replace("&quot;", '"'))
    assert result["tables"] >= 5 and result["images"] >= 4
    assert result["over"] == [] and result["page"] <= result["window"], result


def test_the_report_command_writes_a_pdf_beside_the_html_with_or_without_a_browser(study, tmp_path):
    for name, env in (("browser", {}), ("matplotlib", {"PATH": str(tmp_path / "no-programs")})):
        if name == "browser" and shutil.which("chromium") is None:
            continue
        out = tmp_path / name
        old = os.environ.copy()
        os.environ.update(env)
        try:
            result = CliRunner().invoke(cli, ["report", "--experiment", str(study), "--out", str(out)])
        finally:
            os.environ.clear()
            os.environ.update(old)
        assert result.exit_code == 0, result.output
        pdf = out / "report.pdf"
        assert f"and {pdf}" in result.stdout.splitlines()[1]
        assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 20_000
        assert not list(out.glob(".report.pdf.*"))
