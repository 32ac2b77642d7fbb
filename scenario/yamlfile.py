"""The one YAML loader of the project's input files (scenario files, sweep files).

A file is read and composed into PyYAML's node tree (:class:`YamlDoc`), so that every
value keeps the line it came from (:meth:`YamlDoc.line`, the node -> line mapping), and
every error is a :class:`ConfigError` "file:line: key: what, expected what". A node put
into the tree from elsewhere (a ``--set`` override, a sweep point: :func:`plain_node`)
carries its origin instead of a line, and an error at it names that origin.

Imports nothing of the project (only the standard library and PyYAML).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import yaml


class ConfigError(ValueError):
    """An input file does not validate. The message names file, line, key path, expectation."""

    def __init__(self, message: str, file: str | None = None, line: int | None = None,
                 path: str | None = None):
        self.file, self.line, self.path, self.detail = file, line, path, message
        where = file or "<scenario>"
        if line is not None:
            where += f":{line}"
        super().__init__(f"{where}: {path + ': ' if path else ''}{message}")


class OriginMark(yaml.Mark):
    """The mark of a node that did not come from the file (an override): errors name ``origin``."""

    def __init__(self, origin: str):
        super().__init__(origin, 0, 0, 0, None, None)
        self.origin = origin


def plain_node(value: Any, origin: str) -> yaml.Node:
    """A plain (YAML) value as a node tree whose every node carries ``origin`` (an
    :class:`OriginMark`): how a value given outside the file enters its tree."""
    root = yaml.compose(yaml.safe_dump(value), Loader=yaml.SafeLoader)
    mark = OriginMark(origin)
    stack = [root]
    while stack:
        n = stack.pop()
        n.start_mark = n.end_mark = mark
        if isinstance(n, yaml.SequenceNode):
            stack.extend(n.value)
        elif isinstance(n, yaml.MappingNode):
            stack.extend(x for kv in n.value for x in kv)
    return root


def kind(node: yaml.Node) -> str:
    """``mapping``, ``list`` or ``value``: what a node is, as an error names it."""
    return {yaml.MappingNode: "mapping", yaml.SequenceNode: "list"}.get(type(node), "value")


def is_null(node: yaml.Node | None) -> bool:
    """True for an absent value or an explicit YAML null."""
    return node is None or (isinstance(node, yaml.ScalarNode) and node.tag == "tag:yaml.org,2002:null")


def walk(root: yaml.Node, *keys: str) -> tuple[yaml.Node, bool]:
    """(the deepest node along the mapping keys ``keys`` from ``root`` that the tree has,
    whether it has the whole path): where an error about a key path points."""
    n = root
    for k in keys:
        if not isinstance(n, yaml.MappingNode):
            return n, False
        nxt = next((v for kn, v in n.value if kn.value == k), None)
        if nxt is None:
            return n, False
        n = nxt
    return n, True


class YamlDoc:
    """One composed YAML file: ``root`` (a node, never None) and the errors at its nodes."""

    def __init__(self, file: str, root: yaml.Node):
        self.file, self.root = file, root

    def line(self, node: yaml.Node | None) -> int | None:
        """The 1-based line of ``node`` in the file; None for no node or one from an override."""
        if node is None or isinstance(node.start_mark, OriginMark):
            return None
        return node.start_mark.line + 1

    def where(self, node: yaml.Node | None) -> str:
        """``file:line`` of ``node`` (the origin of an override's node), as errors and
        the origins of values taken from the file start."""
        if node is not None and isinstance(node.start_mark, OriginMark):
            return node.start_mark.origin
        line = self.line(node)
        return self.file if line is None else f"{self.file}:{line}"

    def err(self, node: yaml.Node | None, path: str | None, msg: str) -> ConfigError:
        """The error ``msg`` about the key ``path`` at ``node``: the file and the node's
        line, or the override that put the node there."""
        if node is not None and isinstance(node.start_mark, OriginMark):
            return ConfigError(msg, node.start_mark.origin, None, path)
        return ConfigError(msg, self.file, self.line(node), path)

    def value(self, node: yaml.Node, path: str) -> Any:
        """The plain Python value of ``node`` (a scalar, a list, a mapping), as safe YAML
        constructs it; a tag safe YAML does not construct is an error at the node."""
        try:
            return yaml.safe_load(yaml.serialize(node))
        except yaml.YAMLError:  # e.g. !!python/name:...
            raise self.err(node, path, f"unsupported YAML tag {node.tag!r}: expected a plain value") from None

    def scalar(self, node: yaml.Node, path: str) -> Any:
        """The value of a scalar node; a list or a mapping is an error."""
        if not isinstance(node, yaml.ScalarNode):
            raise self.err(node, path, f"expected a single value, got a {kind(node)}")
        return self.value(node, path)

    def mapping(self, node: yaml.Node, path: str, expected: str = "a mapping"
                ) -> Iterator[tuple[str, yaml.Node, yaml.Node]]:
        """(key, key node, value node) of a mapping node, in file order: every key a string,
        none twice (each checked as it is reached, so the first bad line is the one named)."""
        if not isinstance(node, yaml.MappingNode):
            raise self.err(node, path or "<top>", f"expected {expected}, got a {kind(node)}")
        seen: set[str] = set()
        for knode, vnode in node.value:
            key = self.scalar(knode, path or "<top>")
            if not isinstance(key, str):
                raise self.err(knode, path or "<top>", f"expected a string key, got {key!r}")
            kpath = f"{path}.{key}" if path else key
            if key in seen:
                raise self.err(knode, kpath, "key given twice")
            seen.add(key)
            yield key, knode, vnode


def load_yaml(path: str | Path, *, empty: str, not_found: str = "file not found") -> YamlDoc:
    """Read and compose the YAML file ``path``. ConfigError: ``not_found`` (the file is not
    there), cannot read, not valid YAML (with the line), ``empty`` (no document)."""
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(not_found, file) from None
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", file) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start}): expected a YAML file", file) from None
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise ConfigError(f"not valid YAML: {getattr(exc, 'problem', exc)}", file,
                          mark.line + 1 if mark else None) from None
    if root is None:
        raise ConfigError(f"file is empty: {empty}", file)
    return YamlDoc(file, root)
