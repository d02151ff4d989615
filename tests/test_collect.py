"""``dipa collect``: disturbance on manual steps only, determinism, refusals."""

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.errors import DipaError
from dipa_cli.rollout.collect import CollectConfig, collect
from dipa_cli.rollout.episode import Disturbance
from dipa_cli.tasks.registry import load_task


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def collect_with_sigma(root, method, sigma, task="reach", episodes=4, seed=0, options=None):
    collect(CollectConfig(task=task, iteration=1, dataset=root, episodes=episodes, method=method, seed=seed,
                          task_options=options or {}))
    with DipaDataset.open(root, write=True) as ds:
        ds.set_sigma(2, sigma, full_covariance=False, provenance={"source": "manual"})
    collect(CollectConfig(task=task, iteration=2, dataset=root, episodes=episodes, method=method, seed=seed,
                          task_options=options or {}))
    return DipaDataset.open(root)


def _executed_by_matrix(sigma, clean, rng, bound, low, high):
    """The disturbance's executed ε written with the Σ factor's matrix product and ``np.clip``:
    the oracle of ``Disturbance.executed_on``."""
    sigma = np.asarray(sigma, np.float64)
    factor = np.diag(np.sqrt(sigma)) if sigma.ndim == 1 else None
    if factor is None:
        eigval, eigvec = np.linalg.eigh((sigma + sigma.T) / 2)
        factor = eigvec * np.sqrt(np.clip(eigval, 0, None))
    sample = (factor @ rng.standard_normal(len(clean))).astype(np.float32)
    if bound is not None:
        sample = np.clip(sample, -bound, bound)
    return np.clip(clean + sample, low, high) - clean


@pytest.mark.parametrize("sigma", [[0.0, 1e-6, 4.0, 25.0],
                                   [[2.0, 0.5, 0, 0], [0.5, 1.0, 0, 0], [0, 0, 9.0, 0], [0, 0, 0, 0.0]]])
@pytest.mark.parametrize("bound", [None, np.array([1.0, 1.0, 0.5, 0.2], np.float32)])
def test_the_executed_disturbance_is_the_factors_product_clipped(sigma, bound):
    disturbance, draws = Disturbance(sigma, 4), np.random.default_rng(7)
    high = np.array([10.0, 10.0, 10.0, 2.0], np.float32)
    for _ in range(300):
        clean = (draws.normal(size=4) * draws.choice([0.1, 5.0, 20.0])).astype(np.float32)
        seed = int(draws.integers(1 << 31))
        eps = disturbance.executed_on(clean, np.random.default_rng(seed), bound, -high, high)
        expected = _executed_by_matrix(sigma, clean, np.random.default_rng(seed), bound, -high, high)
        assert eps.tobytes() == expected.tobytes()


@pytest.mark.parametrize("task, options", [("reach", {}), ("pick_place", {"n_objects": 1})])
def test_disturbance_only_on_manual_steps(tmp_path, task, options):
    a_dim = len(load_task(task, **options).action_names)
    ds = collect_with_sigma(tmp_path / "ds", "dipa", [1e-4] * a_dim, task=task, episodes=3, options=options)
    manual = ds.manual_modes
    first, second = ds.episodes([1]), ds.episodes([2])
    assert all(not e.disturbance.any() for e in first)  # Σ_1 = 0
    eps = np.concatenate([e.disturbance for e in second])
    modes = np.concatenate([e.mode for e in second])
    is_manual = np.isin(modes, manual)
    assert is_manual.any() and (~is_manual).any()
    assert np.all(eps[~is_manual] == 0)
    assert np.all(np.abs(eps[is_manual]).sum(axis=1) > 0)
    assert np.std(eps[is_manual]) == pytest.approx(1e-2, rel=0.35)


def test_no_disturbance_for_bc_and_bcpa(tmp_path):
    for method in ("bc", "bcpa"):
        root = tmp_path / method
        for k in (1, 2):
            collect(CollectConfig(task="reach", iteration=k, dataset=root, episodes=2, method=method))
        ds = DipaDataset.open(root)
        assert [e["iteration"] for e in ds.sigma_history] == [1, 2]
        assert all(not e.disturbance.any() for e in ds.episodes())
    assert DipaDataset.open(tmp_path / "bc").modes == [{"id": 0, "name": "manual", "manual": True}]


def test_dart_disturbs_every_step(tmp_path):
    ds = collect_with_sigma(tmp_path / "ds", "dart", [1e-4, 1e-4, 1e-4], episodes=2)
    eps = np.concatenate([e.disturbance for e in ds.episodes([2])])
    assert np.all(np.abs(eps).sum(axis=1) > 0)


def test_same_seed_same_dataset(tmp_path):
    for name in ("a", "b"):
        collect_with_sigma(tmp_path / name, "dipa", [1e-3, 1e-3, 1e-3], episodes=3, seed=5)
    a, b = DipaDataset.open(tmp_path / "a").episodes(), DipaDataset.open(tmp_path / "b").episodes()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.state, y.state)
        np.testing.assert_array_equal(x.disturbance, y.disturbance)
    collect_with_sigma(tmp_path / "c", "dipa", [1e-3, 1e-3, 1e-3], episodes=3, seed=6)
    c = DipaDataset.open(tmp_path / "c").episodes()
    assert not np.array_equal(a[0].state, c[0].state)


def test_collecting_in_two_calls_equals_one(tmp_path):
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "one", episodes=4))
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "two", episodes=2))
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "two", episodes=2))
    for x, y in zip(DipaDataset.open(tmp_path / "one").episodes(), DipaDataset.open(tmp_path / "two").episodes(),
                    strict=True):
        np.testing.assert_array_equal(x.state, y.state)


def test_refusals_leave_the_dataset_unchanged(tmp_path):
    root = tmp_path / "ds"
    assert run("collect", "--task", "reach", "--iter", "1", "--episodes", "2", "--dataset", root)[0] == 0
    before = tree_digest(root)
    cases = [
        (["--iter", "3"], "last iteration is 1; collect --iter 2 first"),
        (["--iter", "2"], "Σ_2 has not been estimated"),
        (["--iter", "1", "--method", "bc"], "was collected for method dipa, not bc"),
        (["--iter", "1", "--option", "max_steps=77"], "holds task reach"),
        (["--iter", "1", "--option", "target_radius=0.5"], "unexpected keyword argument 'target_radius'"),
        (["--iter", "1", "--operator", "nobody"], "unknown operator"),
    ]
    for extra, message in cases:
        code, _, err = run("collect", "--task", "reach", "--episodes", "1", "--dataset", root, *extra)
        assert code == 2, (extra, err)
        assert message in err and err.count("\n") == 1, (extra, err)
        assert tree_digest(root) == before
    code, _, err = run("collect", "--task", "nosuch", "--iter", "1", "--dataset", tmp_path / "new")
    assert code == 2 and "unknown task 'nosuch'" in err and not (tmp_path / "new").exists()


def test_iteration_must_be_positive():
    with pytest.raises(DipaError, match="--iter must be an integer from 1 to"):
        CollectConfig(task="reach", iteration=0, dataset="x")


def test_a_partial_automation_option_against_the_method_is_refused(tmp_path):
    runner = CliRunner()
    contradicting = runner.invoke(cli, ["collect", "--task", "reach", "--method", "dart", "--option",
                                        "partial_automation=true", "--iter", "1", "--episodes", "1",
                                        "--dataset", str(tmp_path / "a")])
    assert contradicting.exit_code == 2 and "contradicts" in contradicting.stderr
    assert not (tmp_path / "a").exists()
    agreeing = runner.invoke(cli, ["collect", "--task", "reach", "--method", "dart", "--option",
                                   "partial_automation=false", "--iter", "1", "--episodes", "1",
                                   "--dataset", str(tmp_path / "b")])
    assert agreeing.exit_code == 0, agreeing.output


@pytest.mark.parametrize("commit_every, committed", [(0.0, [1, 2, 3]), (3600.0, [0, 0, 0])])
def test_progress_counts_committed_episodes_apart_from_recorded_ones(tmp_path, commit_every, committed):
    seen = []
    summary = collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=3,
                                    commit_every_s=commit_every),
                      progress=lambda ep, n: seen.append(n))
    assert seen == committed
    assert summary.episodes == 3 and DipaDataset.open(tmp_path / "ds").num_episodes == 3  # the rest at the end


def test_the_no_pa_operator_style_is_chosen_by_option_and_recorded_in_the_dataset(tmp_path):
    """``dipa collect --option operator_style=...``: the dataset's task configuration says which
    operator drove; a PA dataset's configuration is as it was before the option existed."""
    runner = CliRunner()
    common = ["collect", "--task", "pick_place", "--iter", "1", "--episodes", "1", "--option", "max_steps=60"]
    for method, style in (("bc", None), ("bc", "pa_segments"), ("dipa", "pa_segments")):
        root = tmp_path / f"{method}-{style}"
        result = runner.invoke(cli, common + ["--method", method, "--dataset", str(root)]
                               + (["--option", f"operator_style={style}"] if style else []))
        assert result.exit_code == 0, result.output
        ds = DipaDataset.open(root)
        if method == "dipa":
            assert "operator_style" not in ds.task_config
            continue
        assert ds.task_config["operator_style"] == (style or "manual")
        jumps = np.abs(np.diff(ds.episodes()[0].action, axis=0)).max()
        assert (jumps > 4.0) == (style == "pa_segments")  # the segment walk's 5 cm steps, or by hand
    other = runner.invoke(cli, common + ["--method", "bc", "--dataset", str(tmp_path / "bc-None"),
                                         "--option", "operator_style=pa_segments"])
    assert other.exit_code == 2 and "operator_style" in other.stderr  # one dataset, one operator
    bad = runner.invoke(cli, common + ["--method", "bc", "--dataset", str(tmp_path / "bad"),
                                       "--option", "operator_style=robot"])
    assert bad.exit_code == 2 and "operator_style must be one of manual, pa_segments" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_driving_by_hand_the_operator_hovers_at_one_height_or_at_one_drawn_per_episode(tmp_path):
    """``--option operator_heights=varied``: the hover height on the way to the box is drawn per
    episode (with ``fixed``, the default, it is the same in every one), every episode still
    succeeds, and the configuration records the option only when it varies."""
    common = ["collect", "--task", "pick_place", "--method", "bc", "--iter", "1", "--episodes", "4",
              "--option", "pace=fast"]
    hover = {}
    for heights in ("fixed", "varied"):
        root = tmp_path / heights
        code, _, err = run(*common, "--dataset", root, "--option", f"operator_heights={heights}")
        assert code == 0, err
        ds = DipaDataset.open(root)
        assert ds.task_config.get("operator_heights") == (None if heights == "fixed" else heights)
        assert [e["success"] for e in ds.meta["episodes"]] == [True] * 4
        # the gripper's height where it first passes X = 0, half way from its start to the box
        hover[heights] = [float(e.state[np.argmax(e.state[:, 0] < 0.0), 2]) for e in ds.episodes()]
    assert max(hover["fixed"]) - min(hover["fixed"]) < 0.01
    assert max(hover["varied"]) - min(hover["varied"]) > 0.5

    code, _, err = run(*common, "--dataset", tmp_path / "segments", "--option", "operator_style=pa_segments",
                       "--option", "operator_heights=varied")
    assert code == 2 and err.count("\n") == 1 and "operator_style=manual" in err
    assert not (tmp_path / "segments").exists()
