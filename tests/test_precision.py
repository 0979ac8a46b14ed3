"""The opt-in bfloat16 products of PPDAC's reward estimators (`estimator_precision`) against float32."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from ppdac_core.config import Experiments
from ppdac_core.maths.nets import StackedMLP, _chunks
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
    net = StackedMLP(per_run * runs, 16, (64, 64), 1, out_activation=nn.Tanh(), products=products)
    x = torch.randn(per_run * runs, 640, 16)
    stacked_out = net(x)
    stacked_out.square().sum().backward()
    for r in range(runs):
        run = slice(r * per_run, (r + 1) * per_run)
        alone = StackedMLP(per_run, 16, (64, 64), 1, out_activation=nn.Tanh(), products=products)
        with torch.no_grad():
            for mine, stacked in zip(alone.parameters(), net.parameters(), strict=True):
                mine.copy_(stacked[run])
        out = alone(x[run])
        assert torch.equal(out, stacked_out[run])
        out.square().sum().backward()
        for mine, stacked in zip(alone.parameters(), net.parameters(), strict=True):
            assert torch.equal(mine.grad, stacked.grad[run])
