"""``ragno train ema=DECAY``: the checkpoint's weights are the moving average of every step's weights
(computed here independently from the weights after each step), the raw weights are kept beside them,
a run killed and resumed continues the average, and a bad decay is refused naming the option."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import tiny_data_overrides
from hydra import compose, initialize_config_module

from ragno.errors import ConfigError
from ragno.tasks.train import ema_decay, run

from factories import Kill


class Weights(L.Callback):
    """Every float tensor of the network (parameters and buffers) after each optimiser step."""

    def __init__(self) -> None:
        self.steps: list[dict[str, torch.Tensor]] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.steps.append({k: v.detach().clone() for k, v in module.state_dict().items() if v.is_floating_point()})


def _cfg(root: Path, *overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("train", overrides=[
            *tiny_data_overrides(root), "model=3d_all", "scale=cpu", "net.width=8", "trainer.max_epochs=1",
            "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false", *overrides,
        ])


def test_the_checkpoint_holds_the_moving_average_of_the_steps(tiny_synthetic_root: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # outside Hydra the run directory is the current one
    decay = 0.6
    weights = Weights()
    run(_cfg(tiny_synthetic_root, f"ema={decay}", "data.loader.batch_size=1"), callbacks=[weights])
    assert len(weights.steps) == 3  # 3 train frames, batch 1
    average = dict(weights.steps[0])  # the first step's weights, then avg <- decay * avg + (1 - decay) * w
    for w in weights.steps[1:]:
        average = {k: decay * average[k] + (1 - decay) * w[k] for k in average}
    saved = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    moved = 0
    for k, v in average.items():
        torch.testing.assert_close(saved["state_dict"][k], v, rtol=1e-5, atol=1e-6, msg=k)
        torch.testing.assert_close(saved["current_model_state"][k], weights.steps[-1][k], rtol=0, atol=0, msg=k)
        moved += not torch.allclose(v, weights.steps[-1][k])
    assert moved > len(average) // 2  # the average is not the last step's weights


def test_a_run_killed_and_resumed_continues_the_average(tiny_synthetic_root: Path, tmp_path: Path, monkeypatch) -> None:
    over = ["ema=0.5", "data.loader.batch_size=1", "trainer.max_epochs=2", "checkpoint_every_n_steps=2", "ckpt_path=last"]
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    straight.mkdir(), resumed.mkdir()
    monkeypatch.chdir(straight)
    run(_cfg(tiny_synthetic_root, *over))
    monkeypatch.chdir(resumed)
    with pytest.raises(RuntimeError, match="killed"):
        run(_cfg(tiny_synthetic_root, *over), callbacks=[Kill(at=5)])  # killed in epoch 2; last.ckpt is step 4's
    assert torch.load(resumed / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 4
    run(_cfg(tiny_synthetic_root, *over))  # the same command: continues from step 4
    a = torch.load(straight / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    b = torch.load(resumed / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert a["global_step"] == b["global_step"] == 6
    for key in ("state_dict", "current_model_state"):  # the average and the raw weights both continued
        for k, v in a[key].items():
            torch.testing.assert_close(b[key][k], v, rtol=1e-4, atol=1e-5, msg=f"{key}.{k}")


@pytest.mark.parametrize("value", [1, 0, 1.5, -0.1, True, "fast"])
def test_a_decay_outside_0_1_is_refused(value) -> None:
    with pytest.raises(ConfigError, match=r"ema=.*\(0, 1\)"):
        ema_decay(value)


def test_off_by_default() -> None:
    assert ema_decay(None) is None and ema_decay(False) is None and ema_decay(0.99) == 0.99
