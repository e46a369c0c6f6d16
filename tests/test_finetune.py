"""Fine-tuning: ``ragno train init=...`` starts from another run's network with a fresh optimiser,
schedule and epoch count; ``freeze=[...]`` keeps components fixed; a network that does not match
stops with one line naming the tensors."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch
from torch import nn

from ragno.cli import main
from ragno.compose.inference import init_weights
from ragno.errors import CheckpointError, ConfigError

from conftest import tiny_data_overrides, train_tiny


def _weights(ckpt: Path) -> dict[str, torch.Tensor]:
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    return {k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")}


class FirstStep(L.Callback):
    """The network's weights, the step, the epoch and the optimiser's state when training starts."""

    def on_train_start(self, trainer, module) -> None:
        self.step, self.epoch = trainer.global_step, trainer.current_epoch
        self.weights = {k: v.detach().clone() for k, v in module.model.state_dict().items()}
        self.optimizer_state = dict(trainer.optimizers[0].state_dict()["state"])


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_module

    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("train", overrides=overrides)


def _tiny(data_root: Path, *overrides: str) -> list[str]:
    return [*tiny_data_overrides(data_root), "net.width=8", "trainer.max_epochs=1", "trainer.enable_model_summary=false",
            "trainer.enable_progress_bar=false", *overrides]


@pytest.fixture(scope="module")
def source_run(tiny_synthetic_root: Path, tmp_path_factory) -> Path:
    """A 3D_all run of one epoch: the network a fine-tuning starts from."""
    run = tmp_path_factory.mktemp("source") / "3d_all"
    train_tiny(tiny_synthetic_root, run, "model=3d_all")
    return run


def test_init_starts_from_the_weights_with_a_fresh_optimiser(
    source_run: Path, tiny_synthetic_root: Path, tmp_path: Path, monkeypatch
) -> None:
    from ragno.tasks.train import run

    monkeypatch.chdir(tmp_path)  # outside Hydra the run directory is the current one
    first = FirstStep()
    metrics = run(_compose(_tiny(tiny_synthetic_root, "model=3d_all", f"init={source_run}")), callbacks=[first])
    source = _weights(source_run / "checkpoints" / "last.ckpt")
    assert first.weights.keys() == source.keys()
    for k, v in source.items():  # the run directory's last.ckpt, every tensor
        assert torch.equal(first.weights[k], v), k
    assert first.step == 0 and first.epoch == 0 and first.optimizer_state == {}  # a fresh start
    assert metrics["global_step"] > 0
    tuned = _weights(tmp_path / "checkpoints" / "last.ckpt")
    assert any(not torch.equal(tuned[k], source[k]) for k in source if source[k].is_floating_point())

    # without init= the same command starts elsewhere (the check above is not the seed's doing)
    fresh = FirstStep()
    (tmp_path / "fresh").mkdir()
    monkeypatch.chdir(tmp_path / "fresh")
    run(_compose(_tiny(tiny_synthetic_root, "model=3d_all", "trainer.max_steps=1")), callbacks=[fresh])
    assert any(not torch.equal(fresh.weights[k], source[k]) for k in source if source[k].is_floating_point())


def test_freeze_keeps_components_and_their_batch_statistics(
    source_run: Path, tiny_synthetic_root: Path, tmp_path: Path, monkeypatch
) -> None:
    from ragno.tasks.train import run

    monkeypatch.chdir(tmp_path)
    run(_compose(_tiny(tiny_synthetic_root, "model=3d_all", f"init={source_run}", "freeze=[encoder,fusion,bev_core]")))
    before = _weights(source_run / "checkpoints" / "last.ckpt")
    after = _weights(tmp_path / "checkpoints" / "last.ckpt")
    frozen = [k for k in before if k.startswith(("encoder.", "fusion."))]
    heads = [k for k in before if k.startswith(("cls_head.", "reg_head."))]
    assert frozen and heads
    for k in frozen:  # weights and BatchNorm running statistics alike
        assert torch.equal(before[k], after[k]), k
    assert any(not torch.equal(before[k], after[k]) for k in heads)
    assert any(k.endswith("running_mean") for k in frozen)  # the statistics were among those checked


def test_frozen_batch_norm_stays_in_eval_mode(tiny_synthetic_root: Path) -> None:
    from ragno.compose.build import build_module

    module = build_module(_compose(_tiny(tiny_synthetic_root, "model=3d_all", "freeze=[bev_core]", "optim.one_cycle=false")))
    module.train()
    norms = [m for m in module.model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    core = {id(p) for p in module.model.grad_components()["bev_core"]}
    in_core = [m for m in norms if id(m.weight) in core]
    assert in_core and all(not m.training for m in in_core)
    assert any(m.training for m in norms if id(m.weight) not in core)
    optimizer = module.configure_optimizers()  # a constant rate: the optimiser alone
    trainable = {id(p) for g in optimizer.param_groups for p in g["params"]}
    assert trainable and not trainable & core


def test_freeze_names_an_unknown_component(tiny_synthetic_root: Path, tmp_path: Path, capsys) -> None:
    rc = main(["train", *_tiny(tiny_synthetic_root, "model=3d_all", "freeze=[image_branch]"), f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "freeze=['image_branch']" in err and "encoder, fusion, bev_core, cls_head, reg_head" in err


def test_init_of_another_network_names_the_first_mismatched_tensors(source_run: Path, tiny_synthetic_root: Path,
                                                                     tmp_path: Path, capsys) -> None:
    # another width: every tensor has another shape
    rc = main(["train", *_tiny(tiny_synthetic_root, "model=3d_all", "net.width=16", f"init={source_run}"),
               f"hydra.run.dir={tmp_path / 'wide'}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    line = next(x for x in err if "init=" in x)
    assert "does not match" in line and " is " in line and "there" in line and "more)" in line
    assert str(source_run / "checkpoints" / "last.ckpt") in line
    assert not (tmp_path / "wide" / "checkpoints").exists()  # nothing trained
    # another preset: tensors missing on one side
    rc = main(["train", *_tiny(tiny_synthetic_root, "model=cam3d_all", f"init={source_run}"), f"hydra.run.dir={tmp_path / 'cam'}"])
    line = next(x for x in capsys.readouterr().err.splitlines() if "init=" in x)
    assert rc == 2 and "not there: backbone." in line


def test_init_needs_one_checkpoint(source_run: Path, tmp_path: Path) -> None:
    net = nn.Linear(2, 2)
    with pytest.raises(CheckpointError, match="no such file"):
        init_weights(net, tmp_path / "nope")
    sweep = tmp_path / "sweep"
    for job in ("0", "1"):
        (sweep / job / "checkpoints").mkdir(parents=True)
        (sweep / job / "checkpoints" / "last.ckpt").write_bytes((source_run / "checkpoints" / "last.ckpt").read_bytes())
    with pytest.raises(ConfigError, match="names 2 checkpoints"):
        init_weights(net, sweep)
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="init=.*not a readable checkpoint"):
        init_weights(net, bad)
