"""GradMoCo under Lightning DDP: 2 CPU processes (gloo), launched in a subprocess.

The worker script is written to ``tmp_path`` and run with the venv's Python,
so Lightning's subprocess launcher re-executes *that* script for rank 1 and
the pytest process itself is never forked. Every rank records what it did and
saves it with ``torch.save``; the test then compares the ranks.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

BATCH, STEPS, QUEUE, WORLD = 4, 3, 32, 2  # the queue (32) holds all 3 x 2 x 4 = 24 keys

WORKER = textwrap.dedent(
    '''
    import os, sys
    from pathlib import Path

    import numpy as np
    import pytorch_lightning as pl
    import torch
    import lightly.models.utils as lmu
    from pytorch_lightning.strategies import DDPStrategy
    from torch.utils.data import DataLoader, Dataset

    from grmc_plugin import GradMoCo

    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    BATCH, STEPS, QUEUE = {batch}, {steps}, {queue}
    # A different seed per process: weights, queue and crops start different on
    # every rank, so equality at the end is DDP's doing, not the seed's.
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    pl.seed_everything(100 + local_rank, verbose=False)


    class Scenes(Dataset):
        """Deterministic images with rectangles (Canny has edges to find)."""

        def __len__(self):
            return 64

        def __getitem__(self, i):
            rng = np.random.default_rng(i)
            img = np.full((48, 56, 3), rng.integers(0, 80), np.uint8)
            for _ in range(4):
                y, x = rng.integers(0, 36, 2)
                img[y : y + 12, x : x + 16] = rng.integers(60, 256, 3)
            return img


    model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=BATCH, queue_size=QUEUE,
                     proj_hidden_dim=32, proj_out_dim=8)
    record = {{"keys": [], "shuffles": [], "key_encoder_inputs": []}}

    original_encode = model.encode_key

    def encode_key(key):
        k = original_encode(key)
        record["keys"].append(k.detach().clone())
        return k

    model.encode_key = encode_key

    # grmc.py calls lightly's batch_shuffle, which dispatches to the module
    # global batch_shuffle_distributed: wrap that to see it used and what it did.
    original_shuffle = lmu.batch_shuffle_distributed

    def shuffle_distributed(batch):
        shuffled, shuffle = original_shuffle(batch)
        record["shuffles"].append({{"input": batch.clone(), "output": shuffled.clone(), "shuffle": shuffle.clone()}})
        return shuffled, shuffle

    lmu.batch_shuffle_distributed = shuffle_distributed
    model.backbone_momentum.register_forward_pre_hook(
        lambda module, args: record["key_encoder_inputs"].append(args[0].detach().clone())
    )

    initial = {{n: p.detach().clone() for n, p in model.named_parameters()}}
    loader = DataLoader(Scenes(), batch_size=BATCH, shuffle=True, drop_last=True, num_workers=0,
                        collate_fn=model.collate_fn())
    trainer = pl.Trainer(
        accelerator="cpu", devices=2, strategy=DDPStrategy(process_group_backend="gloo"),
        max_steps=STEPS, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0,
    )
    trainer.fit(model, loader)
    rank = trainer.global_rank

    def group(prefix):
        return {{n: p.detach().clone() for n, p in model.named_parameters() if n.startswith(prefix)}}

    record.update(
        rank=rank, world=trainer.world_size, global_step=trainer.global_step, local_rank=local_rank,
        queue=model.queue.detach().clone(), ptr=model.queue_ptr, queue_filled=int(model.queue_filled),
        query=dict(group("backbone."), **group("projection_head.")),
        key=dict(group("backbone_momentum."), **group("projection_head_momentum.")),
        initial=initial,
    )
    torch.save(record, out / f"rank{{rank}}.pt")
    '''
).format(batch=BATCH, steps=STEPS, queue=QUEUE)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    for name in ("LOCAL_RANK", "NODE_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "CUDA_VISIBLE_DEVICES"):
        env.pop(name, None)
    env["CUDA_VISIBLE_DEVICES"] = ""  # the CPU test must not pick up a GPU
    env["OMP_NUM_THREADS"] = "1"
    return env


@pytest.fixture(scope="module")
def ddp_run(module_tmp_path):
    tmp = module_tmp_path
    script = tmp / "ddp_worker.py"
    script.write_text(WORKER)
    proc = subprocess.run([sys.executable, str(script), str(tmp)], cwd=tmp, env=_env(), capture_output=True,
                          text=True, timeout=180)
    assert proc.returncode == 0, f"DDP worker failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    ranks = [torch.load(tmp / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]
    return ranks


@pytest.mark.slow
def test_both_ranks_ran_distributed(ddp_run):
    for r, rec in enumerate(ddp_run):
        assert (rec["rank"], rec["world"], rec["local_rank"], rec["global_step"]) == (r, WORLD, r, STEPS)
        assert len(rec["keys"]) == STEPS and all(k.shape == (BATCH, 8) for k in rec["keys"])
    # the DistributedSampler gave the ranks different images, hence different keys
    assert not torch.allclose(ddp_run[0]["keys"][0], ddp_run[1]["keys"][0])


@pytest.mark.slow
def test_queue_holds_the_keys_of_both_ranks_in_rank_order(ddp_run):
    expected = F.normalize(
        torch.cat([torch.cat([rec["keys"][t] for rec in ddp_run]) for t in range(STEPS)]), dim=1
    )  # step 0: rank 0, rank 1; step 1: rank 0, rank 1; ...
    n = STEPS * WORLD * BATCH
    for rec in ddp_run:
        torch.testing.assert_close(rec["queue"][:n], expected, rtol=0, atol=1e-6)
        assert rec["ptr"] == n and rec["queue_filled"] == n
        assert rec["queue"].dtype == torch.float32
    assert torch.equal(ddp_run[0]["queue"], ddp_run[1]["queue"])  # the untouched tail too


@pytest.mark.slow
def test_shuffle_bn_used_the_distributed_shuffle(ddp_run):
    # lightly's batch_shuffle_distributed ran once per step on every rank
    assert [len(rec["shuffles"]) for rec in ddp_run] == [STEPS] * WORLD
    crossed = 0
    for t in range(STEPS):
        calls = [rec["shuffles"][t] for rec in ddp_run]
        shuffle = calls[0]["shuffle"]
        # one permutation of the *global* batch, the same on both ranks (broadcast from rank 0)
        assert torch.equal(shuffle, calls[1]["shuffle"])
        assert sorted(shuffle.tolist()) == list(range(WORLD * BATCH))
        gathered = torch.cat([c["input"] for c in calls])
        perm = torch.argsort(shuffle)
        for r, c in enumerate(calls):
            assert torch.equal(c["output"], gathered[perm.view(WORLD, BATCH)[r]])
            # and that shuffled batch is what the key encoder saw
            assert torch.equal(ddp_run[r]["key_encoder_inputs"][t], c["output"])
            crossed += int((perm.view(WORLD, BATCH)[r] // BATCH != r).sum())
    assert crossed > 0  # images really moved between the ranks' BatchNorm batches


@pytest.mark.slow
def test_both_ranks_end_with_identical_encoders(ddp_run):
    r0, r1 = ddp_run
    # the ranks were seeded differently, so they started apart ...
    assert any(not torch.equal(r0["initial"][n], r1["initial"][n]) for n in r0["initial"])
    for part in ("query", "key"):
        assert r0[part].keys() == r1[part].keys() and len(r0[part]) > 0
        for name in r0[part]:
            assert torch.equal(r0[part][name], r1[part][name]), f"{part} weight {name} differs between ranks"
    # ... and training moved the weights away from rank 0's start (which DDP broadcast)
    assert any(not torch.equal(r0["query"][n], r0["initial"][n]) for n in r0["query"])
    assert any(not torch.equal(r0["key"][n], r0["initial"][n]) for n in r0["key"])


@pytest.mark.slow
def test_cli_pretrain_on_two_cpu_processes(tmp_path):
    """``grmc pretrain --devices 2`` through the installed console script (Lightning re-runs it for rank 1)."""
    grmc = Path(sys.executable).with_name("grmc")
    if not grmc.is_file():
        pytest.skip(f"console script {grmc} is not installed")
    run = tmp_path / "run"
    cmd = [str(grmc), "pretrain", "--device", "cpu", "--devices", "2", "--arch", "resnet18", "--input-size", "32",
           "32", "--batch-size", "4", "--queue-size", "16", "--max-steps", "2", "--num-workers", "0", "--no-progress",
           "--run-dir", str(run), "--set", "data.synthetic_images=16", "--set", "model.proj_hidden_dim=32"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    assert "exported encoder" in proc.stdout
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2
    # 2 steps x 2 ranks x 4 images entered the queue (a multiple of the global batch of 8)
    assert ckpt["grmc_queue"]["ptr"] == 0 and int(ckpt["state_dict"]["queue_filled"]) == 16
    assert (run / "encoder.safetensors").is_file()
