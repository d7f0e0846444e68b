"""What the importers share (`plaza.py`, `lias.py`): their report, and the writing of a
converted file, byte for byte the same on a rerun."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fgloc.core.errors import OutputError
from fgloc.core.records import TYPE_NAMES, Record
from fgloc.io.logformat import ReadReport, reproducible_gz, write_records


@dataclass
class ImportReport:
    """What an import wrote, and what it skipped in each source file; `notes` are lines of
    its own said after the first (e.g. a rate it measured)."""

    name: str
    log_path: Path
    truth_path: Path
    written: Counter[str] = field(default_factory=Counter)
    sources: list[ReadReport] = field(default_factory=list)

    @property
    def skipped(self) -> int:
        return sum(s.bad for s in self.sources)

    def notes(self) -> list[str]:
        return []

    def summary(self) -> str:
        """A few lines for a person: the records written and the lines skipped per file."""
        counts = ", ".join(f"{n} {kind}" for kind, n in sorted(self.written.items()))
        rows = [f"{self.name}: {counts} -> {self.log_path}, {self.truth_path}"]
        rows += self.notes()
        rows += [s.summary(show=3) for s in self.sources if s.bad]
        return "\n".join(rows)

    def write(self, path: Path, records: Sequence[Record]) -> None:
        """A `.jsonl.gz` whose gzip header holds no time of writing (mtime 0): a rerun of an
        import writes the very same bytes, so the committed data sets stay as they are."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"cannot write {path}: {err}") from err
        with reproducible_gz(path) as stream:
            write_records(stream, records)
        self.written.update(TYPE_NAMES[type(r)] for r in records)
