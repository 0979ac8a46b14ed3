"""The opt-in bfloat16 products of PPDAC's reward estimators (`estimator_precision`) against float32."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch

from ppdac_core.config import Experiments
from ppdac_core.maths.nets import StackedMLP
from ppdac_core.maths.stats import permutation_p_value
from ppdac_core.records.storage import Database
from ppdac_core.running.group import train_group
from ppdac_core.running.resources import emulated_bfloat16
from ppdac_cli.main import app
from tests.conftest import runner


def layers_by_autograd(net: StackedMLP, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The same stacked MLP by autograd through plain layers whose products alone take `dtype`."""
    h = x
    for i, layer in enumerate(net.linears):
        h = torch.bmm(h.to(dtype), layer.weight.to(dtype)).float() + layer.bias
        if i < len(net.linears) - 1:
            h = torch.relu(h)
    return h


def test_bfloat16_products_round_only_the_products_forward_and_backward() -> None:
    """Outputs and every gradient equal autograd through layers that cast only the products' operands, and
    stay float32; they differ from float32's products (the path is not silently float32) by bfloat16's rounding."""
    torch.manual_seed(0)
    net = StackedMLP(3, 6, (16, 16), 1, products=torch.bfloat16)
    with torch.no_grad():
        for layer in net.linears:  # biases start at zero, where a lost bias would not show
            layer.bias.normal_(0, 0.5)
    x = torch.randn(3, 40, 6)
    out = net(x)
    out.square().sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    reference = layers_by_autograd(net, x, torch.bfloat16)
    reference.square().sum().backward()
    assert out.dtype == torch.float32 and all(g.dtype == torch.float32 for g in grads)
    assert torch.allclose(out, reference, rtol=1e-5, atol=1e-6)
    for got, want in zip(grads, (p.grad for p in net.parameters()), strict=True):
        assert torch.allclose(got, want, rtol=2e-2, atol=1e-3)
    exact = layers_by_autograd(net, x, torch.float32)
    assert not torch.equal(out, exact)
    assert torch.allclose(out, exact, rtol=3e-2, atol=3e-2)
    with torch.no_grad():
        assert torch.allclose(net(x), out, rtol=1e-5, atol=1e-6)


def test_float32_products_are_the_default_and_leave_the_stored_configuration_as_it_was(experiments: Experiments) -> None:
    default = experiments.resolve("ppdac", "coin2", {})
    low = experiments.resolve("ppdac", "coin2", {"estimator_precision": "bfloat16"})
    assert "estimator_precision" not in default.to_json()
    assert json.loads(low.to_json())["params"]["estimator_precision"] == "bfloat16"


@pytest.mark.slow
def test_bfloat16_estimators_learn_as_float32_ones_do_on_a_short_coin2_run(experiments: Experiments, tmp_path: Path) -> None:
    """4 seeds of each, 20,000 steps: the estimators' loss falls from about 1.35 to 0.75 under both, and their
    seed means agree at every evaluation; the returns are indistinguishable by an exact permutation test."""
    curves = {}
    for precision in ("float32", "bfloat16"):
        configs = [experiments.resolve("ppdac", "coin2", {"steps": 20_000, "eval_every": 4_000, "seed": seed,
                                                          "estimator_precision": precision}) for seed in (1, 2, 3, 4)]
        path = tmp_path / f"{precision}.db"
        train_group(configs, Database(f"sqlite:///{path}"))
        with sqlite3.connect(path) as raw:
            rows = raw.execute("select mean_return, diagnostics from evaluations order by run_id, step").fetchall()
        returns = np.array([r[0] for r in rows]).reshape(4, 5)
        losses = np.array([json.loads(r[1])["estimator_loss"] for r in rows]).reshape(4, 5)
        curves[precision] = returns, losses
    (returns32, losses32), (returns16, losses16) = curves["float32"], curves["bfloat16"]
    for losses in (losses32, losses16):
        assert losses[:, -1].mean() < losses[:, 0].mean() - 0.4
    assert not np.array_equal(losses16, losses32)  # the runs did multiply in bfloat16
    assert np.abs(losses16.mean(0) - losses32.mean(0)).max() < 0.02
    scores32, scores16 = returns32.mean(1), returns16.mean(1)
    assert permutation_p_value(scores16, scores32)[0] > 0.025 and permutation_p_value(scores32, scores16)[0] > 0.025


def test_bfloat16_on_a_cpu_without_it_is_warned_of_where_asked(experiments: Experiments) -> None:
    low, exact = (experiments.resolve("ppdac", "coin2", {"estimator_precision": p}) for p in ("bfloat16", "float32"))
    assert "emulated, far slower than float32" in emulated_bfloat16([exact, low], "cpu", {"avx2", "fma"})
    for configs, device, flags in (([low], "cpu", {"avx2", "avx512_bf16"}), ([low], "cpu", {"amx_bf16"}),
                                   ([exact], "cpu", {"avx2"}), ([low], "cuda", {"avx2"})):
        assert emulated_bfloat16(configs, device, flags) is None


def test_run_warns_on_a_cpu_without_bfloat16_and_trains_all_the_same(db_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import ppdac_core.running.resources as resources

    monkeypatch.setattr(resources, "cpu_flags", lambda: {"avx2", "fma"})
    args = ["run", "--algo", "ppdac", "--env", "coin2", "--steps", "2000", "--eval-every", "1000", "--set", "estimator_precision=bfloat16",
            "--db", db_url]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "warning: estimator_precision = \"bfloat16\" on a CPU without native bfloat16" in " ".join(result.output.split())
