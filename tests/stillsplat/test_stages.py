"""The stage runner: a stage runs once, is reused while its fingerprint and outputs hold, and
runs again when either changes or when it failed."""

import json

import pytest

from stillsplat.stages import StageRunner, fingerprint


class Stage:
    """A stage that writes one file and counts its runs."""

    def __init__(self, out, name="a.txt", text="x"):
        self.path, self.text, self.runs = out / name, text, 0

    def __call__(self):
        self.runs += 1
        self.path.write_text(self.text)
        return {"bytes": len(self.text)}


def test_fingerprint_is_stable_and_order_free():
    assert fingerprint("s", {"a": 1, "b": [1, 2]}) == fingerprint("s", {"b": [1, 2], "a": 1})
    assert fingerprint("s", {"a": 1}) != fingerprint("s", {"a": 2})
    assert len(fingerprint("s")) == 16


def test_a_finished_stage_is_reused_while_fingerprint_and_outputs_hold(tmp_path):
    logs = []
    stage = Stage(tmp_path)
    runner = StageRunner(tmp_path, log=logs.append)
    rec = runner.run("a", "fp1", [stage.path], stage)
    assert stage.runs == 1 and rec["fingerprint"] == "fp1" and rec["info"] == {"bytes": 1}
    assert rec["wall_s"] >= 0 and rec["peak_rss_mb"] > 0
    # a new runner on the same folder reads stages.json and reuses the stage
    again = StageRunner(tmp_path, log=logs.append)
    assert again.run("a", "fp1", [stage.path], stage)["info"] == {"bytes": 1}
    assert stage.runs == 1 and any("[a] reusing" in line for line in logs)
    # another fingerprint, a missing output or force: it runs again
    again.run("a", "fp2", [stage.path], stage)
    assert stage.runs == 2
    stage.path.unlink()
    again.run("a", "fp2", [stage.path], stage)
    assert stage.runs == 3 and stage.path.is_file()
    StageRunner(tmp_path, force=True, log=logs.append).run("a", "fp2", [stage.path], stage)
    assert stage.runs == 4
    records = json.loads((tmp_path / "stages.json").read_text())
    assert set(records) == {"a"} and records["a"]["fingerprint"] == "fp2"


def test_a_failed_stage_leaves_no_record_and_runs_again(tmp_path):
    stage = Stage(tmp_path)
    runner = StageRunner(tmp_path, log=lambda m: None)
    runner.run("a", "fp", [stage.path], stage)

    def broken():
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        runner.run("a", "other", [stage.path], broken)
    # the old record is gone (its outputs may be half replaced), so the next run recomputes
    assert "a" not in json.loads((tmp_path / "stages.json").read_text())
    StageRunner(tmp_path, log=lambda m: None).run("a", "fp", [stage.path], stage)
    assert stage.runs == 2


def test_stages_are_independent(tmp_path):
    a, b = Stage(tmp_path, "a.txt"), Stage(tmp_path, "b.txt")
    runner = StageRunner(tmp_path, log=lambda m: None)
    runner.run("a", "1", [a.path], a)
    runner.run("b", "1", [b.path], b)
    runner.run("b", "2", [b.path], b)
    runner.run("a", "1", [a.path], a)
    assert (a.runs, b.runs) == (1, 2)


def test_an_unreadable_record_file_reruns_everything(tmp_path):
    stage = Stage(tmp_path)
    StageRunner(tmp_path, log=lambda m: None).run("a", "fp", [stage.path], stage)
    (tmp_path / "stages.json").write_text("{ not json")
    logs = []
    StageRunner(tmp_path, log=logs.append).run("a", "fp", [stage.path], stage)
    assert stage.runs == 2 and any("unreadable" in line for line in logs)


def test_a_damaged_output_is_recomputed_and_named(tmp_path):
    logs = []
    folder = tmp_path / "frames"
    folder.mkdir()

    def stage():
        stage.runs += 1
        for i in range(3):
            (folder / f"{i}.png").write_bytes(b"frame" * (i + 1))
        return {}

    stage.runs = 0
    runner = StageRunner(tmp_path, log=logs.append, warn=logs.append)
    runner.run("frames", "fp", [folder], stage)
    rec = json.loads((tmp_path / "stages.json").read_text())["frames"]
    assert rec["outputs"]["frames/1.png"][0] == 10
    # a truncated file of a finished stage: its size no longer matches the record
    (folder / "1.png").write_bytes(b"fra")
    StageRunner(tmp_path, log=logs.append, warn=logs.append).run("frames", "fp", [folder], stage)
    assert stage.runs == 2 and any("frames/1.png has 3 bytes, 10" in m for m in logs)
    # the same size, other bytes
    (folder / "2.png").write_bytes(b"x" * 15)
    StageRunner(tmp_path, log=logs.append, warn=logs.append).run("frames", "fp", [folder], stage)
    assert stage.runs == 3 and any("frames/2.png changed" in m for m in logs)
    # a file gone from the folder, and one that the stage did not write
    (folder / "0.png").unlink()
    StageRunner(tmp_path, log=logs.append, warn=logs.append).run("frames", "fp", [folder], stage)
    assert stage.runs == 4 and any("frames/0.png is missing" in m for m in logs)
    (folder / "stray.png").write_bytes(b"?")
    StageRunner(tmp_path, log=logs.append, warn=logs.append).run("frames", "fp", [folder], stage)
    assert stage.runs == 5 and any("stray.png was not written" in m for m in logs)


def test_refresh_records_a_rewritten_output(tmp_path):
    stage = Stage(tmp_path)
    runner = StageRunner(tmp_path, log=lambda m: None)
    runner.run("a", "fp", [stage.path], stage)
    stage.path.write_text("rewritten on purpose")
    runner.refresh("a", [stage.path])
    StageRunner(tmp_path, log=lambda m: None).run("a", "fp", [stage.path], stage)
    assert stage.runs == 1
