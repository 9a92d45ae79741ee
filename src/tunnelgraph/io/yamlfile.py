"""YAML input for user-written files (configs, survey manifests): PyYAML's safe loader with
duplicate mapping keys refused (plain `yaml.safe_load` keeps the last one silently)."""

from __future__ import annotations

from typing import Any

import yaml


class DuplicateKeyError(yaml.constructor.ConstructorError):
    """A mapping repeats a key; `problem_mark` is the repeated key's position."""


class _UniqueKeyLoader(yaml.SafeLoader):
    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)  # type: ignore[no-untyped-call]
            try:
                repeated = key in seen
            except TypeError:  # unhashable key: the base constructor reports it
                break
            if repeated:
                first = seen[key].start_mark.line + 1
                raise DuplicateKeyError(
                    None,
                    None,
                    f"duplicate key {key!r} (first given on line {first})",
                    key_node.start_mark,
                )
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str) -> Any:
    """Parse YAML like `yaml.safe_load`, but a repeated mapping key is a `yaml.YAMLError`
    whose `problem_mark` points at the repetition."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)


def yaml_error_text(exc: yaml.YAMLError) -> str:
    """'line L, column C: problem' of a YAML error (its position when it has one)."""
    mark = getattr(exc, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"{where}{problem}"
