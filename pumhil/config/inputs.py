"""Bounded, strict reading of input files: file type, size, UTF-8 text and YAML.

Every YAML input goes through :class:`StrictLoader`, a ``yaml.SafeLoader`` that

* refuses a duplicate mapping key, naming both lines (a second ``limits:`` block would
  otherwise silently replace the first);
* reads numbers as YAML 1.2 does: ``1e-3``, ``1E3`` and ``1.0e3`` are floats (YAML 1.1 and
  so PyYAML make them strings);
* bounds alias expansion (the "billion laughs"), nesting depth and, in :func:`read_text`,
  the file's size.

:func:`open_regular` refuses a directory, a FIFO or a device before reading a byte (opened
non-blocking, so a FIFO never blocks). Errors are :class:`InputError`: a message and, where
one applies, a 1-based line.

This file exists twice, as ``pumhil/config/inputs.py`` and ``firmware_sim/inputs.py``, identical
(a test compares them): the host and the simulator must not import each other, yet must read
YAML with the same strictness.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Any, BinaryIO

import yaml

MAX_YAML_BYTES = 1_000_000   # a config is a few kB; 1 MB of pure-Python YAML takes ~3 s
MAX_NODES = 100_000          # values in a document after alias expansion
MAX_DEPTH = 100              # nesting levels (the configs have fewer than 10)

__all__ = ["MAX_DEPTH", "MAX_NODES", "MAX_YAML_BYTES", "InputError", "StrictLoader", "decode",
           "load_yaml", "load_yaml_file", "open_regular", "read_text"]


class InputError(ValueError):
    """A refused input. ``line`` is 1-based, 0 where no line applies."""

    def __init__(self, message: str, line: int = 0):
        self.message = message
        self.line = line
        super().__init__(message)

    def where(self, source: str) -> str:
        """``source:line: message`` (or ``source: message``)."""
        return f"{source}:{self.line}: {self.message}" if self.line else f"{source}: {self.message}"


# ---------------------------------------------------------------------------- files

def open_regular(path: str | Path) -> BinaryIO:
    """Open a regular file for reading in binary; anything else is an :class:`InputError`."""
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer. The check is an fstat of the
        # open file, not a stat of the name before: nothing can be swapped in between.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise InputError("file not found") from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise InputError(f"not a regular file ({_kind(mode)})")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "an unknown kind"


def read_text(path: str | Path, limit: int = MAX_YAML_BYTES) -> str:
    """A regular file's text, at most ``limit`` bytes of UTF-8 without NUL bytes."""
    with open_regular(path) as fh:
        data = fh.read(limit + 1)  # not st_size: a file may grow, /proc files report 0
    if len(data) > limit:
        raise InputError(f"larger than the limit of {_size(limit)} for this file")
    return decode(data)


def _size(n: int) -> str:
    return f"{n / 1e6:g} MB" if n >= 1_000_000 else f"{n / 1e3:g} kB"


def decode(data: bytes) -> str:
    """UTF-8 text; a NUL byte (a binary file) or invalid UTF-8 is an :class:`InputError`."""
    nul = data.find(b"\0")
    if nul >= 0:
        raise InputError("a binary file, not text (NUL byte)", data.count(b"\n", 0, nul) + 1)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"not UTF-8 text (byte 0x{data[exc.start]:02x})",
                         data.count(b"\n", 0, exc.start) + 1) from None
    return text.removeprefix("\ufeff")


# ---------------------------------------------------------------------------- YAML

# YAML 1.2 core schema floats (PyYAML resolves YAML 1.1's, which need a dot and a signed
# exponent). Tried after YAML 1.1's int and float resolvers, so integers stay integers.
_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
                           |[-+]?\.(?:inf|Inf|INF)
                           |\.(?:nan|NaN|NAN))$""", re.VERBOSE)
_MERGE_TAG = "tag:yaml.org,2002:merge"


class _Refused(yaml.composer.ComposerError):
    """A document refused by a rule of :class:`StrictLoader` (not a syntax error)."""


class StrictLoader(yaml.SafeLoader):
    """SafeLoader with YAML 1.2 floats, refused duplicate keys, bounded aliases and depth."""

    max_nodes = MAX_NODES
    max_depth = MAX_DEPTH

    def __init__(self, stream: Any):
        super().__init__(stream)
        self._nodes = 0              # nodes so far, an alias counted as the tree it expands to
        self._open: list[int] = []   # per node being composed: the height of its tallest child
        self._anchored: dict[int, tuple[int, int]] = {}  # id(node) -> (size, height) expanded

    def compose_node(self, parent: Any, index: Any) -> Any:
        # counted while composing: a bomb is refused before it is built, never expanded
        event = self.peek_event()
        if len(self._open) >= self.max_depth:
            raise self._refuse(f"nested more than {self.max_depth} levels deep (the limit)", event)
        self._open.append(0)
        before = self._nodes
        try:
            node = super().compose_node(parent, index)
        finally:
            tallest = self._open.pop()
        alias = isinstance(event, yaml.AliasEvent)
        self._account(*(self._alias(node, event) if alias else (1, tallest + 1)), event)
        if event.anchor is not None and not alias:
            self._anchored[id(node)] = (self._nodes - before, tallest + 1)
        return node

    def _account(self, size: int, height: int, event: Any) -> None:
        self._nodes += size
        if self._nodes > self.max_nodes:
            raise self._refuse(f"more than {self.max_nodes} values once aliases are expanded "
                               "(the limit)", event)
        if len(self._open) + height > self.max_depth:
            raise self._refuse(f"nested more than {self.max_depth} levels deep once aliases are "
                               "expanded (the limit)", event)
        if self._open:
            self._open[-1] = max(self._open[-1], height)

    def _alias(self, node: Any, event: Any) -> tuple[int, int]:
        if id(node) not in self._anchored:  # its anchor is still open: the alias is inside it
            raise self._refuse("an alias refers to the node that contains it (a recursive "
                               "document)", event)
        return self._anchored[id(node)]

    @staticmethod
    def _refuse(message: str, event: Any) -> Exception:
        return _Refused(None, None, message, event.start_mark)

    def construct_mapping(self, node: Any, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            self._refuse_duplicates(node)  # before flatten_mapping: '<<' merges may be overridden
        return super().construct_mapping(node, deep=deep)

    def _refuse_duplicates(self, node: yaml.MappingNode) -> None:
        first: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == _MERGE_TAG or not isinstance(key_node, yaml.ScalarNode):
                continue
            key = self.construct_object(key_node)
            if key in first:
                raise _Refused(None, None, f"duplicate key {key!r} (first at line {first[key]})",
                               key_node.start_mark)
            first[key] = key_node.start_mark.line + 1


StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def load_yaml(text: str, loader: type[StrictLoader] = StrictLoader) -> Any:
    """Parse one YAML document with ``loader``; errors are :class:`InputError`."""
    try:
        return yaml.load(text, Loader=loader)
    except yaml.MarkedYAMLError as exc:
        raise _marked(exc) from None
    except yaml.reader.ReaderError as exc:
        raise InputError(f"malformed YAML: special character #x{exc.character:04x} not allowed",
                         text.count("\n", 0, exc.position) + 1) from None
    except yaml.YAMLError as exc:
        raise InputError(f"malformed YAML: {exc}") from None


def load_yaml_file(path: str | Path, limit: int = MAX_YAML_BYTES) -> Any:
    """:func:`read_text` then :func:`load_yaml`."""
    return load_yaml(read_text(path, limit))


def _marked(exc: yaml.MarkedYAMLError) -> InputError:
    mark = exc.problem_mark or exc.context_mark
    problem = exc.problem or exc.context or "malformed"
    if isinstance(exc, (_Refused, yaml.constructor.ConstructorError)):
        msg = problem  # our refusals and unknown tags say what is wrong on their own
    else:
        msg = f"malformed YAML: {problem}" + (f" (column {mark.column + 1})" if mark else "")
    return InputError(msg, mark.line + 1 if mark else 0)
