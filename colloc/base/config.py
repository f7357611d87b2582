"""The one typed TOML reader behind unit.toml, swarm.toml and scenario files, and the one
endpoint grammar.

Rules every file follows: a key's default is its dataclass field's default (written once, in
the dataclass); a wrong type, a NaN or infinite number, a bool where a number is expected
(TOML's ``true`` is not 1) or an unknown key is a :class:`ConfigError` naming the file, the
line (best effort: tomllib gives no positions, so the key is looked up in the text) and the
key. How the key is spelled in a message is the file's :class:`Style`, so each file's errors
read as they always did, with the line added.

Endpoints (:func:`parse_endpoint`): ``udpin:HOST:PORT`` listens, ``udpout:HOST:PORT`` sends,
``udpbcast:ADDR:PORT`` broadcasts, ``mcast:GROUP:PORT`` joins a multicast group,
``tcp:HOST:PORT`` connects, ``serial:/dev/X[:BAUD]`` opens a serial port. The old ``udp:``
meant listen in one place and send in another: it is accepted where its meaning is known,
with a FutureWarning naming the new form (docs/configuration.md).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from colloc.base.errors import ConfigError

__all__ = ["REQUIRED", "SWARM_STYLE", "UNIT_STYLE", "Endpoint", "Source", "Style", "Table",
           "find_line", "parse_endpoint", "read_file", "read_fields"]

REQUIRED = object()  # get(): no default, the key must be there

# ---------------------------------------------------------------------------------------------
# where a key is in the text


_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")


def _split_key(dotted: str) -> list[str]:
    """``a."b.c".d`` -> ["a", "b.c", "d"] (TOML dotted keys; best effort)."""
    parts = re.findall(r'"([^"]*)"|\'([^\']*)\'|([^.\s]+)', dotted)
    return [next(p for p in groups if p) if any(groups) else "" for groups in parts]


def _blocks(text: str) -> list[tuple[tuple, int, list[tuple[int, str]]]]:
    """The text cut at its table headers: (table path, header line, [(line, text)])."""
    counts: dict[tuple, int] = {}
    blocks: list[tuple[tuple, int, list]] = [((), 0, [])]
    for number, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line)
        if m is None or "=" in m.group(2):
            blocks[-1][2].append((number, line))
            continue
        names = _split_key(m.group(2))
        path: list = []
        for i, name in enumerate(names):
            path.append(name)
            last = i == len(names) - 1
            if last and m.group(1) == "[[":
                key = tuple(path)
                counts[key] = counts.get(key, -1) + 1
                path.append(counts[key])
            elif tuple(path) in counts:  # a sub-table of an array's latest element
                path.append(counts[tuple(path)])
        blocks.append((tuple(path), number, []))
    return blocks


def _key_line(lines: list[tuple[int, str]], key: str) -> int | None:
    pattern = re.compile(r"^\s*(?:\"%s\"|'%s'|%s)\s*[=.]" % ((re.escape(key),) * 3))
    for number, line in lines:
        if pattern.match(line):
            return number
    return None


def find_line(text: str | None, table: tuple, key: str | None = None) -> int | None:
    """The line of ``key`` in the table at path ``table`` (names and array indices), else of
    the nearest enclosing thing found (the table's header, the inline table's key); None when
    nothing is found. Best effort: multi-line strings and arrays are not parsed."""
    if not text:
        return None
    blocks = _blocks(text)
    for path, header, lines in blocks:
        if path == tuple(table):
            found = _key_line(lines, key) if key is not None else None
            return found or (header or None)
    # the table is inline (``7 = { top = ... }``) or dotted inside an enclosing block
    best = None
    for path, header, lines in blocks:
        n = len(path)
        if path == tuple(table)[:n] and n < len(table) and (best is None or n > len(best[0])):
            best = (path, header, lines)
    if best is None:
        return None
    rest = tuple(table)[len(best[0]):]
    if isinstance(rest[0], int):
        return best[1] or None
    return _key_line(best[2], str(rest[0])) or (best[1] or None)


# ---------------------------------------------------------------------------------------------
# how a file names a key in its messages


def _label(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


@dataclass(frozen=True)
class Style:
    """How a file spells "key K of table T: message" (each file keeps its own wording)."""

    where: Callable[[str, str, str], str]  # (table label, key, message) -> text
    unknown: Callable[[str, str, list], str]  # (table label, key, known keys) -> text


UNIT_STYLE = Style(
    where=lambda t, k, m: f"[{t}] {k}: {m}" if t else f"{k}: {m}",
    unknown=lambda t, k, known: (f"[{t}] {k}: " if t else f"{k}: ") + "unknown key (typo?)",
)


def _swarm_where(t: str) -> str:
    return t if "[" in t else f"[{t}]"


# swarm.toml's wording (its [ros2] table too): "unit[0]: rate_hz must be ...",
# "[swarm]: unknown key 'x' (known: [...])"
SWARM_STYLE = Style(
    where=lambda t, k, m: f"{_swarm_where(t)}: {k} {m}" if t else f"{k} {m}",
    unknown=lambda t, k, known: (f"{_swarm_where(t)}: " if t else "")
    + f"unknown key {k!r} (known: {known})",
)


# ---------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True)
class Source:
    """The file being read: its path (in messages; relative paths resolve against its folder),
    its text (to find lines; None for a dict that came from elsewhere) and its style."""

    path: Path
    text: str | None = None
    style: Style = UNIT_STYLE
    name: str | None = None  # how messages name the file; default: the path

    def error(self, table: tuple, key: str | None, message: str) -> ConfigError:
        line = find_line(self.text, table, key)
        at = f"{self.path if self.name is None else self.name}" + (f":{line}" if line else "")
        return ConfigError(f"{at}: {message}" if at else message)


def read_file(path: str | Path, what: str = "") -> tuple[dict, str]:
    """(parsed TOML, its text); an unreadable file or bad TOML is a ConfigError naming it."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read{' ' + what if what else ''}: "
                          f"{exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text ({exc.reason})") from exc
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


_KIND_NAMES = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
               list: "an array", tuple: "an array", dict: "a table", Path: "a path string"}


def _kind_name(kinds: tuple) -> str:
    return " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)


def _finite(value) -> bool:
    return not isinstance(value, float) or math.isfinite(value)


class Table:
    """One TOML table being read: typed getters; every error names the file, line and key."""

    def __init__(self, source: Source, data, path: tuple = ()):
        if not isinstance(data, dict):
            raise source.error(path, None, source.style.where(
                _label(path[:-1]), str(path[-1]) if path else "", "must be a table"))
        self.source, self.data, self.path = source, data, tuple(path)
        self.used: set[str] = set()

    @property
    def label(self) -> str:
        return _label(self.path)

    def error(self, key: str, message: str) -> ConfigError:
        return self.source.error(self.path, key.split("[")[0],
                                 self.source.style.where(self.label, key, message))

    def get(self, key: str, kinds, default=REQUIRED, check=None, why: str = ""):
        """The value of ``key`` as one of ``kinds`` (float takes an int; bool is never a
        number; tuple takes an array). ``check(value)`` returns True/None when fine, False
        (then ``why`` is the message) or a message string."""
        self.used.add(key)
        if key not in self.data:
            if default is REQUIRED:
                raise self.error(key, "missing (a required key)")
            return default
        value = self.data[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if isinstance(value, bool):
            ok = bool in kinds
        elif float in kinds and isinstance(value, int):
            value, ok = float(value), True
        elif tuple in kinds and isinstance(value, list):
            value, ok = tuple(value), True
        else:
            ok = isinstance(value, tuple(k for k in kinds if k is not tuple))
        if not ok:
            raise self.error(key, f"must be {_kind_name(kinds)}, got "
                                  f"{type(value).__name__} {value!r}")
        # TOML has nan and inf; no colloc setting means either (a NaN offset would reach the
        # autopilot as a NaN pose)
        if not _finite(value):
            raise self.error(key, f"must be finite, got {value!r}")
        if check is not None:
            verdict = check(value)
            if verdict is False:
                raise self.error(key, f"{why}, got {value!r}")
            if isinstance(verdict, str) and verdict:
                raise self.error(key, f"{verdict}, got {value!r}")
        if isinstance(value, tuple | list) and not all(
                _finite(v) for v in value if not isinstance(v, list | dict)):
            raise self.error(key, f"must hold finite numbers, got {value!r}")
        return value

    def endpoint(self, key: str, allowed, default=None, *, udp_means: str | None = None):
        """An endpoint URL (:func:`parse_endpoint`), returned as written (or ``default``); an
        old ``udp:`` comes back in its new form."""
        url = self.get(key, str, default)
        if url is None:
            return None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                parse_endpoint(url, allowed, udp_means=udp_means, role="")
            except ConfigError as exc:
                raise self.error(key, str(exc)) from None
        for w in caught:  # the deprecation, said against the file, line and key
            warnings.warn(str(self.error(key, str(w.message))), w.category, stacklevel=2)
        if url.startswith("udp:"):  # carried on in the new form, so it is warned about once
            return f"{udp_means}:{url[4:]}"
        return url

    def path_value(self, key: str, default=None) -> Path | None:
        """A path string, relative to the file's folder; ``~`` expanded."""
        value = self.get(key, str, default, lambda v: bool(v), "must not be empty")
        if value is None:
            return None
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.source.path.parent / p

    def sub(self, key: str, required: bool = False) -> Table:
        value = self.get(key, dict, REQUIRED if required else {})
        return Table(self.source, value, self.path + (key,))

    def array(self, key: str, required: bool = False) -> list[Table]:
        """An array of tables (``[[key]]``), one Table per element."""
        items = self.get(key, list, REQUIRED if required else [])
        return [Table(self.source, item, self.path + (key, i)) for i, item in enumerate(items)]

    def only(self, allowed) -> None:
        """Refuse any key not in ``allowed`` now (before reading, where a misspelt table name
        must be named rather than the required key its absence leaves missing)."""
        extra = sorted(set(self.data) - set(allowed))
        if extra:
            raise self.source.error(self.path, extra[0], self.source.style.unknown(
                self.label, extra[0], sorted(allowed)))

    def finish(self) -> None:
        """Every key must have been read: a typo never falls back to a default silently."""
        self.only(self.used)


def _kinds_of(hint) -> tuple[tuple, bool]:
    """(accepted TOML kinds, may be None) of a dataclass field's type."""
    args = typing.get_args(hint)
    optional = False
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        optional = type(None) in args
        kinds = tuple(a for a in args if a is not type(None))
    else:
        kinds = (hint,)
    out = []
    for k in kinds:
        origin = typing.get_origin(k) or k
        out.append(tuple if origin is tuple else origin)
    return tuple(out), optional


def read_fields(table: Table, cls, rules: dict | None = None, *, skip=(), defaults=None,
                finish: bool = True) -> dict:
    """Read the fields of dataclass ``cls`` from ``table``: kinds from the field types,
    defaults from the field defaults (``defaults`` overrides some), ``rules`` maps a key to
    ``(check, why)``. Fields in ``skip`` are left to the caller. Returns the keyword dict."""
    rules, defaults = rules or {}, defaults or {}
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        kinds, _ = _kinds_of(hints[f.name])
        if f.name in defaults:
            default = defaults[f.name]
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = REQUIRED
        check, why = rules.get(f.name, (None, ""))
        if kinds == (Path,):
            out[f.name] = table.path_value(f.name, None if default is REQUIRED else default)
        else:
            out[f.name] = table.get(f.name, kinds, default, check, why)
    if finish:
        table.finish()
    return out


# ---------------------------------------------------------------------------------------------
# endpoints

ENDPOINT_KINDS = ("udpin", "udpout", "udpbcast", "mcast", "tcp", "serial")


@dataclass(frozen=True)
class Endpoint:
    kind: str  # one of ENDPOINT_KINDS
    host: str = ""  # serial: the device path
    port: int = 0  # serial: the baud rate (0: the caller's default)

    @property
    def url(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.host}" + (f":{self.port}" if self.port else "")
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(url, allowed=ENDPOINT_KINDS, *, udp_means: str | None = None,
                   role: str = "endpoint") -> Endpoint:
    """Parse one endpoint URL (the grammar in this module's docstring); ``allowed`` limits the
    kinds. ``udp_means`` is what the old ``udp:`` meant for this role (accepted with a
    FutureWarning); None refuses it. Raises ConfigError naming the URL and the forms."""
    forms = " or ".join(_FORMS[k] for k in allowed)
    role = f"{role} {url!r}" if role else repr(url)  # how messages name it
    if not isinstance(url, str) or ":" not in url:
        raise ConfigError(f"{role}: use {forms}")
    kind, rest = url.split(":", 1)
    if kind == "udp":
        if udp_means is None or udp_means not in allowed:
            raise ConfigError(f"{role}: 'udp:' is ambiguous; use {forms}")
        warnings.warn(f"{role}: 'udp:' is deprecated; here it means "
                      f"{udp_means}:{rest} (write that)", FutureWarning, stacklevel=2)
        kind = udp_means
    if url.startswith("/dev/") and "serial" in allowed:  # a bare device path: serial
        kind, rest = "serial", url
    if kind not in allowed:
        raise ConfigError(f"{role}: use {forms}")
    if kind == "serial":
        path, _, baud = rest.partition(":")
        if not path.startswith("/") or (baud and not baud.isdigit()) or baud == "0":
            raise ConfigError(f"{role}: use {_FORMS['serial']}")
        return Endpoint("serial", path, int(baud or 0))
    host, sep, port = rest.rpartition(":")
    if not sep or ":" in host:
        raise ConfigError(f"{role}: use {forms}")
    try:
        port_n = int(port)
    except ValueError:
        raise ConfigError(f"{role}: port is not a number") from None
    if not 0 <= port_n <= 65535:
        raise ConfigError(f"{role}: port out of range")
    if kind == "tcp" and not (host and port_n):
        raise ConfigError(f"{role}: use {_FORMS['tcp']}")
    return Endpoint(kind, host or "0.0.0.0", port_n)


_FORMS = {"udpin": "udpin:HOST:PORT", "udpout": "udpout:HOST:PORT",
          "udpbcast": "udpbcast:ADDR:PORT", "mcast": "mcast:GROUP:PORT", "tcp": "tcp:HOST:PORT",
          "serial": "serial:/dev/PATH[:BAUD]"}
