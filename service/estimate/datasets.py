"""The datasets one estimate prices, each looked up once: its catalog entry
(`condt.data.catalog`) and its facts (`condt.data.registry`: size, episodes), or, where it is
not on this machine, its full-size version's facts and the problem that says so."""

from __future__ import annotations

from dataclasses import dataclass

from condt.data.catalog import DatasetSpec, get_spec
from condt.data.registry import DatasetFacts
from service.plan import dataset_facts_or_problem


@dataclass(frozen=True)
class Dataset:
    spec: DatasetSpec
    facts: DatasetFacts  # where it is not here, its full-size version's (`assumed_facts`)
    here: bool  # on this machine: its runs can start
    problem: str | None = None  # why it is priced as if it were here


def assumed_facts(spec: DatasetSpec) -> DatasetFacts:
    """A missing dataset's facts as its full-size version would have them (D4RL's and DT's sizes,
    full-length episodes): enough to price its runs."""
    from condt.data.generators import default_transitions

    n = default_transitions(spec)
    return DatasetFacts(spec.name, n, spec.max_ep_len, "not on this machine", max(n // spec.max_ep_len, 1))


def look_up(name: str) -> Dataset:
    """`name`'s catalog entry and facts, else its full-size version's with a problem."""
    spec = get_spec(name)
    facts = dataset_facts_or_problem(name)
    if isinstance(facts, str):
        return Dataset(spec, assumed_facts(spec), False,
                       f"{name} is not on this machine (`condt data info {name}` says how to get it): "
                       "its runs would fail at once; they are priced as if its full-size dataset "
                       "were here")
    return Dataset(spec, facts, True)


class Datasets:
    """The datasets of one estimate (its sweep's and its calibration's finished runs'): each
    looked up on first use (`look_up`), then kept for the rest of the estimate."""

    def __init__(self) -> None:
        self._known: dict[str, Dataset] = {}

    def __getitem__(self, name: str) -> Dataset:
        if name not in self._known:
            self._known[name] = look_up(name)
        return self._known[name]
