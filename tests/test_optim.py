"""ppdac's Adam takes the same steps as torch.optim.Adam, on flat buffers that are the parameters."""

import pytest
import torch
from torch import nn

from ppdac_core.nets import StackedMLP
from ppdac_core.optim import Adam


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
    for a, b in zip([*ours, extra], [*theirs, extra_theirs]):
        assert torch.allclose(a, b, atol=1e-6)


def test_flat_buffers_are_the_parameters_and_their_gradients() -> None:
    """An in-place change of a parameter shows in the buffer, a backward pass lands in the gradient buffer."""
    torch.manual_seed(0)
    net = StackedMLP(2, 3, (4,), 2)
    opt = Adam([net], lr=0.1)
    group = opt.groups[0]
    assert group.data.shape == (2, 3 * 4 + 4 + 4 * 2 + 2)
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
    with pytest.raises(ValueError, match="another layout"):
        opt.load_state_dict(other.state_dict())
