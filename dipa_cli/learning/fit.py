"""Minibatch Adam for the ``MLP``, with the backward pass written out.

The networks are tiny (input → 64 → 64 → output) and the minibatches 256 rows, so autograd and
``torch.optim`` spend about two thirds of each step in Python and dispatch overhead, not in the
matrix products. ``MLPFit`` computes the same forward pass, loss gradient and Adam update as
``loss.backward()`` followed by ``torch.optim.Adam.step()`` (``tests/test_fit.py`` keeps autograd
and ``torch.optim.Adam`` as the oracle), with a few in-place kernels into buffers allocated once,
and the parameters, gradients and Adam moments each in one flat tensor so the update is seven
elementwise kernels for all layers together. ``benchmarks/bench_train.py`` measures the gain.
"""

from __future__ import annotations

import math

import torch

from dipa_cli.learning.networks import MLP

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
"""torch.optim.Adam's defaults."""


class MLPFit:
    """Trains ``net`` in place. Regression: mean squared error over rows and output dimensions
    (``F.mse_loss``); classifier: mean cross-entropy of the logits against one-hot (or
    class-probability) target rows (``F.cross_entropy``)."""

    def __init__(self, net: MLP, *, classifier: bool, lr: float, batch_size: int):
        self.net, self.classifier, self.lr, self.batch_size = net, classifier, lr, batch_size
        linears = list(net.linears)
        device = linears[0].weight.device
        self._device = device
        sizes = [p.numel() for lin in linears for p in (lin.weight, lin.bias)]
        self.params = torch.empty(sum(sizes), device=device)
        self.grads = torch.zeros_like(self.params)
        self._exp_avg = torch.zeros_like(self.params)
        self._exp_avg_sq = torch.zeros_like(self.params)
        self._denom = torch.empty_like(self.params)
        self._bias_correction2_sqrt = torch.ones((), device=device)
        self._eps = torch.full((), ADAM_EPS, device=device)
        self._beta2 = torch.full((), ADAM_BETAS[1], device=device)
        self._steps = 0
        # Each parameter becomes a view of the flat buffer, its gradient a view of the other.
        self._layers, self._grad_views = [], []
        offset = 0
        for lin in linears:
            views = []
            for p in (lin.weight, lin.bias):
                n = p.numel()
                self.params[offset:offset + n].copy_(p.detach().reshape(-1))
                p.data = self.params[offset:offset + n].view_as(p)
                views.append(self.grads[offset:offset + n].view_as(p))
                offset += n
            self._layers.append((lin.weight, lin.weight.t(), lin.bias))
            self._grad_views.append(tuple(views))
        widths = [lin.out_features for lin in linears]
        self._activations = [torch.empty(batch_size, d, device=device) for d in widths]
        self._deltas = [torch.empty(batch_size, d, device=device) for d in widths]
        self._relu_slopes = [torch.empty(batch_size, d, device=device) for d in widths[:-1]]
        self._per_output = torch.full((), 1.0 / widths[-1], device=device)
        self._epoch_loss = torch.zeros((), device=device)
        self._views: dict[int, tuple] = {}
        self._shuffled: tuple | None = None

    def _buffers(self, rows: int) -> tuple:
        """Row views of the buffers for a minibatch of ``rows`` (two sizes per epoch at most),
        and the scale of the loss gradient; slicing costs as much as a small kernel."""
        if rows not in self._views:
            out_dim = self._activations[-1].shape[1]
            scale = 1.0 / rows if self.classifier else 2.0 / (rows * out_dim)
            self._views[rows] = (
                [a[:rows] for a in self._activations], [d[:rows] for d in self._deltas],
                [d[:rows].t() for d in self._deltas], [s[:rows] for s in self._relu_slopes],
                self._deltas[-1][:rows].view(-1), torch.full((), scale, device=self._device))
        return self._views[rows]

    @torch.no_grad()
    def epoch(self, x: torch.Tensor, y: torch.Tensor, order: torch.Tensor) -> float:
        """One pass over (x, y) in minibatches of ``batch_size`` rows taken in ``order``;
        returns the mean loss per row during the pass. The shuffled copy goes into buffers
        allocated at the first epoch, so every minibatch is a view made once."""
        if self._shuffled is None or self._shuffled[0].shape != x.shape:
            xs, ys, b = torch.empty_like(x), torch.empty_like(y), self.batch_size
            self._shuffled = (xs, ys, [(xs[i:i + b], ys[i:i + b]) for i in range(0, len(x), b)])
        xs, ys, batches = self._shuffled
        torch.index_select(x, 0, order, out=xs)
        torch.index_select(y, 0, order, out=ys)
        total = self._epoch_loss.zero_()
        for xb, yb in batches:
            total += self.step(xb, yb)
        return total.item() / len(x)

    @torch.no_grad()
    def step(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """One Adam step on the minibatch (x, y); returns the minibatch's loss *sum* over rows
        (a 0-d tensor, so an epoch's total needs no synchronisation)."""
        activations, deltas, deltas_t, slopes, delta_flat, scale = self._buffers(len(x))
        h = x
        for (_, weight_t, bias), z in zip(self._layers[:-1], activations):
            torch.addmm(bias, h, weight_t, out=z).relu_()
            h = z
        _, weight_t, bias = self._layers[-1]
        out = torch.addmm(bias, h, weight_t, out=activations[-1])

        delta = deltas[-1]
        if self.classifier:
            torch.log_softmax(out, dim=1, out=delta)
            loss_sum = torch.dot(delta_flat, y.view(-1)).neg_()
            delta.exp_().sub_(y)
        else:
            torch.sub(out, y, out=delta)
            loss_sum = torch.dot(delta_flat, delta_flat).mul_(self._per_output)
        delta.mul_(scale)

        for i in range(len(self._layers) - 1, -1, -1):
            grad_w, grad_b = self._grad_views[i]
            below = activations[i - 1] if i else x
            torch.mm(deltas_t[i], below, out=grad_w)
            torch.sum(deltas[i], dim=0, out=grad_b)
            if i:
                torch.mm(deltas[i], self._layers[i][0], out=deltas[i - 1])
                deltas[i - 1].mul_(torch.sign(below, out=slopes[i - 1]))  # ReLU' from its output
        self._adam()
        return loss_sum

    @torch.no_grad()
    def loss(self, x: torch.Tensor, y: torch.Tensor) -> float:
        """The mean loss of the current weights on (x, y) (the validation loss)."""
        out = self.net(x)
        if self.classifier:
            return torch.nn.functional.cross_entropy(out, y).item()
        return torch.nn.functional.mse_loss(out, y).item()

    def _adam(self) -> None:
        """torch.optim.Adam's update (no weight decay, no amsgrad) on the flat buffers."""
        beta1, beta2 = ADAM_BETAS
        self._steps += 1
        self._bias_correction2_sqrt.fill_(math.sqrt(1 - beta2 ** self._steps))
        self._exp_avg.lerp_(self.grads, 1 - beta1)
        self._exp_avg_sq.mul_(self._beta2).addcmul_(self.grads, self.grads, value=1 - beta2)
        torch.sqrt(self._exp_avg_sq, out=self._denom).div_(self._bias_correction2_sqrt).add_(self._eps)
        self.params.addcdiv_(self._exp_avg, self._denom, value=-self.lr / (1 - beta1 ** self._steps))
