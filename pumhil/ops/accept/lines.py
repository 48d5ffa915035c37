"""The script's YAML with the line of every key and item, for ``FILE:LINE:`` messages.

Built on pumhil's strict loader (pumhil/config/inputs.py: duplicate keys refused, YAML 1.2
numbers, bounded aliases), so a script is read by the same rules as every other input.
"""

from __future__ import annotations

from typing import Any

import yaml

from pumhil.config.inputs import StrictLoader

__all__ = ["LDict", "LList", "ScriptLoader", "line_dict"]


class LDict(dict[Any, Any]):
    """A mapping that remembers its own line and the line of each key (1-based)."""

    line = 0
    lines: dict[Any, int]

    def line_of(self, key: Any) -> int:
        return self.lines.get(key, self.line)


class LList(list[Any]):
    """A sequence that remembers its own line and the line of each item (1-based)."""

    line = 0
    lines: list[int]


def line_dict(d: dict[Any, Any], line: int) -> LDict:
    """``d`` as an :class:`LDict` whose keys all point at ``line`` (a mapping YAML did not give
    lines for, or none at all)."""
    if isinstance(d, LDict):
        return d
    out = LDict(d)
    out.line, out.lines = line, {}
    return out


class ScriptLoader(StrictLoader):
    """pumhil's strict YAML, keeping the line of every key and item."""


def _construct_mapping(loader: ScriptLoader, node: yaml.MappingNode) -> LDict:
    d = LDict(loader.construct_mapping(node, deep=True))  # duplicates refused, merges done
    d.line = node.start_mark.line + 1
    d.lines = {loader.construct_object(k): k.start_mark.line + 1 for k, _ in node.value}
    return d


def _construct_sequence(loader: ScriptLoader, node: yaml.SequenceNode) -> LList:
    out = LList(loader.construct_object(n, deep=True) for n in node.value)
    out.line = node.start_mark.line + 1
    out.lines = [n.start_mark.line + 1 for n in node.value]
    return out


ScriptLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
ScriptLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)
