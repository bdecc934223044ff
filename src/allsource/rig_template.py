"""A starting rig for a set of sensor types, with every key at its default and
its meaning as a comment, and the rig's JSON Schema for editor completion."""

from __future__ import annotations

import textwrap
import typing

import yaml

from .rig import EstimatorConfig, InitialState, Rig, parse_rig
from .registry import default_registry

INLINE = 100   # a key's comment goes on its line up to this width, else on the lines above
UNDOCUMENTED = "a field with no description"


def template(types: list[str]) -> str:
    """YAML text of a rig with one sensor per type (ids: the type, numbered when repeated):
    block style, every key with its meaning as a comment (its model field's description)."""
    reg = default_registry()
    known = reg.names()
    bad = [t for t in types if t not in known]
    if bad:
        raise ValueError(f"unknown sensor type(s) {', '.join(bad)} (known: {', '.join(known)})")
    sensors, models, count = [], [], {}
    for t in types:
        count[t] = count.get(t, 0) + 1
        sid = t if types.count(t) == 1 else f"{t}{count[t]}"
        plugin = reg.get(t)
        # the type's typical rate (SensorPlugin.template_rate_hz); the template says to set the real one
        s = {"id": sid, "type": t, "rate_hz": reg.template_rate(t), "latency_s": 0.0,
             "noise": plugin.Noise().model_dump(mode="json"),
             "extrinsic": {"translation": [0.0, 0.0, 0.0], "rpy_deg": [0.0, 0.0, 0.0]}}
        if plugin.Params is not None:   # a GNSS receiver's frame: enu metres, or geodetic fixes
            s["params"] = plugin.Params().model_dump(mode="json")
        sensors.append(s)
        models.append({"noise": plugin.Noise, "params": plugin.Params})
    data = {"version": 1, "name": "my_robot",
            "origin": {"lat_deg": 0.0, "lon_deg": 0.0, "alt_m": 0.0},
            "initial": InitialState().model_dump(mode="json"),
            "estimator": EstimatorConfig().model_dump(mode="json"),
            "sensors": sensors}
    try:
        parse_rig(data, "template", reg)
        note = ""
    except Exception as e:   # a type that needs params (a camera's intrinsics) says what
        note = "# before use: " + str(e).replace("\n", "\n#   ") + "\n"
    lines: list[str] = []
    _block(lines, data, Rig, "", {"sensors": models})
    head = ("# allsource rig: every key at its default (docs/rig.md). Set origin to where the run\n"
            "# starts, each sensor's rate_hz, noise and extrinsic (body -> sensor: x forward, y left,\n"
            "# z up), and the initial state. A GNSS receiver that gives latitude, longitude and\n"
            "# altitude takes `params: {frame: geodetic}`: its fixes are converted at the origin.\n")
    return head + note + "\n".join(lines) + "\n"


def _block(lines: list[str], data: dict, model, indent: str, per_item: dict | None = None,
           first: str | None = None) -> None:
    """Append `data` as block-style YAML, each key with its field's description.
    `model`: the pydantic model of `data`; `per_item`: for a list of mappings, each item's
    models of its free-form dicts (a sensor's noise and params, which depend on its type);
    `first`: the list-item marker ("- ") that leads the first key."""
    fields = getattr(model, "model_fields", {})
    for i, (key, value) in enumerate(data.items()):
        lead = indent if first is None or i else indent[:-len(first)] + first
        f = fields.get(key)
        comment = (f.description or "").split(". ")[0] if f is not None else ""
        # a third-party type's field without a description still gets its line
        comment = comment or f"{UNDOCUMENTED} of {getattr(model, '__name__', 'this block')}"
        if isinstance(value, dict) and value:
            _line(lines, f"{lead}{key}:", comment, indent)
            _block(lines, value, (per_item or {}).get(key) or _submodel(f), indent + "  ")
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            _line(lines, f"{lead}{key}:", comment, indent)
            items = (per_item or {}).get(key) or [None] * len(value)
            for item, item_models in zip(value, items):
                _block(lines, item, _submodel(f), indent + "    ", item_models, "- ")
        else:
            _line(lines, f"{lead}{key}: {_scalar(value)}", comment, indent)


def _line(lines: list[str], text: str, comment: str, indent: str) -> None:
    if len(text) + 4 + len(comment) <= INLINE:
        lines.append(f"{text}  # {comment}")
        return
    lines += [f"{indent}# {c}" for c in textwrap.wrap(comment, INLINE - len(indent) - 2)]
    lines.append(text)


def _scalar(value) -> str:
    """A value as YAML on one line (a vector in flow style)."""
    text = yaml.safe_dump({"k": value}, default_flow_style=True, width=10_000).strip()
    return text[len("{k: "):-1]


def _submodel(f):
    """The pydantic model a field holds (itself, optional, or as a list's items), if any."""
    stack = [] if f is None else [f.annotation]
    while stack:
        a = stack.pop()
        if isinstance(a, type) and hasattr(a, "model_fields"):
            return a
        stack += list(typing.get_args(a))
    return None


def schema() -> dict:
    """JSON Schema of the rig file (the sensors' noise blocks are type-specific: see docs/sensors.md)."""
    s = Rig.model_json_schema()
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    s["title"] = "allsource rig"
    return s
