"""MkDocs hook: the documentation's generated parts, rebuilt from the code at every build.

A page holds a marker line, ``<!-- generated: NAME -->``; :func:`on_page_markdown` replaces it
with ``GENERATORS[NAME]()``:

* ``metrics``: the table of every logged metric, from :data:`qmax.glossary.METRICS`;
* ``config``: the configuration reference, from the schema (:class:`qmax.experiment.config.QmaxConfig`, its
  dataclasses and their types) and the values and ``#`` comments of ``conf/**/*.yaml``;
* ``changelog``: the top-level ``CHANGELOG.md``, its links into ``docs/`` made relative to the
  site.

Nothing generated is committed, so neither table can drift from the code. Problems (an unknown
marker, a YAML key the schema does not have, a schema key no YAML file explains) are logged as
warnings, which ``mkdocs build --strict`` turns into a failed build. ``python
docs/hooks/generate.py NAME`` prints one generated part (tests/test_docs.py calls the generators).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import re
import sys
import types
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "src") not in sys.path:  # this checkout's qmax, whatever the venv has installed
    sys.path.insert(0, str(ROOT / "src"))

log = logging.getLogger("mkdocs.hooks.generate")
MARKER = re.compile(r"^<!-- generated: ([a-z_]+) -->$", re.MULTILINE)


# -- markdown helpers ----------------------------------------------------------------------------
def md_text(text: str) -> str:
    """``text`` safe in a table cell: outside its `code` spans, ``|``, ``<``, ``>`` and ``*``
    escaped (a comment's ``<project>`` is not an HTML tag, ``relu | tanh`` not a new cell)."""
    parts = text.split("`")
    for i in range(0, len(parts), 2):  # the even parts are outside code spans
        parts[i] = (
            parts[i]
            .replace("|", "\\|")
            .replace("<", "&lt;")
            .replace(">", "&gt;")
            .replace("*", "\\*")
        )
    return "`".join(parts)


def md_code(value: str) -> str:
    return f"`{value}`".replace("|", "\\|") if value != "" else ""


def md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(cell.replace("\n", " ") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


# -- metrics ---------------------------------------------------------------------------------------
def metrics_table() -> str:
    """Every metric of :data:`qmax.glossary.METRICS`, in its order."""
    from qmax.glossary import METRICS

    rows = [
        [md_code(name), md_text(when), md_text(meaning)]
        for name, (when, meaning) in METRICS.items()
    ]
    return md_table(["metric", "logged", "meaning"], rows)


# -- the schema --------------------------------------------------------------------------------------
@dataclasses.dataclass
class SchemaKey:
    key: str  # dotted
    type: str  # in words
    default: str  # the schema's own default ("" when the YAML must set it)


def _type_words(tp) -> str:
    """A schema type in words: ``int``, ``one of `a`, `b```, ``list of int``, ``... or null``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        inner = " or ".join(_type_words(a) for a in args)
        return f"{inner} or null" if len(args) < len(typing.get_args(tp)) else inner
    if origin is list:
        (arg,) = typing.get_args(tp)
        return f"list of {_type_words(arg)}"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(f"`{m.value}`" for m in tp)
    if tp is typing.Any:
        return "any"
    return getattr(tp, "__name__", str(tp))


def schema_keys() -> dict[str, SchemaKey]:
    """Every leaf of :class:`qmax.experiment.config.QmaxConfig`, by dotted key, in the schema's order."""
    from omegaconf import MISSING

    from qmax.experiment.config import QmaxConfig

    out: dict[str, SchemaKey] = {}

    def walk(cls, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            key = prefix + f.name
            if dataclasses.is_dataclass(tp):
                walk(tp, key + ".")
                continue
            if f.default is not dataclasses.MISSING and f.default != MISSING:
                default = "null" if f.default is None else str(f.default)
            else:
                default = ""
            out[key] = SchemaKey(key, _type_words(tp), default)

    walk(QmaxConfig, "")
    return out


# -- conf/**/*.yaml with its comments ----------------------------------------------------------
@dataclasses.dataclass
class Setting:
    key: str  # dotted, from the config's root
    value: str  # as written in the YAML ("" for a mapping)
    comment: str


@dataclasses.dataclass
class Option:
    group: str  # "" for conf/config.yaml
    name: str
    path: str  # relative to the project
    header: str  # the file's leading comment
    settings: list[Setting]
    defaults: list[tuple[str, str, str]]  # (group, option, comment) of a defaults list


_LINE = re.compile(
    r"^(?P<indent> *)(?P<key>[A-Za-z_][\w]*):(?:\s+(?P<value>[^#]*?))?\s*(?:#\s?(?P<comment>.*))?$"
)
_DEFAULT = re.compile(
    r"^\s*-\s+(?:override\s+)?(?P<group>[\w/]+)(?::\s*(?P<option>[^#]*?))?\s*(?:#\s?(?P<comment>.*))?$"
)


def read_option(path: Path) -> Option:
    """One YAML file: its header comment, the keys it sets (dotted, from the config's root, with
    the inline comment or the comment lines just above), and its defaults list."""
    rel = path.relative_to(ROOT / "conf")
    group = "" if len(rel.parts) == 1 else "/".join(rel.parts[:-1])
    lines = path.read_text().splitlines()
    package = next((ln.split()[-1] for ln in lines if ln.startswith("# @package ")), None)
    # Hydra's package: the file's group (conf/dataset/regime/x.yaml: dataset.regime) unless a
    # `# @package` line names another (_global_: the root)
    if package is not None:
        prefix = [] if package == "_global_" else package.split(".")
    else:
        prefix = group.split("/") if group else []
    header: list[str] = []
    pending: list[str] = []
    stack: list[tuple[int, str]] = []  # (indent, key) of the mappings we are in
    settings: list[Setting] = []
    defaults: list[tuple[str, str, str]] = []
    in_defaults = seen_key = False
    for line in lines:
        stripped = line.strip()
        if not stripped:
            pending = []
            continue
        if stripped.startswith("#"):
            if not stripped.startswith("# @package "):
                (pending if seen_key else header).append(stripped.lstrip("#").strip())
            continue
        if in_defaults and stripped.startswith("-"):
            m = _DEFAULT.match(line)
            if m:
                defaults.append((m["group"], (m["option"] or "").strip(), m["comment"] or ""))
            continue
        if stripped.startswith("- ") and settings:  # a block-style list item of the last key
            last = settings[-1]
            item = stripped[2:].split(" #")[0].strip()
            last.value = f"{last.value[:-1]}, {item}]" if last.value else f"[{item}]"
            if stack and stack[-1][1] == last.key.rsplit(".", 1)[-1]:
                stack.pop()  # it was a list, not a mapping
            continue
        m = _LINE.match(line)
        if not m:
            log.warning("conf/%s: cannot read the line %r", rel, line)
            continue
        seen_key = True
        indent, key, value = len(m["indent"]), m["key"], (m["value"] or "").strip()
        while stack and stack[-1][0] >= indent:
            stack.pop()
        in_defaults = key == "defaults" and not stack
        if in_defaults:
            pending = []
            continue
        dotted = ".".join([*prefix, *(k for _, k in stack), key])
        comment = m["comment"] or " ".join(pending)
        pending = []
        settings.append(Setting(dotted, value, comment.strip()))
        if value == "":
            stack.append((indent, key))
    return Option(group, path.stem, f"conf/{rel.as_posix()}", " ".join(header), settings, defaults)


def read_conf() -> tuple[Option, dict[str, list[Option]]]:
    """conf/config.yaml, and every group's options (by group, in file-name order)."""
    top = read_option(ROOT / "conf" / "config.yaml")
    groups: dict[str, list[Option]] = {}
    for path in sorted((ROOT / "conf").rglob("*.yaml")):
        if path.parent == ROOT / "conf":
            continue
        opt = read_option(path)
        groups.setdefault(opt.group, []).append(opt)
    return top, groups


# -- the configuration reference ---------------------------------------------------------------------
def anchor(group: str) -> str:
    """A group's heading id: ``dataset/regime`` -> ``dataset-regime``."""
    return group.replace("/", "-")


def config_reference() -> str:
    """The groups (their options and what each sets) and the top-level keys, each key with its
    schema type and its comment; warnings for keys the schema lacks and keys nothing explains."""
    schema = schema_keys()
    top, groups = read_conf()
    default_of = {g: (o, c) for g, o, c in top.defaults}
    order = [g for g, _, _ in top.defaults if g in groups]
    order += [g for g in groups if g not in order]
    # a key's comment: conf/config.yaml's, else its group's default option's, else the first
    comments: dict[str, str] = {}
    defaults_first = [o for g in order for o in groups[g] if default_of.get(g, ("",))[0] == o.name]
    for opt in [top, *defaults_first, *(o for g in order for o in groups[g])]:
        for s in opt.settings:
            if s.comment and s.key not in comments:
                comments[s.key] = s.comment
    containers = {k.rsplit(".", 1)[0] for k in schema if "." in k}
    for opt in [top, *(o for g in order for o in groups[g])]:
        for s in opt.settings:
            if s.key not in schema and s.key not in containers and not s.key.startswith("hydra"):
                log.warning(
                    "%s sets %s, which the schema (qmax.experiment.config.QmaxConfig) does not have",
                    opt.path,
                    s.key,
                )

    out = ["## Groups", ""]
    rows = []
    for g in order:
        option, comment = default_of.get(g, ("", ""))
        names = ", ".join(
            f"`{o.name}`" + (" (default)" if o.name == option else "") for o in groups[g]
        )
        rows.append([f"[`{g}`](#group-{anchor(g)})", names, md_text(comment)])
    out += [md_table(["group", "options", "what it chooses"], rows), ""]
    hydra = [(g, o, c) for g, o, c in top.defaults if g.startswith("hydra/")]
    for g, o, c in hydra:
        out += [f"Hydra's own group `{g}` defaults to `{o}`: {md_text(c)}", ""]

    for g in order:
        opts = groups[g]
        out += [f"### `{g}` {{#group-{anchor(g)}}}", ""]
        for o in opts:
            mark = " (default)" if default_of.get(g, ("",))[0] == o.name else ""
            out.append(f"- `{g}={o.name}`{mark} (`{o.path}`): {md_text(o.header) or '—'}")
        out.append("")
        keys: list[str] = []
        for o in opts:
            for s in o.settings:
                if s.value != "" and s.key not in keys:
                    keys.append(s.key)
        if not keys:
            out += ["(Sets nothing: the other groups' values are this option's.)", ""]
            continue
        head = ["key", "type", *(f"`{o.name}`" for o in opts), "what it is"]
        rows = []
        for key in keys:
            values = []
            for o in opts:
                v = next((s.value for s in o.settings if s.key == key), "")
                values.append(md_code(v))
            typ = schema[key].type if key in schema else ""
            own = [
                (o.name, s.comment) for o in opts for s in o.settings if s.key == key and s.comment
            ]
            if len({c for _, c in own}) > 1:  # each option says what its value means
                what = "; ".join(f"`{name}`: {md_text(c)}" for name, c in own)
            else:
                what = md_text(comments.get(key, ""))
            rows.append([md_code(key), md_text(typ), *values, what])
        out += [md_table(head, rows), ""]

    out += ["## Top-level keys (`conf/config.yaml`)", ""]
    rows = []
    for s in top.settings:
        if s.value == "" and s.key not in schema:
            continue
        typ = schema[s.key].type if s.key in schema else ""
        rows.append(
            [md_code(s.key), md_text(typ), md_code(s.value), md_text(comments.get(s.key, ""))]
        )
    out += [md_table(["key", "type", "value", "what it is"], rows), ""]

    set_anywhere = {
        s.key for o in [top, *(o for g in order for o in groups[g])] for s in o.settings
    }
    unset = [k for k in schema.values() if k.key not in set_anywhere]
    if unset:
        out += ["## Keys no YAML file sets (the schema's default holds)", ""]
        out += [
            md_table(
                ["key", "type", "default"],
                [[md_code(k.key), md_text(k.type), md_code(k.default)] for k in unset],
            ),
            "",
        ]
    for k in schema.values():
        if k.key not in comments:
            log.warning("configuration key %s has no `#` comment in any conf/ file", k.key)
    return "\n".join(out)


def changelog() -> str:
    """CHANGELOG.md without its title (the page has it), links into docs/ relative to the site."""
    text = (ROOT / "CHANGELOG.md").read_text()
    text = re.sub(r"\A# [^\n]*\n", "", text)
    return text.replace("](docs/", "](")


GENERATORS = {"metrics": metrics_table, "config": config_reference, "changelog": changelog}


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace every ``<!-- generated: NAME -->`` marker line by its generated part."""

    def generated(m: re.Match) -> str:
        name = m.group(1)
        if name not in GENERATORS:
            log.warning(
                "%s: unknown generated part %r (known: %s)",
                page.file.src_path,
                name,
                ", ".join(GENERATORS),
            )
            return m.group(0)
        return GENERATORS[name]()

    return MARKER.sub(generated, markdown)


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    print(GENERATORS[sys.argv[1]]())
