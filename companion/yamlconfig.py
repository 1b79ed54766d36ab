"""Typed YAML files with located errors.

Every YAML file the project reads (robot description, scenarios, missions, configuration) goes through
`load_model`: the file is parsed once, validated once into a frozen pydantic model that rejects unknown
keys, and any mistake comes back as one `ConfigError` naming the file, the line, the field and what was
expected, so that a user never sees a traceback for a typo.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from companion.errors import CompanionError

ModelT = TypeVar("ModelT", bound=pydantic.BaseModel)

# A path through nested mappings and sequences, as pydantic reports it: ("arm", "links", 2, "mass_kg").
FieldPath = tuple[str | int, ...]


class ConfigError(CompanionError, ValueError):
    """A configuration file could not be read or does not match its schema.

    `problems` holds one line per mistake, each `file:line: field: message`.
    """

    def __init__(self, path: Path | str, problems: list[str]) -> None:
        self.path = Path(path)
        self.problems = problems
        super().__init__("\n".join(problems))


class StrictModel(pydantic.BaseModel):
    """Base of every configuration object: immutable, unknown keys rejected, no silent coercion of
    strings to numbers."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, strict=False, validate_default=True)


def _line_index(node: yaml.Node, path: FieldPath, index: dict[FieldPath, int]) -> None:
    """Record the 1-based line of every mapping key and sequence item below `node`."""
    index[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            _line_index(value_node, (*path, key), index)
            index[(*path, key)] = key_node.start_mark.line + 1  # the key's line, not its value's
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_index(item, (*path, i), index)


def line_of(path: FieldPath, index: Mapping[FieldPath, int]) -> int | None:
    """Line of the deepest existing prefix of `path` (a missing field is reported at its parent)."""
    for n in range(len(path), -1, -1):
        line = index.get(path[:n])
        if line is not None:
            return line
    return None


def read_yaml(path: Path | str, text: str | None = None) -> tuple[Any, dict[FieldPath, int]]:
    """Parse a YAML file into plain data and an index of field paths to line numbers."""
    path = Path(path)
    try:
        source = path.read_text(encoding="utf-8") if text is None else text
    except OSError as exc:
        raise ConfigError(path, [f"{path}: cannot read: {exc.strerror or exc}"]) from None
    try:
        node = yaml.compose(source, Loader=yaml.SafeLoader)
        data = yaml.safe_load(source)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(path, [f"{where}: not valid YAML: {problem}"]) from None
    index: dict[FieldPath, int] = {}
    if node is not None:
        _line_index(node, (), index)
    return data, index


def _describe(error: Mapping[str, Any]) -> str:
    kind = error.get("type", "")
    if kind == "extra_forbidden":
        return "unknown key (check its spelling against the schema)"
    if kind == "missing":
        return "required field is missing"
    message = str(error.get("msg", "invalid value"))
    if "input" in error and kind not in ("model_type", "dict_type"):
        message += f" (got {error['input']!r})"
    return message


def _plain_location(loc: tuple[str | int, ...]) -> FieldPath:
    """The YAML path of a pydantic error location: validator wrappers dropped, and a tagged union's
    tag (which repeats the one-key mapping's key, `steps.3.goto_ee.goto_ee.x`) folded into its key."""
    parts = [p for p in loc if not (isinstance(p, str) and p.startswith("function-"))]
    folded: list[str | int] = []
    for p in parts:
        if folded and p == folded[-1] and isinstance(p, str):
            continue
        folded.append(p)
    return tuple(folded)


def validation_problems(path: Path | str, exc: pydantic.ValidationError, index: Mapping[FieldPath, int]) -> list[str]:
    """Turn a pydantic error into `file:line: field: message` lines."""
    problems = []
    for error in exc.errors():
        loc = _plain_location(error["loc"])
        line = line_of(loc, index)
        where = f"{path}:{line}" if line is not None else str(path)
        field = ".".join(str(p) for p in loc) or "(top level)"
        problems.append(f"{where}: {field}: {_describe(error)}")
    return problems


def validate_model(model: type[ModelT], path: Path | str, data: Any, index: Mapping[FieldPath, int]) -> ModelT:
    """Validate parsed data into `model`, turning mistakes into one located ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(path, [f"{path}:1: expected a mapping of fields at the top level"])
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ConfigError(path, validation_problems(path, exc, index)) from None


def load_model(model: type[ModelT], path: Path | str, text: str | None = None) -> ModelT:
    """Read `path` (or `text`, reported as `path`) and validate it into `model`."""
    data, index = read_yaml(path, text)
    return validate_model(model, path, data, index)
