"""Reproducibility and crash safety: same seed -> same weights; SIGKILL + --resume -> same weights."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from safetensors.torch import load_file

from grmc_plugin.config import PretrainConfig
from grmc_plugin.training import pretrain


def _cfg(folder, run_dir, steps, workers=0, every=2, **model):
    return PretrainConfig.from_dict({
        "method": "grmc",
        "model": {"arch": "resnet18", "input_size": [48, 48], "batch_size": 4, "queue_size": 16,
                  "proj_hidden_dim": 64, "proj_out_dim": 16, **model},
        "data": {"path": str(folder), "num_workers": workers},
        "trainer": {"run_dir": str(run_dir), "max_steps": steps, "device": "cpu", "progress_bar": False,
                    "checkpoint_every_n_steps": every, "seed": 7},
    })


def _weights(run_dir):
    return load_file(str(run_dir / "encoder.safetensors"))


def _assert_identical(a, b):
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"{len(different)} tensors differ, e.g. {different[:3]}"


@pytest.mark.slow
def test_same_seed_gives_bit_identical_weights_with_any_worker_count(image_folder, tmp_path):
    # bn_splits 2 and the head's BatchNorm: the key shuffle decides which images share BatchNorm
    # statistics, so it must not depend on the global generator that the augmentations advance
    pretrain(_cfg(image_folder, tmp_path / "a", steps=6, bn_splits=2))
    pretrain(_cfg(image_folder, tmp_path / "b", steps=6, bn_splits=2))
    pretrain(_cfg(image_folder, tmp_path / "c", steps=6, workers=2, bn_splits=2))
    _assert_identical(_weights(tmp_path / "a"), _weights(tmp_path / "b"))
    _assert_identical(_weights(tmp_path / "a"), _weights(tmp_path / "c"))
    other = _cfg(image_folder, tmp_path / "d", steps=6, bn_splits=2)
    other.trainer.seed = 8
    pretrain(other)
    assert not torch.equal(_weights(tmp_path / "a")["conv1.weight"], _weights(tmp_path / "d")["conv1.weight"])


@pytest.mark.slow
def test_resume_mid_epoch_matches_uninterrupted_run(image_folder, tmp_path):
    # 16 images / batch 4 = 4 steps per epoch: stopping at step 6 is mid-epoch. A constant
    # schedule, because a cosine schedule over 6 steps is not the first 6 steps of one over 10.
    pretrain(_cfg(image_folder, tmp_path / "full", steps=10, lr_schedule="constant", bn_splits=2))
    pretrain(_cfg(image_folder, tmp_path / "split", steps=6, lr_schedule="constant", bn_splits=2))
    pretrain(_cfg(image_folder, tmp_path / "split", steps=10, lr_schedule="constant", bn_splits=2), resume="auto")
    _assert_identical(_weights(tmp_path / "full"), _weights(tmp_path / "split"))
    q_full = torch.load(tmp_path / "full" / "checkpoints" / "last.ckpt", weights_only=True)["grmc_queue"]["bank"]
    q_split = torch.load(tmp_path / "split" / "checkpoints" / "last.ckpt", weights_only=True)["grmc_queue"]["bank"]
    assert torch.equal(q_full, q_split)


def _global_step(path):
    try:
        return torch.load(path, weights_only=True, map_location="cpu")["global_step"]
    except Exception:  # being replaced right now: the rename is atomic, so retry
        return -1


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted(image_folder, tmp_path):
    steps = 20
    args = ["--data", str(image_folder), "--arch", "resnet18", "--input-size", "48", "48", "--batch-size", "4",
            "--queue-size", "16", "--set", "model.proj_hidden_dim=64", "--set", "model.proj_out_dim=16",
            "--set", "trainer.checkpoint_every_n_steps=2", "--seed", "7", "--device", "cpu", "--num-workers", "0",
            "--no-progress", "--max-steps", str(steps)]
    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "grmc_plugin.cli", "pretrain", "--run-dir", str(run), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = run / "checkpoints" / "last.ckpt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if last.is_file() and _global_step(last) >= 4:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = _global_step(last)
    assert 4 <= killed_at < steps
    assert not (run / "encoder.safetensors").exists()  # it really died mid-run

    resumed = subprocess.run([*cmd, "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    full = tmp_path / "full"
    done = subprocess.run([sys.executable, "-m", "grmc_plugin.cli", "pretrain", "--run-dir", str(full), *args],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert _global_step(last) == steps
    _assert_identical(_weights(full), _weights(run))


def _ft_cfg(run_dir, steps, **model):
    from grmc_plugin.config import FinetuneConfig

    return FinetuneConfig.from_dict({
        "model": {"encoder": "random", "arch": "resnet18", "head": "fcrn", **model},
        "data": {"num_labels": 6, "batch_size": 2, "num_workers": 0, "synthetic_images": 12,
                 "synthetic_size": [32, 48]},
        "trainer": {"run_dir": str(run_dir), "max_steps": steps, "device": "cpu", "progress_bar": False,
                    "checkpoint_every_n_steps": 1, "seed": 3},
    })


@pytest.mark.slow
def test_finetune_resume_mid_epoch_matches_uninterrupted_run(tmp_path):
    from grmc_plugin.finetuning import finetune

    finetune(_ft_cfg(tmp_path / "full", steps=5))
    finetune(_ft_cfg(tmp_path / "split", steps=2))  # 3 steps per epoch: step 2 is mid-epoch
    finetune(_ft_cfg(tmp_path / "split", steps=5), resume="auto")
    full = torch.load(tmp_path / "full" / "checkpoints" / "last.ckpt", weights_only=True)
    split = torch.load(tmp_path / "split" / "checkpoints" / "last.ckpt", weights_only=True)
    assert full["global_step"] == split["global_step"] == 5
    _assert_identical(full["state_dict"], split["state_dict"])
    assert (tmp_path / "full" / "labeled_subset.txt").read_text() == (tmp_path / "split" / "labeled_subset.txt").read_text()


@pytest.mark.slow
def test_finetune_resume_keeps_the_encoder_lr_scale_and_refuses_another(tmp_path):
    from grmc_plugin.errors import CheckpointError
    from grmc_plugin.finetuning import finetune

    finetune(_ft_cfg(tmp_path / "full", steps=3, encoder_lr_scale=0.5))
    finetune(_ft_cfg(tmp_path / "split", steps=2, encoder_lr_scale=0.5))
    last = tmp_path / "split" / "checkpoints" / "last.ckpt"
    before, record = last.read_bytes(), (tmp_path / "split" / "config.yaml").read_text()
    # 2 groups -> 1, a new scale, no encoder, a new lr, another schedule: none would take effect on resume
    for model in ({}, {"encoder_lr_scale": 0.25}, {"freeze_encoder": True}, {"encoder_lr_scale": 0.5, "lr": 2e-4},
                  {"encoder_lr_scale": 0.5, "lr_schedule": "cosine"}):
        with pytest.raises(CheckpointError, match=f"{last}: checkpoint was fine-tuned with model"):
            finetune(_ft_cfg(tmp_path / "split", steps=3, **model), resume="auto")
        assert last.read_bytes() == before  # refused before a step was taken or a checkpoint written,
        assert (tmp_path / "split" / "config.yaml").read_text() == record  # and before the run record changed
    # a model resumed by hand, with Lightning's fit(ckpt_path=...), gets the same refusal from the model
    import pytorch_lightning as pl

    from grmc_plugin.depth import DepthModel

    samples = [{"image": torch.rand(3, 32, 48), "depth": torch.rand(1, 32, 48) * 5 + 0.5} for _ in range(4)]
    trainer = pl.Trainer(max_steps=3, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(CheckpointError, match="model.encoder_lr_scale=0.5, this run has 1.0"):
        trainer.fit(DepthModel(encoder="random", arch="resnet18", head="fcrn"),
                    torch.utils.data.DataLoader(samples, batch_size=2), ckpt_path=str(last))
    finetune(_ft_cfg(tmp_path / "split", steps=3, encoder_lr_scale=0.5), resume="auto")
    full = torch.load(tmp_path / "full" / "checkpoints" / "last.ckpt", weights_only=True)
    split = torch.load(last, weights_only=True)
    assert split["global_step"] == 3 and [g["lr"] for g in split["optimizer_states"][0]["param_groups"]] == \
        pytest.approx([0.5e-4, 1e-4])
    _assert_identical(full["state_dict"], split["state_dict"])


@pytest.mark.slow
def test_last_checkpoint_is_the_final_step_even_off_the_save_interval(image_folder, tmp_path):
    pretrain(_cfg(image_folder, tmp_path / "r", steps=5, every=2))
    assert torch.load(tmp_path / "r" / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 5
