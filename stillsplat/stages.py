"""Resumable pipeline stages.

Each stage writes its outputs atomically and is recorded in ``OUT/stages.json`` with a fingerprint
of everything it depends on (its settings and the fingerprints of the stages it reads). A rerun
reuses a stage whose record, fingerprint and outputs are all present, and reruns it otherwise, so an
interrupted run loses at most the stage in progress and a changed setting recomputes exactly the
stages it affects.
"""

from __future__ import annotations

import hashlib
import json
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.atomic import atomic_write_json


def fingerprint(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable parts."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _reset_peak_rss() -> bool:
    try:  # Linux: writing 5 resets the peak resident set size of this process
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_mb(reset_ok: bool) -> float:
    if reset_ok:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@dataclass
class StageRunner:
    out: Path
    force: bool = False
    log: Callable[[str], None] = print
    records: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        path = self.out / "stages.json"
        if path.is_file():
            try:
                self.records = json.loads(path.read_text())
            except json.JSONDecodeError:
                self.log(f"{path} is unreadable; all stages will run again")
                self.records = {}

    def _save(self) -> None:
        atomic_write_json(self.out / "stages.json", self.records)

    def is_done(self, name: str, fp: str, outputs: list[Path]) -> bool:
        rec = self.records.get(name)
        return bool(rec) and rec.get("fingerprint") == fp and all(Path(p).exists() for p in outputs)

    def run(self, name: str, fp: str, outputs: list[Path], fn: Callable[[], dict | None]) -> dict:
        """Run ``fn`` unless stage ``name`` is already done with fingerprint ``fp``; returns its
        record."""
        if not self.force and self.is_done(name, fp, outputs):
            rec = self.records[name]
            self.log(
                f"[{name}] reusing finished stage ({rec.get('wall_s', 0):.1f} s when computed)"
            )
            return rec
        self.records.pop(name, None)
        self._save()
        self.log(f"[{name}] running")
        reset_ok = _reset_peak_rss()
        w0, c0 = time.perf_counter(), time.process_time()
        info = fn() or {}
        rec = {
            "fingerprint": fp,
            "wall_s": round(time.perf_counter() - w0, 3),
            "cpu_s": round(time.process_time() - c0, 3),
            "peak_rss_mb": round(_peak_rss_mb(reset_ok), 1),
            "info": info,
        }
        self.records[name] = rec
        self._save()
        self.log(
            f"[{name}] done in {rec['wall_s']:.1f} s "
            f"({rec['cpu_s']:.1f} CPU-s, peak RSS {rec['peak_rss_mb']:.0f} MB)"
        )
        return rec
