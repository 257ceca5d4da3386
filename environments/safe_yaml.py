"""Reading YAML that a user was handed: safe, strict and bounded in time and memory.

Every YAML text opeb reads (a ``--config`` file, a ``--set`` value, an environment spec's
option) goes through :func:`load`. It builds only plain data (``yaml.SafeLoader``: no tags that
construct objects), and it refuses, with one :class:`YamlError` line, what ``yaml.safe_load``
lets through:

- a text longer than ``MAX_TEXT`` characters;
- a mapping that names the same key twice (``safe_load`` keeps the last one silently);
- a document that expands to more than ``MAX_NODES`` values once its aliases are followed: a
  ten-line "billion laughs" alias bomb is a few hundred nodes as written but ``10^9`` after
  expansion, and anything that walks it (validation, an error message) would take minutes and
  gigabytes. The expanded size is counted on the composed node graph with one visit per node,
  so counting is linear in the text however large the expansion.
"""

from __future__ import annotations

from typing import Any

import yaml

MAX_TEXT = 1 << 20  # characters: a config is a few kilobytes
MAX_NODES = 100_000  # values after following aliases; the largest shipped preset has ~150


class YamlError(ValueError):
    """YAML text that is malformed, ambiguous or too large to read; the message is one line."""


_MERGE_TAG = "tag:yaml.org,2002:merge"  # the ``<<`` of a merge key, not a key of its own


class _StrictLoader(yaml.SafeLoader):
    """``SafeLoader`` that refuses a key given twice in one mapping."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == _MERGE_TAG:
                continue
            key = self.construct_object(key_node, deep=False)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: construct_mapping itself reports it
                continue
            if duplicate:
                line = key_node.start_mark.line + 1
                raise YamlError(f"the key {key!r} appears twice in one mapping (line {line})")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load(text: str) -> Any:
    """The data of one YAML document, refusing what the module docstring lists."""
    if len(text) > MAX_TEXT:
        raise YamlError(f"the YAML text is {len(text):,} characters, more than {MAX_TEXT:,}")
    try:
        loader = _StrictLoader(text)
    except yaml.YAMLError as error:  # characters YAML does not allow
        raise YamlError(f"not valid YAML: {getattr(error, 'reason', None) or error}") from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        expanded = _expanded_size(node)
        if expanded > MAX_NODES:
            raise YamlError(
                f"the YAML expands to more than {MAX_NODES:,} values through its aliases "
                "(&anchor / *alias); write the values out"
            )
        return loader.construct_document(node)
    except YamlError:
        raise
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or "invalid syntax"
        raise YamlError(f"not valid YAML{where}: {problem}") from None
    except (ValueError, TypeError) as error:  # impossible dates (2001-13-45), unhashable keys
        raise YamlError(f"not valid YAML: {error}") from None
    except RecursionError:
        raise YamlError("not valid YAML: nested too deeply") from None
    finally:
        loader.dispose()


def _expanded_size(root: yaml.Node) -> int:
    """How many values ``root`` holds with every alias followed, or ``MAX_NODES + 1`` if more.

    A node reached through several aliases is the same object in the graph; its size is computed
    once (post-order, iteratively, so depth costs no stack) and then added per reference.
    """
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()  # entered, children not yet sized: meeting one again is a cycle
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in sizes:
            continue
        children = _children(node)
        if children_done or not children:
            total = 1 + sum(sizes[id(child)] for child in children)
            sizes[id(node)] = min(total, MAX_NODES + 1)
            open_nodes.discard(id(node))
            continue
        if id(node) in open_nodes:
            return MAX_NODES + 1  # an alias inside its own anchor: it expands without end
        open_nodes.add(id(node))
        stack.append((node, True))
        stack.extend((child, False) for child in children if id(child) not in sizes)
    return sizes[id(root)]


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []
