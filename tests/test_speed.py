"""ragno.runtime.speed: which stages compile=true compiles, channels-last weights, the compile-time report, and
the options' errors; eval / predict run under inference_mode."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module
from torch import nn

from ragno.cli import main
from ragno.compose.build import build_network
from ragno.errors import ConfigError
from ragno.models.fpn import FPNCore, FPNHead
from ragno.models.pointpillars import PillarBackbone
from ragno.runtime.speed import CallTimes, channels_last_choice, dense_modules, flag, prepare_network


def _network(preset: str) -> nn.Module:
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=[f"model={preset}", "scale=cpu", "net.width=8"])
    return build_network(cfg)


@pytest.mark.parametrize("preset", ["cam3d_few", "3d_all", "cam_all", "pp_all"])
def test_compile_takes_the_dense_stages_and_leaves_the_per_voxel_ones_eager(preset):
    net = _network(preset)
    keys = list(net.state_dict())
    dense = dense_modules(net)
    kinds = [type(m) for m in dense]
    if preset == "pp_all":
        assert kinds == [PillarBackbone, nn.Conv2d, nn.Conv2d]  # backbone, class and box heads
    else:
        image = int(preset.startswith("cam"))  # the image branch: its FPN core and RGB feature head
        assert sum(isinstance(m, FPNCore) for m in dense) == 1 + image  # + the BEV core
        assert sum(isinstance(m, FPNHead) for m in dense) == 2 + image  # + the class and regression heads
    prepare_network(net, compile=True)
    compiled = {id(m) for m in net.modules() if getattr(m, "_compiled_call_impl", None) is not None}
    assert compiled == {id(m) for m in dense}
    per_voxel = [m for name in ("encoder", "fusion") if getattr(net, name, None) is not None for m in getattr(net, name).modules()]
    per_voxel = [m for m in per_voxel if not any(m is d or any(m is x for x in d.modules()) for d in dense)]
    assert per_voxel and not any(id(m) in compiled for m in per_voxel)
    assert list(net.state_dict()) == keys  # checkpoints load either way


def test_channels_last_weights():
    net = prepare_network(_network("3d_all"), channels_last=True)
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
    assert all(not c.weight.is_contiguous() for c in convs if c.kernel_size != (1, 1) and c.in_channels > 1)


def test_call_times_summary():
    t = CallTimes()
    assert "no batch ran" in t.summary("batch")
    t.add(41.5)
    assert "first batch took 41.5 s" in t.summary("batch")
    for s in (0.2, 0.3, 0.25):
        t.add(s)
    line = t.summary("training step")
    assert "first training step took 41.5 s" in line and "0.250 s (median of 3)" in line and "41.2 s of compiling" in line


def test_flag_values():
    assert flag(True, "compile") is True and flag(False, "eval.compile") is False
    with pytest.raises(ConfigError, match="eval.compile must be true or false, got 'yes'"):
        flag("yes", "eval.compile")


@pytest.mark.parametrize("command,option", [("train", "compile=yes"), ("eval", "eval.compile=1"), ("predict", "compile=maybe")])
def test_a_non_boolean_value_is_a_one_line_error(command, option, capsys, tmp_path):
    ckpt = [] if command == "train" else ["ckpt=none"]
    rc = main([command, option, *ckpt, f"hydra.run.dir={tmp_path}"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "takes true or false" in err and option.split("=")[0] in err


class _Module:
    device = torch.device("cpu")


class _Trainer:
    is_global_zero = True


def test_step_times_callback_times_each_step_and_gives_the_compile_seconds(caplog):
    import logging
    import time

    from ragno.runtime.speed import StepTimes

    cb = StepTimes()
    assert cb.compile_seconds() is None
    for i, pause in enumerate((0.30, 0.02, 0.03, 0.02)):
        cb.on_train_batch_start(_Trainer(), _Module(), None, i)
        time.sleep(pause)
        cb.on_train_batch_end(_Trainer(), _Module(), None, None, i)
    assert len(cb.times.seconds) == 4 and cb.times.seconds[0] >= 0.30
    assert 0.25 <= cb.compile_seconds() <= cb.times.seconds[0]
    with caplog.at_level(logging.INFO, logger="ragno.runtime.speed"):
        cb.on_fit_end(_Trainer(), _Module())
    assert "first training step took" in caplog.text


def test_channels_last_auto_is_on_for_the_cpu_only():
    assert channels_last_choice("auto", "channels_last", "cpu") is True
    assert channels_last_choice("auto", "channels_last", "cuda") is False
    assert channels_last_choice(False, "channels_last", "cpu") is False and channels_last_choice(True, "x", "cuda") is True
    with pytest.raises(ConfigError, match="eval.channels_last must be true, false or auto, got 'yes'"):
        channels_last_choice("yes", "eval.channels_last", "cpu")
