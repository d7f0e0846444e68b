"""What fgloc writes in an output folder, and what it calls it: the outputs of each kind of
run (`Product`), fgloc's own names in DIR, and the injective names node IDs and logs get
there (`safe_name`, `folder_name`)."""

from __future__ import annotations

import fnmatch
import hashlib
from dataclasses import dataclass
from urllib.parse import quote

MANIFEST_NAME = ".fgloc-outputs.jsonl"
LOCK_NAME = ".fgloc.lock"


@dataclass(frozen=True)
class Product:
    """What one part of a run writes in DIR: `group` names it in the manifest; `names` are
    the top-level names it owns (file names, folder names, or `fnmatch` patterns);
    `folders` are those of `names` it fills with files of its own (`tum`)."""

    group: str
    names: tuple[str, ...]
    folders: tuple[str, ...] = ()


FOLDER_FILES = {"tum": "*.tum"}  # the names a run writes in its folders
MAX_NAME_BYTES = 200


def safe_name(text: str) -> str:
    """A plain file name for any text, injective: percent-encoding (`/` -> `%2F`, `%` ->
    `%25`, `~` -> `%7E`, a leading `.` -> `%2E`), and a text whose encoding is longer than
    `MAX_NAME_BYTES` shortened to its start, `~` and the SHA-256 of the whole text (`~`
    appears in no other name, so a shortened name never equals an ordinary one)."""
    name = quote(text, safe="-_", errors="surrogatepass").replace("~", "%7E")
    if name.startswith("."):  # no hidden files, no `.` or `..`
        name = "%2E" + name[1:]
    if len(name) > MAX_NAME_BYTES:  # ASCII: characters are bytes
        digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()
        name = f"{name[: MAX_NAME_BYTES - len(digest) - 1]}~{digest}"
    return name


def folder_name(text: str) -> str:
    """`safe_name`, and never one of fgloc's own names in DIR, nor one that starts as a
    pattern of them does (`capture.`: in any letter case; the first character is then
    percent-encoded too), so a log's folder cannot take their place nor be taken for one."""
    name = safe_name(text)
    lower = name.lower()
    if lower.startswith(_OWN_PREFIXES) or any(fnmatch.fnmatch(lower, own) for own in _OWN_LOWER):
        name = f"%{ord(name[0]):02X}{name[1:]}"
    return name


ESTIMATES = Product("estimates", ("estimates.jsonl", "status.json", "config.yaml", "tum"), ("tum",))
# `--wgs84`: every node's track in WGS84, listed in ESTIMATES' group only when it is written
# (a user's own file of that name is refused then, never otherwise)
GEOJSON_NAME = "tracks.geojson"
RECORDING = Product("recording", ("recording.rrd",))
LIVE_LOG = Product("live-log", ("log.jsonl",))
CAPTURES = Product("captures", ("capture.*.fgcap",))
RUNS_NAME = "runs.json"
TRACKIO_SIMULATION = Product(
    "simulation", ("log.jsonl", "truth.jsonl", "scenario.json", "labels.jsonl")
)
PNPLOC_SIMULATION = Product(
    "simulation", ("log.jsonl", "tdoa.jsonl", "truth.jsonl", "scenario.json", "schedule.json")
)
DRONE_SIMULATION = Product("simulation", ("log.jsonl", "truth.jsonl", "scenario.json"))
CAMERA_SIMULATION = Product("simulation", ("log.jsonl", "nodes.jsonl", "truth.jsonl"))
SWEEP_SIMULATION = Product(
    "simulation", ("log.jsonl", "truth.jsonl", "scenario.json", "building.json")
)
LOCATE3D_SIMULATION = Product(
    "simulation", ("log.jsonl", "truth.jsonl", "candidates.jsonl", "plan.jsonl")
)
NETWORK_RECORDING = Product("network-recording", ("network.rrd",))  # `fgloc network --rerun save`
EMULATOR_FILES = ("mapping.yaml", "truth.jsonl")  # beside the emulator's --info file
IMPORT = Product("import", ("log.jsonl.gz", "truth.jsonl.gz"))
# `import rosbag` writes `NAME.part` and renames it once whole (a failed import leaves no log
# that looks complete)
ROSBAG_IMPORT = Product("import", (*IMPORT.names, "log.jsonl.gz.part", "truth.jsonl.gz.part"))
FLOORS = Product("floors", ("heights.jsonl", "floors.json"))  # `fgloc floors`, beside ESTIMATES
OWN_NAMES = (
    *ESTIMATES.names,
    *RECORDING.names,
    *LIVE_LOG.names,
    *CAPTURES.names,
    RUNS_NAME,
    *TRACKIO_SIMULATION.names,
    *PNPLOC_SIMULATION.names,
    *CAMERA_SIMULATION.names,
    *SWEEP_SIMULATION.names,
    *LOCATE3D_SIMULATION.names,
    *NETWORK_RECORDING.names,
    *EMULATOR_FILES,
    *ROSBAG_IMPORT.names,
    *FLOORS.names,
    MANIFEST_NAME,
    LOCK_NAME,
)
_OWN_LOWER = tuple(own.lower() for own in OWN_NAMES)
_OWN_PREFIXES = tuple(own.split("*")[0] for own in _OWN_LOWER if "*" in own)  # "capture."
