"""One configuration mechanism: the options of build, serve and the remote client as pydantic models.

Every options class (:class:`~cachekit.build.BuildOptions`, :class:`~cachekit.server.ServerConfig`,
:class:`~cachekit.remote.RemoteOptions`, :class:`~cachekit.prune.run.PruneOptions`,
:class:`~cachekit.paper.PaperOptions`) derives from :class:`Options` or :class:`EnvOptions`: fields
with types and bounds, ``extra="forbid"``, and construction that raises one
:class:`~cachekit.errors.ConfigError` listing *every* bad field by name (``--batch-size`` for the
CLI-shaped ones), never just the first. Sizes are one annotated type, :data:`Size` (``8388608``,
``"8M"``, ``"200G"``, ``"64GiB"``).

:class:`EnvOptions` (pydantic-settings) are the options that may also come from environment
variables: the server's configuration, which travels to uvicorn's worker processes as
``CACHEKIT_SERVE_*``, and the remote client's ``CACHEKIT_TOKEN`` / ``CACHEKIT_CACHE_*``. Their
constructor reads only its arguments (a call means the same thing in every environment);
:meth:`EnvOptions.from_env` reads the environment (``os.environ`` or a given mapping), with the
given values taking precedence, and :meth:`EnvOptions.to_env` writes the variables back.

    ServerConfig(root="caches", workers=0, port=70000)
    # ConfigError: port: must be <= 65535 (got 70000); workers: must be >= 1 (got 0)
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from .compat import env_source
from .errors import ConfigError

__all__ = ["EnvOptions", "Options", "Size", "parse_size", "validation_problems"]

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
_SIZE = re.compile(r"\s*(\d+)\s*([kmgt]?)(i?b)?\s*", re.IGNORECASE)


def parse_size(value: Any) -> Any:
    """``"200G"`` -> 200 * 2**30: a whole number of bytes with an optional binary unit (k, M, G, T; a
    trailing ``iB`` or ``B`` is allowed, case is not significant). Numbers pass through to pydantic's
    ``int`` validation; other strings and booleans are refused."""
    if isinstance(value, str):
        if m := _SIZE.fullmatch(value):
            return int(m[1]) * _UNITS[m[2].lower()]
    elif not isinstance(value, bool):
        return value
    raise ValueError(f"must be a number of bytes such as 8388608, 512M or 200G, got {value!r}")


#: A size in bytes: an int, or a string such as ``"512M"`` or ``"200G"`` (binary units); never negative.
Size = Annotated[int, BeforeValidator(parse_size), Field(ge=0, strict=False)]

# pydantic's messages, shortened where the field name already says what is meant
_MESSAGES = (
    ("Input should be greater than or equal to", "must be >="),
    ("Input should be less than or equal to", "must be <="),
    ("Input should be greater than", "must be >"),
    ("Input should be less than", "must be <"),
    ("Input should be a valid", "must be a valid"),
    ("Input should be", "must be"),
)


def validation_problems(
    e: ValidationError,
    *,
    label: Any = None,
    known: Any = (),
    env_prefix: str | None = None,
    unknown: str = "unknown option",
) -> list[str]:
    """One readable line per error of ``e``: ``"<field>: <what is wrong> (got <value>)"``; a check
    of our own (a ``ValueError`` in a validator) says it in a whole sentence, kept as it is.

    ``label(name)`` says how a field is called (default: its name; ``--batch-size`` for CLI options);
    ``known`` lists the accepted names, shown after ``unknown`` when another one is given; ``env_prefix``
    names the variable that can give a missing field."""
    out = []
    for err in e.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"])
        field, *inner = [str(p) for p in err["loc"]] or [""]
        # a field by its label, an element inside it by key: --codec[image]
        name = (label(field) + "".join(f"[{k}]" for k in inner)) if label and field else loc
        if err["type"] == "extra_forbidden":
            hint = f" (known: {', '.join(known)})" if known else ""
            out.append(f"{unknown} {loc!r}{hint}")  # only Python callers pass fields by name: no flag spelling
            continue
        if err["type"] == "missing":
            out.append(
                f"{name} is required" + (f" (environment: {env_prefix}{loc.upper()})" if env_prefix is not None else "")
            )
            continue
        if err["type"] == "value_error":  # our own checks: whole sentences, named unless they name the field
            msg = err["msg"].removeprefix("Value error, ")
            out.append(msg if not name or msg.startswith(name) or loc.replace("_", " ") in msg else f"{name}: {msg}")
            continue
        msg = err["msg"]
        for old, new in _MESSAGES:
            if msg.startswith(old):
                msg = new + msg[len(old) :]
                break
        got = f" (got {err['input']!r})"
        out.append(f"{name}: {msg}{got}" if name else f"{msg}{got}")
    return out


class _Checked:
    """Shared by both bases: a ValidationError becomes one ConfigError naming every bad field."""

    #: ``True``: fields are named as CLI flags (``--batch-size``) in errors.
    _flag_names: ClassVar[bool] = False
    #: Fields whose flag is not their name with dashes (``key_overrides`` is ``--map``).
    _flags: ClassVar[dict[str, str]] = {}
    #: How an unknown field is introduced in its error.
    _unknown: ClassVar[str] = "unknown option"

    @classmethod
    def _label(cls, name: str) -> str:
        if not cls._flag_names:
            return name
        return cls._flags.get(name) or "--" + name.replace("_", "-")

    @classmethod
    def _config_error(cls, e: ValidationError) -> ConfigError:
        known = list(cls.model_fields)  # type: ignore[attr-defined]
        prefix = cls.model_config.get("env_prefix") if issubclass(cls, BaseSettings) else None
        return ConfigError(
            validation_problems(e, label=cls._label, known=known, env_prefix=prefix, unknown=cls._unknown)
        )


class Options(_Checked, BaseModel):
    """Base of cachekit's options: typed, no unknown fields, every problem reported at once.

    The constructor raises :class:`~cachekit.errors.ConfigError` (pydantic calls it from
    ``model_validate`` too, which then wraps that error in a ``ValidationError``)."""

    model_config = ConfigDict(extra="forbid", validate_default=True)

    def __init__(self, **values: Any):
        try:
            super().__init__(**values)
        except ValidationError as e:
            raise self._config_error(e) from None


class EnvOptions(_Checked, BaseSettings):
    """Options that may also come from ``<env_prefix><FIELD>`` environment variables (pydantic-settings).

    The constructor takes only its arguments; :meth:`from_env` adds the environment."""

    model_config = SettingsConfigDict(extra="forbid", validate_default=True, env_ignore_empty=True)
    #: Fields :meth:`from_env` reads (None: all of them).
    _env_fields: ClassVar[frozenset[str] | None] = None

    def __init__(self, **values: Any):
        try:
            super().__init__(**values)
        except ValidationError as e:
            raise self._config_error(e) from None

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        *args: PydanticBaseSettingsSource,
        **kwargs: Any,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)  # the environment only through from_env

    @classmethod
    def env_values(cls, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
        """The fields set by ``<env_prefix><FIELD>`` variables of ``environ`` (default ``os.environ``), undecoded
        where simple (pydantic validates them), JSON-decoded where the field is a mapping or list."""
        values = env_source(cls, os.environ if environ is None else environ)()
        return {k: v for k, v in values.items() if cls._env_fields is None or k in cls._env_fields}

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **given: Any) -> Any:
        """The options from ``given`` and, for the fields not given, the environment (``os.environ``
        or ``environ``); ConfigError lists every problem."""
        return cls(**{**cls.env_values(environ), **given})

    def to_env(self) -> dict[str, str]:
        """``<env_prefix><FIELD>`` variables that :meth:`from_env` turns back into these options: paths
        resolved (a worker may start elsewhere), None as an empty value, mappings and lists as JSON."""
        prefix, names = str(self.model_config.get("env_prefix", "")), type(self)._env_fields
        out = {}
        for name, value in self.model_dump(mode="json").items():
            if names is not None and name not in names:
                continue
            raw = getattr(self, name)
            if raw is None:
                text = ""
            elif isinstance(raw, bool):
                text = "1" if raw else "0"
            elif isinstance(raw, Path):
                text = str(raw.resolve())
            elif isinstance(value, dict | list):
                text = json.dumps(value)
            else:
                text = str(value)
            out[prefix + name.upper()] = text
        return out
