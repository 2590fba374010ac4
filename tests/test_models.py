"""Every policy shipped in models/ loads from a fresh clone, matches its manifest hash, and
controls its own problem (finite closed-loop costs from states of its box)."""
import hashlib
import json
import os

import numpy as np
import pytest
import torch

from learner.evaluation import EvalConfig, closed_loop_costs, policy_controller
from learner.policy import Policy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.path.join(ROOT, "models")
MANIFEST = json.load(open(os.path.join(MODELS, "manifest.json"))) if os.path.isfile(
    os.path.join(MODELS, "manifest.json")) else {}


def test_every_shipped_file_is_in_the_manifest():
    files = sorted(f for f in os.listdir(MODELS) if f.endswith(".pt"))
    assert files, "no shipped policies"
    assert files == sorted(e["file"] for e in MANIFEST.values())


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_shipped_policy(name):
    e = MANIFEST[name]
    path = os.path.join(MODELS, e["file"])
    assert hashlib.sha256(open(path, "rb").read()).hexdigest() == e["sha256"]
    assert e["command"].split()[0] in ("oclearn", "ocfactory", "python")
    pi = Policy.load(path, dtype=torch.float64)
    assert pi.problem_desc == e["problem"]
    prob = pi.make_problem()
    x0 = prob.sample_x0(4, 0)
    J = closed_loop_costs(prob, policy_controller(pi), x0, 0.0, config=EvalConfig(rtol=1e-6, atol=1e-6))
    assert np.all(np.isfinite(J)) and np.all(J > 0)
    if "test" in e:
        assert e["test"]["mean"] >= 1 - 1e-6 and e["test"]["max"] >= e["test"]["mean"]
