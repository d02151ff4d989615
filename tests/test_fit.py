"""The hand-written training step against its oracle: autograd and torch.optim.Adam."""

import copy

import pytest
import torch
import torch.nn.functional as F

from dipa_cli.learning import fit as fit_module
from dipa_cli.learning.fit import MLPFit, StackedMLPFit
from dipa_cli.learning.networks import MLP


def _data(classifier: bool, rows: int, in_dim: int = 7, out_dim: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(rows, in_dim, generator=g)
    if classifier:
        labels = torch.randint(0, out_dim, (rows,), generator=g)
        return x, labels, F.one_hot(labels, out_dim).float()
    y = torch.randn(rows, out_dim, generator=g)
    return x, y, y


def _pair(in_dim=7, out_dim=4, hidden=(64, 64), lr=1e-3):
    torch.manual_seed(3)
    net = MLP(in_dim, out_dim, hidden)
    oracle = copy.deepcopy(net)
    return net, oracle, torch.optim.Adam(oracle.parameters(), lr=lr)


@pytest.mark.parametrize("classifier", [False, True])
def test_one_step_matches_autograd_and_adam(classifier):
    x, y, target = _data(classifier, 256)
    net, oracle, optimizer = _pair()
    fit = MLPFit(net, classifier=classifier, lr=1e-3, batch_size=256)

    loss_sum = fit.step(x, target)
    loss = (F.cross_entropy if classifier else F.mse_loss)(oracle(x), y)
    optimizer.zero_grad()
    loss.backward()
    expected_grads = torch.cat([p.grad.reshape(-1) for p in oracle.parameters()])
    optimizer.step()

    assert loss_sum.item() == pytest.approx(loss.item() * 256, rel=1e-6)
    torch.testing.assert_close(fit.grads, expected_grads, rtol=1e-5, atol=1e-7)
    for mine, theirs in zip(net.parameters(), oracle.parameters()):
        torch.testing.assert_close(mine, theirs, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("classifier", [False, True])
def test_many_steps_with_ragged_batches_track_the_oracle(classifier):
    """Sixty steps over an epoch size that leaves a short last batch: the weights stay with the
    oracle's (float rounding aside) and so do the losses."""
    x, y, target = _data(classifier, 600, in_dim=13, out_dim=4, seed=1)
    net, oracle, optimizer = _pair(in_dim=13, hidden=(32, 16, 8), lr=3e-3)
    fit = MLPFit(net, classifier=classifier, lr=3e-3, batch_size=256)
    loss_fn = F.cross_entropy if classifier else F.mse_loss
    for _ in range(20):
        for start in range(0, 600, 256):
            xb, yb = x[start:start + 256], y[start:start + 256]
            mine = fit.step(xb, target[start:start + 256]).item() / len(xb)
            loss = loss_fn(oracle(xb), yb)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            assert mine == pytest.approx(loss.item(), rel=1e-4, abs=1e-6)
    for mine, theirs in zip(net.parameters(), oracle.parameters()):
        torch.testing.assert_close(mine, theirs, rtol=1e-4, atol=1e-5)
    assert fit.loss(x, target) == pytest.approx(loss_fn(oracle(x), y).item(), rel=1e-4)


def test_training_actually_learns():
    x = torch.randn(512, 5, generator=torch.Generator().manual_seed(0))
    y = torch.stack([x[:, 0] * 2 - x[:, 1], torch.tanh(x[:, 2])], dim=1)
    torch.manual_seed(0)
    fit = MLPFit(MLP(5, 2, (64, 64)), classifier=False, lr=1e-3, batch_size=128)
    before = fit.loss(x, y)
    for _ in range(50):
        for start in range(0, 512, 128):
            fit.step(x[start:start + 128], y[start:start + 128])
    assert fit.loss(x, y) < 0.05 * before


def test_the_network_reads_the_trained_weights():
    """The module's parameters are views of the trained buffer: the module computes what was
    trained, and a state_dict copy is what gets saved."""
    x, y, _ = _data(False, 64)
    net, _, _ = _pair()
    fit = MLPFit(net, classifier=False, lr=1e-2, batch_size=64)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    fit.step(x, y)
    after = net.state_dict()
    assert all(not torch.equal(before[k], after[k]) for k in before)
    assert fit.loss(x, y) == pytest.approx(F.mse_loss(net(x), y).item())


@pytest.mark.parametrize("classifier", [False, True])
@pytest.mark.parametrize("sizes, shape", [([600, 700, 300, 512, 120], (7, 4, (64, 64))),
                                          ([96, 97, 96, 95, 96], (7, 4, (64, 64))),
                                          ([200, 130, 70, 200, 99], (5, 3, (16, 8)))])
@pytest.mark.parametrize("batched", ["where checked exact", "never"])
def test_a_stack_trains_each_network_as_it_would_be_trained_alone(classifier, sizes, shape, batched, monkeypatch):
    """Five networks with different data sizes (short last minibatches, one a whole number of
    minibatches after one with as many minibatches and a short last one, one smaller than a
    minibatch; or all smaller than a minibatch, one of them one row longer, so that it alone
    takes a whole one), so the stack's steps mix batched and single products and have different
    networks; validation sets of different sizes (one network without); two frozen on the way:
    every epoch's training and validation loss and the final weights equal MLPFit's, bit for
    bit. The small shape has parameter counts that are no multiple of 16 and products whose
    values on some CPUs depend on alignment and batch count; "never" takes the per-network
    fallback of every batched product and of the batched validation."""
    if batched == "never":
        monkeypatch.setattr(fit_module, "_same_values", lambda *args: False)
    in_dim, out_dim, hidden = shape
    nets, data, val = [], [], []
    for p, rows in enumerate(sizes):
        torch.manual_seed(p)
        nets.append(MLP(in_dim, out_dim, hidden))
        x, _, target = _data(classifier, rows, in_dim, out_dim, seed=10 + p)
        data.append((x, target))
        x_val, _, y_val = _data(classifier, 50 + 30 * p, in_dim, out_dim, seed=20 + p)
        val.append((x_val, y_val) if p != 2 else (None, None))
    alone = [MLPFit(copy.deepcopy(net), classifier=classifier, lr=1e-3, batch_size=min(256, len(x)))
             for net, (x, _) in zip(nets, data)]
    stack = StackedMLPFit(nets, [x for x, _ in data], [y for _, y in data], classifier=classifier,
                          lr=1e-3, batch_size=256, x_val=[x for x, _ in val], y_val=[y for _, y in val])
    frozen_at = {6: 1, 11: 3}
    for epoch in range(16):
        assert all(stack.flat_params(p).data_ptr() % 64 == 0 for p in stack.active)
        orders = {p: torch.randperm(sizes[p], generator=torch.Generator().manual_seed(100 * epoch + p))
                  for p in stack.active}
        losses = stack.epoch(orders)
        assert set(losses) == set(orders)
        for p, order in orders.items():
            assert losses[p] == alone[p].epoch(*data[p], order)
        val_losses = stack.validation_losses()
        assert set(val_losses) == set(orders) - {2}
        for p, loss in val_losses.items():
            assert loss == alone[p].loss(*val[p])
        if epoch in frozen_at:
            stack.freeze(frozen_at[epoch])
    assert sorted(stack.active) == [0, 2, 4]
    for p, fit in enumerate(alone):
        assert torch.equal(stack.flat_params(p), fit.params)
        for mine, theirs in zip(nets[p].parameters(), fit.net.parameters()):
            assert torch.equal(mine, theirs)


def test_a_frozen_network_stays_as_it_is():
    nets = [MLP(5, 2, (16,)) for _ in range(3)]
    x, y = torch.randn(100, 5), torch.randn(100, 2)
    stack = StackedMLPFit(nets, [x] * 3, [y] * 3, classifier=False, lr=1e-2, batch_size=32)
    stack.epoch({p: torch.arange(100) for p in range(3)})
    stack.freeze(1)
    before = stack.flat_params(1).clone()
    others = [stack.flat_params(p).clone() for p in (0, 2)]
    stack.epoch({p: torch.arange(100) for p in (0, 2)})
    assert torch.equal(stack.flat_params(1), before)
    assert all(not torch.equal(stack.flat_params(p), o) for p, o in zip((0, 2), others))
    assert torch.equal(torch.cat([t.reshape(-1) for t in nets[1].parameters()]), before)


def test_a_stack_needs_one_shape():
    with pytest.raises(ValueError, match="one shape"):
        StackedMLPFit([MLP(5, 2, (16,)), MLP(5, 2, (8,))], [torch.randn(10, 5)] * 2,
                      [torch.randn(10, 2)] * 2, classifier=False, lr=1e-3, batch_size=4)
