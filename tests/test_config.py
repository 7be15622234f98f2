from pathlib import Path

import numpy as np
import pytest
from wysiwyg.pipeline.config import ConfigError, Grid, config_from_dict, load_config


def test_paper_preset_is_the_papers_grid() -> None:
    cfg = load_config("paper")
    assert cfg.grid.shape == (32, 400, 400)
    assert (cfg.grid.x_min, cfg.grid.x_max, cfg.grid.z_min, cfg.grid.z_max) == (-50, 50, -5, 3)
    assert cfg.grid.voxel == 0.25
    assert cfg.sweeps.n_sweeps == 10
    assert cfg.logodds.hit == pytest.approx(np.log(0.7 / 0.3))
    assert cfg.logodds.miss == pytest.approx(np.log(0.4 / 0.6))
    assert cfg.logodds.clamp_min == pytest.approx(-2.0, abs=1e-4)
    assert cfg.logodds.clamp_max == pytest.approx(3.5115, abs=1e-3)
    assert cfg.detector.filters == (96, 192, 384)
    assert cfg.detector.layer_nums == (3, 5, 5)


def test_tiny_preset_is_small() -> None:
    cfg = load_config("tiny")
    assert cfg.grid.shape == (16, 128, 128)
    assert np.prod(cfg.grid.shape) <= np.prod(load_config("paper").grid.shape) / 19


def test_config_by_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text("[grid]\nx_min = -10.0\nx_max = 10.0\ny_min = -10.0\ny_max = 10.0\nvoxel = 0.5\n")
    cfg = load_config(path)
    assert cfg.name == "mine" and cfg.grid.shape == (16, 40, 40)


def test_unknown_key_and_section_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[grid]\nvoxle = 0.5\n")
    with pytest.raises(ConfigError, match="voxle"):
        load_config(path)
    with pytest.raises(ConfigError, match="gird"):
        config_from_dict({"gird": {}})
    with pytest.raises(ConfigError, match="no config preset"):
        load_config("nonexistent")


def test_grid_must_tile_its_extent() -> None:
    with pytest.raises(ConfigError, match="whole number"):
        Grid(x_min=-1.1, x_max=1.0, voxel=0.25)


def test_grid_indexing() -> None:
    grid = Grid(x_min=-2, x_max=2, y_min=-2, y_max=2, z_min=-1, z_max=1, voxel=0.5)
    assert grid.shape == (4, 8, 8)
    pts = np.array([[-2.0, -2.0, -1.0], [1.99, 1.99, 0.99], [2.0, 0.0, 0.0], [-0.25, 0.25, 0.0]])
    assert grid.voxel_index(pts).tolist() == [[0, 0, 0], [7, 7, 3], [8, 4, 2], [3, 4, 2]]
    assert grid.contains(pts).tolist() == [True, True, False, True]


def test_modes_and_the_sweep_limit_are_checked_when_the_config_loads(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\[detector\] fusion must be one of \['early', 'late', 'none', 'only'\]"):
        config_from_dict({"detector": {"fusion": "erly"}})
    with pytest.raises(ConfigError, match=r"\[augment\] mode must be one of"):
        config_from_dict({"augment": {"mode": "drill"}})
    with pytest.raises(ConfigError, match="at most 15 sweeps.*clamp = true"):
        config_from_dict({"sweeps": {"n_sweeps": 15}})
    assert config_from_dict({"sweeps": {"n_sweeps": 14}}).sweeps.n_sweeps == 14
    assert config_from_dict({"sweeps": {"n_sweeps": 20}, "logodds": {"clamp": True}}).sweeps.n_sweeps == 20
