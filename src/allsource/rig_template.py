"""A starting rig for a set of sensor types, with every key at its default and
its meaning as a comment, and the rig's JSON Schema for editor completion."""

from __future__ import annotations

import yaml

from .rig import EstimatorConfig, InitialState, Rig, parse_rig
from .registry import default_registry


def template(types: list[str]) -> str:
    """YAML text of a rig with one sensor per type (ids: the type, numbered when repeated)."""
    reg = default_registry()
    known = reg.names()
    bad = [t for t in types if t not in known]
    if bad:
        raise ValueError(f"unknown sensor type(s) {', '.join(bad)} (known: {', '.join(known)})")
    sensors, count = [], {}
    for t in types:
        count[t] = count.get(t, 0) + 1
        sid = t if types.count(t) == 1 else f"{t}{count[t]}"
        # the type's typical rate (SensorPlugin.template_rate_hz); the template says to set the real one
        sensors.append({"id": sid, "type": t, "rate_hz": reg.template_rate(t),
                        "noise": reg.get(t).Noise().model_dump(mode="json"),
                        "extrinsic": {"translation": [0.0, 0.0, 0.0], "rpy_deg": [0.0, 0.0, 0.0]}})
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
    comments = _descriptions()
    lines = []
    for line in yaml.dump(data, Dumper=_Dumper, sort_keys=False).splitlines():
        key = line.strip().split(":")[0].lstrip("- ")
        c = comments.get(key)
        lines.append(f"{line}  # {c}" if c and ":" in line else line)
    head = ("# allsource rig: every key at its default (docs/rig.md). Set origin to where the run\n"
            "# starts, each sensor's rate_hz, noise and extrinsic (body -> sensor: x forward, y left,\n"
            "# z up), and the initial state.\n")
    return head + note + "\n".join(lines) + "\n"


class _Dumper(yaml.SafeDumper):
    """Block mappings, flow lists: one key per line, vectors on it."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def _descriptions() -> dict[str, str]:
    out = {}
    reg = default_registry()
    models = [EstimatorConfig, InitialState] + [reg.get(t).Noise for t in reg.names()]
    for m in models:
        for name, f in m.model_fields.items():
            if f.description and name not in out:
                out[name] = f.description.split(". ")[0]
    return out


def schema() -> dict:
    """JSON Schema of the rig file (the sensors' noise blocks are type-specific: see docs/sensors.md)."""
    s = Rig.model_json_schema()
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    s["title"] = "allsource rig"
    return s
