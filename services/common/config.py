"""Typed service configs: defaults in code, then environment variables, then command-line flags.

A service's config is a dataclass deriving from :class:`ServiceConfig`; each field is declared with
:func:`option` (default, one-line help with its reason). ``Cfg.from_args(argv)`` builds the
argparse parser from the fields, so every field is a flag ``--field-name`` and an environment
variable ``AEROTWIN_FIELD_NAME``, and ``Cfg.env_vars()`` lists the variables the service reads
(compose.yaml is checked against it).

The bus fields follow the zenoh examples: ``--mode``, ``--connect``, ``--listen``, ``--config``,
``--no-multicast-scouting``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Sequence, TypeVar

ENV_PREFIX = "AEROTWIN_"
STRICT_ENV = ENV_PREFIX + "STRICT_ENV"
# AEROTWIN_* variables that are no service's option: the tests' and benchmarks' own, and the strict switch itself
NOT_OPTIONS = frozenset({STRICT_ENV, "AEROTWIN_DATA", "AEROTWIN_ARTIFACTS", "AEROTWIN_FAST", "AEROTWIN_LIMIT",
                         "AEROTWIN_RATE", "AEROTWIN_TEST_TRAIN_S", "AEROTWIN_RECON_IN", "AEROTWIN_RECON_OUT"})
T = TypeVar("T", bound="ServiceConfig")


def option(default: Any, help: str, *, choices: Sequence[Any] | None = None, flag: str | None = None,
           env: str | None = None, positional: bool = False) -> Any:
    """A config field: its default, its help (say why that default), optional choices and names."""
    meta = {"help": help, "choices": choices, "flag": flag, "env": env, "positional": positional}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def _env_name(f: dataclasses.Field) -> str:
    return f.metadata.get("env") or ENV_PREFIX + f.name.upper()


def _flag_name(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def _parse_bool(s: str) -> bool:
    if s.strip().lower() in ("1", "true", "yes", "on"):
        return True
    if s.strip().lower() in ("0", "false", "no", "off", ""):
        return False
    raise ValueError(f"not a boolean: {s!r}")


def _env_error(prog: str, message: str) -> typing.NoReturn:
    """A bad environment variable: one line naming it (argparse's usage would bury it), exit 2 as argparse."""
    import sys

    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _convert(tp: Any, raw: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X], X | None
        inner = [a for a in args if a is not type(None)][0]
        return None if raw.strip().lower() in ("", "none", "null") else _convert(inner, raw)
    if origin in (list, tuple):
        inner = args[0] if args else str
        parts = json.loads(raw) if raw.strip().startswith("[") else [p for p in raw.split(",") if p.strip()]
        return [_convert(inner, str(p)) for p in parts]
    if tp is bool:
        return _parse_bool(raw)
    if tp in (int, float, str):
        return tp(raw)
    raise TypeError(f"unsupported config type {tp}")


def write_resolved_json(folder: str | os.PathLike, service: str, config: dict[str, Any], **more: Any) -> str:
    """``FOLDER/config.json``: a program's resolved configuration as ``{"service": ..., "config": ...}`` (and any
    ``more`` keys), written atomically (a temporary file renamed), so a reader never sees half of one."""
    path = os.path.join(os.fspath(folder), "config.json")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump({"service": service, "config": config, **more}, f, indent=1, sort_keys=True, default=str)
        f.write("\n")
    os.replace(tmp, path)
    return path


def read_resolved_json(path: str | os.PathLike, service: str) -> dict[str, Any]:
    """What :func:`write_resolved_json` wrote (all of it); a ValueError if it is another program's."""
    with open(path) as f:
        data = json.load(f)
    if data.get("service") != service:
        raise ValueError(f"{path}: a {data.get('service')!r} configuration, not {service!r}")
    return data


@dataclass
class ServiceConfig:
    """The flags every service takes (docs/design.md §3.4)."""

    SERVICE: typing.ClassVar[str] = "service"
    # With AEROTWIN_STRICT_ENV=true (the images set it) an AEROTWIN_* variable that is no option of this program stops
    # it in one line: in a container, a mistyped variable is otherwise silently a default. A helper that runs
    # beside a service in its environment (the health check) says False.
    STRICT: typing.ClassVar[bool] = True

    mode: str = option("peer", "zenoh mode: peer, client or router (the launcher runs services as clients of its router)",
                       choices=("peer", "client", "router"))
    connect: list[str] = option([], "zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7447 (repeatable or comma-separated)")
    listen: list[str] = option([], "zenoh endpoints to listen on (repeatable or comma-separated)")
    zenoh_config: str | None = option(None, "a zenoh JSON5 config file; the flags above override it",
                                      flag="--config", env="AEROTWIN_ZENOH_CONFIG")
    no_multicast_scouting: bool = option(False, "disable zenoh multicast scouting (needed inside containers and in tests)")
    certs: str = option("", "secure bus: a folder from `aerotwin certs` (ca.pem, IDENTITY.pem/.key); every link is then "
                            "mutual TLS (tls/ endpoints only) as --identity")
    identity: str = option("", "secure bus: the certificate to present; default: the service's name, drone-{drone} for "
                               "sim and field")
    instance: str = option("", "instance name in health keys; default: hostname-pid")
    log_level: str = option("INFO", "logging level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    # ------------------------------------------------------------------
    @classmethod
    def parser(cls, prog: str | None = None, description: str | None = None) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog=prog or f"aerotwin {cls.SERVICE}", description=description or cls.__doc__,
                                    formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                    allow_abbrev=False)  # '--deploy X' must not become '--deploy-epsilon X'
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            meta = f.metadata
            help_ = f"{meta.get('help', '')} [env {_env_name(f)}]"
            if meta.get("positional"):
                p.add_argument(f.name, nargs="?", default=argparse.SUPPRESS, help=help_)
                continue
            flag = _flag_name(f)
            if tp is bool and flag.startswith("--no-"):  # a negative name reads as English only one way round
                p.add_argument(flag, dest=f.name, action="store_true", default=argparse.SUPPRESS, help=help_)
            elif tp is bool:
                p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                               help=help_)
            elif typing.get_origin(tp) in (list, tuple):
                p.add_argument(flag, dest=f.name, action="append", default=argparse.SUPPRESS, help=help_,
                               metavar=f.name.upper())
            else:
                p.add_argument(flag, dest=f.name, type=lambda s, tp=tp: _convert(tp, s), default=argparse.SUPPRESS,
                               choices=meta.get("choices"), help=help_, metavar=f.name.upper())
        return p

    @classmethod
    def from_args(cls: type[T], argv: Sequence[str] | None = None, env: dict[str, str] | None = None,
                  prog: str | None = None, description: str | None = None) -> T:
        """Defaults in code, overridden by ``AEROTWIN_*`` environment variables, overridden by flags."""
        env = os.environ if env is None else env
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        parser = cls.parser(prog, description)
        cls.check_env(env, parser.prog)
        for f in dataclasses.fields(cls):
            name = _env_name(f)
            if name in env:
                try:
                    values[f.name] = _convert(hints[f.name], env[name])
                except (ValueError, TypeError) as e:
                    _env_error(parser.prog, f"environment variable {name}={env[name]!r}: {e}")
                choices = f.metadata.get("choices")
                if choices and values[f.name] not in choices:
                    _env_error(parser.prog, f"environment variable {name}={env[name]!r}: not one of {list(choices)}")
        ns = parser.parse_args(list(argv) if argv is not None else None)
        for k, v in vars(ns).items():
            if isinstance(v, list) and typing.get_origin(hints[k]) in (list, tuple):  # --x a,b --x c
                v = [item for s in v for item in _convert(hints[k], s)] if v and isinstance(v[0], str) else v
            values[k] = v
        cfg = cls(**values)
        if cfg.certs:
            cfg.check_secure()
        if not cfg.instance:
            cfg.instance = f"{socket.gethostname()}-{os.getpid()}".replace("/", "_")
        return cfg

    def default_identity(self) -> str:
        """The certificate a service presents when ``--identity`` is not given: a drone's own for the programs that
        speak for one drone (``sim``, ``field``), else the service's name."""
        drone = getattr(self, "drone", "")
        if self.SERVICE in ("sim", "field") and isinstance(drone, str) and drone and drone != "auto":
            return f"drone-{drone}"
        return self.SERVICE

    def check_secure(self) -> None:
        """With ``--certs``: settle the identity and check its files and endpoints now, so a bad setup is one line
        at start (``aerotwin X: error: ...``, exit 2), never a plain-TCP session."""
        import sys

        from .certs import CertError, check_endpoints, check_identity

        if not self.identity:
            self.identity = self.default_identity()
        if not self.instance and self.identity.startswith("drone-"):
            self.instance = self.identity[len("drone-"):]  # a drone's row allows health/{service}/{drone} only
        try:
            check_identity(self.certs, self.identity)
            check_endpoints(self.certs, [*self.connect, *self.listen])
        except CertError as e:
            print(f"aerotwin {self.SERVICE}: error: {e}", file=sys.stderr)
            raise SystemExit(2) from None

    @classmethod
    def check_env(cls, env: typing.Mapping[str, str], prog: str) -> None:
        """Strict mode (``AEROTWIN_STRICT_ENV``): every ``AEROTWIN_*`` variable is an option of this program."""
        try:
            strict = cls.STRICT and _parse_bool(env.get(STRICT_ENV, ""))
        except ValueError:
            _env_error(prog, f"environment variable {STRICT_ENV}={env[STRICT_ENV]!r}: not a boolean")
        if not strict:
            return
        known = cls.env_vars()
        unknown = sorted(k for k in env if k.startswith(ENV_PREFIX) and k not in known and k not in NOT_OPTIONS)
        if unknown:
            import difflib

            near = difflib.get_close_matches(unknown[0], sorted(known), n=1)
            _env_error(prog, f"environment variable {unknown[0]} is no option of {prog}"
                             + (f" (did you mean {near[0]}?)" if near else "")
                             + (f"; also unknown: {', '.join(unknown[1:])}" if unknown[1:] else ""))

    @classmethod
    def env_vars(cls) -> set[str]:
        return {_env_name(f) for f in dataclasses.fields(cls)}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def write_resolved(self, folder: str | os.PathLike) -> str:
        """Write the resolved configuration beside a run's results (``FOLDER/config.json``), as KISS-ICP saves its
        config with its results, so any figure can be reproduced: ``Cfg.read_resolved(path)`` rebuilds it.
        Atomic (a temporary file renamed), so a reader never sees half of one."""
        return write_resolved_json(folder, self.SERVICE, self.to_dict())

    @classmethod
    def read_resolved(cls: type[T], path: str | os.PathLike) -> T:
        """The config a run wrote with :meth:`write_resolved` (its service must be this class's)."""
        data = read_resolved_json(path, cls.SERVICE)
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data["config"].items() if k in names})

    def bus_args(self) -> list[str]:
        """The bus flags of this config, to hand on to a child process."""
        out = ["--mode", self.mode]
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.zenoh_config:
            out += ["--config", self.zenoh_config]
        if self.no_multicast_scouting:
            out.append("--no-multicast-scouting")
        if self.certs:
            out += ["--certs", self.certs, "--identity", self.identity]
        return out
