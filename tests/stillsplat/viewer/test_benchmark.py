import argparse
import json
import os
import subprocess
import sys

import pytest

from stillsplat.viewer import benchmark


def test_benchmark_without_browser_writes_results(tmp_path):
    parser = argparse.ArgumentParser()
    benchmark.add_arguments(parser)
    benchmark.run(
        parser.parse_args(["--out", str(tmp_path), "--sizes", "2000,500", "--no-browser"])
    )
    results = json.loads((tmp_path / "results.json").read_text())
    rows = results["rows"]
    assert [r["gaussians"] for r in rows] == [2000, 500] and [r["shown"] for r in rows] == [
        2000,
        500,
    ]
    assert all(
        r["load_cpu_s"] > 0 and r["build_cpu_s"] > 0 and "first_frame_wall_s" not in r for r in rows
    )
    assert "| 2,000 |" in (tmp_path / "report.md").read_text()
    assert not list(tmp_path.glob("*.ply"))  # the synthetic PLYs are removed


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc (Linux)")
def test_descendants_cpu_counts_a_busy_child():
    code = (
        "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.4: pass\n"
        "print(1, flush=True)\ntime.sleep(30)"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "1"  # the child has burnt its CPU time
        assert benchmark.descendants_cpu_s() >= 0.4
    finally:
        child.kill()
        child.wait()
