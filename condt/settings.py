"""The core's settings: one typed object read from the environment, `get_settings()`.

Each field names the variable it is read from: ours (``CONDT_*``) and the third-party ones the
core reads itself (``MLFLOW_TRACKING_URI``, ``MINARI_REMOTE``, ...). An empty variable counts
as unset. The getter is cached, and reads the environment again only when one of its variables
changed (a trial sets ``CONDT_HOME`` and ``MLFLOW_TRACKING_URI`` for its process, tests set
them too), so it is never stale. The worker's own settings (`worker.settings`) and the service's
(`service.core.config`) are built the same way; `describe` turns any of them into rows of the
docs' table (docs/settings.md, written by ``python -m lab.settings --write``).

What the core tells third-party libraries and child processes through the environment goes
through here as well: `set_environment`, `scoped_environment`, `child_environment`,
`prepend_path`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def setting(env: str | tuple[str, ...], default: Any, help: str, shown: str | None = None,
            empty_is_set: bool = False) -> Any:
    """A settings field read from `env` (several names: the first one set wins); `shown`: the
    default as the docs' table gives it (e.g. where None stands for a computed one);
    `empty_is_set`: an empty variable is a value (else it counts as unset)."""
    names = (env,) if isinstance(env, str) else env
    return dataclasses.field(default=default, metadata={"env": names, "help": help, "shown": shown,
                                                        "empty_is_set": empty_is_set})


@dataclasses.dataclass(frozen=True)
class Settings:
    home: Path | None = setting("CONDT_HOME", None, "the data home: datasets, runs and their "
                                "checkpoints, the SQLite stores", shown="`~/.condt`")
    tracking_uri: str | None = setting(
        "MLFLOW_TRACKING_URI", None, "the MLflow store: a server (http(s)://...) or a database URI",
        shown="`sqlite:///$CONDT_HOME/mlflow.db`")
    mlflow_wait_s: float = setting("CONDT_MLFLOW_WAIT_S", 600.0, "how long a trial waits for an "
                                   "unreachable MLflow server at its start and end")
    cpu_kernels: bool = setting("CONDT_CPU_KERNELS", True, "the fused C++ CPU kernels (built at "
                                "first use); 0: the PyTorch path, whose dropout masks differ for "
                                "a seed (docs/fidelity.md item 37)")
    policy_workdir: Path | None = setting(
        "CONDT_POLICY_WORKDIR", None, "the work folders of `condt data train-policies` "
        "(snapshots, resume points), one per environment and seed", shown="`~/.cache/condt/sac`")
    url: str = setting("CONDT_URL", "http://127.0.0.1:8000", "the service `condt sweep` talks to")
    api_token: str | None = setting("CONDT_API_TOKEN", None, "the bearer token `condt sweep` sends "
                                    "(the service's own CONDT_API_TOKEN)")
    minari_remote: str | None = setting(
        "MINARI_REMOTE", None, "Minari's remote for `condt data download` (hf://<organisation> or "
        "gcp://<bucket>)", shown="Minari's default")
    hf_hub_offline: bool = setting(
        "HF_HUB_OFFLINE", False, "Hugging Face's offline mode (the `condt` command sets 1 unless "
        "set); `condt data download` lifts it for its own requests")
    system_metrics: bool = setting("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", True,
                                   "MLflow's system metrics (system/*) of every run")
    system_metrics_interval_s: float = setting(
        "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", 5.0, "seconds between system metrics samples")
    onednn_max_cpu_isa: str | None = setting(
        ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"), None, "oneDNN's ISA cap (e.g. AVX2), which the "
        "fast path's CPU probe follows: this CPU then behaves as the smaller one")
    cuda_visible_devices: str | None = setting(
        "CUDA_VISIBLE_DEVICES", None, "the GPUs torch may see (empty: none); recorded with a run's "
        "device choice", empty_is_set=True)


def _kind(annotation: Any) -> type:
    """The type a field's value is parsed into: its annotation without None."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return args[0]
    return annotation


def _parse(kind: type, raw: str, name: str) -> Any:
    if kind is bool:
        if raw.strip().lower() in _TRUE + _FALSE:
            return raw.strip().lower() in _TRUE
        raise ValueError(f"{name} must be 1 or 0 (or true/false, yes/no, on/off), got {raw!r}")
    if kind is Path:
        return Path(raw).expanduser()
    try:
        return kind(raw)
    except ValueError:
        raise ValueError(f"{name} must be a {kind.__name__}, got {raw!r}") from None


def _env_names(cls: type) -> tuple[str, ...]:
    return tuple(n for f in dataclasses.fields(cls) for n in f.metadata["env"])


def read(cls: type[T], environ: Mapping[str, str]) -> T:
    """`cls`'s fields from `environ`: each from the first of its variables that is set."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        raw = next((environ[n] for n in f.metadata["env"]
                    if environ.get(n) or (n in environ and f.metadata["empty_is_set"])), None)
        if raw is not None:
            values[f.name] = _parse(_kind(hints[f.name]), raw, f.metadata["env"][0])
    return cls(**values)


def reader(cls: type[T]) -> Callable[[], T]:
    """A cached getter of `cls` from this process's environment, read again when one of its
    variables changed."""
    names = _env_names(cls)

    @functools.lru_cache(maxsize=4)
    def load(values: tuple[str | None, ...]) -> T:
        return read(cls, {n: v for n, v in zip(names, values, strict=True) if v is not None})

    def get() -> T:
        return load(tuple(os.environ.get(n) for n in names))

    get.__doc__ = f"This process's `{cls.__name__}` (cached while its variables stay the same)."
    return get


get_settings = reader(Settings)


# -- what the core tells libraries and child processes -----------------------------------------------
def set_environment(values: Mapping[str, str], *, keep_set: bool = False) -> None:
    """Set `values` in this process's environment, for the libraries it imports next and the
    processes it starts; `keep_set`: only the variables not set yet."""
    for name, value in values.items():
        if keep_set:
            os.environ.setdefault(name, value)
        else:
            os.environ[name] = value


@contextlib.contextmanager
def scoped_environment(**values: str) -> Iterator[None]:
    """`values` set for the duration, then every variable back as it was (unset if it was)."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, old in saved.items():
            if old is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = old


def child_environment(**values: str) -> dict[str, str]:
    """This process's environment with `values` on top: a child process's ``env``."""
    return {**os.environ, **values}


def prepend_path(directory: Path) -> None:
    """`directory` first on ``PATH``, where this process and its children look for programs."""
    os.environ["PATH"] = os.pathsep.join([str(directory), os.environ.get("PATH", "")])


# -- the docs' table ------------------------------------------------------------------------------------
def _type_name(annotation: Any) -> str:
    kind = _kind(annotation)
    return {bool: "bool (1/0)", Path: "path", str: "text"}.get(kind, getattr(kind, "__name__", str(kind)))


def _shown(value: Any) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "`1`" if value else "`0`"
    return f"`{value:g}`" if isinstance(value, float) else f"`{value}`"


def describe(cls: type) -> list[tuple[str, str, str, str]]:
    """(variables, type, default, meaning) of each field of a settings class: a dataclass made
    with `setting`, or a pydantic-settings class (variables ``<env_prefix><FIELD>`` or its
    validation aliases)."""
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls)
        return [(" or ".join(f"`{n}`" for n in f.metadata["env"]), _type_name(hints[f.name]),
                 f.metadata["shown"] or _shown(f.default), f.metadata["help"])
                for f in dataclasses.fields(cls)]
    prefix = cls.model_config.get("env_prefix", "")
    rows = []
    for name, f in cls.model_fields.items():
        alias = getattr(f.validation_alias, "choices", None) or [f"{prefix}{name}".upper()]
        rows.append((" or ".join(f"`{a}`" for a in alias), _type_name(f.annotation), _shown(f.default),
                     f.description or ""))
    return rows


def markdown(cls: type) -> str:
    """`describe(cls)` as a Markdown table."""
    lines = ["| variable | type | default | meaning |", "|---|---|---|---|"]
    lines += [f"| {' | '.join(cell.replace('|', '/') for cell in row)} |" for row in describe(cls)]
    return "\n".join(lines) + "\n"

