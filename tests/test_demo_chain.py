"""The demo's stages chained through the CLI on a tiny set: simulate -> preprocess -> train -> evaluate -> inspect."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from wysiwyg.cli.main import cli


def test_stages_chain(tmp_path: Path) -> None:
    runner = CliRunner()
    root, cache = tmp_path / "nuscenes", tmp_path / "cache"

    def ok(*args: str) -> str:
        res = runner.invoke(cli, list(args))
        assert res.exit_code == 0, f"{args[0]}: {res.output}"
        return res.output

    ok("simulate", "--dataroot", str(root), "--version", "v1.0-trainval", "--scenes", "2", "--duration", "1.5",
       "--quiet")
    for split in ("train", "val"):
        ok("preprocess", "--split", split, "--workers", "0", "--dataroot", str(root), "--config", "tiny",
           "--store", str(cache / f"{split}.zarr"), "--quiet")
    ok("train", "--config", "tiny", "--store", str(cache / "train.zarr"), "--out", str(tmp_path / "run"),
       "--epochs", "1", "--batch-size", "1", "--samples", "2", "--quiet")
    out = ok("evaluate", "--run", str(tmp_path / "run"), "--store", str(cache / "val.zarr"), "--no-curves")
    assert "mAP" in out
    result = json.loads((tmp_path / "run" / "eval-val" / "results_nusc.json").read_text())
    assert len(result["results"]) == 3  # the val scene's three keyframes
    ok("inspect", "--store", str(cache / "val.zarr"), "--out", str(tmp_path / "inspect"))
    assert (tmp_path / "inspect" / "bev.png").exists()
