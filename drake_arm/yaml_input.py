"""Reading a scenario's YAML with limits: what Drake's ``yaml_load`` reads, checked first.

``pydrake.common.yaml.yaml_load`` parses with PyYAML's pure-Python ``SafeLoader`` (a
subclass that turns a tagged mapping such as ``!PidSpec {...}`` into a dict with a
``_tag`` key). It accepts duplicate keys (the last wins), expands aliases without
bound, recurses once per nesting level and reads files of any size. :func:`parse_yaml`
reads the same documents with the same ``SafeLoader`` rules, and refuses, with one line
naming the line and column:

* a file larger than :data:`MAX_YAML_BYTES` (before parsing; a scenario is a few KB);
* mappings and lists nested deeper than :data:`MAX_YAML_DEPTH` levels;
* more than :data:`MAX_YAML_ALIASES` aliases (``*name``), a recursive alias, or a
  document of more than :data:`MAX_YAML_VALUES` values once every alias is expanded
  (a "billion laughs" document of a few hundred bytes);
* a key given twice in one mapping (at any depth);
* a tag (``!Name``) on anything but a mapping.

A tagged mapping is a :class:`TaggedMapping`: the tag is kept apart from the keys, so a
key the user writes as ``_tag`` stays an (unknown) key. As Drake's loader does, keys of
the top-level mapping that start with ``_`` are dropped (a place for anchors).
"""

import reprlib
import stat
from pathlib import Path

import yaml

MAX_YAML_BYTES = 256 * 1024  # a scenario is a few KB; PyYAML reads ~0.2 MB/s
MAX_YAML_DEPTH = 32  # nested mappings and lists; a scenario nests 4 levels
MAX_YAML_ALIASES = 100  # alias uses (*name) in one document
MAX_YAML_VALUES = 10_000  # scalars, lists and mappings, aliases expanded (a scenario: ~100)
MAX_INT_CHARACTERS = 100  # of an integer (YAML 1.1's 1:2:3 integers take quadratic time)
MAX_QUOTE = 80  # characters of a value quoted in a message

_STANDARD_TAG = "tag:yaml.org,2002:"


class _ShortRepr(reprlib.Repr):
    def repr_TaggedMapping(self, value, level):
        return f"{value.tag} {self.repr_dict(value, level)}"


_repr = _ShortRepr()
_repr.maxstring = _repr.maxother = MAX_QUOTE - 20
_repr.maxlist = _repr.maxtuple = _repr.maxdict = _repr.maxset = 8
_repr.maxlevel = 3


def short_repr(value) -> str:
    """``repr(value)``, cut to about :data:`MAX_QUOTE` characters (for messages)."""
    text = _repr.repr(value)
    return text if len(text) <= MAX_QUOTE else text[: MAX_QUOTE - 3] + "..."


def short_text(text: str) -> str:
    """``text`` cut to about :data:`MAX_QUOTE` characters, control characters escaped (for
    messages: one line, nothing the terminal would act on)."""
    text = text if text.isprintable() else repr(text)[1:-1]
    return text if len(text) <= MAX_QUOTE else text[: MAX_QUOTE - 3] + "..."


def one_line(text: str, limit: int = 400) -> str:
    """``text`` as one printable line of at most about ``limit`` characters: its first line,
    control characters escaped, and the middle cut out of a longer one (the end says what
    is allowed, so it is kept)."""
    lines = str(text).strip().splitlines()
    line = lines[0] if lines else ""
    if not line.isprintable():
        line = "".join(c if c.isprintable() else repr(c)[1:-1] for c in line)
    if len(line) > limit:
        line = line[: limit // 2] + " ... " + line[-(limit // 2) :]
    return line


def display_tag(tag: str) -> str:
    """A YAML tag as written: ``!!python/object`` rather than its full URI."""
    return "!!" + tag[len(_STANDARD_TAG) :] if tag.startswith(_STANDARD_TAG) else tag


class TaggedMapping(dict):
    """A YAML mapping written with a tag (``!PidSpec {...}``); ``tag`` is that tag."""

    def __init__(self, tag: str, items=()):
        super().__init__(items)
        self.tag = tag


def _at(mark) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


class _CheckedLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader with the limits of this module checked while composing."""

    # The tags SafeLoader constructs (!!str, !!float, ...), and `<<` (merged into its mapping).
    _known_tags = {*yaml.SafeLoader.yaml_constructors, _STANDARD_TAG + "merge"}

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0  # mappings and lists open around the node being composed
        self._path = []  # keys and [indices] down to it, for messages
        self._aliases = 0
        self._values = 0  # nodes composed so far, an alias counting as its anchor's size
        self._sizes = {}  # id(anchored node) -> its size, once composed
        self._keys = {}  # id(mapping node) -> {(tag, key): the line of its first use}

    def _where(self) -> str:
        text = "".join(self._path).lstrip(".") or "the document"
        text = text if text.isprintable() else repr(text)[1:-1]
        return text if len(text) <= MAX_QUOTE else "..." + text[-MAX_QUOTE:]

    def _count(self, size: int, mark) -> None:
        self._values += size
        if self._values > MAX_YAML_VALUES:
            raise ValueError(
                f"the document has more than {MAX_YAML_VALUES:,} values (aliases expanded) at "
                f"{_at(mark)}: a scenario may have at most {MAX_YAML_VALUES:,}"
            )

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_YAML_ALIASES:
                raise ValueError(
                    f"more than {MAX_YAML_ALIASES} aliases (the last *{event.anchor} at "
                    f"{_at(event.start_mark)}): a scenario may use at most {MAX_YAML_ALIASES}"
                )
            node = super().compose_node(parent, index)  # PyYAML names an undefined alias
            if id(node) not in self._sizes:
                raise ValueError(
                    f"the alias *{event.anchor} at {_at(event.start_mark)} is inside the node "
                    "it names (a recursive alias): not allowed"
                )
            self._count(self._sizes[id(node)], event.start_mark)
            return node
        if isinstance(index, yaml.Node):  # the value of the key `index` of mapping `parent`
            self._check_key(parent, index)
            self._path.append(f".{index.value}" if isinstance(index, yaml.ScalarNode) else ".?")
        elif isinstance(index, int):
            self._path.append(f"[{index}]")
        else:  # the document, or a key
            self._path.append("")
        self._depth += 1
        if self._depth > MAX_YAML_DEPTH:
            raise ValueError(
                f"the document nests deeper than {MAX_YAML_DEPTH} levels at "
                f"{_at(event.start_mark)}: a scenario may nest at most {MAX_YAML_DEPTH}"
            )
        start = self._values
        self._count(1, event.start_mark)
        node = super().compose_node(parent, index)
        if not isinstance(node, yaml.MappingNode) and node.tag not in self._known_tags:
            # Drake's loader reads a tag only on a mapping (a variant: the controller).
            kind = "list" if isinstance(node, yaml.SequenceNode) else "value"
            raise ValueError(
                f"{self._where()}: the tag {short_text(display_tag(node.tag))} on a {kind} at "
                f"{_at(node.start_mark)} is not allowed: a tag picks a mapping's type "
                "(controller: !NmpcSpec or !PidSpec)"
            )
        if event.anchor is not None:
            self._sizes[id(node)] = self._values - start
        self._depth -= 1
        self._path.pop()
        return node

    def _check_key(self, mapping, key) -> None:
        if not isinstance(key, yaml.ScalarNode) or key.tag == _STANDARD_TAG + "merge":
            return  # a complex key (refused when constructed) or `<<` (merged, not repeated)
        seen = self._keys.setdefault(id(mapping), {})
        token = (key.tag, key.value)
        if token in seen:
            self._path.append(f".{key.value}")
            where = self._where()
            self._path.pop()
            raise ValueError(
                f"duplicate key '{where}' at line {key.start_mark.line + 1} (first at line "
                f"{seen[token]}): give each key once"
            )
        seen[token] = key.start_mark.line + 1

    def construct_yaml_int(self, node):
        text = node.value.replace("_", "")
        if len(text) > MAX_INT_CHARACTERS:
            raise ValueError(
                f"the integer at {_at(node.start_mark)} has {len(text):,} characters: a "
                f"scenario's integers have at most {MAX_INT_CHARACTERS}"
            )
        return super().construct_yaml_int(node)


_CheckedLoader.add_constructor(_STANDARD_TAG + "int", _CheckedLoader.construct_yaml_int)


def _construct_tagged(loader, tag, node):
    return TaggedMapping(display_tag(tag), loader.construct_mapping(node))


_CheckedLoader.add_multi_constructor("", _construct_tagged)


def parse_yaml(text: str):
    """The data of the YAML document ``text`` as Drake's ``yaml_load`` reads it (a tagged
    mapping as a :class:`TaggedMapping`), with the limits of this module checked. A YAML
    error is PyYAML's (see :func:`describe_yaml_error`); a limit's is a ValueError."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_YAML_BYTES:
        raise ValueError(_too_large(size))
    loader = _CheckedLoader(text)
    try:
        data = loader.get_single_data()
    finally:
        loader.dispose()
    if isinstance(data, dict):  # as yaml_load(private=False): top-level "_" keys are private
        for key in [k for k in data if isinstance(k, str) and k.startswith("_")]:
            del data[key]
    return data


def _too_large(size: int) -> str:
    return (
        f"the file is {size:,} bytes: a scenario file may be at most {MAX_YAML_BYTES:,} bytes "
        f"({MAX_YAML_BYTES // 1024} KiB)"
    )


def read_yaml_file(path: Path) -> str:
    """The text of the YAML file ``path``; a ValueError says what it is if it cannot be one
    (missing, a directory, not a regular file, unreadable, too large, not UTF-8)."""
    name = repr(str(path))
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ValueError(f"scenario file {name} does not exist") from None
    except (OSError, ValueError) as error:  # ValueError: a NUL in the name
        raise ValueError(f"scenario file {name} cannot be read: {_reason(error)}") from None
    if stat.S_ISDIR(info.st_mode):
        raise ValueError(f"scenario file {name} is a directory: give a YAML file")
    if not stat.S_ISREG(info.st_mode):  # opening a FIFO would wait for a writer
        raise ValueError(
            f"scenario file {name} is not a regular file (it is a {_kind(info.st_mode)}): "
            "give a YAML file"
        )
    if info.st_size > MAX_YAML_BYTES:
        raise ValueError(f"scenario file {name}: {_too_large(info.st_size)}")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_YAML_BYTES + 1)  # a file that grew since stat stays bounded
    except OSError as error:
        raise ValueError(f"scenario file {name} cannot be read: {_reason(error)}") from None
    if len(data) > MAX_YAML_BYTES:
        raise ValueError(f"scenario file {name}: {_too_large(len(data))}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise ValueError(
            f"{path}: not UTF-8 text: byte {error.start} (line {line}) is "
            f"{data[error.start : error.start + 1]!r}"
        ) from None


def _reason(error: Exception) -> str:
    return (getattr(error, "strerror", None) or str(error) or type(error).__name__).lower()


def _kind(mode: int) -> str:
    kinds = [
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISFIFO, "named pipe"),
        (stat.S_ISSOCK, "socket"),
    ]
    return next((kind for test, kind in kinds if test(mode)), "special file")


def describe_yaml_error(error: yaml.YAMLError, text: str | None = None) -> str:
    """One line for PyYAML's error: what is wrong, and where (line, column)."""
    if isinstance(error, yaml.MarkedYAMLError):
        mark = error.problem_mark or error.context_mark
        line = f"not valid YAML at {_at(mark)}" if mark else "not valid YAML"
        problem = error.problem or error.context or "cannot be read"
        line += f": {problem}"
        if error.problem and error.problem.startswith("but ") and error.context:
            line = line[: -len(problem)] + f"{error.context}, {problem}"  # PyYAML's composer
        elif error.context and error.problem:
            context_at = f" at {_at(error.context_mark)}" if error.context_mark else ""
            line += f" ({error.context}{context_at})"
        return one_line(line)
    if isinstance(error, yaml.reader.ReaderError):
        where = f"character {error.position}"
        if text is not None:
            before = text[: error.position]
            where = f"line {before.count(chr(10)) + 1}, column {len(before.split(chr(10))[-1]) + 1}"
        character = error.character
        code = character[0] if isinstance(character, bytes) else character
        return one_line(f"not valid YAML at {where}: character #x{code:04x} ({error.reason})")
    return one_line(f"not valid YAML: {error}")
