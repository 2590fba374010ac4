"""Settings declared once (factory.common.settings): bounds, declarations, the generic check and
its one-line messages, the texts of help and docs; every settings dataclass fully declared."""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, fields

import numpy as np
import pytest

from factory.common.settings import (REQUIRED, Bounds, check, check_value, declared, default_text, setting,
                                     type_text, value_text)


@dataclass
class Demo:
    """A settings dataclass of every kind."""

    n: int = setting(3, bounds="[1, inf)", help="count")
    lr: float = setting(1e-3, bounds="(0, inf)", help="rate")
    frac: float = setting(0.5, bounds="(0, 1]", help="fraction")
    cap: float = setting(1.0, bounds="(0, inf]", help="a cap, inf allowed")
    x: float = setting(0.0, help="any finite number")
    flag: bool = setting(False, help="a flag")
    mode: str = setting("a", choices=("a", "b"), help="a choice")
    opt: int | None = setting(None, bounds="[0, 9]", none="off", help="optional")
    words: tuple[str, ...] = setting(("p", "q"), help="words")
    items: list = setting(factory=list, help="mutable")


@dataclass(kw_only=True)
class Needs:
    """A required setting."""

    path: str = setting(help="a path")
    plain: int = 1  # no declaration: not checked, not an option


def test_bounds_parse_describe_and_contain():
    b = Bounds.parse("(0, 1]")
    assert (b.lo, b.hi, b.lo_open, b.hi_open) == (0.0, 1.0, True, False)
    assert str(b) == "(0, 1]" and b.describe() == "> 0 and <= 1"
    assert 1.0 in b and 0.0 not in b and 0.5 in b
    assert Bounds.parse("[1e-14, 1)").describe() == ">= 1e-14 and < 1"
    assert Bounds.parse("[0, inf)").describe() == ">= 0" and Bounds.parse("(-inf, 2]").describe() == "<= 2"
    assert Bounds.parse("(0, inf]").allows_infinite(math.inf) and not Bounds.parse("(0, inf)").allows_infinite(math.inf)
    for bad in ("0, 1", "(1, 0)", "[a, 1]"):
        with pytest.raises(ValueError):
            Bounds.parse(bad)


def test_declared_resolves_types_and_defaults():
    ds = {d.name: d for d in declared(Demo)}
    assert list(ds) == [f.name for f in fields(Demo)]
    assert ds["n"].kind == "int" and ds["lr"].kind == "float" and ds["flag"].kind == "bool"
    assert ds["opt"].optional and ds["opt"].base is int and not ds["n"].optional
    assert ds["words"].kind is None and ds["items"].default == []
    needs = {d.name: d for d in declared(Needs)}
    assert list(needs) == ["path"] and needs["path"].default is REQUIRED
    with pytest.raises(TypeError):
        Needs()


@pytest.mark.parametrize("over,msg", [
    ({"n": 0}, "n must be an integer >= 1, got 0"),
    ({"n": 2.0}, "n must be an integer >= 1, got 2.0"),
    ({"n": True}, "n must be an integer >= 1, got True"),
    ({"lr": float("nan")}, "lr must be a finite number, got nan"),
    ({"lr": -1.0}, "lr must be > 0, got -1.0"),
    ({"lr": math.inf}, "lr must be > 0 and finite, got inf"),
    ({"lr": "1e-3"}, "lr must be a finite number, got '1e-3'"),
    ({"frac": 1.5}, "frac must be > 0 and <= 1, got 1.5"),
    ({"x": -math.inf}, "x must be a finite number, got -inf"),
    ({"flag": 1}, "flag must be true or false, got 1"),
    ({"mode": "c"}, "mode must be one of a, b (unknown mode 'c')"),
    ({"opt": 10}, "opt must be an integer >= 0 and <= 9, got 10"),
])
def test_check_gives_one_line_naming_the_field(over, msg):
    with pytest.raises(ValueError) as e:
        check(Demo(**over))
    assert str(e.value) == msg
    with pytest.raises(ValueError, match="^sl\\." + msg.split()[0]):
        check(Demo(**over), "sl.")


def test_check_accepts_good_values():
    assert check(Demo()) is not None
    check(Demo(n=np.int64(4), lr=1, cap=math.inf, opt=None, frac=1.0))
    check_value("polish epochs", 3, int, "[1, inf)")
    with pytest.raises(ValueError, match="^polish lr must be a finite number"):
        check_value("polish lr", float("nan"), float, "(0, inf)")


def test_texts_for_help_and_docs():
    ds = {d.name: d for d in declared(Demo)}
    assert default_text(ds["lr"]) == "0.001" and default_text(ds["opt"]) == "off"
    assert default_text(ds["flag"]) == "off" and default_text(ds["words"]) == "p,q"
    assert default_text(ds["items"]) == "none" and default_text(declared(Needs)[0]) == "required"
    assert type_text(ds["mode"]) == "a|b" and type_text(ds["words"]) == "tuple[str, ...]"
    assert value_text(1e6) == "1e6" and value_text(1e-5) == "1e-5" and value_text(1e-10) == "1e-10"


DATACLASSES = ["factory.solver.options:SolverOptions", "factory.solver.options:GenerateOptions",
               "learner.training.config:NetConfig", "learner.training.config:SLConfig",
               "learner.training.config:DOConfig", "learner.training.config:FinetuneConfig",
               "learner.evaluation.closed_loop:EvalConfig", "learner.workflows.adaptive:AdaptiveConfig",
               "learner.workflows.fit:FitConfig", "learner.workflows.mining:MineConfig",
               "learner.workflows.pipeline:DemoConfig", "learner.rl.ppo:PPOConfig", "learner.rl.env:EnvConfig"]


@pytest.mark.parametrize("ref", DATACLASSES)
def test_every_field_is_declared_and_its_default_passes(ref):
    module, name = ref.split(":")
    cls = getattr(importlib.import_module(module), name)
    assert [d.name for d in declared(cls)] == [f.name for f in fields(cls)], "a field without setting()"
    for d in declared(cls):
        assert d.setting.help and not d.setting.help.endswith("."), d.name
        assert d.default is not REQUIRED, d.name
        if d.default is None:
            assert d.optional and d.setting.none, f"{d.name}: say what None means"
    check(cls())
