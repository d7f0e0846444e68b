"""The mapping file: which fgloc node each device ID is, and which device is on which port.

A DWM1001 names devices by their 16-bit UWB address, printed as four hex digits (`0C2B`);
fgloc's records name nodes. The mapping file (YAML or JSON) says how one becomes the other:

    devices:                      # device ID -> node
      "C0A1": {node: uav}
      "B001": {node: beacon1, anchor: true}   # its reported position becomes an anchor record
      "0005": {node: s1, sigma: 0.15}         # range sigma for ranges to it, m (optional)
    sources:                      # which device is on which port, as named on the command line
      "/dev/ttyACM0": "C0A1"
    fix_sigma_m: 2.5              # sigma of the position (POS) a tag reports, m (default 0.5)
    anchor_sigma_m: 0.03          # sigma of an anchor's configured position, m (default exact)

IDs are matched case-insensitively. A mapping that names a device under `sources` that is not
in `devices`, a node twice, or a source not on the command line is a `MappingError` before
anything starts. A device heard on the air that is not in the mapping is counted and skipped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgloc.core.errors import FglocError


class MappingError(FglocError):
    """The mapping file is unreadable or inconsistent with itself or the sources."""

    exit_code = 2


@dataclass(frozen=True)
class Device:
    node: str
    anchor: bool = False
    sigma: float | None = None


@dataclass
class Mapping:
    devices: dict[str, Device] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    fix_sigma_m: float = 0.5
    anchor_sigma_m: float | None = None

    def device(self, device_id: str) -> Device | None:
        return self.devices.get(device_id.upper())

    def source_device(self, spec: str) -> Device | None:
        """The device on the port `spec` (None if the mapping does not say)."""
        dev = self.sources.get(spec)
        return None if dev is None else self.devices[dev]

    def to_json(self) -> dict[str, Any]:
        return {
            "devices": {
                k: {"node": d.node, "anchor": d.anchor, "sigma": d.sigma}
                for k, d in self.devices.items()
            },
            "sources": dict(self.sources),
            "fix_sigma_m": self.fix_sigma_m,
            "anchor_sigma_m": self.anchor_sigma_m,
        }


def _positive(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise MappingError(f"{what} must be a positive number, got {value!r}")
    return float(value)


def mapping_from_json(doc: Any, where: str = "mapping") -> Mapping:
    """A mapping from its parsed document; every inconsistency is a MappingError."""
    if not isinstance(doc, dict):
        raise MappingError(f"{where}: expected a mapping with 'devices' (and 'sources')")
    devices: dict[str, Device] = {}
    nodes: dict[str, str] = {}
    raw = doc.get("devices") or {}
    if not isinstance(raw, dict):
        raise MappingError(f"{where}: 'devices' must map device IDs to {{node: ...}}")
    for dev_id, spec in raw.items():
        key = str(dev_id).upper()
        if isinstance(spec, str):
            spec = {"node": spec}
        if not isinstance(spec, dict) or not isinstance(spec.get("node"), str) or not spec["node"]:
            raise MappingError(f"{where}: device '{dev_id}' needs a node name ({{node: NAME}})")
        if spec["node"] in nodes:
            raise MappingError(
                f"{where}: node '{spec['node']}' is given to devices {nodes[spec['node']]} "
                f"and {key}"
            )
        sigma = spec.get("sigma")
        devices[key] = Device(
            spec["node"],
            bool(spec.get("anchor", False)),
            None if sigma is None else _positive(sigma, f"{where}: sigma of device {key}"),
        )
        nodes[spec["node"]] = key
    sources_raw = doc.get("sources") or {}
    if not isinstance(sources_raw, dict):
        raise MappingError(f"{where}: 'sources' must map source names to device IDs")
    sources = {}
    for spec, dev_id in sources_raw.items():
        key = str(dev_id).upper()
        if key not in devices:
            raise MappingError(
                f"{where}: source '{spec}' names device '{dev_id}', which is not in 'devices'"
            )
        sources[str(spec)] = key
    anchor_sigma = doc.get("anchor_sigma_m")
    return Mapping(
        devices,
        sources,
        _positive(doc.get("fix_sigma_m", 0.5), f"{where}: fix_sigma_m"),
        None if anchor_sigma is None else _positive(anchor_sigma, f"{where}: anchor_sigma_m"),
    )


def load_mapping(path: Path | None) -> Mapping:
    """The mapping in `path` (YAML or JSON); no path: an empty mapping."""
    if path is None:
        return Mapping()
    import yaml

    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise MappingError(f"{path}: cannot read the mapping file ({err.strerror or err})") from err
    except yaml.YAMLError as err:
        raise MappingError(f"{path}: not YAML or JSON ({err})") from err
    return mapping_from_json(doc, str(path))


def check_sources(mapping: Mapping, specs: list[str], needs_device: bool) -> None:
    """Every source the mapping names is on the command line; with `needs_device` (a protocol
    whose frames do not name the reporting device) every source has its device."""
    for spec in mapping.sources:
        if spec not in specs:
            raise MappingError(f"the mapping names source '{spec}', which is not being read")
    if needs_device:
        for spec in specs:
            if spec not in mapping.sources:
                raise MappingError(
                    f"source '{spec}': the mapping's 'sources' must say which device is on it "
                    "(its frames do not name the device that measured them)"
                )


def mapping_json_text(mapping: Mapping) -> str:
    return json.dumps(mapping.to_json(), indent=2) + "\n"
