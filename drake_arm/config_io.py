"""Loading typed configurations from YAML, with errors that name the field.

Drake's ``yaml_load_typed`` rejects unknown keys and wrong types, but its
messages do not always say which field, what was given, and what is
allowed (an ``int`` field given ``five`` says only "invalid literal for
int()"). :func:`yaml_load_checked` checks the document field by field first,
so every bad input becomes one ``ValueError`` of one line such as::

    NmpcConfig.horizon = 'five' (in scenario.yaml) is not allowed: expected int

and a missing file a ``FileNotFoundError`` naming the file.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path


def _type_name(annotation) -> str:
    if isinstance(annotation, str):
        return annotation
    if typing.get_args(annotation):  # list[float], float | None, ...
        return str(annotation).replace("typing.", "")
    if getattr(annotation, "__module__", None) == "builtins":
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())


def yaml_load_checked(
    schema: type,
    *,
    owner: str,
    filename: str | Path | None = None,
    data: str | None = None,
    child_name: str | None = None,
):
    """``yaml_load_typed(schema=schema, ...)`` with one-line, field-naming errors.

    ``schema`` is a dataclass whose fields all have defaults; ``owner`` is
    the name used in messages (e.g. ``"NmpcConfig"``). Exactly one of
    ``filename`` and ``data`` is given. Raises FileNotFoundError for a
    missing file and ValueError for YAML that does not parse, is not a
    mapping, has unknown keys or a value of the wrong type.
    """
    from pydrake.common.yaml import yaml_dump, yaml_load, yaml_load_typed

    if (filename is None) == (data is None):
        raise ValueError(f"{owner}: give exactly one of filename and data")
    if filename is not None:
        source = str(filename)
        if not Path(filename).is_file():
            raise FileNotFoundError(f"{owner}: YAML file {source!r} does not exist")
    else:
        source = "YAML data"
    try:
        document = (
            yaml_load(filename=str(filename)) if filename is not None else yaml_load(data=data)
        )
    except Exception as error:  # yaml.YAMLError and friends: report, do not trace
        raise ValueError(f"{owner}: {source} is not valid YAML: {_one_line(error)}") from None
    if child_name is not None:
        if not isinstance(document, dict) or child_name not in document:
            raise ValueError(f"{owner}: {source} has no top-level key {child_name!r}")
        document = document[child_name]
    if document is None:
        document = {}
    if not isinstance(document, dict):
        raise ValueError(
            f"{owner} (in {source}) = {document!r} is not allowed: expected a mapping of "
            "field names to values"
        )
    fields = {field.name: field for field in dataclasses.fields(schema)}
    unknown = [key for key in document if key not in fields]
    if unknown:
        raise ValueError(
            f"{owner}: unknown field(s) {unknown} in {source}; allowed fields: {list(fields)}"
        )
    hints = typing.get_type_hints(schema)
    for key, value in document.items():
        try:
            yaml_load_typed(schema=schema, data=yaml_dump({key: value}))
        except Exception as error:
            raise ValueError(
                f"{owner}.{key} = {value!r} (in {source}) is not allowed: expected "
                f"{_type_name(hints.get(key, fields[key].type))} ({_one_line(error)})"
            ) from None
    return yaml_load_typed(schema=schema, data=yaml_dump(document))
