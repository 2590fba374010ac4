"""Copy a trained policy into ``models/`` and record it in ``models/manifest.json``.

    python -m benchmarks.ship_model NAME --policy RUN/adaptive/final.pt --fit-json RUN/fit.json \
        --command "oclearn fit -p examples.cartpole:CartPole --out RUN --jobs 2"
    python -m benchmarks.ship_model NAME --policy P.pt --eval-report EVAL/report.json --command "..."

The manifest entry holds the command that made the policy, its sha256, the software versions
recorded in the checkpoint, the problem it was trained for, and (with ``--fit-json``) the
test-set figures and seeds of that run; with ``--eval-report`` the figures of an ``oclearn evaluate``
run of the policy. ``tests/test_models.py`` checks every entry.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import sys

import torch

from benchmarks.report import ROOT
from factory.common.files import sha256_of as sha256
from learner.model.policy import Policy

MODELS = os.path.join(ROOT, "models")


def _relative(obj, run: str):
    """``obj`` with every string that starts with the folder ``run`` rewritten as RUN/..."""
    if isinstance(obj, dict):
        return {k: _relative(v, run) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_relative(v, run) for v in obj)
    if isinstance(obj, str) and (obj == run or obj.startswith(run + os.sep)):
        return "RUN" + obj[len(run):]
    return obj


def ship(name: str, policy: str, command: str, note: str = "", extra: dict | None = None,
         run: str | None = None, models: str = MODELS) -> dict:
    """Copy ``policy`` to MODELS/NAME.pt (without its resume state), or a PPO model (``.zip``
    from ``oclearn ppo``) to MODELS/NAME.zip, and record it in MODELS/manifest.json.

    command: the command that made it.  extra: more manifest fields (seeds, test figures ...).
    run: the run folder whose paths inside the checkpoint's history are written as RUN/...
    (default: two folders above the policy).  models: the folder (default models/).  Returns
    the manifest entry.
    """
    if not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"bad model name {name!r} (letters, digits, - and _)")
    if policy.endswith(".zip"):
        entry = _ship_ppo(name, policy, command, note, extra, models)
    else:
        entry = _ship_policy(name, policy, command, note, extra, run, models)
    path = os.path.join(models, "manifest.json")
    manifest = json.load(open(path)) if os.path.isfile(path) else {}
    manifest[name] = entry
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(dict(sorted(manifest.items())), fh, indent=1, default=str)
        fh.write("\n")
    os.replace(tmp, path)
    return entry


def _ship_policy(name, policy, command, note, extra, run, models) -> dict:
    pi = Policy.load(policy)  # a loadable policy, or an error before anything is copied
    os.makedirs(models, exist_ok=True)
    dst = os.path.join(models, name + ".pt")
    # the checkpoint's training history names its data files: written relative to the run
    # folder (RUN/adaptive/final.pt -> RUN), so that no path of the training machine ships
    run = os.path.abspath(run) if run else os.path.dirname(os.path.dirname(os.path.abspath(policy)))
    ck = torch.load(policy, map_location="cpu", weights_only=True)
    ck["history"] = _relative(ck.get("history"), run)
    ck.pop("train_state", None)  # optimiser moments and RNG states: for resuming a run, not for using it
    tmp_pt = dst + ".tmp"
    torch.save(ck, tmp_pt)
    os.replace(tmp_pt, dst)
    return {"file": name + ".pt", "sha256": sha256(dst), "command": command, "problem": pi.problem_desc,
            "versions": getattr(pi, "versions", None), "note": note, **(extra or {})}


def _ship_ppo(name, model, command, note, extra, models) -> dict:
    """A PPO model (stable-baselines3 zip from ``oclearn ppo``), copied as it is."""
    from learner.rl.ppo import load_model  # the rl extra

    meta = load_model(model).ocfactory_meta  # a loadable ocfactory PPO model, or an error first
    os.makedirs(models, exist_ok=True)
    dst = os.path.join(models, name + ".zip")
    shutil.copyfile(model, dst + ".tmp")
    os.replace(dst + ".tmp", dst)
    return {"file": name + ".zip", "kind": "ppo", "sha256": sha256(dst), "command": command,
            "problem": meta["problem"], "versions": meta.get("versions"), "note": note, **(extra or {})}


def _json(path: str) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e})") from None


def _figures(report: str, label: str | None) -> dict:
    """Manifest fields from an ``oclearn evaluate`` report.json: the noise-free figures of one controller."""
    rep = _json(report)
    rows = [r for r in rep["results"] if float(r.get("sigma", 0.0)) == 0.0 and (label is None or r["controller"] == label)]
    if len(rows) != 1:
        raise ValueError(f"--eval-report {report}: {len(rows)} noise-free results"
                         f"{' labelled ' + repr(label) if label else ''} (want one; pass --label)")
    return dict(test={k: rows[0]["stats"].get(k) for k in ("n", "mean", "max", "median", "n_inf")},
                evaluation=rep["meta"].get("command"))


def _fit_figures(fit_json: str) -> dict:
    """Manifest fields from an ``oclearn fit`` run's fit.json: seeds, test figures, sweep, CPU."""
    fit = _json(fit_json)
    cfg = fit.get("config", {})
    return dict(seeds={k: cfg.get(k) for k in ("seed", "test_seed", "sweep_seed")},
                test={k: fit["results"]["fit"].get(k) for k in ("n", "mean", "max", "median", "n_inf")},
                sweep=fit.get("sweep"), reference=fit.get("reference", {}).get("note"),
                cpu_seconds=fit.get("cpu_seconds_this_run"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name", help="file stem under models/ (letters, digits, - and _)")
    ap.add_argument("--policy", required=True)
    ap.add_argument("--command", required=True, help="the command that made the policy")
    ap.add_argument("--fit-json", help="fit.json of the run: test-set figures and seeds")
    ap.add_argument("--eval-report", help="report.json of an `oclearn evaluate` run of this policy: its test figures")
    ap.add_argument("--label", help="the policy's label in --eval-report (default: its only controller)")
    ap.add_argument("--note", default="")
    ap.add_argument("--models", default=MODELS, help="folder of the shipped policies and manifest.json")
    a = ap.parse_args()
    if a.eval_report and a.fit_json:
        sys.exit("error: --eval-report and --fit-json both give test figures: pass one")
    try:
        extra = _figures(a.eval_report, a.label) if a.eval_report else _fit_figures(a.fit_json) if a.fit_json else {}
        entry = ship(a.name, a.policy, a.command, a.note, extra, models=a.models)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, pickle.UnpicklingError) as e:  # a missing or malformed file: one line
        sys.exit(f"error: {e if isinstance(e, ValueError) else f'{type(e).__name__}: {e}'}")
    print(f"{os.path.join(a.models, entry['file'])}: sha256 {entry['sha256'][:16]}...; manifest updated")


if __name__ == "__main__":
    main()
