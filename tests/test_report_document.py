"""The report of a small pick-and-place study: which test episodes its figures draw, the
demonstration table per operator, the study's settings and provenance, and the HTML as a
browser lays it out."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dipa_cli.errors import DipaError
from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.operators import tlx
from dipa_cli.report.document import DEMONSTRATION_HEADER, write_report

DIPA = "pick_place_dipa_n_objects-1_pace-fast_seed-0"
BCPA = "pick_place_bcpa_n_objects-1_pace-fast_seed-0"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "study"
    run_experiment(RunConfig(task="pick_place", methods=["dipa", "bcpa"], out=out, iterations=2, episodes=2,
                             seeds=1, task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=3,
                             train={"epochs": 5, "patience": 5}, workers=1))
    return out


@pytest.fixture
def copy(study, tmp_path):
    target = tmp_path / "study"
    shutil.copytree(study, target)
    return target


def set_outcomes(root, run, outcomes):
    """Rewrite the final evaluation's per-episode success flags of one run."""
    path = root / run / "dipa" / "evaluations" / "iter-002" / "metrics.json"
    metrics = json.loads(path.read_text())
    for episode, success in zip(metrics["per_episode"], outcomes):
        episode["success"] = success
    path.write_text(json.dumps(metrics))


def section(md, heading_start):
    return [block for block in md.split("\n## ") if block.startswith(heading_start)]


def test_the_figures_draw_the_episodes_their_captions_name(copy):
    set_outcomes(copy, DIPA, [False, True, True])
    set_outcomes(copy, BCPA, [False, True, False])
    paths = write_report(copy)
    md = paths["markdown"].read_text()
    # DIPA solved episodes 1 and 2; BCPA failed only 2 of them: the timeline shows episode 2
    [timeline] = section(md, "Modes chosen along test episode")
    assert timeline.startswith("Modes chosen along test episode 2 of training seed 0 (the same test seed) by "
                               "dipa (succeeded) and bcpa (failed)")
    [trajectories] = section(md, "Test trajectories of dipa")
    assert "first success: seed 0, episode 1" in trajectories and "first failure: seed 0, episode 0" in trajectories
    for name in ("mode_timeline.png", "trajectories.png", "sigma_per_dimension.png"):
        assert (paths["figures"] / name).stat().st_size > 5000
    assert not (paths["figures"] / f"trajectory_{DIPA}.png").exists()

    set_outcomes(copy, DIPA, [False, False, False])
    md = write_report(copy)["markdown"].read_text()
    [trajectories] = section(md, "Test trajectories of dipa")
    assert "first failure: seed 0, episode 0" in trajectories and "(no successful episode in them)" in trajectories
    assert "first success:" not in trajectories


def test_no_cell_shows_a_spread_of_one_run_as_plus_minus_zero(study, tmp_path):
    paths = write_report(study, tmp_path / "report")
    assert "±" not in paths["markdown"].read_text()
    tables = json.loads((paths["tables"] / "tables.json").read_text())
    summary = tables["summary"]
    wrong = summary["header"].index("episodes with a wrong switch % [95 % interval]")
    assert all("(1 run, 3 episodes)" in row[wrong] for row in summary["rows"])
    dims = tables["last-estimated-per-action-dimension"]
    assert dims["header"][3:] == ["delta.x σ [cm]", "delta.y σ [cm]", "delta.z σ [cm]", "delta.theta σ [rad]"]
    assert [row[0] for row in dims["rows"]] == ["dipa"]
    assert all("[" not in cell for cell in dims["rows"][0][3:])  # one run: a point, no interval


def test_the_demonstration_table_has_a_row_per_human_operator(copy):
    meta_path = copy / DIPA / "meta" / "dipa.json"
    meta = json.loads(meta_path.read_text())
    for i, episode in enumerate(meta["episodes"]):
        episode["operator"] = {"kind": "human", "id": "alice" if i % 2 == 0 else "bob"}
    meta_path.write_text(json.dumps(meta))
    tables = json.loads((write_report(copy)["tables"] / "tables.json").read_text())
    table = tables["demonstration-burden-and-test-success"]
    rows = {(row[0], row[2]): row for row in table["rows"]}
    assert set(rows) == {("dipa", "all"), ("dipa", "alice"), ("dipa", "bob"), ("bcpa", "all")}
    steps = table["header"].index("manual steps per demonstration [95 % interval]")
    for i, operator in enumerate(("alice", "bob")):
        mine = [e["manual_steps"] for e in meta["episodes"][i::2]]
        assert rows[("dipa", operator)][steps].startswith(f"{np.mean(mine):.0f} [")
        assert f"(1 run, {len(mine)} episodes)" in rows[("dipa", operator)][steps]
        assert rows[("dipa", operator)][4] == "-"  # two operators demonstrated the run: no test success of one
    assert rows[("dipa", "all")][4].endswith("(1 run, 3 episodes)")


def test_the_settings_version_and_commit_are_stated(study, tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-C", str(repo), "-c", "user.name=x", "-c", "user.email=x@x"]
    subprocess.run(git[:3] + ["init", "-q"], check=True)
    subprocess.run(git + ["commit", "-q", "--allow-empty", "-m", "x"], check=True)
    head = subprocess.run(git[:3] + ["rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    monkeypatch.chdir(repo)
    md = write_report(study, tmp_path / "in-repo")["markdown"].read_text()
    assert f"git commit {head}." in md
    [settings] = section(md, "Settings of the study")
    assert "| 1 | methods | [\"dipa\", \"bcpa\"] |" in settings and "| 1 | runs | 2 runs |" in settings
    assert "| 1 | test_episodes | 3 |" in settings

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", str(tmp_path / "no-programs"))  # no git at all
    md = write_report(study, tmp_path / "no-git")["markdown"].read_text()
    assert "git commit unknown." in md and "Made with dipa " in md


def test_a_broken_experiment_record_is_a_clear_error(copy, tmp_path):
    (copy / "experiment.json").write_text(json.dumps({"invocations": "everything"}))
    with pytest.raises(DipaError, match="experiment.json is not an experiment record"):
        write_report(copy, tmp_path / "report")
    assert not (tmp_path / "report").exists()


CHECK = """<script>
window.addEventListener('load', () => {
  const images = [...document.images];
  const wide = [...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right >
                                                                   window.innerWidth + 1).map(e => e.tagName);
  document.title = 'CHECK ' + JSON.stringify({images: images.length,
    broken: images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt),
    scrollWidth: document.documentElement.scrollWidth, innerWidth: window.innerWidth, wide: wide});
});
</script>"""


def browser_layout(page, tmp_path, width):
    """What headless Chromium finds in ``page`` at ``width`` pixels: its images, broken ones,
    elements wider than the window; and a screenshot, ``tmp_path / page.png``."""
    checked = tmp_path / "checked.html"
    checked.write_text(page.read_text().replace("</body>", CHECK + "</body>"))
    common = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--window-size={width},900",
              "--virtual-time-budget=10000"]
    dom = subprocess.run(common + ["--dump-dom", checked.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    result = json.loads(dom.split("<title>CHECK ", 1)[1].split("</title>", 1)[0].replace("&quot;", '"'))
    subprocess.run(common + [f"--screenshot={tmp_path / 'page.png'}", page.as_uri()], capture_output=True,
                   timeout=120)
    return result


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium")
@pytest.mark.parametrize("width", [1280, 800])
def test_a_browser_shows_every_figure_and_nothing_wider_than_the_window(study, tmp_path, width):
    result = browser_layout(write_report(study, tmp_path / "report")["html"], tmp_path, width)
    assert result["images"] >= 5 and result["broken"] == []
    assert result["scrollWidth"] <= result["innerWidth"], result["wide"]
    assert (tmp_path / "page.png").stat().st_size > 10_000


RATINGS = {"alice": [{"mental": 30, "physical": 10, "temporal": 45, "performance": 20, "effort": 40,
                      "frustration": 15},
                     {"mental": 50, "physical": 20, "temporal": 35, "performance": 30, "effort": 60,
                      "frustration": 25}],
           "bob": [{"mental": 80, "physical": 35, "temporal": 70, "performance": 55, "effort": 75,
                    "frustration": 90}]}


def rate_workload(root):
    """Make DIPA's demonstrations alice's and bob's, with the NASA-TLX ratings of RATINGS."""
    meta_path = root / DIPA / "meta" / "dipa.json"
    meta = json.loads(meta_path.read_text())
    for i, episode in enumerate(meta["episodes"]):
        episode["operator"] = {"kind": "human", "id": "alice" if i % 2 == 0 else "bob"}
    meta["workload"] = [tlx.workload_entry({"kind": "human", "id": who}, 1 + n, 1, ratings)
                        for who, rated in RATINGS.items() for n, ratings in enumerate(rated)]
    meta_path.write_text(json.dumps(meta))


def test_the_demonstration_table_gives_the_nasa_tlx_per_method_and_operator(copy):
    plain = json.loads((write_report(copy)["tables"] / "tables.json").read_text())
    assert plain["demonstration-burden-and-test-success"]["header"] == DEMONSTRATION_HEADER  # no ratings, no TLX
    t = len(DEMONSTRATION_HEADER)
    rate_workload(copy)
    paths = write_report(copy)
    table = json.loads((paths["tables"] / "tables.json").read_text())["demonstration-burden-and-test-success"]
    header = table["header"]
    assert header[t:] == ["NASA-TLX ratings", "raw TLX 0-100 [95 % interval]", "mental demand [95 % interval]",
                          "physical demand [95 % interval]", "temporal demand [95 % interval]",
                          "performance [95 % interval]", "effort [95 % interval]", "frustration [95 % interval]"]
    rows = {(row[0], row[2]): row for row in table["rows"]}
    everyone = [ratings for rated in RATINGS.values() for ratings in rated]
    for key, rated in ((("dipa", "alice"), RATINGS["alice"]), (("dipa", "bob"), RATINGS["bob"]),
                       (("dipa", "all"), everyone)):
        row = rows[key]
        raw = np.mean([tlx.raw_tlx(r) for r in rated])
        assert row[t] == str(len(rated))
        if len(rated) == 1:  # one rating: a point, no interval
            assert row[t + 1] == f"{raw:.1f} (1 rating)" and row[t + 2:] == [str(v) for v in rated[0].values()]
            continue
        assert row[t + 1].startswith(f"{raw:.1f} [") and row[t + 1].endswith(f"(1 run, {len(rated)} ratings)")
        for column, scale in enumerate(tlx.SCALES, start=t + 2):
            assert row[column].startswith(f"{np.mean([r[scale] for r in rated]):.0f} [")
    low, high = rows[("dipa", "all")][t + 1].split("[")[1].split("]")[0].split(", ")
    assert float(low) < np.mean([tlx.raw_tlx(r) for r in everyone]) < float(high)
    assert rows[("bcpa", "all")][t:] == ["0"] + ["-"] * 7  # nobody rated bcpa's (scripted) demonstrations
    assert "NASA-TLX ratings are the workload people reported" in paths["markdown"].read_text()


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium")
def test_a_browser_fits_the_table_with_nasa_tlx_columns_in_a_narrow_window(copy, tmp_path):
    rate_workload(copy)
    result = browser_layout(write_report(copy, tmp_path / "report")["html"], tmp_path, 800)
    assert result["broken"] == [] and result["scrollWidth"] <= result["innerWidth"], result["wide"]


def test_writing_the_report_imports_neither_torch_nor_mujoco(study, tmp_path):
    code = ("import sys\nfrom dipa_cli.report.document import DEMONSTRATION_HEADER, write_report\n"
            f"write_report({str(study)!r}, {str(tmp_path / 'report')!r})\n"
            "sys.exit(' '.join(m for m in ('torch', 'mujoco', 'lerobot') if m in sys.modules) or None)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "report" / "figures" / "mode_timeline.png").exists()


def test_a_threshold_grid_gets_its_bars_with_intervals(copy):
    for run in (DIPA, BCPA):
        twin = copy / run.replace("pace-fast", "pace-fast_threshold-xm")
        shutil.copytree(copy / run, twin)
        meta = json.loads((twin / "meta" / "dipa.json").read_text())
        meta["task"]["config"]["threshold"] = "xm"
        (twin / "meta" / "dipa.json").write_text(json.dumps(meta))
        for path in (twin / "dipa" / "evaluations").glob("*/metrics.json"):
            metrics = json.loads(path.read_text())
            metrics["task_config"] = meta["task"]["config"]
            path.write_text(json.dumps(metrics))
    paths = write_report(copy)
    assert (paths["figures"] / "success_by_threshold.png").stat().st_size > 5000
    assert "## Threshold comparison X_L / X_M / X_S" in paths["markdown"].read_text()


def test_the_per_run_and_per_episode_values_are_written(copy):
    import csv

    set_outcomes(copy, DIPA, [False, True, True])
    paths = write_report(copy)
    per_run = {r["run"]: r for r in csv.DictReader((paths["tables"] / "per_run.csv").open())}
    assert set(per_run) == {DIPA, BCPA}
    dipa = per_run[DIPA]
    assert (dipa["method"], dipa["seed"], dipa["iterations completed"]) == ("dipa", "0", "2")
    assert (dipa["final test episodes"], dipa["final successes"]) == ("3", "2")
    assert float(dipa["final success"]) == pytest.approx(2 / 3)
    meta = json.loads((copy / DIPA / "meta" / "dipa.json").read_text())
    last = [e for e in meta["sigma_history"] if e["provenance"].get("source") == "estimate"][-1]
    sigma = np.asarray(last["sigma"])
    sigma = np.diag(sigma) if sigma.ndim == 2 else sigma
    assert float(dipa["final Σ (position)"]) == pytest.approx(sigma[:3].sum(), rel=1e-12)
    episodes = list(csv.DictReader((paths["tables"] / "per_episode.csv").open()))
    for run in (DIPA, BCPA):
        for evaluation in ("iter-001", "iter-002"):
            metrics = json.loads((copy / run / "dipa" / "evaluations" / evaluation / "metrics.json").read_text())
            rows = [e for e in episodes if e["run"] == run and e["evaluation"] == evaluation]
            assert [int(e["success"]) for e in rows] == [int(e["success"]) for e in metrics["per_episode"]]
            assert [int(e["env seed"]) for e in rows] == [e["env_seed"] for e in metrics["per_episode"]]
            assert [e["first wrong switch step"] for e in rows] == [
                str(e["first_wrong_switch"]["step"]) if e["first_wrong_switch"] else "" for e in metrics["per_episode"]]


def test_the_protocol_is_recorded_at_the_start_and_shown_in_the_report(study, copy, tmp_path):
    from dipa_cli.loop.run import RunConfig, run_experiment
    from dipa_cli.report.provenance import code_version

    [start] = json.loads((study / "protocol.json").read_text())["starts"]
    assert start["code"] == code_version() and start["command"] and start["started"].startswith("20")
    [grid] = start["settings"]
    assert grid["methods"] == ["dipa", "bcpa"] and grid["episodes"] == 2 and grid["task_grid"]["n_objects"] == [1]
    planned = tmp_path / "preregistered.json"
    planned.write_text(json.dumps({"code": "0" * 12, "settings": {**grid, "episodes": 30, "test_episodes": 3}}))
    summary = run_experiment(RunConfig(task="pick_place", methods=["dipa", "bcpa"], out=copy, iterations=2,
                                       episodes=2, seeds=1, task_grid={"n_objects": [1], "pace": ["fast"]},
                                       test_episodes=3, train={"epochs": 5, "patience": 5}, workers=1),
                             preregistered=planned)
    differences = summary["protocol_differences"]
    assert len(differences) == 2 and differences[0].startswith("code: pre-registered 000000000000, run ")
    assert differences[1] == "episodes: pre-registered 30, run 2"
    starts = json.loads((copy / "protocol.json").read_text())["starts"]
    assert len(starts) == 2 and starts[1]["preregistered"]["differences"] == differences
    md = write_report(copy)["markdown"].read_text()
    assert "2 difference(s): code: pre-registered 000000000000" in md and "episodes: pre-registered 30, run 2" in md
    assert md.count("Started 20") == 2


def test_a_pre_registration_that_is_not_one_is_refused_before_anything_runs(copy, tmp_path):
    from dipa_cli.loop.run import RunConfig, run_experiment

    before = (copy / "protocol.json").read_bytes()
    bad = tmp_path / "bad.json"
    for text in ("not json", json.dumps({"settings": 3}), json.dumps({"code": 1, "settings": {}})):
        bad.write_text(text)
        with pytest.raises(DipaError, match="pre-registered protocol"):
            run_experiment(RunConfig(task="pick_place", methods=["dipa"], out=copy, iterations=2, episodes=2,
                                     seeds=1, task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=3,
                                     train={"epochs": 5, "patience": 5}, workers=1), preregistered=bad)
    assert (copy / "protocol.json").read_bytes() == before


STRESS_COMPARISONS = [
    {"name": "DIPA > BCPA", "paper": "DIPA stays high where BCPA fails", "quantity": "final success",
     "greater": {"method": "dipa", "n_objects": 1, "pace": "fast"},
     "lesser": {"method": "bcpa", "n_objects": 1, "pace": "fast"}},
    {"name": "DIPA > BCPA after iteration 2", "paper": "DIPA learns faster", "quantity": "success after iteration 2",
     "greater": {"method": "dipa", "n_objects": 1, "pace": "fast"},
     "lesser": {"method": "bcpa", "n_objects": 1, "pace": "fast"}},
]


def test_a_pre_registration_s_comparisons_are_recorded_and_decided_by_the_report(copy, tmp_path):
    from dipa_cli.loop.run import RunConfig, run_experiment

    planned = tmp_path / "preregistered.json"
    planned.write_text(json.dumps({"settings": {"episodes": 2}, "comparisons": STRESS_COMPARISONS}))
    run_experiment(RunConfig(task="pick_place", methods=["dipa", "bcpa"], out=copy, iterations=2, episodes=2, seeds=1,
                             task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=3,
                             train={"epochs": 5, "patience": 5}, workers=1), preregistered=planned)
    starts = json.loads((copy / "protocol.json").read_text())["starts"]
    assert starts[-1]["preregistered"]["comparisons"] == STRESS_COMPARISONS
    md = write_report(copy)["markdown"].read_text()
    assert f"Pre-registered comparisons ({planned})" in md
    assert "| DIPA > BCPA | final success: dipa N=1 > bcpa N=1 |" in md
    assert "success after iteration 2: dipa N=1 > bcpa N=1" in md
    # the task's own claims are not decided beside the pre-registered ones
    assert "DIPA > DIPA(-) at N = 3" not in md


@pytest.mark.parametrize("comparisons, problem", [
    ([], "a list of 1 to"),
    ([{**STRESS_COMPARISONS[0], "quantity": "final vibes"}], "quantity must be one of"),
    ([{**STRESS_COMPARISONS[0], "greater": {"method": "dipa", "n_objects": "3"}}], "greater.n_objects must be"),
    ([{**STRESS_COMPARISONS[0], "lesser": {"method": "bcpa", "colour": "red"}}], "unknown key 'colour'"),
    ([{**STRESS_COMPARISONS[0], "greater_low": {"method": "dipa"}}], "names both greater_low and lesser_low"),
])
def test_a_pre_registration_with_bad_comparisons_is_refused_before_anything_runs(copy, tmp_path, comparisons, problem):
    from dipa_cli.loop.run import RunConfig, run_experiment

    before = (copy / "protocol.json").read_bytes()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"settings": {"episodes": 2}, "comparisons": comparisons}))
    with pytest.raises(DipaError, match=problem):
        run_experiment(RunConfig(task="pick_place", methods=["dipa"], out=copy, iterations=2, episodes=2,
                                 seeds=1, task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=3,
                                 train={"epochs": 5, "patience": 5}, workers=1), preregistered=bad)
    assert (copy / "protocol.json").read_bytes() == before


def test_a_pre_registration_that_is_a_fifo_is_refused_without_blocking(copy, tmp_path):
    from dipa_cli.loop.run import read_preregistration

    fifo = tmp_path / "planned.json"
    os.mkfifo(fifo)
    with pytest.raises(DipaError, match="not a regular file"):
        read_preregistration(fifo)
