"""Run folders you can trust: complete, or marked incomplete with the reason; never silently
overwritten.

A run writes into its folder with a marker file ``INCOMPLETE`` present from the first byte
to the last; the marker is removed only when the run (and its report) completed.  An
interrupted or failed run keeps the marker and gets the reason written into it.  An existing
folder is refused unless ``force`` (and even then only a folder that holds a run: one with a
marker, a ``run.json`` or a ``summary.txt``, or an empty one) -- ``--out ~ --force`` deletes
nothing.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

from btms_schema import ConfigError

MARKER = "INCOMPLETE"
_RUN_FILES = (MARKER, "run.json", "summary.txt")


def _is_run_folder(path: Path) -> bool:
    return not any(path.iterdir()) or any((path / f).exists() for f in _RUN_FILES)


class RunFolder:
    """``with RunFolder(path, force=...) as f:`` write into ``f.path``."""

    def __init__(self, path: Path, *, force: bool = False, resume: bool = False, keep_marker: bool = False):
        self.path, self.force, self.resume, self.keep_marker = Path(path), force, resume, keep_marker
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"{self.path}: --out names a file (allowed: a folder)")
        if resume:
            if not (self.path / "run.json").exists():
                raise ConfigError(f"{self.path}: no recorded run here (allowed: a folder written by --no-report)")
        elif self.path.exists() and any(self.path.iterdir()):
            if not force:
                raise ConfigError(f"{self.path}: run folder exists (allowed: a new folder, or --force to replace it)")
            if not _is_run_folder(self.path):
                raise ConfigError(f"{self.path}: not a run folder (no {', '.join(_RUN_FILES)}); --force replaces "
                                  f"run folders only (allowed: a new folder)")

    @property
    def marker(self) -> Path:
        return self.path / MARKER

    def __enter__(self) -> "RunFolder":
        if self.path.exists() and self.force and not self.resume:
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.marker.write_text(f"started {time.strftime('%Y-%m-%d %H:%M:%S')}; the run has not completed\n")
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            if self.keep_marker:
                self.marker.write_text("recorded; the report is pending (btms hil --report-only)\n")
            else:
                self.marker.unlink(missing_ok=True)
            return
        reason = "interrupted (Ctrl-C)" if exc_type is KeyboardInterrupt else f"failed: {exc_type.__name__}: {exc}"
        self.marker.write_text(f"{reason} at {time.strftime('%Y-%m-%d %H:%M:%S')}; files here are partial\n")
