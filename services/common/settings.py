"""Typed settings for every service: defaults < config file < `PF_*` env vars < CLI flags.

Each service subclasses `ServiceSettings` with its own fields. `load_settings(cls, argv)` builds
an argparse parser from the fields (so every service gets `--help` for free), reads an optional
YAML or TOML file (`--config FILE` or `PF_CONFIG`), then environment variables with the `PF_`
prefix (lists and maps as JSON, e.g. `PF_CONNECT='["tcp/10.0.0.2:7447"]'`), then the flags given
on the command line. Field names map to flags with dashes: `control_period` -> `--control-period`.

A field may be a *section*: a pydantic model of its own (the planner's `mppi`, `cost`, `loop`),
so that a service hands each part of its settings to the part of the code it configures. A
section's fields are flags, `PF_*` variables and config-file keys of their own names, flat as
the others (`loop.settle_time`: `--settle-time`, `PF_SETTLE_TIME`, `settle_time:`), unless
marked not to be (`json_schema_extra={"flag": False}`) or named otherwise
(`json_schema_extra={"flag_name": ...}`); `setting_fields` lists them, and settings built in
code take the same flat names (`PlannerSettings(settle_time=0.1)`).
"""

from __future__ import annotations

import argparse
import contextvars
import ipaddress
import json
import os
import tomllib
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

S = TypeVar("S", bound="ServiceSettings")
_FILE_VALUES: contextvars.ContextVar[dict] = contextvars.ContextVar("pf_file_values", default={})


def _section(info: FieldInfo) -> type[BaseModel] | None:
    """The model of a section field (a pydantic model, not settings of their own), else None."""
    t = info.annotation
    if isinstance(t, type) and issubclass(t, BaseModel) and not issubclass(t, BaseSettings):
        return t
    return None


def setting_fields(cls: type[BaseModel]) -> dict[str, tuple[tuple[str, ...], FieldInfo]]:
    """Every setting by its flat name (its flag without dashes, its `PF_` variable lowercased):
    ``(path to it, its field)``; a section's fields are one level down (``("loop", "settle_time")``)."""
    out: dict[str, tuple[tuple[str, ...], FieldInfo]] = {}
    for name, info in cls.model_fields.items():
        section = _section(info)
        if section is None:
            out[name] = ((name,), info)
            continue
        for sub, sub_info in section.model_fields.items():
            extra = sub_info.json_schema_extra if isinstance(sub_info.json_schema_extra, dict) else {}
            if extra.get("flag") is False:
                continue
            out[str(extra.get("flag_name", sub))] = ((name, sub), sub_info)
    return out


def nest(cls: type[BaseModel], values: dict[str, Any]) -> dict[str, Any]:
    """Flat setting names in ``values`` moved into their sections (a flat value wins over the same
    one already nested); names that are not settings are left as they are."""
    fields = setting_fields(cls)
    out = dict(values)
    for flat, value in values.items():
        path = fields.get(flat, ((flat,), None))[0]
        if len(path) == 2:
            del out[flat]
            section = out.get(path[0])
            section = dict(section) if isinstance(section, dict) else {}
            section[path[1]] = value
            out[path[0]] = section
    return out


def _complex(info: FieldInfo) -> bool:
    origin, _ = _origin(info.annotation)
    return origin in (list, tuple, dict, set)


class _FileSource(PydanticBaseSettingsSource):
    """Values read from the `--config` file (lowest precedence above the defaults)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        values = _FILE_VALUES.get()
        return values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        fields = setting_fields(self.settings_cls)
        return nest(self.settings_cls, {k: v for k, v in _FILE_VALUES.get().items() if k in fields})


class _SectionEnvSource(PydanticBaseSettingsSource):
    """`PF_<NAME>` variables of the sections' fields (the top-level ones are pydantic's)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        env = {k.lower(): v for k, v in os.environ.items()}
        found: dict[str, Any] = {}
        for flat, (path, info) in setting_fields(self.settings_cls).items():
            raw = env.get(f"pf_{flat}")
            if len(path) == 2 and raw is not None:
                found[flat] = json.loads(raw) if _complex(info) else raw
        return nest(self.settings_cls, found)


class ServiceSettings(BaseSettings):
    """Settings every service shares: Zenoh transport, identity, logging."""

    model_config = SettingsConfigDict(env_prefix="PF_", extra="forbid", validate_default=True)

    mode: Literal["peer", "client", "router"] = Field(
        "peer", description="Zenoh mode: peer (embedded default) or client of a router"
    )
    listen: list[str] = Field(default_factory=list, description="Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    connect: list[str] = Field(default_factory=list, description="Zenoh endpoints to connect to, e.g. tcp/zenoh:7447")
    router_timeout: float = Field(30.0, ge=0, description="seconds a client waits for its router at start "
                                   "(it reconnects by itself later)")
    multicast_scouting: bool = Field(False, description="Zenoh multicast scouting (off: use explicit endpoints)")
    namespace: str = Field("", description="Zenoh namespace prefixed to every key (empty: none)")
    instance: str = Field("", description="instance name for the liveliness token (default: host-pid)")
    log_level: str = Field("INFO", description="logging level: DEBUG, INFO, WARNING, ERROR")
    log_json: bool = Field(False, description="log one JSON object per line instead of text")
    credentials: str = Field("", description="folder made by `pf credentials`: log in to the router with this "
                             "identity's password (a router: check logins and apply the access control); "
                             "empty: no authentication")
    identity: str = Field("", description="login name in --credentials (default: the service's own; operator "
                          "for tools)")
    acl: str = Field("", description="a router's access-control file (default: <credentials>/router/acl.json5)")

    @classmethod
    def settings_customise_sources(
        cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings
    ):
        return (init_settings, env_settings, _SectionEnvSource(settings_cls), _FileSource(settings_cls))

    @model_validator(mode="before")
    @classmethod
    def _nest_flat(cls, values: Any) -> Any:
        """Settings built in code may name a section's field flat, as its flag does."""
        return nest(cls, values) if isinstance(values, dict) else values

    def flat(self) -> dict[str, Any]:
        """Every setting by its flat name (``setting_fields``), as ``type(self)(**flat)`` takes them."""
        out = {}
        for flat, (path, _) in setting_fields(type(self)).items():
            value = self
            for part in path:
                value = getattr(value, part)
            out[flat] = value
        return out

    def replace(self: S, **changes: Any) -> S:
        """These settings with ``changes`` (flat names), validated again."""
        return type(self)(**{**self.flat(), **changes})

    @field_validator("log_level")
    @classmethod
    def _level(cls, value: str) -> str:
        value = value.upper()
        if value not in {"DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"}:
            raise ValueError(f"log_level must be DEBUG, INFO, WARNING or ERROR, got {value!r}")
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if "/" not in endpoint:
                raise ValueError(f"a Zenoh endpoint looks like tcp/HOST:PORT, got {endpoint!r}")
        return value


def is_loopback(host: str) -> bool:
    """Whether a bind address only listens on this machine (``localhost`` or a loopback address; a
    host name other than ``localhost`` is not known to be)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def stats_period_field(default: float = 1.0) -> Any:
    """The ``stats_period`` setting each service declares, with its own default."""
    return Field(default, ge=0, description="seconds between Stats publications on pf/stats/<service>/<instance> "
                 "(0: only on request)")


def read_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """A YAML (.yaml/.yml/.json) or TOML (.toml) file as a flat dict of field values."""
    path = Path(path)
    text = path.read_text()
    if path.suffix == ".toml":
        data = tomllib.loads(text)
    else:
        data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a settings file holds one mapping, got {type(data).__name__}")
    return {str(k).replace("-", "_"): v for k, v in data.items()}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _origin(annotation: Any) -> tuple[Any, tuple]:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _origin(inner[0])
    return origin, args


def add_settings_arguments(parser: argparse.ArgumentParser, cls: type[ServiceSettings]) -> None:
    """Add one flag per settings field (default None: only flags the user gives override)."""
    parser.add_argument("--config", metavar="FILE", help="YAML or TOML settings file (also PF_CONFIG)")
    group = parser.add_argument_group("settings (also from PF_<NAME> env vars or the --config file)")
    for name, (_, info) in setting_fields(cls).items():
        origin, args = _origin(info.annotation)
        default = info.get_default(call_default_factory=True)
        if isinstance(default, Enum):
            default = default.value
        elif isinstance(default, tuple):
            default = list(default)
        help_text = f"{info.description or name} (default: {default!r})"
        kwargs: dict[str, Any] = {"dest": name, "default": None, "help": help_text}
        if info.annotation is bool or (origin is None and info.annotation is bool):
            group.add_argument(_flag(name), action=argparse.BooleanOptionalAction, **kwargs)
        elif origin in (list, tuple):
            item = args[0] if args and args[0] in (int, float, str) else str
            group.add_argument(_flag(name), nargs="*", type=item, metavar="VALUE", **kwargs)
        elif origin is dict:
            group.add_argument(_flag(name), type=json.loads, metavar="JSON", **kwargs)
        elif origin is Literal:
            group.add_argument(_flag(name), choices=list(args), **kwargs)
        elif isinstance(info.annotation, type) and issubclass(info.annotation, Enum):
            group.add_argument(_flag(name), choices=[e.value for e in info.annotation], **kwargs)
        elif info.annotation in (int, float, str):
            group.add_argument(_flag(name), type=info.annotation, **kwargs)
        else:
            group.add_argument(_flag(name), metavar="VALUE", **kwargs)


def settings_from_args(cls: type[S], args: argparse.Namespace) -> S:
    """Build settings from parsed flags over env vars over the config file over defaults."""
    config = getattr(args, "config", None) or os.environ.get("PF_CONFIG")
    file_values = read_config_file(config) if config else {}
    known = setting_fields(cls)
    unknown = sorted(set(file_values) - set(known))
    if unknown:
        raise ValueError(f"{config}: unknown settings {unknown}; known: {sorted(known)}")
    overrides = {
        name: getattr(args, name)
        for name in known
        if getattr(args, name, None) is not None
    }
    token = _FILE_VALUES.set(file_values)
    try:
        return cls(**overrides)
    finally:
        _FILE_VALUES.reset(token)


def settings_from_flags(cls: type[S], flags: list[str], **fixed: Any) -> S:
    """Settings from a service's command-line flags, read as the service reads them (a flag given
    twice: the later one; a boolean as ``--name`` / ``--no-name``), with ``fixed`` values over them."""
    parser = argparse.ArgumentParser(prog=cls.__name__, add_help=False)
    add_settings_arguments(parser, cls)
    return settings_from_args(cls, parser.parse_args(flags)).replace(**fixed)


def load_settings(cls: type[S], argv: list[str] | None = None, prog: str | None = None,
                  description: str | None = None) -> S:
    """Parse `argv` for a service whose only arguments are its settings."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_settings_arguments(parser, cls)
    return settings_from_args(cls, parser.parse_args(argv))
