"""Scenario files as text: the YAML source, key paths with their lines, and the error messages.

Every problem found while loading is raised as one :class:`ScenarioError`
whose message names the file, the YAML line, the key path and what was
expected: ``<file>:<line>: <key path>: <problem>``.  A :class:`Source` keeps a
file's YAML node tree to put a line on any key path, and :meth:`Source.validate`
turns pydantic's errors into such messages (unknown keys get a did-you-mean).
"""

from __future__ import annotations

import difflib
import functools
import re
import types
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Iterable, Literal, Union, get_args, get_origin

from pydantic import BaseModel

from pgflow_cli.reading import InputFileError, read_text
from pgflow_cli.scenario.models import Scenario

if TYPE_CHECKING:
    import yaml

Loc = tuple[Union[str, int], ...]
"""A key path as a tuple: ``("buildings", 2, "radius")`` is ``buildings[2].radius``."""

Problem = tuple[Loc, str]
"""Where something is wrong (or risky) and what."""

_DISCRIMINATORS = ("shape", "kind")  # the keys that pick a building's or target's model

# Limits on what a scenario file may hold, checked before anything walks it (the shipped files are
# under 4 KiB and nest 5 levels).  MAX_YAML_NODES: no more values, aliases expanded, than a 256 KiB file
# without aliases could spell out, so an alias bomb is refused at once.
MAX_SCENARIO_BYTES = 256 << 10  # checked before the file is read: PyYAML composes it in a few seconds
MAX_YAML_DEPTH = 64            # lists and mappings nested, aliases followed
MAX_YAML_NODES = 1_000_000     # values once aliases are expanded
MAX_NUMBER_CHARS = 400         # digits of a whole number (Python reads no more than 4300)
MAX_MESSAGE_CHARS = 400        # an error or warning line: a huge value never floods the terminal

_SURROGATE = re.compile("[\ud800-\udfff]")


class ScenarioError(ValueError):
    """A scenario file is invalid; ``str(error)`` is one line for the user."""

    def __init__(self, message: str, *, path: Path | None = None,
                 key: str | None = None, line: int | None = None):
        super().__init__(message)
        self.path = path
        self.key = key
        self.line = line


@dataclass(frozen=True)
class ScenarioWarning:
    """A risky but valid choice, located like a :class:`ScenarioError`."""

    path: Path
    line: int | None
    key: str
    message: str

    def __str__(self) -> str:
        return _located(self.path, self.line, self.key, self.message)


def _located(path: Path, line: int | None, key: str, message: str) -> str:
    where = f"{path}:{line}" if line is not None else f"{path}"
    text = f"{where}: {key}: {message}" if key else f"{where}: {message}"
    return text if len(text) <= MAX_MESSAGE_CHARS else text[:MAX_MESSAGE_CHARS - 3] + "..."


def key_path(parts: Iterable[str | int]) -> str:
    """A key path as text: ``("buildings", 2, "radius")`` -> ``buildings[2].radius``."""
    text = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in parts)
    return text.lstrip(".")


YAML12_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$")
"""Floats with an exponent as YAML 1.2 (and so editors) read them, ``1e3`` and ``2.5e-3``; PyYAML's
YAML 1.1 reads them as text unless they have a dot and a signed exponent (``1.0e+3``)."""


@functools.cache
def yaml_loader() -> type:
    """The YAML loader of scenario files: PyYAML's safe loader, reading every :data:`YAML12_EXPONENT_FLOAT` as a number
    and refusing to nest deeper than :data:`MAX_YAML_DEPTH` (its composer recurses once per level)."""
    import yaml

    class ScenarioLoader(yaml.SafeLoader):
        depth = 0

        def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
            if self.depth >= MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                                                  self.peek_event().start_mark)
            self.depth += 1
            try:
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

    ScenarioLoader.add_implicit_resolver("tag:yaml.org,2002:float", YAML12_EXPONENT_FLOAT, list("-+.0123456789"))
    return ScenarioLoader


def _tab_problem(text: str, mark: yaml.Mark) -> str:
    """What a tab PyYAML cannot read means for the user, at ``mark`` (the tab)."""
    lines = text.splitlines()
    line = lines[mark.line] if mark.line < len(lines) else ""
    if "\t" in line[:len(line) - len(line.lstrip(" \t"))]:
        return "tabs are not allowed in YAML indentation; use spaces"
    return f"a tab (column {mark.column + 1}) cannot separate YAML values here; use spaces"


def _read_text(path: Path) -> str:
    """The file's text: a regular file of at most :data:`MAX_SCENARIO_BYTES`, UTF-8, no control characters."""
    try:
        return read_text(path, MAX_SCENARIO_BYTES, "a scenario file")
    except InputFileError as exc:
        raise ScenarioError(str(exc), path=path, line=exc.line) from None


def _refuse_expansion(path: Path, root: yaml.Node) -> None:
    """Refuse recursive aliases, nesting past :data:`MAX_YAML_DEPTH` and more than :data:`MAX_YAML_NODES`
    values once aliases are expanded, duplicate keys, and lone surrogates (``"\\uD800"``) in text; each node
    is visited once (an aliased one at its first key path)."""
    import yaml

    measured: dict[int, tuple[int, int]] = {}   # id(node) -> (values it expands to, levels below it)
    open_nodes: set[int] = set()

    def refuse(node: yaml.Node, loc: Loc, message: str) -> None:
        line = node.start_mark.line + 1
        raise ScenarioError(_located(path, line, key_path(loc), message), path=path, key=key_path(loc), line=line)

    def visit(node: yaml.Node, loc: Loc) -> tuple[int, int]:
        if id(node) in open_nodes:
            refuse(node, loc, "a recursive alias (an anchor used inside itself) cannot be read")
        if id(node) not in measured:
            if isinstance(node, yaml.ScalarNode) and _SURROGATE.search(node.value):
                refuse(node, loc, "text with a lone surrogate (like \"\\uD800\") is not valid Unicode")
            if node.tag == "tag:yaml.org,2002:int" and len(node.value) > MAX_NUMBER_CHARS:
                refuse(node, loc, f"a number of {len(node.value):,} characters is out of range")
            if isinstance(node, yaml.MappingNode):
                seen: dict[str, int] = {}             # key -> the line it was first given on
                for key in (key for key, _ in node.value if isinstance(key, yaml.ScalarNode)):
                    if key.value in seen and key.value != "<<":
                        refuse(key, (*loc, key.value), f"duplicate key {key.value!r} (first given on line "
                                                       f"{seen[key.value]})")
                    seen[key.value] = key.start_mark.line + 1
                children = [(child, (*loc, key.value if isinstance(key, yaml.ScalarNode) else "?"))
                            for key, value in node.value for child in (key, value)]
            elif isinstance(node, yaml.SequenceNode):
                children = [(child, (*loc, index)) for index, child in enumerate(node.value)]
            else:
                children = []
            if children and len(loc) + 1 >= MAX_YAML_DEPTH:
                refuse(node, loc, f"nested deeper than {MAX_YAML_DEPTH} levels (aliases followed)")
            open_nodes.add(id(node))
            count, height = 1, 0
            for child, child_loc in children:
                child_count, child_height = visit(child, child_loc)
                count, height = count + child_count, max(height, child_height + 1)
            open_nodes.discard(id(node))
            if count > MAX_YAML_NODES:
                refuse(node, loc, f"its aliases expand to {count:,} values, over the limit of {MAX_YAML_NODES:,}")
            measured[id(node)] = count, height
        count, height = measured[id(node)]
        if len(loc) + height >= MAX_YAML_DEPTH:
            refuse(node, loc, f"nested deeper than {MAX_YAML_DEPTH} levels (aliases followed)")
        return count, height

    visit(root, ())


class Source:
    """A scenario file's text as data plus its YAML node tree, to put line numbers on key paths."""

    def __init__(self, path: Path, root: yaml.Node, data: dict):
        self.path = path
        self.root = root
        self.data = data

    @classmethod
    def read(cls, path: Path, what: str = "name, arena and drones") -> Source:
        return cls.parse(path, _read_text(path), what)

    @classmethod
    def parse(cls, path: Path, text: str, what: str = "name, arena and drones") -> Source:
        """The source of YAML ``text`` read from ``path`` (or built for it: a sweep's varied scenario);
        ``what`` names the keys a file that is no mapping lacks."""
        import yaml

        loader = None
        try:
            loader = yaml_loader()(text)
            root = loader.get_single_node()
            if root is not None:
                _refuse_expansion(path, root)
            data = loader.construct_document(root) if root is not None else None
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = mark.line + 1 if mark is not None else None
            problem = (exc.problem or exc.context or "syntax error").removeprefix("but ")
            if "'\\t'" in problem and exc.problem_mark is not None:
                problem = _tab_problem(text, exc.problem_mark)
            elif exc.context and exc.problem and exc.context_mark is not None:
                problem += f" ({exc.context} started on line {exc.context_mark.line + 1})"
            raise ScenarioError(_located(path, line, "", f"invalid YAML: {problem}"), path=path, line=line) from None
        except yaml.YAMLError as exc:
            raise ScenarioError(f"{path}: invalid YAML: {exc}", path=path) from None
        finally:
            if loader is not None:
                loader.dispose()
        if not isinstance(data, dict):
            line = root.start_mark.line + 1 if root is not None else 1
            got = "an empty file" if data is None else f"{show(data)}"
            raise ScenarioError(_located(path, line, "", f"expected a mapping with {what}, got {got}"),
                                path=path, line=line)
        return cls(path, root, data)

    # -- locating
    def where(self, loc: Loc) -> tuple[str, int]:
        """Key path text and 1-based line of ``loc`` (a pydantic loc or a plain key path).

        Parts that name a discriminator tag (pydantic inserts ``"box"`` after ``buildings[0]``)
        are dropped; a key that is missing from the file gets the line of its parent.  A tag that
        is also a key (``kind: rigid_body, rigid_body: 7``) is the tag where more of the loc follows
        and the key holds no more (a number).
        """
        import yaml

        node, anchor, parts = self.root, self.root, []
        for at, element in enumerate(loc):
            if isinstance(node, yaml.MappingNode) and isinstance(element, str):
                entry = next(((k, v) for k, v in node.value if k.value == element), None)
                tagged = any(k.value in _DISCRIMINATORS and v.value == element for k, v in node.value)
                if tagged and (entry is None or (at + 1 < len(loc) and isinstance(entry[1], yaml.ScalarNode))):
                    continue
                parts.append(element)
                if entry is None:
                    node = None
                else:
                    anchor, node = entry
            elif isinstance(node, yaml.SequenceNode) and isinstance(element, int):
                parts.append(element)
                if 0 <= element < len(node.value):
                    anchor = node = node.value[element]
                else:
                    node = None
            else:
                parts.append(element)
                node = None
        return key_path(parts), anchor.start_mark.line + 1

    def error(self, loc: Loc, message: str) -> ScenarioError:
        key, line = self.where(loc)
        return ScenarioError(_located(self.path, line, key, message), path=self.path, key=key, line=line)

    def warning(self, loc: Loc, message: str) -> ScenarioWarning:
        key, line = self.where(loc)
        return ScenarioWarning(self.path, line, key, message)

    def raise_first(self, problems: Iterable[Problem]) -> None:
        """Raise the problem that comes first in the file, if any."""
        located = [(self.where(loc)[1], order, loc, message) for order, (loc, message) in enumerate(problems)]
        if located:
            _, _, loc, message = min(located, key=lambda item: item[:2])
            raise self.error(loc, message)

    # -- the checks

    def validate(self, model: type[BaseModel] = Scenario) -> Any:
        """The typed file (a :class:`Scenario`, or another ``model`` with a ``base_dir`` field, like a sweep's);
        raises for the first schema problem (the models' own rules included)."""
        from pydantic import ValidationError

        problems: list[Problem] = []
        if "base_dir" in self.data:
            problems.append((("base_dir",), _unknown_key("base_dir", _field_names((), model))))
        typed = None
        try:
            typed = model.model_validate({**self.data, "base_dir": self.path.resolve().parent})
        except ValidationError as exc:
            problems += [_pydantic_problem(error, model) for error in _root_causes(exc.errors())]
        self.raise_first(problems)
        return typed


# ------------------------------------------------------------- pydantic errors

def _root_causes(errors: list[dict]) -> list[dict]:
    """Drop errors that another error explains.

    An error on a container is explained by an error inside it; a missing key by an
    unknown key in the same mapping (most likely the same key, misspelt).
    """
    locs = [tuple(error["loc"]) for error in errors]
    misspelt_in = {loc[:-1] for error, loc in zip(errors, locs) if error["type"] == "extra_forbidden"}
    return [error for error, loc in zip(errors, locs)
            if not any(len(other) > len(loc) and other[:len(loc)] == loc for other in locs)
            and not (error["type"] == "missing" and loc[:-1] in misspelt_in)]


def type_options(annotation: Any) -> list:
    """The concrete types an annotation allows (Annotated, Optional and unions unwrapped)."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return type_options(get_args(annotation)[0])
    if origin is Union or origin is types.UnionType:
        return [option for arg in get_args(annotation) for option in type_options(arg)]
    return [] if annotation is type(None) else [annotation]


def is_model(option: Any) -> bool:
    return isinstance(option, type) and issubclass(option, BaseModel)


def _tags(model: type[BaseModel]) -> set[str]:
    """The values of the model's Literal fields (its discriminator tag)."""
    return {value for field in model.model_fields.values() if get_origin(field.annotation) is Literal
            for value in get_args(field.annotation)}


def _types_at(loc: Loc, root: type[BaseModel] = Scenario) -> list:
    """The types that a pydantic loc (tags included) of a ``root`` model may hold."""
    options: list = [root]
    for element in loc:
        following: list = []
        for option in options:
            if is_model(option):
                if element in option.model_fields:
                    following += type_options(option.model_fields[element].annotation)
                if element in _tags(option):        # a tag can also be a key: kind: rigid_body, rigid_body: 7
                    following.append(option)
            elif get_origin(option) is dict:   # a sweep's vary: any key
                following += type_options(get_args(option)[1])
            elif get_origin(option) is tuple and isinstance(element, int):
                args = get_args(option)
                if len(args) == 2 and args[1] is Ellipsis:
                    following += type_options(args[0])
                elif element < len(args):
                    following += type_options(args[element])
        options = following
    return options


def _field_names(loc: Loc, root: type[BaseModel] = Scenario) -> list[str]:
    names = {name for option in _types_at(loc, root) if is_model(option) for name in option.model_fields}
    return sorted(names - {"base_dir"})


def _fixed_length(loc: Loc, root: type[BaseModel]) -> int | None:
    lengths = {len(get_args(option)) for option in _types_at(loc, root)
               if get_origin(option) is tuple and Ellipsis not in get_args(option)}
    return lengths.pop() if len(lengths) == 1 else None


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the choice closest to ``word``, or "" when none is close."""
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _unknown_key(key: Any, fields: list[str]) -> str:
    hint = did_you_mean(key, fields)
    return f"unknown key {key!r}{hint}" if hint else f"unknown key {key!r}; expected one of: {', '.join(fields)}"


def format_point(point: Iterable[float]) -> str:
    """A point as ``(x, y, z)`` with the shortest exact-looking numbers, as every message writes one."""
    return "(" + ", ".join(f"{value:g}" for value in point) + ")"


SHOW_CHARS = 60   # how much of a value a message shows; show() renders no more than a few times this


def show(value: Any) -> str:
    """A short YAML-like rendering of a value for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        text = "[" + ", ".join(show(item) for item in value[:SHOW_CHARS // 2]) + "]"
    elif isinstance(value, dict):
        items = list(value.items())[:SHOW_CHARS // 2]
        text = "{" + ", ".join(f"{str(key)[:SHOW_CHARS]}: {show(item)}" for key, item in items) + "}"
    elif isinstance(value, str):
        text = repr(value[:SHOW_CHARS])
    else:
        text = str(value)
    limit = SHOW_CHARS  # keep the message on one readable line
    return text if len(text) <= limit else text[:limit - 3] + "..."


_BOUND_WORDS = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="),
                "less_than": ("lt", "<"), "less_than_equal": ("le", "<=")}
_EXPECTED = {
    "float_parsing": "a number", "float_type": "a number",
    "int_parsing": "a whole number", "int_type": "a whole number", "int_from_float": "a whole number",
    "bool_parsing": "true or false", "bool_type": "true or false",
    "tuple_type": "a list", "list_type": "a list",
    "model_type": "a mapping (key: value pairs)", "dict_type": "a mapping (key: value pairs)",
    "model_attributes_type": "a mapping (key: value pairs)",
    "finite_number": "a finite number",
}


_NUMBER_TEXT = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


def _is_number_text(value: Any) -> bool:
    """True for a string that would be a number without its quotes: a quoted ``"1e3"`` in the file."""
    return isinstance(value, str) and _NUMBER_TEXT.fullmatch(value.strip()) is not None


def _pydantic_problem(error: dict, root: type[BaseModel]) -> Problem:
    """One pydantic error of a ``root`` model as (loc, readable message)."""
    kind, loc = error["type"], tuple(error["loc"])
    ctx, got = error.get("ctx") or {}, error.get("input")
    if kind == "extra_forbidden":
        return loc, _unknown_key(loc[-1], _field_names(loc[:-1], root))
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        key = str(ctx.get("discriminator", "")).strip("'\"")
        tags = sorted(tag for option in _types_at(loc, root) if is_model(option) for tag in _tags(option))
        if kind == "union_tag_not_found":
            return (*loc, key), f"required key missing: one of {', '.join(tags)}"
        return (*loc, key), f"unknown {key} {ctx.get('tag')!r}{did_you_mean(ctx.get('tag'), tags)} " \
                            f"(expected one of: {', '.join(tags)})"
    if kind == "missing":
        if loc and isinstance(loc[-1], int):
            return loc[:-1], f"expected {_fixed_length(loc[:-1], root) or 'more'} values, got {len(got)}: {show(got)}"
        return loc, "required key missing"
    if kind == "string_too_long" or (kind == "too_long" and isinstance(got, str)):
        return loc, f"must be at most {ctx.get('max_length')} characters, got {len(got)}: {show(got)}"
    if kind in ("too_short", "too_long"):
        fixed = _fixed_length(loc, root)
        count = ctx.get("actual_length")
        if fixed is not None:
            return loc, f"expected {fixed} values, got {count}: {show(got)}"
        if kind == "too_short":
            return loc, f"needs at least {ctx.get('min_length')} item(s), got {count}"
        return loc, f"allows at most {ctx.get('max_length')} item(s), got {count}"
    if kind in _BOUND_WORDS:
        name, word = _BOUND_WORDS[kind]
        return loc, f"must be {word} {show(ctx.get(name))}, got {show(got)}"
    if kind in _EXPECTED:
        unquote = " (drop the quotes)" if kind in ("float_type", "int_type") and _is_number_text(got) else ""
        return loc, f"expected {_EXPECTED[kind]}, got {show(got)}{unquote}"
    if kind == "string_type":
        quote = " (quote it)" if isinstance(got, (int, float)) else ""
        return loc, f"expected a text string, got {show(got)}{quote}"
    if kind == "string_too_short":
        return loc, "must not be empty"
    if kind == "literal_error":
        return loc, f"expected {ctx.get('expected')}, got {show(got)}"
    if kind == "value_error":
        return loc, str(error["msg"]).removeprefix("Value error, ")
    message = str(error["msg"])
    return loc, f"{message[:1].lower()}{message[1:]}, got {show(got)}"

