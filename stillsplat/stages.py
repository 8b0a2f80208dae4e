"""Resumable pipeline stages.

Each stage writes its outputs atomically and is recorded in ``OUT/stages.json`` with a fingerprint
of everything it depends on (its settings and the fingerprints of the stages it reads) and the size
and checksum of every file it wrote. A rerun reuses a stage whose record and fingerprint match and
whose files are all there, unchanged; it reruns it otherwise (saying which file changed), so an
interrupted run loses at most the stage in progress, a changed setting recomputes exactly the
stages it affects, and a damaged output (a truncated file) is recomputed instead of read.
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


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    return [path] if path.is_file() else []


def _digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()[:16]


def output_manifest(root: Path, outputs: list[Path]) -> dict[str, list]:
    """``{path: [bytes, checksum]}`` of every file of ``outputs`` (folders are walked); paths
    relative to ``root`` where they lie inside it."""
    manifest = {}
    for out in outputs:
        for f in _files(Path(out)):
            key = str(f.relative_to(root)) if f.is_relative_to(root) else str(f)
            manifest[key] = [f.stat().st_size, _digest(f)]
    return manifest


def manifest_problem(root: Path, outputs: list[Path], recorded: dict[str, list]) -> str | None:
    """Why the files of ``outputs`` differ from ``recorded`` (the first difference), or None."""
    for out in outputs:
        if not Path(out).exists():
            return f"{out} is missing"
    current = output_manifest(root, outputs)
    for name, (size, digest) in recorded.items():
        if name not in current:
            return f"{name} is missing"
        if current[name][0] != size:
            return f"{name} has {current[name][0]} bytes, {size} when the stage finished"
        if current[name][1] != digest:
            return f"{name} changed since the stage finished"
    extra = sorted(set(current) - set(recorded))
    if extra:
        return f"{extra[0]} was not written by the stage"
    return None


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
    warn: Callable[[str], None] = print  # a finished stage's outputs that changed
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

    def check(self, name: str, fp: str, outputs: list[Path]) -> tuple[bool, str | None]:
        """(done, why not): done when the stage's record has fingerprint ``fp`` and its files are
        as it wrote them; ``why not`` names a damaged or missing output of a finished stage."""
        rec = self.records.get(name)
        if not rec or rec.get("fingerprint") != fp:
            return False, None
        if "outputs" not in rec:  # a record without checksums cannot vouch for its files
            return False, "its record holds no checksums"
        problem = manifest_problem(self.out, outputs, rec["outputs"])
        return problem is None, problem

    def is_done(self, name: str, fp: str, outputs: list[Path]) -> bool:
        return self.check(name, fp, outputs)[0]

    def refresh(self, name: str, outputs: list[Path]) -> None:
        """Record the files of a finished stage again, after the pipeline rewrote one of them on
        purpose (scene.json follows a moved scene)."""
        self.records[name]["outputs"] = output_manifest(self.out, outputs)
        self._save()

    def run(self, name: str, fp: str, outputs: list[Path], fn: Callable[[], dict | None]) -> dict:
        """Run ``fn`` unless stage ``name`` is already done with fingerprint ``fp``; returns its
        record."""
        if not self.force:
            done, problem = self.check(name, fp, outputs)
            if done:
                rec = self.records[name]
                self.log(
                    f"[{name}] reusing finished stage ({rec.get('wall_s', 0):.1f} s when computed)"
                )
                return rec
            if problem:
                self.warn(
                    f"[{name}] warning: the finished stage's outputs do not match its record "
                    f"({problem}); running it again"
                )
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
            "outputs": output_manifest(self.out, outputs),
        }
        self.records[name] = rec
        self._save()
        self.log(
            f"[{name}] done in {rec['wall_s']:.1f} s ({rec['cpu_s']:.1f} CPU-s, peak RSS "
            f"{rec['peak_rss_mb']:.0f} MB)"
        )
        return rec
