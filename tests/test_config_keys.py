"""Every section of the configuration forbids unknown keys, and a typo is one error line
naming the key and the nearest valid one."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import BaseModel

from fgloc.core.config import EstimatorConfig, load_config
from fgloc.core.errors import ConfigError


def _sections(model: type[BaseModel], at: str = "") -> Iterator[tuple[str, type[BaseModel]]]:
    yield at, model
    for name, field in model.model_fields.items():
        kind = field.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            yield from _sections(kind, f"{at}{name}.")


SECTIONS = list(_sections(EstimatorConfig))


def test_every_section_forbids_unknown_keys() -> None:
    assert len(SECTIONS) == 1 + len(EstimatorConfig.model_fields)  # top level and its sections
    for at, model in SECTIONS:
        assert model.model_config.get("extra") == "forbid", at or "the top level"


def _typos() -> Iterator[tuple[str, str, str]]:
    for at, model in SECTIONS:
        for name in model.model_fields:
            yield at, name, name[:-1] + "x" + name[-1]  # one letter more: lag_xs for lag_s


@pytest.mark.parametrize(("at", "name", "typo"), list(_typos()))
def test_a_typo_names_the_key_and_the_nearest_valid_one(at: str, name: str, typo: str) -> None:
    *path, _ = f"{at}{typo}".split(".")
    overrides: dict[str, object] = {typo: 1}
    for part in reversed(path):
        overrides = {part: overrides}
    with pytest.raises(ConfigError) as err:
        load_config(**overrides)
    assert f"{at}{typo}: unknown key; did you mean '{name}'?" in str(err.value)


def test_a_typo_in_a_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("online: {lag_sec: 5}\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value) == f"config {path}: online.lag_sec: unknown key; did you mean 'lag_s'?"
