"""The run's directory: what ``polab upload DIR`` sends later (CONTRACT18.md).

DIR/run.json               {"name", "tags", "config", "seed"}
DIR/batches/00000000.json  {"seq", "points", "events"}   (seq = file number)
DIR/end.json               {"outcome", "error"}
DIR/uploaded.json          {"server", "execution_id"}: the server holds all of it
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def write_json(path: Path, value: Any) -> None:
    """Writes a file whole: a reader sees the old one or the new one, never a part."""
    part = path.with_name(path.name + ".part")
    with part.open("w", encoding="utf-8") as f:
        json.dump(value, f)
    os.replace(part, path)


class Spool:
    """A run's directory, created empty."""

    def __init__(self, directory: Path, run: dict[str, Any]) -> None:
        if (directory / "run.json").exists():
            raise FileExistsError(f"{directory} already holds a run")
        self.directory = directory
        self.batches = directory / "batches"
        self.batches.mkdir(parents=True, exist_ok=True)
        write_json(directory / "run.json", run)

    def batch(self, seq: int, points: list[Any], events: list[Any]) -> dict[str, Any]:
        """Writes batch ``seq`` and returns it."""
        batch = {"seq": seq, "points": points, "events": events}
        write_json(self.batches / f"{seq:08d}.json", batch)
        return batch

    def end(self, outcome: str, error: str | None) -> None:
        """Records how the run ended."""
        write_json(self.directory / "end.json", {"outcome": outcome, "error": error})

    def uploaded(self, server: str, execution_id: int) -> None:
        """Records that the server holds every batch (and, outside the queue, the end)."""
        write_json(
            self.directory / "uploaded.json", {"server": server, "execution_id": execution_id}
        )
