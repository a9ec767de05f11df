"""The ``config`` target: the strategies for configuration files (the documented
configuration and schema-shaped tables rendered as TOML, then mutated as text and as
bytes), and :func:`config`, which loads each through ``load_config`` and cross-checks it
against ``config_from_dict(tomllib.loads(...))``."""
from __future__ import annotations

import dataclasses
import functools
import json
import re
import tomllib
from typing import Any

from hypothesis import strategies as st

from companion.config import Config, ConfigError, config_from_dict, describe, load_config
from companion.lab.fuzz.mutate import (BYTE_PIECES, HUGE_INTS, INF, NUMBER, TEXT_PIECES, Defect,
                                       _message, _scratch, json_mutated, mutated)


# ---- config ----------------------------------------------------------------------------
@functools.cache
def _schema() -> dict[str, dict[str, Any]]:
    cfg = Config()
    return {s.name: {f.name: getattr(getattr(cfg, s.name), f.name)
                     for f in dataclasses.fields(getattr(cfg, s.name))}
            for s in dataclasses.fields(cfg)}


def _config_value(default) -> st.SearchStrategy:
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(0, 2000) | HUGE_INTS
    if isinstance(default, float):
        return st.floats(-1, 400, allow_nan=False) | NUMBER
    if isinstance(default, str):
        return st.just(default) | st.text(max_size=12)
    n = len(default) or 3
    return st.lists(st.floats(-5, 5, allow_nan=False), min_size=n, max_size=n) | st.lists(
        NUMBER, min_size=n, max_size=n)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else "inf" if v == INF else "-inf" if v == -INF else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml(x)}" for k, x in v.items()
                               if x is not None) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v if x is not None) + "]"
    return '"?"'


def _render(tables: dict) -> str:
    """A {section: {key: value}} document as TOML (values that are not tables first,
    as TOML requires; None, which TOML cannot say, left out)."""
    top = [f"{_toml_key(str(k))} = {_toml(v)}" for k, v in tables.items()
           if not isinstance(v, dict) and v is not None]
    for k, v in tables.items():
        if isinstance(v, dict):
            top.append(f"[{_toml_key(str(k))}]")
            top += [f"{_toml_key(str(kk))} = {_toml(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(top) + "\n"


@functools.cache
def _config_inputs() -> st.SearchStrategy:
    schema = _schema()
    sections = st.sampled_from(sorted(schema)).flatmap(lambda s: st.tuples(
        st.just(s), st.fixed_dictionaries({}, optional={k: _config_value(v)
                                                        for k, v in schema[s].items()})))
    tables = st.lists(sections, max_size=4).map(dict)
    text = st.just(describe()) | json_mutated(tables).map(
        lambda t: _render(t) if isinstance(t, dict) else f"x = {_toml(t)}\n")
    pieces = TEXT_PIECES | st.sampled_from(("= nan", "= inf", "= " + "9" * 400, "= -1",
                                            "[bogus]\n", "[vehicle]\n", "bogus = 1\n", "= [1, 2]",
                                            "= {a = 1}", '= "s"', "= true", "= []"))
    as_bytes = mutated(text, pieces).map(lambda s: s.encode("utf-8", "surrogatepass"))
    return mutated(as_bytes, BYTE_PIECES, most=1)


def config(data: bytes) -> str:
    path = _scratch() / "companion.toml"
    path.write_bytes(data)
    try:
        parsed = tomllib.loads(data.decode("utf-8"))
    except (ValueError, RecursionError):  # TOMLDecodeError, UnicodeDecodeError, 5000 digits
        parsed = None
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        msg = _message(str(exc), "ConfigError")
        if msg.startswith(f"{path}: "):
            if parsed is not None:
                raise Defect(f"file refused ({msg}) but it parses as TOML") from None
            return f"rejected: <file>: {msg[len(str(path)) + 2:]}"
        names = set(_schema()) | set(parsed or ())
        if not any(msg.startswith(n + c) for n in names for c in ".:[ "):
            raise Defect(f"rejection does not name the key: {msg!r}") from None
        return f"rejected: {msg}"
    if parsed is None or config_from_dict(parsed) != cfg:
        raise Defect("load_config and config_from_dict(tomllib.loads()) disagree")
    return "accepted"
