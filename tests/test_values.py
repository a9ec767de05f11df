"""The typed values built every tick (companion.flight.values.quick_init): the same
constructor, equality, hashing, repr, replace, pickling and immutability as the
dataclass's own."""
from __future__ import annotations

import dataclasses
import inspect
import pickle

import pytest

from companion.flight.values import (Estimate, Health, MocapPose, Reference, Setpoint,
                                     SetpointForm, quick_init)

QUICK = (MocapPose, Estimate, Reference, Setpoint)


def _generated(cls):
    """The same fields in a dataclass with the generated __init__."""
    return dataclasses.make_dataclass(
        cls.__name__, [(f.name, f.type, dataclasses.field(default=f.default)
                        if f.default is not dataclasses.MISSING else dataclasses.field())
                       for f in dataclasses.fields(cls)], frozen=True)


@pytest.mark.parametrize("cls", QUICK, ids=lambda c: c.__name__)
def test_constructor_is_the_generated_one(cls):
    assert str(inspect.signature(cls)) == str(inspect.signature(_generated(cls)))


def _sample(cls):
    required = [f for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
    return {f.name: (i + 1.5 if "float" in str(f.type) else (float(i), 2.0, 3.0))
            for i, f in enumerate(required)}


@pytest.mark.parametrize("cls", QUICK, ids=lambda c: c.__name__)
def test_behaves_as_a_frozen_dataclass(cls):
    kw = _sample(cls)
    a, b = cls(**kw), cls(*kw.values())
    ref = _generated(cls)(**kw)
    assert a == b and hash(a) == hash(b)
    assert repr(a) == repr(ref)
    assert dataclasses.asdict(a) == dataclasses.asdict(ref)
    assert pickle.loads(pickle.dumps(a)) == a
    name = dataclasses.fields(cls)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(a, name, 0.0)
    c = dataclasses.replace(a, **{name: 42.0})
    assert getattr(c, name) == 42.0 and c != a and type(c) is cls
    with pytest.raises(TypeError):
        cls()
    with pytest.raises(TypeError):
        cls(**kw, not_a_field=1)


def test_defaults_are_the_declared_ones():
    sp = Setpoint((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5, 7.0)
    assert sp.form is SetpointForm.ATTITUDE and sp.saturated is False
    est = Estimate(0.0, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, Health.FRESH)
    assert est.position_sigma == 0.0 and est.age == 0.0
    ref = Reference((0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.1)
    assert ref.q == (1.0, 0.0, 0.0, 0.0) and ref.drift is None and ref.thrust == 0.0


def test_refuses_what_it_cannot_build():
    with pytest.raises(TypeError, match="plain fields"):
        @quick_init
        @dataclasses.dataclass(frozen=True)
        class WithFactory:
            xs: list = dataclasses.field(default_factory=list)

    with pytest.raises(TypeError, match="__post_init__"):
        @quick_init
        @dataclasses.dataclass(frozen=True)
        class WithPostInit:
            x: float = 0.0

            def __post_init__(self):
                pass
