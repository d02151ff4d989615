"""Minibatch Adam for the ``MLP``, with the backward pass written out.

The networks are tiny (input → 64 → 64 → output) and the minibatches 256 rows, so autograd and
``torch.optim`` spend about two thirds of each step in Python and dispatch overhead, not in the
matrix products. ``MLPFit`` computes the same forward pass, loss gradient and Adam update as
``loss.backward()`` followed by ``torch.optim.Adam.step()`` (``tests/test_fit.py`` keeps autograd
and ``torch.optim.Adam`` as the oracle), with a few in-place kernels into buffers allocated once,
and the parameters, gradients and Adam moments each in one flat tensor so the update is seven
elementwise kernels for all layers together. ``benchmarks/bench_train.py`` measures the gain.

``StackedMLPFit`` trains several networks of one shape at once (the seeds of a study's cell, or
``dipa train --seeds``), each exactly as ``MLPFit`` would train it alone.
"""

from __future__ import annotations

import math

import torch

from dipa_cli.learning.networks import MLP

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
"""torch.optim.Adam's defaults."""


def _mean_loss(out: torch.Tensor, y: torch.Tensor, classifier: bool) -> torch.Tensor:
    """The mean loss of outputs ``out`` against targets ``y`` (a 0-d tensor)."""
    if classifier:
        return torch.nn.functional.cross_entropy(out, y)
    return torch.nn.functional.mse_loss(out, y)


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
                self._deltas[-1][:rows].view(1, -1), torch.full((), scale, device=self._device),
                _logits_by_class(out_dim, rows, self._device) if self.classifier else None)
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
        activations, deltas, deltas_t, slopes, delta_row, scale, by_class = self._buffers(len(x))
        h = x
        for (_, weight_t, bias), z in zip(self._layers[:-1], activations):
            torch.addmm(bias, h, weight_t, out=z).relu_()
            h = z
        _, weight_t, bias = self._layers[-1]
        out = torch.addmm(bias, h, weight_t, out=activations[-1])

        delta = deltas[-1]
        if self.classifier:
            _log_softmax_by_class(out, *by_class, delta)
            loss_sum = torch.linalg.vecdot(delta_row, y.view(1, -1))[0].neg_()
            delta.exp_().sub_(y)
        else:
            torch.sub(out, y, out=delta)
            loss_sum = torch.linalg.vecdot(delta_row, delta_row)[0].mul_(self._per_output)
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
        return _mean_loss(self.net(x), y, self.classifier).item()

    def _adam(self) -> None:
        """torch.optim.Adam's update (no weight decay, no amsgrad) on the flat buffers."""
        beta1, beta2 = ADAM_BETAS
        self._steps += 1
        self._bias_correction2_sqrt.fill_(math.sqrt(1 - beta2 ** self._steps))
        self._exp_avg.lerp_(self.grads, 1 - beta1)
        self._exp_avg_sq.mul_(self._beta2).addcmul_(self.grads, self.grads, value=1 - beta2)
        torch.sqrt(self._exp_avg_sq, out=self._denom).div_(self._bias_correction2_sqrt).add_(self._eps)
        self.params.addcdiv_(self._exp_avg, self._denom, value=-self.lr / (1 - beta1 ** self._steps))


def _logits_by_class(classes: int, rows: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Buffers for ``_log_softmax_by_class`` of (rows, classes) logits."""
    return torch.empty(classes, rows, device=device), torch.empty(classes, rows, device=device)


def _log_softmax_by_class(logits: torch.Tensor, by_class: torch.Tensor, log_probs: torch.Tensor,
                          out: torch.Tensor) -> None:
    """``log_softmax`` of (…, rows, classes) logits over the classes, into ``out``, computed on a
    (…, classes, rows) copy: over a handful of contiguous classes the kernel runs element by
    element, across contiguous rows it vectorises (ten times faster at 256 × 4). A row's values
    may depend on how many rows there are (the vector kernel's tail), so a network's rows are
    always given in a buffer of their own count."""
    by_class.copy_(logits.transpose(-1, -2))
    torch.log_softmax(by_class, dim=-2, out=log_probs)
    out.copy_(log_probs.transpose(-1, -2))


class StackedMLPFit:
    """Several ``MLP``s of one shape trained at once, each on its own data with its own
    minibatch order, computing for each exactly what ``MLPFit`` computes for it alone (the same
    losses and weights bit for bit: ``tests/test_fit.py``).

    The networks' parameters are the rows of one (networks × parameters) buffer. A step of
    networks that all take full minibatches is one batched product (``bmm``/``baddbmm``) per
    product of ``MLPFit.step``, at these shapes about 1.3× faster than one product per network.
    Whether a batched product gives each matrix exactly ``mm``'s values depends on the BLAS
    build and the CPU (on some machines it does not for a few shapes, e.g. outputs of 2 or 3
    columns), so each one is checked once on the stack's own buffers, with random values,
    against one product per network, and where they differ the step takes one product per
    network. The elementwise kernels and the Adam update run once for the whole stack, on
    tensors as many times larger, which saves their launches but not their memory traffic
    (``benchmarks/bench_stacked.py``).

    Data sizes may differ. A network's minibatches hold ``batch_size`` rows (all of its rows
    when it has fewer), and a network whose epoch has fewer minibatches sits the remaining steps
    of the epoch out (the stack is ordered by row count, so the networks of a step are a prefix
    of it, those taking a full minibatch a prefix of those). A network's short last
    minibatch takes its own products, on its own rows, as alone. Each network keeps its own Adam
    step count. ``freeze`` takes a network out of the stack (early stopping); the others go on.
    ``validation_losses`` gives each network's ``MLPFit.loss`` on its validation data, the
    networks' forward passes as one batched product per layer over rows padded to the longest.
    """

    def __init__(self, nets: list[MLP], xs: list[torch.Tensor], ys: list[torch.Tensor], *,
                 classifier: bool, lr: float, batch_size: int,
                 x_val: list[torch.Tensor | None] | None = None, y_val: list[torch.Tensor | None] | None = None):
        self.nets, self.classifier, self.lr = nets, classifier, lr
        shapes = [[tuple(lin.weight.shape) for lin in net.linears] for net in nets]
        if any(shape != shapes[0] for shape in shapes):
            raise ValueError("stacked networks must share one shape")
        if not (len(nets) == len(xs) == len(ys)):
            raise ValueError("one x and one y per network")
        linears = list(nets[0].linears)
        self._dims = [linears[0].in_features] + [lin.out_features for lin in linears]
        self._device = linears[0].weight.device
        self._x, self._y = xs, ys
        self._x_val = x_val or [None] * len(nets)
        self._y_val = y_val or [None] * len(nets)
        self._rows = [len(x) for x in xs]
        self._batch_sizes = [min(batch_size, n) for n in self._rows]
        self._minibatches = [-(-n // b) for n, b in zip(self._rows, self._batch_sizes)]
        self._flat: dict[int, torch.Tensor] = {}
        """A network taken out of the stack: its parameters in their own flat tensor."""
        order = sorted(range(len(nets)), key=lambda p: -self._rows[p])
        params = torch.stack([torch.cat([t.detach().reshape(-1) for lin in nets[p].linears
                                         for t in (lin.weight, lin.bias)]) for p in order])
        self._build(order, params, torch.zeros_like(params), torch.zeros_like(params), [0] * len(order))

    @property
    def active(self) -> list[int]:
        """The networks still in the stack (indices into ``nets``)."""
        return list(self._stack)

    def flat_params(self, p: int) -> torch.Tensor:
        """Network ``p``'s parameters as one flat tensor (a view: writing it sets the net)."""
        if p in self._flat:
            return self._flat[p]
        return self.params[self._stack.index(p)]

    def freeze(self, p: int) -> None:
        """Take network ``p`` out of the stack; its parameters stay as they are."""
        q = self._stack.index(p)
        self._flat[p] = self.params[q].clone()
        _point(self.nets[p], self._flat[p])
        keep = [i for i in range(len(self._stack)) if i != q]
        if keep:
            index = torch.tensor(keep, device=self._device)
            self._build([self._stack[i] for i in keep], self.params.index_select(0, index),
                        self._exp_avg.index_select(0, index), self._exp_avg_sq.index_select(0, index),
                        [self._steps[i] for i in keep])
        else:
            self._stack = []

    def _build(self, stack: list[int], params, exp_avg, exp_avg_sq, steps) -> None:
        """Buffers, views and the step plan for the networks ``stack``, in stack order."""
        self._stack, m, dev = stack, len(stack), self._device
        self._exact: dict[tuple, bool] = {}
        self._steps = steps
        # Every network's block of every buffer starts 64 bytes aligned, as its own buffers
        # would alone: on some CPUs a BLAS kernel's values depend on its operands' alignment.
        self.params, self._exp_avg, self._exp_avg_sq, self.grads, self._denom = (
            _aligned_blocks(m, (params.shape[1],), dev) for _ in range(5))
        for buffer, values in ((self.params, params), (self._exp_avg, exp_avg), (self._exp_avg_sq, exp_avg_sq)):
            buffer.copy_(values)
        self._adam_views: dict[tuple[int, int], tuple] = {}
        for q, p in enumerate(stack):
            _point(self.nets[p], self.params[q])
        params = self.params
        dims, b = self._dims, max(self._batch_sizes[p] for p in stack)
        length = max(self._minibatches[p] * self._batch_sizes[p] for p in stack)
        # zeros: rows past a network's data are never read by a product, but stay finite
        self._xs = _aligned_blocks(m, (length, dims[0]), dev)
        self._ys = _aligned_blocks(m, (length, dims[-1]), dev)
        self._acts = [_aligned_blocks(m, (b, d), dev) for d in dims[1:]]
        self._deltas = [_aligned_blocks(m, (b, d), dev) for d in dims[1:]]
        self._by_class = [_aligned_blocks(m, (dims[-1], b), dev) for _ in range(2 if self.classifier else 0)]
        self._batch_loss = torch.zeros(m, device=dev)
        self._epoch_loss = torch.zeros(m, device=dev)
        self._per_output = torch.full((), 1.0 / dims[-1], device=dev)
        validated = [q for q, p in enumerate(stack) if self._x_val[p] is not None]
        self._val = None
        if validated:
            hi = validated[-1] + 1
            longest = max(len(self._x_val[stack[q]]) for q in validated)
            x_val = _aligned_blocks(hi, (longest, dims[0]), dev)
            for q in validated:
                x_val[q, :len(self._x_val[stack[q]])] = self._x_val[stack[q]]
            layers = [(weight.transpose(1, 2), bias) for weight, bias in self._layer_views(params, 0, hi)]
            self._val = (validated, x_val, layers, [_aligned_blocks(hi, (longest, d), dev) for d in dims[1:]])
            if not self._batched_validation_is_exact():
                self._val = None
        self._plan = []
        for j in range(self._minibatches[stack[0]]):
            taking = [p for p in stack if self._minibatches[p] > j]
            counts = [min(self._rows[p] - j * self._batch_sizes[p], self._batch_sizes[p]) for p in taking]
            full = sum(1 for r in counts if r == b)
            self._plan.append(self._step_views(len(taking), full, counts, j * b))
        for scratch in (self._xs, self._ys, self.grads, *self._acts, *self._deltas):
            scratch.zero_()  # the checks above wrote random values into them

    def _layer_views(self, tensor: torch.Tensor, lo: int, hi: int) -> list[tuple]:
        """Rows lo..hi of a (networks × parameters) buffer as each layer's (weights, bias)
        stacks: (n, out, in) and (n, 1, out)."""
        views, offset = [], 0
        for a, d in zip(self._dims[:-1], self._dims[1:]):
            weight = tensor[lo:hi, offset:offset + a * d].view(hi - lo, d, a)
            offset += a * d
            views.append((weight, tensor[lo:hi, offset:offset + d].view(hi - lo, 1, d)))
            offset += d
        return views

    def _step_views(self, m: int, full: int, counts: list[int], start: int) -> tuple:
        """Everything one step touches: the first ``m`` networks of the stack, network q taking
        ``counts[q]`` rows from ``start`` of its shuffled data, the first ``full`` of them a whole
        minibatch (a network with fewer rows than a minibatch has one minibatch, so all start
        together). Views are made once (a view costs as much as a small kernel)."""
        b = self._acts[0].shape[1]
        layers = len(self._dims) - 1
        params, grads = self._layer_views(self.params, 0, m), self._layer_views(self.grads, 0, m)
        stacked = None
        if full:
            x = self._xs[:full, start:start + b]
            below = [x, *(a[:full] for a in self._acts[:-1])]
            deltas = [d[:full] for d in self._deltas]
            weights = [params[i][0][:full] for i in range(layers)]
            stacked = (
                [self._checked(torch.baddbmm, torch.addmm, (params[i][1][:full], below[i], weights[i].transpose(1, 2)),
                               self._acts[i][:full], scratch=(below[i],), bias=True) for i in range(layers)],
                [self._checked(torch.bmm, torch.mm, (deltas[i].transpose(1, 2), below[i]), grads[i][0][:full],
                               scratch=(deltas[i], below[i])) for i in range(layers)],
                [self._checked_bias_sum(deltas[i], grads[i][1][:full]) for i in range(layers)],
                [self._checked(torch.bmm, torch.mm, (deltas[i], weights[i]), deltas[i - 1], scratch=(deltas[i],))
                 for i in range(1, layers)])
        alone = []
        for q in range(full, m):  # a short last minibatch: this network's own products
            r = counts[q]
            x = self._xs[q, start:start + r]
            acts, deltas = [a[q, :r] for a in self._acts], [d[q, :r] for d in self._deltas]
            below = [x, *acts[:-1]]
            alone.append((
                [(params[i][1][q, 0], below[i], params[i][0][q].t(), acts[i]) for i in range(layers)],
                [(deltas[i].t(), below[i], grads[i][0][q]) for i in range(layers)],
                [(deltas[i], grads[i][1][q, 0]) for i in range(layers)],
                [(deltas[i], params[i][0][q], deltas[i - 1]) for i in range(1, layers)]))
        # Each network's loss terms as rows: the full minibatches' in one (full, b · outputs)
        # block, each short one's alone; its log-softmax input by class, in buffers of its rows.
        loss_terms, by_class = [], []
        if full:
            loss_terms.append((self._deltas[-1][:full].view(full, -1), self._ys[:full, start:start + b].view(full, -1),
                               self._batch_loss[:full]))
            if self.classifier:
                by_class.append((self._acts[-1][:full], *(t[:full] for t in self._by_class),
                                 self._deltas[-1][:full]))
        for q in range(full, m):
            r = counts[q]
            loss_terms.append((self._deltas[-1][q, :r].reshape(1, -1), self._ys[q, start:start + r].reshape(1, -1),
                               self._batch_loss[q:q + 1]))
            if self.classifier:
                by_class.append((self._acts[-1][q, :r], *_logits_by_class(self._dims[-1], r, self._device),
                                 self._deltas[-1][q, :r]))
        per_row = [1.0 / r if self.classifier else 2.0 / (r * self._dims[-1]) for r in counts]
        scale = torch.tensor(per_row, dtype=torch.float32, device=self._device).view(m, 1, 1)
        return (stacked, alone, loss_terms, by_class, scale,
                self._ys[:m, start:start + b], [a[:m] for a in self._acts], [d[:m] for d in self._deltas],
                self._batch_loss[:m], self._epoch_loss[:m], m)

    def _checked(self, batched, single, args: tuple, out: torch.Tensor, *, scratch: tuple, bias: bool = False):
        """A call computing ``batched(*args, out=out)``, or, where that does not give each network
        exactly ``single``'s values on its own matrices, ``single`` network by network. Checked
        on random values written into the ``scratch`` inputs (the stack's own buffers; the
        parameters are inputs only), once per layout and alignment."""
        def looped():
            for q in range(len(out)):
                single(*((a[q, 0] if bias and k == 0 else a[q]) for k, a in enumerate(args)), out=out[q])

        def at_once():
            batched(*args, out=out)

        return self._exact_or_looped((batched, *_layout(*args, out)), at_once, looped, out, scratch)

    def _checked_bias_sum(self, deltas: torch.Tensor, out: torch.Tensor):
        """The bias gradients' row sums, checked as ``_checked`` checks a product."""
        def looped():
            for q in range(len(out)):
                torch.sum(deltas[q], dim=0, out=out[q, 0])

        def at_once():
            torch.sum(deltas, dim=1, keepdim=True, out=out)

        return self._exact_or_looped((torch.sum, *_layout(deltas, out)), at_once, looped, out, (deltas,))

    def _exact_or_looped(self, key: tuple, at_once, looped, out: torch.Tensor, scratch: tuple):
        """``at_once`` if it gives ``looped``'s values (checked once per ``key``), else ``looped``."""
        if key not in self._exact:
            self._exact[key] = _same_values(at_once, looped, out, scratch)
        return at_once if self._exact[key] else looped

    def _batched_validation_is_exact(self) -> bool:
        """Whether the batched validation pass over padded rows gives each network exactly
        ``MLPFit.loss``'s outputs (checked on random inputs); if not, each network is validated
        alone."""
        validated, x_val, layers, acts = self._val
        saved = x_val.clone()
        x_val.normal_(generator=torch.Generator(device=x_val.device).manual_seed(0))
        h = x_val
        for i, ((weight_t, bias), out) in enumerate(zip(layers, acts)):
            torch.baddbmm(bias, h, weight_t, out=out)
            if i < len(layers) - 1:
                out.relu_()
            h = out
        exact = all(torch.equal(h[q, :len(self._x_val[self._stack[q]])],
                                self.nets[self._stack[q]](x_val[q, :len(self._x_val[self._stack[q]])]))
                    for q in validated)
        x_val.copy_(saved)
        return exact

    @torch.no_grad()
    def validation_losses(self) -> dict[int, float]:
        """``MLPFit.loss`` of each network in the stack that has validation data."""
        if self._val is None:
            return {p: _mean_loss(self.nets[p](self._x_val[p]), self._y_val[p], self.classifier).item()
                    for p in self._stack if self._x_val[p] is not None}
        validated, h, layers, acts = self._val
        for i, ((weight_t, bias), out) in enumerate(zip(layers, acts)):
            torch.baddbmm(bias, h, weight_t, out=out)
            if i < len(layers) - 1:
                out.relu_()
            h = out
        losses = [_mean_loss(h[q, :len(self._y_val[self._stack[q]])], self._y_val[self._stack[q]], self.classifier)
                  for q in validated]
        return dict(zip((self._stack[q] for q in validated), torch.stack(losses).tolist()))

    @torch.no_grad()
    def epoch(self, orders: dict[int, torch.Tensor]) -> dict[int, float]:
        """One pass of every network in the stack over its data, network ``p`` taking its rows
        in ``orders[p]``; returns each one's mean loss per row during the pass."""
        for q, p in enumerate(self._stack):
            n = self._rows[p]
            torch.index_select(self._x[p], 0, orders[p], out=self._xs[q, :n])
            torch.index_select(self._y[p], 0, orders[p], out=self._ys[q, :n])
        self._epoch_loss.zero_()
        for views in self._plan:
            self._step(*views)
        return {p: total / self._rows[p] for p, total in zip(self._stack, self._epoch_loss.tolist())}

    def _step(self, stacked, alone, loss_terms, by_class, scale, y, acts, deltas, batch_loss, epoch_loss,
              m) -> None:
        """``MLPFit.step`` for the networks of one step."""
        layers = len(acts)
        for i in range(layers):
            if stacked:
                stacked[0][i]()
            for forward, *_ in alone:
                torch.addmm(*forward[i][:3], out=forward[i][3])
            if i < layers - 1:
                acts[i].relu_()

        delta = deltas[-1]
        if self.classifier:
            for buffers in by_class:
                _log_softmax_by_class(*buffers)
            for delta_rows, target_rows, loss in loss_terms:
                torch.linalg.vecdot(delta_rows, target_rows, out=loss)
            epoch_loss.sub_(batch_loss)
            delta.exp_().sub_(y)
        else:
            torch.sub(acts[-1], y, out=delta)
            for delta_rows, _, loss in loss_terms:
                torch.linalg.vecdot(delta_rows, delta_rows, out=loss)
            epoch_loss.add_(batch_loss.mul_(self._per_output))
        delta.mul_(scale)

        for i in range(layers - 1, -1, -1):
            if stacked:
                stacked[1][i]()
                stacked[2][i]()
                if i:
                    stacked[3][i - 1]()
            for _, weight_grads, bias_grads, back in alone:
                torch.mm(*weight_grads[i][:2], out=weight_grads[i][2])
                torch.sum(bias_grads[i][0], dim=0, out=bias_grads[i][1])
                if i:
                    torch.mm(*back[i - 1][:2], out=back[i - 1][2])
            if i:  # ReLU' from its output: the values of MLPFit's multiplication by the sign, in one kernel
                torch.ops.aten.threshold_backward.grad_input(deltas[i - 1], acts[i - 1], 0, grad_input=deltas[i - 1])
        self._adam(m)

    def _adam(self, m: int) -> None:
        """``MLPFit._adam`` for the first ``m`` networks, each with its own step count; networks
        with the same count are neighbours in the stack, and each such group takes its step
        sizes as ``MLPFit`` does."""
        beta1, beta2 = ADAM_BETAS
        steps = self._steps
        for q in range(m):
            steps[q] += 1
        params, grads, exp_avg, exp_avg_sq, denom = self._adam_slices(0, m)
        exp_avg.lerp_(grads, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grads, grads, value=1 - beta2)
        torch.sqrt(exp_avg_sq, out=denom)
        lo = 0
        for hi in range(1, m + 1):
            if hi < m and steps[hi] == steps[lo]:
                continue
            t = steps[lo]
            params, _, exp_avg, _, denom = self._adam_slices(lo, hi)
            denom.div_(math.sqrt(1 - beta2 ** t)).add_(ADAM_EPS)
            params.addcdiv_(exp_avg, denom, value=-self.lr / (1 - beta1 ** t))
            lo = hi

    def _adam_slices(self, lo: int, hi: int) -> tuple:
        """Rows lo..hi of the parameters, gradients, moments and denominator (made once)."""
        if (lo, hi) not in self._adam_views:
            self._adam_views[lo, hi] = tuple(t[lo:hi] for t in (self.params, self.grads, self._exp_avg,
                                                                 self._exp_avg_sq, self._denom))
        return self._adam_views[lo, hi]


def _aligned_blocks(m: int, shape: tuple[int, ...], device) -> torch.Tensor:
    """Zeros of shape (m, *shape) whose m blocks each start at a multiple of 64 bytes (16 floats)."""
    size = math.prod(shape)
    block = -(-size // 16) * 16
    inner = [math.prod(shape[i + 1:]) for i in range(len(shape))]
    return torch.zeros(m * block, device=device).as_strided((m, *shape), (block, *inner))


def _layout(*tensors: torch.Tensor) -> tuple:
    """What a BLAS kernel's choice may depend on: shapes, strides and 64-byte alignment."""
    return tuple((tuple(t.shape), t.stride(), t.data_ptr() % 64) for t in tensors)


def _same_values(first, second, out: torch.Tensor, scratch: tuple) -> bool:
    """Whether calls ``first`` and ``second``, both writing ``out``, give the same values, with
    random values in the ``scratch`` tensors."""
    generator = torch.Generator(device=out.device).manual_seed(0)
    for t in scratch:
        t.normal_(generator=generator)
    first()
    result = out.clone()
    second()
    return torch.equal(result, out)


def _point(net: MLP, flat: torch.Tensor) -> None:
    """Make ``net``'s parameters views of ``flat`` (weight, bias of each layer in turn)."""
    offset = 0
    for lin in net.linears:
        for t in (lin.weight, lin.bias):
            t.data = flat[offset:offset + t.numel()].view_as(t)
            offset += t.numel()
