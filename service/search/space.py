"""The search space: the axis grammar of a sweep's `search.space`, checked without Tune, and the
same axes as Ray Tune's domains.

An axis is one ``{kind: args}``, with Tune's names: ``{"grid": [..]}`` and ``{"choice": [..]}`` list
their values; the sampled kinds take numbers, as many as `ARITY` says (``[low, high]``, a
quantised one ``[low, high, q]``, a normal one ``[mean, sd]`` or ``[mean, sd, q]``).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from typing import Any

from service.search.tune import import_tune

# how many numbers each sampled kind takes: the one table of the axis grammar
ARITY = {"choice": None, "uniform": 2, "quniform": 3, "loguniform": 2, "qloguniform": 3,
         "randint": 2, "qrandint": 3, "lograndint": 2, "qlograndint": 3, "randn": 2, "qrandn": 3}
SAMPLED_KINDS = tuple(ARITY)
AXIS_KINDS = ("grid", *SAMPLED_KINDS)


def no_duplicates(values: list[Any]) -> list[Any]:
    """`values` unchanged; ValueError naming the repeated ones."""
    dups = sorted({str(v) for v, n in Counter(values).items() if n > 1})
    if dups:
        raise ValueError(f"duplicates are not allowed; repeated: {', '.join(dups)}")
    return values


def axis_kind(axis: dict[str, Any]) -> tuple[str, list[Any]]:
    ((kind, args),) = axis.items()
    return kind, list(args)


def axis_problem(key: str, axis: Any) -> str | None:
    """What is wrong with one search axis, if anything."""
    kinds = ", ".join(AXIS_KINDS)
    if not isinstance(axis, dict) or len(axis) != 1:
        return f"search.space['{key}'] must be one of {{kind: values}} with kind one of: {kinds}"
    ((kind, args),) = axis.items()
    if kind not in AXIS_KINDS:
        return f"search.space['{key}']: unknown kind '{kind}'; use one of: {kinds}"
    if not isinstance(args, list) or not args:
        return f"search.space['{key}']: {kind} takes a non-empty list, e.g. {{\"{kind}\": [...]}}"
    if kind in ("grid", "choice"):
        return _duplicate_problem(key, args)
    return _bounds_problem(key, kind, args)


def _bounds_problem(key: str, kind: str, args: list[Any]) -> str | None:
    arity = ARITY[kind]
    if len(args) != arity or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        shape = "[mean, sd]" if kind.endswith("randn") else "[low, high]"
        return f"search.space['{key}']: {kind} takes {shape}{', q' if arity == 3 else ''} as numbers"
    if kind.endswith("randn"):
        return None if args[1] > 0 else f"search.space['{key}']: {kind}'s sd must be > 0"
    low, high = args[0], args[1]
    if not low < high:
        return f"search.space['{key}']: {kind} needs low < high, got {low} and {high}"
    if "log" in kind and low <= 0:
        return f"search.space['{key}']: {kind} needs low > 0, got {low}"
    if kind.endswith("randint") and not all(float(a).is_integer() for a in args[:2]):
        return f"search.space['{key}']: {kind} takes integer bounds"
    if arity == 3 and not args[2] > 0:
        return f"search.space['{key}']: {kind}'s q must be > 0"
    return None


def _duplicate_problem(key: str, values: list[Any]) -> str | None:
    try:
        no_duplicates([json.dumps(v, sort_keys=True) for v in values])
    except ValueError as exc:
        return f"search.space['{key}']: {exc}"
    except TypeError:
        return f"search.space['{key}']: values must be JSON numbers, strings, booleans or lists"
    return None


def axis_samples(axis: dict[str, list[Any]]) -> list[Any]:
    """Values to validate an axis with against RunConfig: every listed value, or its bounds."""
    kind, args = axis_kind(axis)
    if kind in ("grid", "choice"):
        return args
    if kind.endswith("randn"):
        return [args[0]]
    low, high = args[0], args[1]
    return [int(low), int(high) - (0 if kind.startswith("q") else 1)] \
        if kind.endswith("randint") else [low, high]


def grid_points(space: dict[str, dict[str, Any]]) -> int:
    """How many points the space's grid axes make (1 without any)."""
    count = 1
    for axis in space.values():
        kind, args = axis_kind(axis)
        count *= len(args) if kind == "grid" else 1
    return count


# -- as Tune's domains ------------------------------------------------------------------------------
def tune_domain(kind: str, args: list[Any]):
    """One axis as a Tune domain (or grid)."""
    import_tune()
    from ray import tune

    if kind == "grid":
        return tune.grid_search(args)
    if kind == "choice":
        return tune.choice(args)
    return getattr(tune, kind)(*args)


def tune_space(space: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The payload's axes as Tune domains, under their dotted keys (flat: Tune reads a nested
    dict whose only key is ``eval`` or ``grid_search`` as its own syntax, so a space of nothing
    but ``eval.*`` axes nested as {"eval": {...}} was taken for an expression to evaluate)."""
    return {key: tune_domain(*axis_kind(axis)) for key, axis in space.items()}


def dotted(config: dict[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    """A configuration Tune made as the axes' dotted keys and plain values: flat (`tune_space`),
    or nested as an Optuna searcher saved before the space was flat suggests it."""
    out = {}
    for key in keys:
        node: Any = config
        if key in config:
            node = config[key]
        else:
            for part in key.split("."):
                node = node[part]
        out[key] = node.item() if hasattr(node, "item") else node  # numpy scalars from Tune
    return out
