"""n-step returns and advantage normalisation on tiny hand-computed rollouts."""

import numpy as np
import pytest
import torch

from ppdac_core.maths.rollout import (
    RolloutBuffer, bootstrap_values, member_major, normalise, nstep_returns, time_major,
)

GAMMA = 0.5
REWARDS = torch.tensor([1.0, 2.0, 3.0]).view(3, 1, 1)
NEXT_VALUES = torch.tensor([10.0, 20.0, 30.0]).view(3, 1, 1)


def flags(*steps: int) -> torch.Tensor:
    out = torch.zeros(3, 1, dtype=torch.bool)
    out[list(steps)] = True
    return out


def returns(terminated: torch.Tensor, truncated: torch.Tensor) -> list[float]:
    return nstep_returns(REWARDS, NEXT_VALUES, terminated, truncated, GAMMA).flatten().tolist()


def test_bootstraps_at_rollout_end_only_when_nothing_ends() -> None:
    # Y2 = 3 + .5*30 = 18, Y1 = 2 + .5*18 = 11, Y0 = 1 + .5*11 = 6.5
    assert returns(flags(), flags()) == [6.5, 11.0, 18.0]


def test_truncation_bootstraps_from_the_final_observation() -> None:
    # truncated at t=0: Y0 = 1 + .5 * V(final obs of step 0) = 1 + 5
    assert returns(flags(), flags(0)) == [6.0, 11.0, 18.0]


def test_termination_does_not_bootstrap() -> None:
    # terminated at t=1: Y1 = 2, Y0 = 1 + .5*2 = 2
    assert returns(flags(1), flags()) == [2.0, 2.0, 18.0]


def test_termination_at_the_last_step_ignores_the_rollout_end_bootstrap() -> None:
    # Y2 = 3, Y1 = 2 + 1.5, Y0 = 1 + .5*3.5
    assert returns(flags(2), flags()) == [2.75, 3.5, 3.0]


def test_envs_and_agents_are_independent() -> None:
    rewards = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0], [0.0, 0.0]]])  # (T=2, B=2, N=2)
    next_values = torch.full((2, 2, 2), 4.0)
    terminated = torch.tensor([[False, True], [False, False]])
    truncated = torch.zeros(2, 2, dtype=torch.bool)
    out = nstep_returns(rewards, next_values, terminated, truncated, GAMMA)
    # env 0: Y1 = r1 + .5*4, Y0 = r0 + .5*Y1; env 1 terminated at t=0: Y0 = r0
    assert out[:, 0].tolist() == [[1 + 0.5 * 3, 0 + 0.5 * 3], [3.0, 3.0]]
    assert out[0, 1].tolist() == [0.0, 1.0]
    assert out[1, 1].tolist() == [2.0, 2.0]


def test_normalise_gives_zero_mean_unit_std_per_agent() -> None:
    x = torch.tensor([[[1.0, 10.0]], [[3.0, 30.0]]])  # (T=2, B=1, N=2)
    out = normalise(x)
    assert out[:, 0, 0].tolist() == pytest.approx([-0.70710678, 0.70710678], abs=1e-6)
    assert out[:, 0, 1].tolist() == pytest.approx([-0.70710678, 0.70710678], abs=1e-6)


def test_member_major_round_trip() -> None:
    x = torch.arange(2 * 3 * 4 * 5).view(2, 3, 4, 5)
    members = member_major(x)
    assert members.shape == (4, 6, 5)
    assert torch.equal(members[2, 3 * 1 + 1], x[1, 1, 2])
    assert torch.equal(time_major(members, 2, 3), x)


def test_double_precision_rollouts_keep_double_precision_discounts() -> None:
    """A float64 rollout gets γ^k in float64: with γ = 0.99, γ^2 in float32 differs from it by 2e-8."""
    gamma = 0.99
    rewards = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).view(3, 1, 1)
    out = nstep_returns(rewards, torch.zeros_like(rewards), flags(2), flags(), gamma)
    assert out.dtype == torch.float64
    assert out.flatten().tolist() == [gamma**2, gamma, 1.0]


def test_normalise_keeps_the_signs_of_a_nearly_constant_member() -> None:
    """The 1e-8 is added to the std: a member whose advantages barely vary (std 7e-10) keeps their signs, each
    far below 1, where subtracting it would flip them."""
    signs = normalise(torch.tensor([[[0.0]], [[1e-9]]]))[:, 0, 0]  # (T=2, B=1, N=1)
    assert signs[0] < 0 < signs[1] and signs.abs().max() < 0.1


def collected(truncated_at: list[tuple[int, int]], terminated_at: list[tuple[int, int]] = ()) -> RolloutBuffer:
    """A buffer of 5 steps of 3 copies for 2 members, distinct next observations, episodes ended where asked."""
    buf = RolloutBuffer(5, 3, 2, 4)
    buf.next_obs[:] = np.arange(buf.next_obs.size, dtype=np.float32).reshape(buf.next_obs.shape) / 7
    buf.rewards[:] = np.arange(buf.rewards.size, dtype=np.float32).reshape(buf.rewards.shape) % 3
    for t, b in truncated_at:
        buf.truncated[t, b] = True
    for t, b in terminated_at:
        buf.terminated[t, b] = True
    return buf


@pytest.mark.parametrize(
    ("truncated_at", "inside"), [([], False), ([(4, 1)], False), ([(3, 0)], True), ([(2, 0)], True), ([(0, 2), (4, 0)], True)]
)
def test_a_collected_rollout_says_whether_an_episode_was_truncated_before_its_last_step(
    truncated_at: list[tuple[int, int]], inside: bool
) -> None:
    """Only truncations before the last step need next values inside the rollout; one at the last step is the
    rollout's own bootstrap. A rollout made by hand keeps the safe default."""
    rollout = collected(truncated_at).rollout()
    assert rollout.truncated_inside is inside
    assert rollout.to(torch.device("cpu")).truncated_inside is inside
    by_hand = type(rollout)(**{name: getattr(rollout, name) for name in ("obs", "actions", "rewards", "next_obs",
                                                                       "terminated", "truncated", "ids")})
    assert by_hand.truncated_inside is True


@pytest.mark.parametrize("truncated_at", [[], [(4, 1)], [(2, 0)], [(0, 2), (3, 1), (4, 0)]])
def test_values_only_where_targets_bootstrap_give_the_targets_of_values_everywhere(
    truncated_at: list[tuple[int, int]]
) -> None:
    """With no truncation inside, only the last step's observations go through the network, and every target is
    what values of every next observation give; with one inside, every step's do."""
    rollout = collected(truncated_at, terminated_at=[(1, 2)]).rollout()
    seen: list[int] = []

    def values_of(obs: torch.Tensor) -> torch.Tensor:
        seen.append(obs.shape[0])
        return obs.sum(-1) - 3.0

    everywhere = values_of(rollout.next_obs)
    seen.clear()
    partial = bootstrap_values(values_of, rollout)
    assert seen == ([1, 4] if rollout.truncated_inside else [1])
    args = (rollout.terminated, rollout.truncated, 0.9)
    assert torch.equal(nstep_returns(rollout.rewards, partial, *args), nstep_returns(rollout.rewards, everywhere, *args))
    assert torch.equal(partial[-1], everywhere[-1])
    if not rollout.truncated_inside:
        assert not partial[:-1].any()
