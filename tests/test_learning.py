"""Training, checkpoints, inference and the Σ update on a fake 4-mode task."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.learning import (
    LearnedSystem,
    TrainConfig,
    TrainJob,
    crossfit_sigma,
    train_system,
    train_systems,
    update_disturbance,
)
from dipa_cli.learning.disturbance import sigma_inputs
from dipa_cli.learning.networks import MLP
from dipa_cli.methods import get_method
from dipa_cli.tasks.base import Mode, Task

AUTO = {1: np.array([1.0, 0.0], np.float32), 3: np.array([0.0, -1.0], np.float32)}


class PointTask(Task):
    """A point whose x runs 0 → 4 over an episode; the mode is floor(x): 0 manual, 1 auto,
    2 manual, 3 auto. The action policy sees (y, z) only, the mode policy everything."""

    name = "fake-point"

    def __init__(self, partial_automation: bool = True):
        self.pa = partial_automation

    @property
    def config(self):
        return {"partial_automation": self.pa}

    @property
    def modes(self):
        if not self.pa:
            return (Mode(0, "manual", True),)
        return (Mode(0, "reach", True), Mode(1, "carry", False), Mode(2, "place", True),
                Mode(3, "return", False))

    @property
    def cycle(self):
        return (0, 1, 2, 3) if self.pa else (0,)

    state_names = ("x", "y", "z")
    action_names = ("dx", "dy")
    fps = 10
    max_steps = 100

    @property
    def action_policy_inputs(self):
        return ("y", "z") if self.pa else self.state_names

    def auto_action(self, mode, state):
        return AUTO[mode]

    def make_env(self, render_mode=None):
        raise NotImplementedError


def manual_action(y, z):
    return np.stack([y + 0.5 * z, y - z], axis=-1)


def make_episodes(n, seed, *, pa=True, place_sign=1.0, length=60, iteration=1, first_index=0):
    """Synthetic episodes: manual actions f(y, z) in mode 0 and place_sign · f(y, z) in mode 2."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n):
        x = np.linspace(0, 4, length, endpoint=False) + rng.uniform(0, 0.05)
        y, z = rng.uniform(-1, 1, (2, length))
        mode = np.floor(x).astype(np.int64) if pa else np.zeros(length, np.int64)
        action = manual_action(y, z)
        action[mode == 2] *= place_sign
        for m, a in AUTO.items():
            action[mode == m] = a
        episodes.append(Episode(state=np.stack([x, y, z], 1), action=action,
                                disturbance=np.zeros_like(action), mode=mode,
                                iteration=iteration, index=first_index + i))
    return episodes


FIT = TrainConfig(epochs=150, batch_size=32, lr=3e-3, patience=25, seed=0)
QUICK = TrainConfig(epochs=6, batch_size=64, seed=3)


@pytest.fixture(scope="module")
def dipa_run(tmp_path_factory):
    episodes = make_episodes(12, seed=1)
    out = tmp_path_factory.mktemp("dipa")
    result = train_system(episodes, PointTask(), get_method("dipa"), FIT, out)
    return episodes, result, LearnedSystem.load(out)


def normalised_mse(system, name, episodes, steps_of):
    net = system.networks[name]
    states = np.concatenate([ep.state for ep in episodes])
    actions = np.concatenate([ep.action for ep in episodes])
    rows = steps_of(np.concatenate([ep.mode for ep in episodes]))
    err = net.raw(states[rows]) - net.output_norm.normalize(actions[rows])
    return float(np.mean(err.astype(np.float64) ** 2))


# Training ----------------------------------------------------------------------------------

def test_training_reduces_loss_and_fits(dipa_run):
    _, result, system = dipa_run
    losses = json.loads((result.out_dir / "losses.json").read_text())
    for name in ("action", "mode"):
        assert losses[name]["train"][-1] < 0.2 * losses[name]["train"][0]
        assert min(losses[name]["val"]) < 0.2 * losses[name]["val"][0]
    test = make_episodes(4, seed=99)
    states = np.concatenate([ep.state for ep in test])
    modes = np.concatenate([ep.mode for ep in test])
    manual = np.isin(modes, (0, 2))
    truth = manual_action(states[manual, 1], states[manual, 2])
    residual = system.manual_actions(states[manual], modes[manual]) - truth
    assert np.mean(residual ** 2) < 0.05 * np.var(truth)  # the labels of auto steps are unused
    accuracy = np.mean(system.mode_probs(states).argmax(1) == modes)
    assert accuracy > 0.9


def test_split_is_by_episode(dipa_run):
    episodes, result, system = dipa_run
    train, val = set(result.train_episodes), set(result.val_episodes)
    assert train and val and not train & val
    assert train | val == {ep.index for ep in episodes}
    manual_in = {ep.index: int(np.isin(ep.mode, (0, 2)).sum()) for ep in episodes}
    entry = system.meta["networks"]["action"]
    assert entry["train_steps"] == sum(manual_in[i] for i in train)
    assert entry["val_steps"] == sum(manual_in[i] for i in val)
    assert system.meta["networks"]["mode"]["train_steps"] == 60 * len(train)


def test_best_epoch_weights_are_kept(dipa_run):
    episodes, result, system = dipa_run
    losses = json.loads((result.out_dir / "losses.json").read_text())["action"]
    best = losses["best_epoch"]
    assert losses["val"][best - 1] == min(losses["val"])
    val_episodes = [ep for ep in episodes if ep.index in set(result.val_episodes)]
    recomputed = normalised_mse(system, "action", val_episodes, lambda m: np.isin(m, (0, 2)))
    assert recomputed == pytest.approx(losses["val"][best - 1], rel=1e-4)


def test_single_episode_trains_without_early_stopping(tmp_path):
    result = train_system(make_episodes(1, seed=2), PointTask(), get_method("dipa"), QUICK,
                          tmp_path)
    assert result.val_episodes == [] and "single episode" in result.validation
    assert all(fit.epochs_run == QUICK.epochs and fit.best_epoch == QUICK.epochs
               and fit.best_val_loss is None for fit in result.networks.values())


def test_same_seed_gives_identical_checkpoints(tmp_path):
    episodes = make_episodes(5, seed=4)
    dipa = get_method("dipa")
    for name in ("a", "b"):
        train_system(episodes, PointTask(), dipa, QUICK, tmp_path / name)
    for file in ("action.safetensors", "mode.safetensors", "system.json", "losses.json"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes()
    other = replace(QUICK, seed=4)
    train_system(episodes, PointTask(), dipa, other, tmp_path / "c")
    a, c = LearnedSystem.load(tmp_path / "a"), LearnedSystem.load(tmp_path / "c")
    assert a.checkpoint_sha256["action.safetensors"] != c.checkpoint_sha256["action.safetensors"]


def test_method_and_task_must_agree_on_partial_automation(tmp_path):
    with pytest.raises(DipaError, match="partial automation"):
        train_system(make_episodes(2, seed=0, pa=False), PointTask(False), get_method("dipa"),
                     QUICK, tmp_path)


# Checkpoints and inference -----------------------------------------------------------------

def test_checkpoint_holds_only_safetensors_and_json(dipa_run):
    _, result, _ = dipa_run
    names = sorted(p.name for p in result.out_dir.iterdir())
    assert names == ["action.safetensors", "losses.json", "mode.safetensors", "system.json"]


def test_numpy_forward_equals_torch_forward(dipa_run):
    episodes, result, system = dipa_run
    states = np.concatenate([ep.state for ep in episodes])
    for name, net in system.networks.items():
        entry = system.meta["networks"][name]
        torch_net = MLP(len(entry["inputs"]), len(entry["outputs"]), tuple(entry["hidden"]))
        torch_net.load_state_dict(load_file(result.out_dir / entry["file"]))
        x = net.input_norm.normalize(states[:, net.input_index])
        with torch.no_grad():
            expected = torch_net(torch.from_numpy(x)).numpy()
        np.testing.assert_allclose(net.raw(states), expected, rtol=1e-5, atol=1e-5)
        # the single-step path is the same computation
        np.testing.assert_allclose(net.raw(states[7]), expected[7], rtol=1e-5, atol=1e-5)


def test_reloading_gives_the_same_predictions(dipa_run):
    episodes, result, system = dipa_run
    again = LearnedSystem.load(result.out_dir)
    states = episodes[0].state
    np.testing.assert_array_equal(again.mode_probs(states), system.mode_probs(states))
    np.testing.assert_array_equal(again.manual_actions(states, np.zeros(len(states))),
                                  system.manual_actions(states, np.zeros(len(states))))
    np.testing.assert_allclose(system.manual_action(states[5], 2),
                               system.manual_actions(states, np.full(len(states), 2))[5],
                               rtol=1e-6, atol=1e-6)


def test_tampered_checkpoint_is_refused(dipa_run, tmp_path):
    _, result, _ = dipa_run
    for p in result.out_dir.iterdir():
        (tmp_path / p.name).write_bytes(p.read_bytes())
    data = bytearray((tmp_path / "mode.safetensors").read_bytes())
    data[-1] ^= 1
    (tmp_path / "mode.safetensors").write_bytes(bytes(data))
    with pytest.raises(DipaError, match="sha256"):
        LearnedSystem.load(tmp_path)


def test_constrained_and_unconstrained_decoding(dipa_run):
    _, _, system = dipa_run
    late = np.array([3.5, 0.2, -0.3], np.float32)  # deep in mode 3
    assert system.decide_mode(late, 0, constrained=False) == 3
    assert system.decide_mode(late, 0) in (0, 1)
    assert system.decide_mode(late, 2) == 3
    assert system.decide_mode(late, 3) == 3  # staying beats advancing to 0
    states = make_episodes(1, seed=5)[0].state
    current = np.roll(np.floor(states[:, 0]).astype(int), 1) % 4
    batch = system.decide_modes(states, current)
    assert batch.tolist() == [system.decide_mode(s, c) for s, c in zip(states, current)]
    start = np.zeros(len(states), int)  # from mode 0 the two decodings part on later states
    free = system.decide_modes(states, start, constrained=False)
    assert free.tolist() == [system.decide_mode(s, 0, constrained=False) for s in states]
    assert (free != system.decide_modes(states, start)).any()
    with pytest.raises(ValueError, match="not a manual mode"):
        system.manual_action(late, 1)


def random_network(rng, inputs, hidden, outputs, n_states):
    """A network of the given shape with random weights, reading ``inputs`` of ``n_states``."""
    from dipa_cli.learning.normalize import Normalizer
    from dipa_cli.learning.system import NumpyMLP

    dims = [inputs, *hidden, outputs]
    f32 = lambda *shape, scale=1.0: (rng.normal(size=shape) * scale).astype(np.float32)  # noqa: E731
    return NumpyMLP(input_index=np.sort(rng.choice(n_states, inputs, replace=False)),
                    input_norm=Normalizer(f32(inputs), np.abs(f32(inputs)) + 0.5),
                    weights=tuple(f32(a, b, scale=a ** -0.5) for a, b in zip(dims, dims[1:])),
                    biases=tuple(f32(b) for b in dims[1:]),
                    output_norm=Normalizer(f32(outputs), np.abs(f32(outputs)) + 0.5))


@pytest.mark.parametrize("shape", [(14, (64, 64), 4), (13, (64, 64), 3), (5, (16, 8), 2)])
def test_a_network_on_each_row_of_a_batch_gives_each_rows_answer_alone(shape):
    """What lock-stepped test episodes rely on: every bit of a row's output is that of the row
    alone, whatever the batch (inputs picked out of the state, so their columns are strided)."""
    rng = np.random.default_rng(0)
    net = random_network(rng, *shape, n_states=20)
    assert all(w.dtype == np.float32 for w in net.weights)
    states = (rng.normal(size=(600, 20)) * 10).astype(np.float32)
    alone = np.stack([net(s) for s in states])
    for lo, hi in ((0, 600), (3, 20), (7, 8)):
        np.testing.assert_array_equal(net.each(states[lo:hi]), alone[lo:hi])


def test_a_systems_batch_decisions_are_its_decisions_row_by_row(dipa_run):
    _, _, system = dipa_run
    states = np.concatenate([ep.state for ep in make_episodes(4, seed=9)])
    current = np.roll(np.floor(states[:, 0]).astype(int), 1) % 4
    for constrained in (True, False):
        assert system.decide_modes_each(states, current, constrained).tolist() == [
            system.decide_mode(s, c, constrained) for s, c in zip(states, current)]
    manual = np.where(current % 2 == 0, current, 0)
    np.testing.assert_array_equal(system.manual_actions_each(states, manual),
                                  np.stack([system.manual_action(s, m) for s, m in zip(states, manual)]))
    with pytest.raises(ValueError, match="not manual modes"):
        system.manual_actions_each(states[:2], np.array([0, 1]))


def test_s_dipa_learns_one_network_per_manual_mode(tmp_path):
    task, method = PointTask(), get_method("s-dipa-minus")
    # mode 2's actions are the negation of mode 0's: one shared (y, z) network cannot fit both
    episodes = make_episodes(12, seed=6, place_sign=-1.0)
    train_system(episodes, task, method, FIT, tmp_path)
    system = LearnedSystem.load(tmp_path)
    assert set(system.networks) == {"action-mode0", "action-mode2", "mode"}
    test = make_episodes(3, seed=7, place_sign=-1.0)
    states = np.concatenate([ep.state for ep in test])
    modes = np.concatenate([ep.mode for ep in test])
    for m, sign in ((0, 1.0), (2, -1.0)):
        rows = modes == m
        truth = sign * manual_action(states[rows, 1], states[rows, 2])
        residual = system.manual_actions(states[rows], modes[rows]) - truth
        assert np.mean(residual ** 2) < 0.05 * np.var(truth)
    # Σ of S-DIPA(-) compares the demonstrated mode's network
    arrays = sigma_inputs(system, test, task, method)
    rows = arrays["demo_mode"] == 2
    np.testing.assert_allclose(arrays["policy_action"][rows],
                               system.networks["action-mode2"](states[rows]), rtol=1e-5, atol=1e-6)


# The Σ update ------------------------------------------------------------------------------

def test_update_disturbance_pools_seeds(dipa_run, tmp_path):
    episodes, result, system = dipa_run
    config = replace(FIT, seed=1, epochs=30)
    train_system(episodes, PointTask(), get_method("dipa"), config, tmp_path)
    systems = [system, LearnedSystem.load(tmp_path)]
    est = update_disturbance(systems, episodes, PointTask(), get_method("dipa"), mask="union-recorded")
    per_seed = est.provenance["per_seed"]
    assert est.mask == "union-recorded" and est.provenance["seeds"] == [0, 1]
    assert est.steps == sum(p["steps"] for p in per_seed)
    pooled = sum(np.array(p["sigma"]) * p["steps"] for p in per_seed) / est.steps
    np.testing.assert_allclose(est.sigma, pooled)
    np.testing.assert_allclose(est.action_error_part + est.mode_error_part, est.sigma)
    manual_steps = sum(int(np.isin(ep.mode, (0, 2)).sum()) for ep in episodes)
    assert all(p["steps"] >= manual_steps for p in per_seed)
    assert est.provenance["checkpoints"][0]["sha256"] == system.checkpoint_sha256
    json.dumps(est.to_dict())
    # The default, the paper's: nobody can say what this fake task's operator would do by hand,
    # so the steps predicted manual where the operator was not are left out of S and counted.
    paper = update_disturbance(systems, episodes, PointTask(), get_method("dipa"))
    assert paper.mask == "predicted-manual" and paper.targets["queried"] == 0
    assert paper.steps == paper.targets["recorded"] == sum(p["targets"]["recorded"]
                                                           for p in paper.provenance["per_seed"])
    assert paper.provenance["operators"] == [
        {"kind": "scripted", "id": "scripted",
         "status": "no scripted operator for task 'fake-point'; controllers "
                   "are installed for pick_place, reach, soil_fill, soil_flatten"}]
    assert paper.provenance["variants"]["union-recorded"]["sigma"] == est.sigma.tolist()
    with pytest.raises(DipaError, match="no disturbance"):
        update_disturbance(systems, episodes, PointTask(), get_method("bcpa"))
    with pytest.raises(DipaError, match="trained for method 'dipa'"):
        update_disturbance(systems, episodes, PointTask(), get_method("dipa-minus"))


def test_without_partial_automation_one_policy_on_every_step(tmp_path):
    task, method = PointTask(partial_automation=False), get_method("dart")
    episodes = make_episodes(6, seed=8, pa=False)
    result = train_system(episodes, task, method, QUICK, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == \
        ["action.safetensors", "losses.json", "system.json"]
    system = LearnedSystem.load(tmp_path)
    assert not system.partial_automation and system.manual_modes == (0,)
    assert system.meta["networks"]["action"]["inputs"] == ["x", "y", "z"]
    assert result.networks["action"].train_steps == 60 * len(result.train_episodes)
    state = episodes[0].state
    np.testing.assert_array_equal(system.mode_probs(state), np.ones((60, 1)))
    assert system.decide_mode(state[10], 0) == 0
    est = update_disturbance([system], episodes, task, method)
    assert (est.mask, est.steps, est.mode_error_steps) == ("all", 6 * 60, 0)


def test_crossfit_scores_each_episode_with_systems_that_never_saw_it(tmp_path):
    task, method = PointTask(), get_method("dipa-minus")
    episodes = (make_episodes(2, seed=9, iteration=1)
                + make_episodes(4, seed=10, iteration=2, first_index=2))
    est = crossfit_sigma(episodes, task, method, QUICK, tmp_path, folds=2, seeds=(0, 1))
    folds = est.provenance["folds"]
    assert sorted(sum(folds, [])) == [2, 3, 4, 5] and len(folds) == 2
    for checkpoint in est.provenance["checkpoints"]:
        system = LearnedSystem.load(tmp_path / checkpoint["dir"])
        training = system.meta["training"]
        seen = set(training["train_episodes"] + training["val_episodes"])
        assert seen == {0, 1, 2, 3, 4, 5} - set(folds[checkpoint["fold"]])
    manual_steps = sum(int(np.isin(ep.mode, (0, 2)).sum()) for ep in episodes[2:])
    assert est.steps == 2 * manual_steps  # two seeds, demonstrated mask
    assert est.provenance["estimate"] == "cross-fitted by episode"


def test_crossfit_uses_the_methods_estimator(tmp_path):
    task, method = PointTask(), get_method("dipa")
    episodes = make_episodes(4, seed=11)
    est = crossfit_sigma(episodes, task, method, QUICK, tmp_path, folds=2)
    assert est.mask == "predicted-manual" and set(est.targets) == {"recorded", "queried", "fallback"}
    assert est.steps == est.targets["recorded"] + est.targets["queried"]
    assert est.provenance["operators"][0]["kind"] == "scripted"  # asked (it cannot answer this fake task)
    assert set(est.provenance["variants"]) == {"predicted-manual", "predicted-recorded", "union-recorded"}


def test_systems_trained_together_give_the_files_of_systems_trained_alone(tmp_path):
    """train_systems stacks the jobs' networks; each job's checkpoint is byte for byte the one
    train_system writes, early stopping included (the seeds stop at different epochs): seeds on
    shared episodes, a seed with episodes of its own (another size), and a configuration
    differing in more than the seed, which goes into a stack of its own."""
    shared = make_episodes(8, seed=6)
    base = TrainConfig(epochs=60, batch_size=32, lr=3e-3, patience=4)
    jobs = [TrainJob(shared, replace(base, seed=s), tmp_path / "together" / str(s)) for s in range(3)]
    jobs.append(TrainJob(make_episodes(11, seed=7, length=45), replace(base, seed=3), tmp_path / "together" / "3",
                         selection={"successful_only": True, "left_out_episodes": [4]}))
    jobs.append(TrainJob(shared, replace(base, seed=0, lr=1e-3), tmp_path / "together" / "4"))
    together = train_systems(jobs, PointTask(), get_method("s-dipa-minus"))
    alone = [train_system(job.episodes, PointTask(), get_method("s-dipa-minus"), job.config,
                          tmp_path / "alone" / str(i), selection=job.selection) for i, job in enumerate(jobs)]
    epochs = {(r.seed, name): fit.epochs_run for r in together for name, fit in r.networks.items()}
    assert len(set(epochs.values())) > 1 and min(epochs.values()) < base.epochs
    for mine, theirs in zip(together, alone):
        assert mine.out_dir != theirs.out_dir and mine.seed == theirs.seed
        assert mine.networks == theirs.networks and mine.val_episodes == theirs.val_episodes
        files = sorted(p.name for p in theirs.out_dir.iterdir())
        assert sorted(p.name for p in mine.out_dir.iterdir()) == files
        for name in files:
            assert (mine.out_dir / name).read_bytes() == (theirs.out_dir / name).read_bytes(), name


def test_a_stack_is_checked_whole_before_anything_is_written(tmp_path):
    good = make_episodes(4, seed=1)
    bad = make_episodes(4, seed=2)
    bad[1].state[3, 0] = np.nan
    jobs = [TrainJob(good, TrainConfig(epochs=2, seed=0), tmp_path / "0"),
            TrainJob(bad, TrainConfig(epochs=2, seed=1), tmp_path / "1")]
    with pytest.raises(DipaError, match="NaN"):
        train_systems(jobs, PointTask(), get_method("dipa"))
    assert not (tmp_path / "0").exists() and not (tmp_path / "1").exists()
