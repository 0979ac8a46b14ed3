"""Plain re-computations of docs/algorithms.md, one agent and one sample at a time, for the pinned tests.

Nothing here calls the code under test: networks are evaluated from cloned
weights with explicit loops, returns by the backward recursion of docs/algorithms.md, and
every loss is written out per agent. The stacked, vectorised implementation
must agree with these to float precision, values and gradients.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ppdac_core.maths.nets import StackedLinear, StackedMLP
from ppdac_core.maths.rollout import Rollout


class PlainMLP:
    """One member of a StackedMLP as leaf tensors: (weight (in, out), bias (out,)) per layer."""

    def __init__(self, net: StackedMLP, member: int, tanh: bool = False) -> None:
        layers = [m for m in net.net if isinstance(m, StackedLinear)]
        self.layers = [
            (m.weight.detach()[member].clone().requires_grad_(), m.bias.detach()[member, 0].clone().requires_grad_())
            for m in layers
        ]
        self.tanh = tanh

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return torch.tanh(x) if self.tanh else x

    def params(self) -> list[torch.Tensor]:
        return [p for layer in self.layers for p in layer]


def members(net: StackedMLP, count: int, tanh: bool = False) -> list[PlainMLP]:
    return [PlainMLP(net, g, tanh) for g in range(count)]


def returns(
    rewards: Sequence[float], next_values: Sequence[float], terminated: Sequence[bool], truncated: Sequence[bool],
    gamma: float,
) -> list[torch.Tensor]:
    """Y_t backwards: r_t at a termination, r_t + γ V(next) at a truncation or the last step, else r_t + γ Y_{t+1}."""
    out: list[torch.Tensor] = [torch.tensor(0.0)] * len(rewards)
    for t in reversed(range(len(rewards))):
        if terminated[t]:
            out[t] = torch.as_tensor(rewards[t])
        elif truncated[t] or t == len(rewards) - 1:
            out[t] = rewards[t] + gamma * next_values[t]
        else:
            out[t] = rewards[t] + gamma * out[t + 1]
    return out


def normalised(x: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit (sample) standard deviation over every entry."""
    centred = x - x.mean()
    return centred / ((centred.pow(2).sum() / (x.numel() - 1)).sqrt() + 1e-8)


def random_rollout(
    steps: int, envs: int, members_: int, obs_dim: int, actions: int, seed: int, first_id: int = 0
) -> Rollout:
    """Normal observations and rewards, uniform actions, no episode ends; ids t * envs + b from `first_id`."""
    g = torch.Generator().manual_seed(seed)
    flags = torch.zeros(steps, envs, members_, dtype=torch.bool)
    return Rollout(
        obs=torch.randn(steps, envs, members_, obs_dim, generator=g),
        actions=torch.randint(0, actions, (steps, envs, members_), generator=g),
        rewards=torch.randn(steps, envs, members_, generator=g),
        next_obs=torch.randn(steps, envs, members_, obs_dim, generator=g),
        terminated=flags,
        truncated=flags.clone(),
        ids=torch.arange(steps * envs).view(steps, envs) + first_id,
    )


def critic_terms(
    critic: PlainMLP, rollout: Rollout, agent: int, rewards: torch.Tensor, gamma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """`critic` on `agent`'s experience: squared n-step errors (T, B) and normalised advantages (T, B)."""
    steps, envs = rewards.shape[:2]
    values = torch.stack([torch.stack([critic(rollout.obs[t, b, agent])[0] for b in range(envs)]) for t in range(steps)])
    per_env = []
    for b in range(envs):
        with torch.no_grad():
            next_values = [critic(rollout.next_obs[t, b, agent])[0] for t in range(steps)]
        per_env.append(torch.stack(returns(
            rewards[:, b].tolist(), next_values, rollout.terminated[:, b, agent].tolist(),
            rollout.truncated[:, b, agent].tolist(), gamma,
        )))
    targets = torch.stack(per_env, 1)
    return (targets - values).pow(2), normalised(targets - values.detach())


def log_policy(actor: PlainMLP, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log π(a|o) and entropy per sample for obs (T, B, D) and actions (T, B)."""
    logits = actor(obs)
    logp = logits - torch.logsumexp(logits, -1, keepdim=True)
    chosen = torch.stack([
        torch.stack([logp[t, b, actions[t, b]] for b in range(obs.shape[1])]) for t in range(obs.shape[0])
    ])
    return chosen, -(logp.exp() * logp).sum(-1)


def grads(loss: torch.Tensor, nets: Sequence[PlainMLP]) -> list[list[torch.Tensor]]:
    """d loss / d every member's parameters, per member."""
    flat = [p for net in nets for p in net.params()]
    found = torch.autograd.grad(loss, flat, allow_unused=True, retain_graph=True)
    found = [torch.zeros_like(p) if g is None else g for p, g in zip(flat, found, strict=True)]
    per = len(nets[0].params())
    return [list(found[i * per:(i + 1) * per]) for i in range(len(nets))]


def clipped(member_grads: list[list[torch.Tensor]], max_norm: float) -> list[list[torch.Tensor]]:
    """Each member's gradient clipped as torch.nn.utils.clip_grad_norm_ clips one network."""
    out = []
    for parts in member_grads:
        copies = [torch.nn.Parameter(torch.zeros_like(g)) for g in parts]
        for c, g in zip(copies, parts, strict=True):
            c.grad = g.clone()
        torch.nn.utils.clip_grad_norm_(copies, max_norm)
        out.append([c.grad for c in copies])
    return out


def stacked_grads(net: StackedMLP) -> list[list[torch.Tensor]]:
    """The gradient a StackedMLP holds, split per member, in PlainMLP's parameter order."""
    layers = [m for m in net.net if isinstance(m, StackedLinear)]
    return [
        [p for m in layers for p in (m.weight.grad[g], m.bias.grad[g, 0])]
        for g in range(net.members)
    ]


def assert_grads_close(actual: list[list[torch.Tensor]], expected: list[list[torch.Tensor]]) -> None:
    assert len(actual) == len(expected)
    for a_parts, e_parts in zip(actual, expected, strict=True):
        for a, e in zip(a_parts, e_parts, strict=True):
            assert torch.allclose(a, e, atol=1e-6, rtol=1e-4), (a - e).abs().max()
