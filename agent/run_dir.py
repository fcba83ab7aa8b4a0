"""The run directory (docs/architecture.md, "Run directory"): created at start, with the resolved config in it."""

from __future__ import annotations

import json
import time
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

from pydantic import BaseModel

from core.config import dump_toml
from core.errors import ConfigError


def create_run_dir(out: Path | None, settings: BaseModel) -> Path:
    """Make the run directory (default runs/<timestamp>) and write config.toml into it."""
    run_dir = out if out is not None else Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError(f"--out {run_dir} exists and is not empty: choose a new directory")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(dump_toml(settings))
    return run_dir


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temp file, then rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


class MetricsLog:
    """metrics.jsonl: one JSON object per wall-clock second, written when the second is over."""

    def __init__(self, path: Path, period_s: float = 1.0) -> None:
        self._file: TextIO = path.open("w")
        self._period = period_s
        self._next = time.monotonic() + period_s

    def due(self) -> bool:
        """True once a period has passed since the last line."""
        return time.monotonic() >= self._next

    def write(self, record: dict[str, Any]) -> None:
        """Append one line and start the next period."""
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        self._next = time.monotonic() + self._period

    def close(self) -> None:
        """Close the file."""
        self._file.close()
