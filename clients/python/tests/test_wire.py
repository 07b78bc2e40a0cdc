"""The ctypes mirrors agree with the Rust wire types (ipc-schema/wire-layout.json)."""

import ctypes
import json
from pathlib import Path

import numpy as np

from matching_client import wire

LAYOUT = json.loads((Path(__file__).parents[3] / "ipc-schema" / "wire-layout.json").read_text())


def test_every_type_matches_size_alignment_name_and_field_offsets() -> None:
    rust = {t["name"]: t for t in LAYOUT["types"]}
    mirrors = {t.__name__: t for t in wire.WIRE_TYPES}
    assert sorted(rust) == sorted(mirrors), "the mirror has other types than ipc-schema"
    for name, layout in rust.items():
        mirror = mirrors[name]
        assert ctypes.sizeof(mirror) == layout["size"], f"size of {name}"
        assert ctypes.alignment(mirror) == layout["align"], f"alignment of {name}"
        assert mirror.type_name() == layout["type_name"], f"type name of {name}"
        fields = [(f, getattr(mirror, f).offset, getattr(mirror, f).size) for f, *_ in mirror._fields_]
        expected = [(f["name"], f["offset"], f["size"]) for f in layout["fields"]]
        assert fields == expected, f"fields of {name}"


def test_constants_match() -> None:
    for name, value in LAYOUT["constants"].items():
        assert getattr(wire, name) == value, name


def test_cloud_point_dtype_matches_the_struct() -> None:
    assert wire.CLOUD_POINT_DTYPE.itemsize == ctypes.sizeof(wire.CloudPoint)
    for name, *_ in wire.CloudPoint._fields_:
        assert wire.CLOUD_POINT_DTYPE.fields[name][1] == getattr(wire.CloudPoint, name).offset, name
    points = np.zeros(2, wire.CLOUD_POINT_DTYPE)
    points[1]["position_in_world"] = [1.0, 2.0, 3.0]
    points[1]["anchor"] = 7
    second = wire.CloudPoint.from_buffer_copy(points.tobytes()[24:])
    assert list(second.position_in_world) == [1.0, 2.0, 3.0] and second.anchor == 7


def test_code_classes_match_the_schema_codes_exactly() -> None:
    for class_name, codes in LAYOUT["codes"].items():
        mirror = getattr(wire, class_name)
        mirrored = {k: v for k, v in vars(mirror).items() if k.isupper() and isinstance(v, int)}
        assert mirrored == codes, f"wire.{class_name}"


def test_drop_reason_names_match_the_schema() -> None:
    assert list(wire.DROP_REASON_NAMES) == LAYOUT["drop_reason_names"]
