"""ppdac's Adam takes the same steps as torch.optim.Adam."""

import torch

from ppdac_core.optim import Adam


def test_matches_torch_adam_over_several_steps() -> None:
    torch.manual_seed(0)
    ours = [torch.nn.Parameter(torch.randn(3, 4)), torch.nn.Parameter(torch.randn(4))]
    theirs = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    mine, reference = Adam(ours, lr=3e-3, eps=1e-4), torch.optim.Adam(theirs, lr=3e-3, eps=1e-4)
    for step in range(6):
        for params, opt in ((ours, mine), (theirs, reference)):
            opt.zero_grad()
            ((params[0] ** 2).sum() * (step + 1) + params[1].sin().sum()).backward()
            opt.step()
    for a, b in zip(ours, theirs):
        assert torch.allclose(a, b, atol=1e-6)


def test_state_round_trip_continues_identically() -> None:
    p = torch.nn.Parameter(torch.ones(5))
    opt = Adam([p], lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        (p * torch.arange(5.0)).sum().backward()
        opt.step()
    q = torch.nn.Parameter(p.detach().clone())
    copy = Adam([q], lr=0.1)
    copy.load_state_dict(opt.state_dict())
    for params, o in (([p], opt), ([q], copy)):
        o.zero_grad()
        (params[0] ** 3).sum().backward()
        o.step()
    assert torch.equal(p, q)
