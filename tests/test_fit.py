"""The hand-written training step against its oracle: autograd and torch.optim.Adam."""

import copy

import pytest
import torch
import torch.nn.functional as F

from dipa_cli.learning.fit import MLPFit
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
