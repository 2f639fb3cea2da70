"""Generate docs/spec.md, the guide to the JSON run spec, from its JSON Schema.

The page is made from ``granular.spec.run_spec_schema()`` (every field and every
registered plugin's parameters: types, defaults, bounds, descriptions), with the
plugin classes' docstring summaries as the kinds' one-line descriptions and, for
fields whose default is a factory (absent from the schema), the pydantic
model's default.  Only plugins of the ``granular`` distribution itself are
documented, so the page does not depend on which third-party plugins happen to
be installed (``granular schema`` shows those too).

    python docs/gen_spec.py            # (re)write docs/spec.md
    python docs/gen_spec.py --check    # exit 1 if docs/spec.md is out of date

The same file is a mkdocs hook (``hooks:`` in mkdocs.yml): at build time the
page is regenerated in memory, so the site never shows a stale spec guide.
"""
from __future__ import annotations

import inspect
import json
import re
import sys
from pathlib import Path

SPEC_MD = Path(__file__).resolve().parent / "spec.md"
DISTRIBUTIONS = ("granular",)


def _roles() -> dict:
    """$defs name of a plugin role → (registry role, title, where it appears in a spec),
    from the one table of roles, ``granular.registry.ROLES``."""
    from granular import registry

    return {r.entry_type: (r.name, r.plural.capitalize(), r.field) for r in registry.ROLES}


ROLES = _roles()

#: $defs name of a fixed section → (where it appears in a spec, anchor)
SECTIONS = {
    "GrainSpec": ("grains[]", "grains"),
    "StressSpec": ("stress", "stress"),
    "RandomStart": ("initial", "initial-random"),
    "FileStart": ("initial", "initial-file"),
    "ConvergenceSpec": ("convergence", "convergence"),
    "LimitsSpec": ("limits", "limits"),
    "OutputSpec": ("output", "output"),
}

EXAMPLE = """{
  "seed": 1,
  "grains": [{"shape": {"kind": "tetrahedron"}, "count": 24}],
  "stress": {"pressure": 1e-3},
  "convergence": {"force": 1e-6, "stress": 1e-6},
  "analyses": [{"kind": "contacts"}, {"kind": "stress"}, {"kind": "face-contacts"}]
}"""

#: Descriptions for top-level fields whose schema has none.
FALLBACK = {
    "version": "Spec format version (only 1 exists).",
    "grains": "The species: one entry per shape, with its count.",
    "cell": "How the periodic cell may deform (which metric entries are variables).",
    "initial": "Where the grains start: random at a low density, or a packing from a file.",
    "protocol": "The sequence of minimizations (stages) the run carries out.",
    "optimizer": "The minimizer of the enthalpy.",
    "broad_phase": "The neighbour search that finds candidate pairs.",
    "output": "What the run file records, and how often.",
    "analyses": "Analyses run on the final state and stored under `/analysis` of the run file.",
}


# --------------------------------------------------------------------------- text helpers
def _clean(text: str | None) -> str:
    """One line of Markdown from a docstring or schema description."""
    if not text:
        return ""
    text = re.sub(r":(?:class|func|meth|attr|mod|data|obj):`~?([^`]+)`", r"`\1`", text)
    text = text.replace("``", "`")
    return " ".join(text.split())


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _summary(cls) -> str:
    doc = inspect.getdoc(cls) or ""
    return _clean(doc.split("\n\n")[0])


def _fmt(value) -> str:
    return "`" + json.dumps(value, ensure_ascii=False) + "`"


# --------------------------------------------------------------------------- schema helpers
def _resolve(schema: dict, node: dict) -> dict:
    ref = node.get("$ref")
    if ref and ref.startswith("#/$defs/"):
        return schema["$defs"][ref[len("#/$defs/"):]]
    return node


def _type(schema: dict, node: dict) -> str:
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        if name in ROLES:
            return f"[{ROLES[name][1].lower()} entry](#{_role_anchor(name)})"
        if name in SECTIONS:
            return f"[object](#{SECTIONS[name][1]})"
        return "object"
    if "const" in node:
        return _fmt(node["const"])
    if "enum" in node:
        return "one of " + ", ".join(_fmt(v) for v in node["enum"])
    for key in ("anyOf", "oneOf"):
        if key in node:
            opts = [_type(schema, o) for o in node[key]]
            return " or ".join(dict.fromkeys(opts))
    t = node.get("type")
    if t == "array":
        items = node.get("items")
        return "array" if items is None else f"array of {_type(schema, items)}"
    if t == "object":
        return "object"
    if t == "number":
        return "number"
    return t or "any"


_BOUNDS = (("minimum", "≥ {}"), ("exclusiveMinimum", "> {}"), ("maximum", "≤ {}"),
           ("exclusiveMaximum", "< {}"), ("minItems", "at least {} item(s)"),
           ("maxItems", "at most {} item(s)"), ("minLength", "length ≥ {}"),
           ("maxLength", "length ≤ {}"), ("pattern", "matches `{}`"))


def _bounds(node: dict) -> str:
    nodes = [node] + [o for o in node.get("anyOf", []) if o.get("type") != "null"]
    out = []
    for n in nodes:
        for key, fmt in _BOUNDS:
            if key in n:
                v = n[key]
                out.append(fmt.format(_num(v) if isinstance(v, (int, float)) else v))
    return ", ".join(dict.fromkeys(out))


def _num(v) -> str:
    if isinstance(v, bool) or not isinstance(v, float):
        return str(v)
    return repr(v) if 1e-4 <= abs(v) < 1e6 or v == 0 else f"{v:g}"


def _model_default(model, field: str):
    """(has_default, value) of a pydantic field, calling a default factory."""
    if model is None or field not in getattr(model, "model_fields", {}):
        return False, None
    info = model.model_fields[field]
    if info.is_required():
        return False, None
    value = info.get_default(call_default_factory=True)
    if hasattr(value, "model_dump"):
        value = value.model_dump(mode="json")
    return True, value


def _table(schema: dict, node: dict, model=None, skip=("kind",), extra_default=None,
           fallback=None) -> list[str]:
    props = node.get("properties", {})
    required = set(node.get("required", []))
    rows = [(name, prop) for name, prop in props.items() if name not in skip]
    if not rows:
        return ["No parameters."]
    lines = ["| field | type | default | bounds | description |", "|---|---|---|---|---|"]
    for name, prop in rows:
        if name in required:
            default = "**required**"
        elif "default" in prop:
            default = _fmt(prop["default"])
        else:
            has, value = _model_default(model, name)
            if extra_default and name in extra_default:
                default = extra_default[name]
            elif has and isinstance(value, dict) and len(value) > 2 and "$ref" in prop:
                default = f"every field's default ({_type(schema, prop).replace('object', 'see')})"
            elif has and value is not None:
                default = _fmt(value)
            else:
                default = "see description" if has else "—"
        desc = _clean(prop.get("description") or _resolve(schema, prop).get("description")
                      or (fallback or {}).get(name) or _ref_description(prop))
        lines.append(f"| `{name}` | {_cell(_type(schema, prop))} | {_cell(default)} | "
                     f"{_cell(_bounds(prop))} | {_cell(desc)} |")
    return lines


def _ref_description(prop: dict) -> str:
    name = prop.get("$ref", "").rsplit("/", 1)[-1]
    if name in ROLES:
        return f"One `{{\"kind\": ...}}` entry of the {ROLES[name][1].lower()} listed below."
    return ""


def _role_anchor(def_name: str) -> str:
    return ROLES[def_name][0]


# --------------------------------------------------------------------------- the page
def render(schema: dict | None = None) -> str:
    """The Markdown of docs/spec.md (pure: no file is written)."""
    from granular import registry, spec as spec_module

    if schema is None:
        schema = spec_module.run_spec_schema()
    defs = schema["$defs"]
    out = [
        "# The run spec",
        "",
        "<!-- Generated by docs/gen_spec.py from granular.spec.run_spec_schema(); do not edit by "
        "hand: run `python docs/gen_spec.py` (tests/test_docs.py checks it is current). -->",
        "",
        "A run is one JSON object.  It is validated strictly: an unknown field, an unknown plugin "
        "`kind`, a wrong type, NaN or infinity, or a number out of bounds is an error that names "
        "the field (`granular validate SPEC.json` exits 2 with one line per problem).  Every "
        "plugin entry is `{\"kind\": NAME, ...parameters}`; the parameters of each kind are "
        "listed below.  `granular validate SPEC.json --print` prints a spec with every default "
        "filled in, and `granular schema` prints the JSON Schema this page is generated from "
        "(including plugins of other installed distributions, which this page leaves out).",
        "",
        "A small complete spec (the [tutorial](tutorial.md)'s):",
        "",
        "```json",
        EXAMPLE,
        "```",
        "",
        "Units: lengths are in the unit of the shapes' sizes, energies in the potential's scale, "
        "pressure and deviatoric stress in energy/length³; residuals are dimensionless (see "
        "[physics](physics.md)).",
        "",
        "## Top-level fields {#top-level}",
        "",
    ]
    top = dict(schema)
    out += _table(schema, top, spec_module.RunSpec, skip=(), fallback=FALLBACK,
                  extra_default={"potential": "by shape (see description)"})
    out.append("")

    for def_name, (where, anchor) in SECTIONS.items():
        node = defs[def_name]
        model = getattr(spec_module, def_name, None)
        kind = node.get("properties", {}).get("kind", {}).get("const")
        suffix = f" — kind `{kind}`" if kind else ""
        out += [f"## `{where}`{suffix} {{#{anchor}}}", ""]
        desc = _clean(node.get("description"))
        if desc:
            out += [desc, ""]
        skip = () if def_name in ("RandomStart", "FileStart") else ("kind",)
        out += _table(schema, node, model, skip=skip)
        out.append("")

    for def_name, (role, title, where) in ROLES.items():
        options = defs[def_name]["oneOf"]
        kinds = []
        for opt in options:
            kind = opt["properties"]["kind"]["const"]
            if registry.info(role, kind).distribution in DISTRIBUTIONS:
                kinds.append((kind, opt))
        out += [f"## {title} (`{where}`) {{#{role}}}", ""]
        out += [f"Kinds: " + ", ".join(f"[`{k}`](#{role}-{k})" for k, _ in kinds) + ".", ""]
        for kind, opt in kinds:
            cls = registry.load(role, kind)
            out += [f"### `{kind}` {{#{role}-{kind}}}", ""]
            summary = _summary(cls)
            if summary:
                out += [summary, ""]
            out += [f"Class `{cls.__module__}.{cls.__qualname__}`.", ""]
            out += _table(schema, opt, getattr(cls, "Params", None))
            out.append("")
    out += ["Writing your own plugin of any of these roles: see [plugins](plugins.md).", ""]
    return "\n".join(out)


def write(path: Path = SPEC_MD) -> bool:
    """Write the page; True if it changed."""
    text = render()
    old = path.read_text(encoding="utf-8") if path.exists() else None
    if old != text:
        path.write_text(text, encoding="utf-8")
        return True
    return False


# --------------------------------------------------------------------------- mkdocs hook
def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 (mkdocs hook signature)
    """mkdocs hook: serve the freshly generated page instead of the stored one."""
    if page.file.src_uri == "spec.md":
        return render()
    return markdown


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--check" in argv:
        current = SPEC_MD.read_text(encoding="utf-8") if SPEC_MD.exists() else ""
        if current != render():
            print(f"{SPEC_MD} is out of date: run python docs/gen_spec.py", file=sys.stderr)
            return 1
        print(f"{SPEC_MD} is up to date")
        return 0
    changed = write()
    print(f"{SPEC_MD}: {'written' if changed else 'unchanged'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
