"""Stacked networks behave exactly like independent ones."""

import numpy as np
import pytest
import torch
from torch import nn

from ppdac_core.maths.nets import TORCH_BATCH, StackedMLP, _chunks
from ppdac_core.maths.optim import Adam, FlatParameters


def test_stacked_mlp_matches_each_member_as_a_plain_mlp() -> None:
    torch.manual_seed(0)
    net = StackedMLP(3, 5, (8, 8), 2)
    x = torch.randn(3, 7, 5)
    out = net(x)
    for g in range(3):
        h = x[g]
        layers = [m for m in net.net if hasattr(m, "weight")]
        for i, layer in enumerate(layers):
            h = h @ layer.weight[g] + layer.bias[g]
            if i < len(layers) - 1:
                h = torch.relu(h)
        assert torch.allclose(out[g], h, atol=1e-6)


def test_members_get_only_their_own_gradient() -> None:
    torch.manual_seed(0)
    net = StackedMLP(2, 4, (6,), 1)
    x = torch.randn(2, 5, 4)
    net(x)[1].sum().backward()
    for p in net.parameters():
        assert torch.count_nonzero(p.grad[0]) == 0
        assert torch.count_nonzero(p.grad[1]) > 0


@pytest.mark.parametrize("fan_out", [1, 5])
def test_init_is_orthogonal_with_gain_sqrt2_and_zero_bias(fan_out: int) -> None:
    """Every layer of every member, the output layer too (docs/algorithms.md): all singular values sqrt 2, zero bias."""
    net = StackedMLP(3, 21, (64, 64), fan_out)
    assert len(net.linears) == 3
    for layer in net.linears:
        for g in range(3):
            singular = torch.linalg.svdvals(layer.weight[g].detach())
            assert torch.allclose(singular, torch.full_like(singular, 2**0.5), atol=1e-5)
        assert torch.count_nonzero(layer.bias) == 0


def test_clip_per_member_matches_clip_grad_norm_per_network() -> None:
    torch.manual_seed(0)
    net = StackedMLP(2, 3, (4,), 2)
    flat = FlatParameters(net)
    (net(torch.randn(2, 6, 3)) ** 2 * torch.tensor([1.0, 100.0]).view(2, 1, 1)).sum().backward()
    expected = []
    for g in range(2):
        copies = [nn.Parameter(p.detach()[g].clone()) for p in net.parameters()]
        for c, p in zip(copies, net.parameters(), strict=True):
            c.grad = p.grad[g].clone()
        torch.nn.utils.clip_grad_norm_(copies, 0.5)
        expected.append([c.grad for c in copies])
    norms = flat.clip_per_member(0.5)
    assert norms.shape == (2,)
    for g in range(2):
        for p, e in zip(net.parameters(), expected[g], strict=True):
            assert torch.allclose(p.grad[g], e, atol=1e-6)


def test_numpy_forward_matches_torch_and_follows_updates() -> None:
    torch.manual_seed(0)
    net = StackedMLP(3, 5, (8, 8), 4)
    x = torch.randn(3, 7, 5)
    assert torch.allclose(torch.from_numpy(net.numpy_forward(x.numpy())), net(x), atol=1e-6)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(0.5)
    assert torch.allclose(torch.from_numpy(net.numpy_forward(x.numpy())), net(x), atol=1e-6)


@pytest.mark.parametrize(("members", "fan_in", "hidden", "fan_out", "samples"), [
    (3, 4, (6, 7), 5, 9),
    (3, 4, (6, 7), 1, 9),
    (6, 200, (96, 8), 1, 256),  # 3 chunks of 2 members; the input is wider than any layer's output
])
def test_written_out_backward_equals_autograd_of_the_layers(
    members: int, fan_in: int, hidden: tuple[int, ...], fan_out: int, samples: int
) -> None:
    """The fast forward/backward is the plain layer stack's map and gradient, for a wide and a skinny output, and
    over several chunks, which backward must cut as forward did (by the widest layer, not the widest input)."""
    torch.manual_seed(0)
    net = StackedMLP(members, fan_in, hidden, fan_out).double()
    x = torch.randn(members, samples, fan_in, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(members, samples, fan_out, dtype=torch.float64)
    (net(x) * weights).sum().backward()
    fast = [p.grad.clone() for p in net.parameters()] + [x.grad.clone()]
    net.zero_grad()
    x.grad = None
    (net.net(x) * weights).sum().backward()
    slow = [p.grad for p in net.parameters()] + [x.grad]
    assert torch.allclose(net(x), net.net(x), atol=1e-12)
    for a, b in zip(fast, slow, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


@pytest.mark.parametrize("products", [None, torch.bfloat16])
def test_torch_func_grad_uncompiled_equals_autograd(products: torch.dtype | None) -> None:
    """`compiled_gradient` differentiates with torch.func, which eager (a frame dynamo gives up on runs eagerly)
    refused where forward returned a weight it had not cast: an input returned as-is and saved."""
    torch.manual_seed(2)
    net = StackedMLP(2, 3, (4,), 2, products=products)
    x = torch.randn(2, 5, 3)
    params = {name: p.detach() for name, p in net.named_parameters()}
    grads = torch.func.grad(lambda p: torch.func.functional_call(net, p, (x,)).square().sum())(params)
    net(x).square().sum().backward()
    for name, p in net.named_parameters():
        assert torch.equal(grads[name], p.grad), name


def test_written_out_backward_passes_gradcheck() -> None:
    torch.manual_seed(1)
    net = StackedMLP(2, 3, (4,), 2).double()
    x = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x_, *p: net(x_), (x, *net.parameters()))


def test_numpy_forward_gives_each_call_its_own_output_whatever_the_batch() -> None:
    torch.manual_seed(0)
    net = StackedMLP(2, 5, (8, 6), 3)
    batches = [torch.randn(2, b, 5).numpy() for b in (4, 7, 4)]
    outputs = [net.numpy_forward(x) for x in batches]
    for x, out in zip(batches, outputs, strict=True):
        h = x
        for i, layer in enumerate(net.linears):
            h = h @ layer.weight.detach().numpy() + layer.bias.detach().numpy()
            h = np.maximum(h, 0) if i < len(net.linears) - 1 else h
        assert np.array_equal(out, h)  # bit for bit, and not overwritten by the calls after it
    assert not np.shares_memory(outputs[0], outputs[2])


def test_numpy_forward_follows_parameters_moved_into_flat_buffers_and_their_updates() -> None:
    torch.manual_seed(0)
    net = StackedMLP(2, 5, (8,), 3)
    x = torch.randn(2, 4, 5)
    net.numpy_forward(x.numpy())  # views of the parameters' first memory
    opt = Adam([net], lr=0.1)  # moves every parameter into a flat buffer
    assert torch.allclose(torch.from_numpy(net.numpy_forward(x.numpy())), net(x), atol=1e-6)
    opt.zero_grad()
    net(x).pow(2).sum().backward()
    opt.step()
    assert torch.allclose(torch.from_numpy(net.numpy_forward(x.numpy())), net(x), atol=1e-6)


def test_numpy_forward_of_large_batches_matches_and_does_not_depend_on_the_stack() -> None:
    """Evaluation-sized batches take the torch path: the same map, and each member's output is what it is alone."""
    torch.manual_seed(0)
    net = StackedMLP(4, 5, (8, 8), 3)
    x = torch.randn(4, TORCH_BATCH, 5)
    out = net.numpy_forward(x.numpy().swapaxes(0, 1).copy().swapaxes(0, 1))
    assert torch.allclose(torch.from_numpy(out), net(x), atol=1e-6)
    for g in range(4):
        alone = StackedMLP(1, 5, (8, 8), 3)
        with torch.no_grad():
            for a, b in zip(alone.parameters(), net.parameters(), strict=True):
                a.copy_(b[g : g + 1])
        assert np.array_equal(alone.numpy_forward(x[g : g + 1].numpy()), out[g : g + 1])


def test_forward_without_gradients_gives_the_chains_numbers() -> None:
    """Bootstrap values and rankings (no_grad) see exactly what the training forward computes."""
    torch.manual_seed(0)
    net = StackedMLP(3, 5, (8, 8), 1)
    x = torch.randn(3, 40, 5)
    with torch.no_grad():
        plain = net(x)
    assert torch.equal(plain, net(x).detach())


def test_chunks_hold_2_pow_19_bytes_of_the_products_operands_and_never_one_member_alone() -> None:
    """At the estimators' shape (640 samples, 64 wide) bfloat16 chunks are 6 members, float32's 3, and a lone
    last member joins the chunk before it, unless every chunk is one member."""
    x = torch.randn(7, 640, 16)
    weights = [torch.randn(7, 16, 64), torch.randn(7, 64, 64)]
    assert _chunks(x, [w.bfloat16() for w in weights]) == [slice(0, 7)]
    assert _chunks(x, weights) == [slice(0, 3), slice(3, 7)]
    assert _chunks(x[:6], weights) == [slice(0, 3), slice(3, 6)]
    assert _chunks(x[:1], weights) == [slice(0, 1)]
    wide = torch.randn(3, 2048, 16)  # one member fills a chunk: every member alone, stacked or not
    assert _chunks(wide, [w[:3] for w in weights]) == [slice(0, 1), slice(1, 2), slice(2, 3)]


@pytest.mark.parametrize(("products", "per_run"), [(torch.bfloat16, 6), (None, 6), (None, 4)])
def test_a_run_gets_the_same_numbers_in_any_chunk_of_the_estimators_shape(
    products: torch.dtype | None, per_run: int
) -> None:
    """The estimators of a coin2 run (3 or, with ensemble_size 2, 2 for each of 2 agents) get bit for bit the
    outputs and gradients they get alone, whichever chunk they share with other runs' (a lone member's product
    would round differently)."""
    torch.manual_seed(0)
    runs = 3
    net = StackedMLP(per_run * runs, 16, (64, 64), 1, products=products)
    x = torch.randn(per_run * runs, 640, 16)
    stacked_out = net(x)
    stacked_out.square().sum().backward()
    for r in range(runs):
        run = slice(r * per_run, (r + 1) * per_run)
        alone = StackedMLP(per_run, 16, (64, 64), 1, products=products)
        with torch.no_grad():
            for mine, stacked in zip(alone.parameters(), net.parameters(), strict=True):
                mine.copy_(stacked[run])
        out = alone(x[run])
        assert torch.equal(out, stacked_out[run])
        out.square().sum().backward()
        for mine, stacked in zip(alone.parameters(), net.parameters(), strict=True):
            assert torch.equal(mine.grad, stacked.grad[run])
