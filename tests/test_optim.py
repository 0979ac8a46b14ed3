"""ppdac's Adam takes the same steps as torch.optim.Adam, on flat buffers that are the parameters."""

import pytest
import torch
from torch import nn

from ppdac_core.maths.nets import StackedMLP
from ppdac_core.maths.compiled import compiled_gradient, compiler_available
from ppdac_core.maths.optim import ROW_ALIGN, Adam


def test_matches_torch_adam_over_several_steps() -> None:
    torch.manual_seed(0)
    ours = [torch.nn.Parameter(torch.randn(3, 4)), torch.nn.Parameter(torch.randn(3))]
    theirs = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    extra = torch.nn.Parameter(torch.randn(2, 2, 2))
    extra_theirs = torch.nn.Parameter(extra.detach().clone())
    mine = Adam([nn.ParameterList(ours), nn.ParameterList([extra])], lr=3e-3, eps=1e-4)
    reference = torch.optim.Adam([*theirs, extra_theirs], lr=3e-3, eps=1e-4)
    for step in range(6):
        for params, e, opt in ((ours, extra, mine), (theirs, extra_theirs, reference)):
            opt.zero_grad()
            ((params[0] ** 2).sum() * (step + 1) + params[1].sin().sum() + (e**3).sum()).backward()
            opt.step()
    for a, b in zip([*ours, extra], [*theirs, extra_theirs], strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_flat_buffers_are_the_parameters_and_their_gradients() -> None:
    """An in-place change of a parameter shows in the buffer, a backward pass lands in the gradient buffer."""
    torch.manual_seed(0)
    net = StackedMLP(2, 3, (4,), 2)
    opt = Adam([net], lr=0.1)
    group = opt.groups[0]
    assert group.data.shape == (2, ROW_ALIGN)  # 3 * 4 + 4 + 4 * 2 + 2 = 26 parameters, then zeros
    with torch.no_grad():
        net.net[0].bias[1, 0, 2] = 7.0
    assert group.data[1, 12 + 2] == 7.0
    opt.zero_grad()
    net(torch.randn(2, 5, 3))[0].sum().backward()
    assert torch.count_nonzero(group.grad[0]) > 0 and torch.count_nonzero(group.grad[1]) == 0
    net.zero_grad()
    opt.zero_grad()
    net(torch.randn(2, 5, 3)).sum().backward()
    assert torch.count_nonzero(group.grad[1]) > 0


def test_state_round_trip_continues_identically() -> None:
    p = torch.nn.Parameter(torch.ones(5))
    opt = Adam([nn.ParameterList([p])], lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        (p * torch.arange(5.0)).sum().backward()
        opt.step()
    q = torch.nn.Parameter(p.detach().clone())
    copy = Adam([nn.ParameterList([q])], lr=0.1)
    copy.load_state_dict(opt.state_dict())
    for params, o in (([p], opt), ([q], copy)):
        o.zero_grad()
        (params[0] ** 3).sum().backward()
        o.step()
    assert torch.equal(p, q)


def test_state_of_another_layout_is_refused() -> None:
    opt = Adam([nn.ParameterList([nn.Parameter(torch.ones(5))])], lr=0.1)
    other = Adam([nn.ParameterList([nn.Parameter(torch.ones(4))])], lr=0.1)
    with pytest.raises(ValueError, match="^optimizer state of another layout$"):
        opt.load_state_dict(other.state_dict())


def test_per_member_clipping_is_torch_clip_grad_norm_of_each_member_alone() -> None:
    """A member above the limit is scaled as torch scales it, one below it is untouched (never scaled up),
    and one exactly at it still gets torch's factor max_norm / (norm + 1e-6), just under 1.

    The norms agree with torch's to rounding only: torch takes the norm of the per-tensor norms."""
    torch.manual_seed(0)
    net = StackedMLP(3, 3, (4,), 2)
    opt = Adam([net], lr=0.1)
    opt.zero_grad()
    (net(torch.randn(3, 6, 3)) * torch.tensor([30.0, 0.01, 1.0]).view(3, 1, 1)).sum().backward()
    group = opt.groups[0]
    group.grad[2] *= 0.5 / torch.linalg.vector_norm(group.grad[2])
    members = []
    for g in range(3):
        alone = [nn.Parameter(p.detach()[g].clone()) for p in net.parameters()]
        for a, p in zip(alone, net.parameters(), strict=True):
            a.grad = p.grad[g].clone()
        members.append((alone, torch.nn.utils.clip_grad_norm_(alone, 0.5)))
    before = group.grad.clone()
    norms = opt.clip_per_member(0.5)[0]
    assert norms[0] > 0.5 > norms[1] and torch.isclose(norms[2], torch.tensor(0.5))
    assert torch.equal(group.grad[1], before[1])
    assert torch.allclose(group.grad[2], before[2] * (0.5 / (0.5 + 1e-6)), rtol=5e-7, atol=0)
    assert not torch.equal(group.grad[2], before[2])
    for g, (alone, norm) in enumerate(members):
        assert torch.allclose(norms[g], norm, rtol=1e-6, atol=0)
        flat = torch.cat([a.grad.reshape(-1) for a in alone])
        assert torch.allclose(group.grad[g, :len(flat)], flat, rtol=1e-6, atol=0)


def test_rows_are_padded_with_zeros_that_adam_never_moves() -> None:
    """Each member's row ends in zeros up to a multiple of ROW_ALIGN, so no parameter meets the fused kernel's
    scalar tail in one stack and its vector loop in another; the zeros get no gradient and no step."""
    torch.manual_seed(0)
    net = StackedMLP(3, 3, (4,), 2)
    opt = Adam([net], lr=0.1)
    group = opt.groups[0]
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(3, 5, 3)).pow(2).sum().backward()
        opt.step()
    assert group.data.shape[1] % ROW_ALIGN == 0
    assert torch.count_nonzero(group.data[:, 26:]) == 0 and torch.count_nonzero(opt.exp_avg_sq[0][:, 26:]) == 0
    assert torch.count_nonzero(opt.exp_avg_sq[0][:, :26]) > 0


def test_moments_saved_before_the_padding_load_into_the_rows_leading_columns() -> None:
    net = StackedMLP(2, 3, (4,), 2)
    opt = Adam([net], lr=0.1)
    saved = {"steps": 4, "exp_avg": [torch.full((2, 26), 0.5)], "exp_avg_sq": [torch.full((2, 26), 2.0)]}
    opt.load_state_dict(saved)
    assert opt.steps == 4
    assert torch.equal(opt.exp_avg[0][:, :26], saved["exp_avg"][0]) and torch.count_nonzero(opt.exp_avg[0][:, 26:]) == 0
    with pytest.raises(ValueError, match="another layout"):
        opt.load_state_dict({"steps": 1, "exp_avg": [torch.ones(2, 25)], "exp_avg_sq": [torch.ones(2, 25)]})


def _two_networks() -> tuple[StackedMLP, StackedMLP, Adam, torch.Tensor]:
    torch.manual_seed(0)
    first, second = StackedMLP(3, 3, (4,), 2), StackedMLP(3, 2, (), 1)
    return first, second, Adam([first, second], lr=0.1), torch.randn(3, 5, 3)


def _objective(first: StackedMLP, second: StackedMLP, x: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Member 0's gradient is far above the clip, member 1's far below; aux is a detached value."""
    out = second(first(x)) * scale.view(3, 1, 1)
    return out.pow(2).sum(), {"mean": out.detach().mean((1, 2))}


def test_gradient_writes_autograds_gradient_clipped_per_member_and_returns_the_aux() -> None:
    first, second, opt, x = _two_networks()
    scale = torch.tensor([30.0, 0.01, 1.0])
    reference = [(p.detach().clone().requires_grad_()) for net in (first, second) for p in net.parameters()]
    aux = opt.gradient(lambda x_: _objective(first, second, x_, scale), 0.5, x)
    w1, b1, w2, b2, w3, b3 = reference
    out = (torch.relu(x @ w1 + b1) @ w2 + b2) @ w3 + b3
    (out * scale.view(3, 1, 1)).pow(2).sum().backward()
    for group, params in zip(opt.groups, (reference[:4], reference[4:]), strict=True):
        raw = torch.cat([p.grad.reshape(3, -1) for p in params], 1)
        factor = (0.5 / (raw.norm(dim=1) + 1e-6)).clamp(max=1.0)
        assert factor[0] < 0.01 and factor[1] == 1.0
        assert torch.allclose(group.grad[:, :raw.shape[1]], raw * factor[:, None], rtol=1e-5, atol=1e-8)
        assert not group.grad[:, raw.shape[1]:].any()  # the padding
    assert torch.allclose(aux["mean"], (out * scale.view(3, 1, 1)).detach().mean((1, 2)))


@pytest.mark.skipif(not compiler_available(), reason="torch.compile finds no C++ compiler here")
def test_the_compiled_gradient_is_the_plain_one_in_one_frame() -> None:
    """Over two steps, so that the second call sees the first step's parameters, not values traced at the first."""
    first, second, opt, x = _two_networks()
    twin_first, twin_second, twin, _ = _two_networks()
    scale = torch.tensor([30.0, 0.01, 1.0])
    fast = compiled_gradient(lambda x_: _objective(twin_first, twin_second, x_, scale), twin, 0.5)
    for _ in range(2):
        aux = opt.gradient(lambda x_: _objective(first, second, x_, scale), 0.5, x)
        fast_aux = fast(x)
        for group, twin_group in zip(opt.groups, twin.groups, strict=True):
            assert torch.allclose(twin_group.grad, group.grad, rtol=1e-5, atol=1e-8)
        assert torch.allclose(fast_aux["mean"], aux["mean"], rtol=1e-6)
        opt.step()
        twin.step()
    assert not torch.equal(twin.groups[0].data, _two_networks()[2].groups[0].data)
