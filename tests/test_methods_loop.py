"""Hand-driven Alg. 1 through the CLI for every method: collect, train, update Σ, collect, evaluate."""

import json
import re

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.methods import METHODS


def dipa(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output + result.stderr
    return result.stdout


@pytest.mark.parametrize("method", list(METHODS))
def test_two_iterations_by_hand(tmp_path, method):
    ds_dir = tmp_path / "ds"
    common = ["--dataset", ds_dir]
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 3, "--method", method, *common)
    dipa("train", "--iter", 1, "--seeds", 2, "--epochs", 5, "--patience", 5, *common)
    m = METHODS[method]
    if m.disturbance:
        out = dipa("update-disturbance", "--iter", 1, *common)
        assert out.startswith(f"Σ_2 ({m.sigma_mask} mask)")
        assert all(re.search(rf"^{re.escape(name)}\s", out, re.M) for name in ("delta.x", "delta.y", "delta.z"))
    else:
        result = CliRunner().invoke(cli, ["update-disturbance", "--iter", "1", "--dataset", str(ds_dir)])
        assert result.exit_code == 2 and "injects no disturbance" in result.stderr
    dipa("collect", "--task", "reach", "--iter", 2, "--episodes", 2, "--method", method, *common)
    dipa("train", "--iter", 2, "--seeds", 1, "--epochs", 5, "--patience", 5, *common)
    out = dipa("evaluate", "--iter", 2, "--test-episodes", 2, "--workers", 1, *common)
    assert out.startswith("success ")

    ds = DipaDataset.open(ds_dir)
    assert ds.iterations == [1, 2] and ds.method == method
    sigma2 = ds.sigma_history[1]
    if m.disturbance:
        assert sigma2["provenance"]["source"] == "estimate" and sigma2["provenance"]["mask"] == m.sigma_mask
        assert len(sigma2["provenance"]["policies"]) == 2
        assert np.any(np.asarray(sigma2["sigma"]) > 0)
        parts = np.add(sigma2["provenance"]["action_error_part"], sigma2["provenance"]["mode_error_part"])
        np.testing.assert_allclose(parts, sigma2["sigma"], rtol=1e-9)
        targets = sigma2["provenance"]["targets"]
        assert targets["recorded"] + targets["queried"] == sigma2["provenance"]["steps"]
        assert targets["fallback"] == 0  # the scripted operator answers every query
        estimator = sigma2["provenance"]["estimator"]
        assert [(d["name"], d["unit"]) for d in estimator["per_dimension"]] == \
            [("delta.x", "cm"), ("delta.y", "cm"), ("delta.z", "cm")]
        assert ("variants" in estimator) == m.sigma_uses_mode_policy
    else:
        assert not np.any(sigma2["sigma"]) and not any(e.disturbance.any() for e in ds.episodes())
    current = json.loads((ds_dir / "dipa/policies/iter-002/current.json").read_text())
    assert [s["seed"] for s in current["seeds"]] == [0]
    system = json.loads((ds_dir / "dipa/policies/iter-002" / current["set"] / "seed-0/system.json").read_text())
    networks = set(system["networks"])
    if not m.partial_automation:
        assert networks == {"action"}
    elif m.action_policy_per_mode:
        assert "mode" in networks and len(networks) == 1 + len(ds.manual_modes)
    else:
        assert networks == {"action", "mode"}
    assert system["training"]["iterations"] == [1, 2]
    assert not list(ds_dir.rglob("*.pt")) and not list(ds_dir.rglob("*.pkl"))
