"""The record dataclasses are the one definition of the log format's fields: the reader's
table and its plausibility bands are derived from them."""

from __future__ import annotations

from dataclasses import MISSING, fields

import pytest

from fgloc.core.records import RECORD_TYPES, Attitude, Estimate, Odometry, Truth
from fgloc.io.schema import SCHEMA, parse_record


@pytest.mark.parametrize("kind", sorted(RECORD_TYPES))
def test_the_readers_table_is_the_records_fields(kind: str) -> None:
    cls = RECORD_TYPES[kind]
    logged = [f for f in fields(cls) if f.name != "extra"]
    assert [(name, required) for name, _, required in SCHEMA[kind]] == [
        (f.name, f.default is MISSING) for f in logged
    ]


BAND_UNITS = {
    "range": "m",
    "position": "m",
    "coord": "m",
    "height": "m",
    "sigma_m": "m",
    "sigma_rad": "rad",
    "angle": "rad",
    "interval": "s",
    "rx": "dBm",
}


@pytest.mark.parametrize("kind", sorted(RECORD_TYPES))
def test_a_fields_unit_is_its_bands(kind: str) -> None:
    for f in fields(RECORD_TYPES[kind]):
        if f.metadata.get("band"):
            assert f.metadata["unit"] == BAND_UNITS[f.metadata["band"]], (kind, f.name)


def test_bands_that_differ_by_record() -> None:
    def band(cls: type, name: str) -> str | None:
        return next(f.metadata["band"] for f in fields(cls) if f.name == name)

    assert band(Attitude, "sigma") == "sigma_rad"  # an attitude's sigma is an angle
    assert band(Odometry, "sigma") == "sigma_m"
    assert band(Truth, "yaw") is None and band(Estimate, "yaw") is None  # unwrapped output
    assert band(Attitude, "yaw") == "angle"


def test_an_optional_field_defaults_to_absent() -> None:
    record = parse_record({"type": "range", "t": 1, "a": "u", "b": "v", "range": 2.0})
    assert record.sigma is None and record.rx_dbm is None  # type: ignore[union-attr]
