"""A black-box audit of PPDAC's answering path: does an agent's answer leak more than the ε it claims?

Two neighbouring private datasets of one agent differ only in its rewards on
one pair of trajectories, so that its truthful answer to the query "which of
the two was better?" is 0 under one and 1 under the other. The audit asks the
query many times of a real PPDAC agent holding each dataset, exactly as a run
does (`PPDAC.rank`: the score from the agent's own data, then randomized
response), and bounds from the observed answer frequencies how far apart the
two answer distributions can be. With Clopper–Pearson intervals (Bonferroni
over all of them), ln(lower P(o | D) / upper P(o | D')) for the most telling
answer o is a lower confidence bound on the ε the mechanism really has; a
bound above the claimed ε = ln((3 − 2ζ)/ζ) proves the claim false.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from envs import make_vec_env
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.config import Experiments
from ppdac_core.maths.privacy import ANSWERS, epsilon
from ppdac_core.running.trainer import build_algorithm

CHUNK = 4096
"""Queries asked in one batch."""


@dataclass(frozen=True)
class AuditResult:
    zeta: float
    samples: int
    confidence: float
    counts: dict[str, tuple[int, int]]
    """Per answer: how often it came under D and under D'."""
    lower_bound: float
    """Lower confidence bound on the mechanism's ε."""
    claimed: float

    @property
    def violated(self) -> bool:
        return self.lower_bound > self.claimed


def answers_under(algo: PPDAC, first_better: bool, samples: int) -> np.ndarray:
    """Agent 0's answers to `samples` copies of one query, its rewards making the first trajectory better (or not)."""
    m = algo.params[0].trajectory_length
    ids = torch.arange(2 * m).view(2, m)
    history = algo.history
    history.obs.zero_()
    history.rewards.zero_()
    history.rewards[0, ids[0 if first_better else 1]] = 1.0  # only agent 0's private rewards differ
    out = []
    for start in range(0, samples, CHUNK):
        size = min(CHUNK, samples - start)
        pairs = ids.expand(algo.members, size, 2, m)
        answers, _ = algo.rank(pairs)
        out.append(answers[0].cpu().numpy())
    return np.concatenate(out)


def clopper_pearson(k: int, n: int, alpha: float) -> tuple[float, float]:
    """One-sided bounds, each holding with probability 1 − alpha, on a binomial proportion seen k times in n."""
    from scipy.stats import beta

    low = 0.0 if k == 0 else float(beta.ppf(alpha, k, n - k + 1))
    high = 1.0 if k == n else float(beta.ppf(1 - alpha, k + 1, n - k))
    return low, high


def audit(experiments: Experiments, zeta: float, samples: int, confidence: float, seed: int = 0) -> AuditResult:
    """Collect `samples` answers under each dataset and bound the mechanism's ε from below."""
    config = experiments.resolve("ppdac", "coin2", {"zeta": zeta, "seed": seed})
    env = make_vec_env(config.env, 1)
    algo = build_algorithm([config], env.obs_dim, env.num_actions, env.num_agents)
    assert isinstance(algo, PPDAC)
    first, second = answers_under(algo, True, samples), answers_under(algo, False, samples)
    alpha = (1 - confidence) / (4 * len(ANSWERS))  # Bonferroni: a lower and an upper bound per answer and dataset
    counts, best = {}, -math.inf
    for answer in ANSWERS:
        k_first, k_second = int((first == answer).sum()), int((second == answer).sum())
        counts[f"{answer:g}"] = (k_first, k_second)
        first_low, first_high = clopper_pearson(k_first, samples, alpha)
        second_low, second_high = clopper_pearson(k_second, samples, alpha)
        for low, high in ((first_low, second_high), (second_low, first_high)):
            if low > 0:
                best = max(best, math.log(low / high))
    return AuditResult(zeta, samples, confidence, counts, max(best, 0.0), epsilon(zeta))
