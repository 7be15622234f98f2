"""bench/gpu_check.py's tiny version (what it runs without CUDA): the whole chain, and a table
whose figures are the run's own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_gpu_check_runs_small_on_the_cpu(tmp_path: Path) -> None:
    work = tmp_path / "check"
    res = subprocess.run([sys.executable, str(REPO / "bench" / "gpu_check.py"), "--device", "cpu", "--steps", "4",
                          "--work", str(work)], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = dict(line.split(" | ", 1) for line in res.stdout.splitlines() if " | " in line)
    rows = {k.strip(): v.strip() for k, v in rows.items()}
    assert rows["training steps"].startswith("4 at batch")
    logged = [json.loads(line) for line in (work / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(logged) == 4
    # the table's rate and wait share are the metrics log's, after the first (warm-up) step
    timed = logged[1:]
    step = sum(x["step_time"] for x in timed)
    assert float(rows["steps/s (after the first steps)"]) == round(len(timed) / step, 2)
    assert all(0 <= x["data_time"] <= x["step_time"] for x in logged)
    assert rows["loader wait, share of step time"] == f"{100 * sum(x['data_time'] for x in timed) / step:.0f} %"
    assert rows["peak GPU memory (allocated)"] == "- (no GPU)"
    assert int(rows["peak host memory (training + workers)"].split()[0]) > 100  # torch alone is more
    assert "mAP" in "".join(rows) and rows["mAP / NDS on the check's val split"].endswith("%")
    assert (work / "run" / "eval-mini_val" / "results_nusc.json").exists()
    hours = float(rows["projected full `paper` training (187,540 steps)"].split()[0])
    assert abs(hours - 187_540 / (len(timed) / step) / 3600) <= 0.05 + 0.001 * hours
