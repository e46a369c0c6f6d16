"""ragno's errors: one base class (``RagnoError``) with configuration, data and checkpoint errors beneath
it, each raised with a one-line message naming the culprit; the command line prints any of them as one
``error:`` line and exits with status 2."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from ragno.errors import CheckpointError, ConfigError, DataError, RagnoError

KINDS = (ConfigError, DataError, CheckpointError)


def _one_line(e: pytest.ExceptionInfo) -> str:
    message = str(e.value)
    assert message and "\n" not in message, message
    return message


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_is_a_ragno_error_and_a_value_error(kind: type[RagnoError]) -> None:
    assert issubclass(kind, RagnoError) and issubclass(kind, ValueError)
    assert not any(issubclass(kind, other) for other in KINDS if other is not kind)
    with pytest.raises(ValueError, match="x=1: bad"):  # code that caught ValueError (or DataError) still does
        raise kind("x=1: bad")


def test_the_data_package_re_exports_the_same_data_error() -> None:
    from ragno.data import errors

    assert errors.DataError is DataError


def test_components_that_do_not_go_together_are_a_config_error() -> None:
    from ragno.models.rpn import check_combination

    with pytest.raises(ConfigError, match="backbone=none encoder=none fusion=none: the model has no input") as e:
        check_combination("none", "none", "none", None)
    _one_line(e)


def test_a_missing_kitti_folder_is_a_data_error(tmp_path: Path) -> None:
    from ragno.data.kitti import KittiReader

    with pytest.raises(DataError, match=re.escape(f"{tmp_path / 'nowhere'}: KITTI root folder not found")) as e:
        KittiReader(tmp_path / "nowhere", "train")
    _one_line(e)


def test_a_missing_truncated_or_foreign_file_is_a_checkpoint_error(tmp_path: Path) -> None:
    from ragno.compose.inference import read_checkpoint

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(256)}}, good)
    assert set(read_checkpoint(good)["state_dict"]) == {"w"}
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    for path, option, why in ((tmp_path / "nothing.ckpt", "ckpt", "no such checkpoint file"),
                              (truncated, "init", "not a readable checkpoint ("),
                              (foreign, "ckpt", "not a Lightning checkpoint (no state_dict)")):
        with pytest.raises(CheckpointError, match=re.escape(f"{option}={path}: {why}")) as e:
            read_checkpoint(path, option)
        _one_line(e)


def test_a_checkpoint_whose_config_no_longer_builds_is_a_checkpoint_error(tmp_path: Path) -> None:
    """The configuration error of its config is wrapped, naming the checkpoint (the cause kept)."""
    from ragno.compose.inference import load_model

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=["model=3d_few", "fusion=concat", "net.width=8"])  # no image backbone
    path = tmp_path / "odd.ckpt"
    torch.save({"state_dict": {}, "ragno": {"config": OmegaConf.to_container(cfg, resolve=True)}}, path)
    with pytest.raises(CheckpointError, match=re.escape(f"ckpt={path}: its config does not build with this code: ")) as e:
        load_model(path)
    assert "fusion=concat" in _one_line(e) and isinstance(e.value.__cause__, ConfigError)


def test_the_command_line_prints_any_ragno_error_as_one_line(tmp_path: Path, capsys) -> None:
    from ragno.cli import main

    run = f"hydra.run.dir={tmp_path / 'run'}"
    assert main(["eval", run]) == 2  # a ConfigError: nothing to evaluate
    err = capsys.readouterr().err
    assert err == "error: ragno eval needs ckpt=... (checkpoints, run or sweep folders) or results=... (KITTI-format result folders)\n"
    nothing = tmp_path / "nothing"
    assert main(["eval", f"ckpt={nothing}", "eval.device=cpu", "eval.threads=null", run]) == 2  # a CheckpointError
    assert capsys.readouterr().err == f"error: ckpt={nothing}: no such file or directory\n"
