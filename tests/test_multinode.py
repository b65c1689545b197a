"""``grmc pretrain`` on two nodes: two ``torchrun --nnodes 2 --nproc-per-node 1`` on 127.0.0.1 (gloo, CPU).

Each "node" is one torchrun agent with its own node rank, rendezvousing at
127.0.0.1 exactly as two machines would (they share the run directory, as
nodes share a filesystem). The worker wraps the real CLI
(``grmc_plugin.cli.main``) and, after training, saves what its rank holds
(queue, query and key weights) so the test can compare the ranks. A second
leg resumes the run from its checkpoint on the same two nodes through the
installed ``grmc`` console script, as the README's recipe does; a third tries
to resume it on one process and must be refused in one line.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

BATCH, QUEUE = 4, 32

WORKER = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    import torch

    import grmc_plugin.training as training
    from grmc_plugin import GradMoCo, cli

    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    seen = {}
    original = training.fit_resuming

    def fit_resuming(trainer, model, *args, **kwargs):
        original(trainer, model, *args, **kwargs)
        seen.update(trainer=trainer, model=model)

    training.fit_resuming = fit_resuming
    keys = []
    encode_key = GradMoCo.encode_key

    def recording_encode_key(self, key):
        k = encode_key(self, key)
        keys.append(k.detach().clone())
        return k

    GradMoCo.encode_key = recording_encode_key
    code = cli.main(sys.argv[2:])
    trainer, model = seen["trainer"], seen["model"]
    bank = model.criterion.memory_bank
    record = {
        "rank": trainer.global_rank, "node_rank": trainer.node_rank, "world": trainer.world_size,
        "num_nodes": trainer.num_nodes, "global_step": trainer.global_step,
        "queue": bank.bank.detach().clone(), "ptr": int(bank.bank_ptr), "keys": keys,
        "weights": {n: p.detach().clone() for n, p in model.named_parameters()},
    }
    torch.save(record, out / f"rank{trainer.global_rank}.pt")
    sys.exit(code)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE",
                                                                      "MASTER_", "RANK", "GROUP_RANK"))}
    env.update(CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo")
    return env


def _pretrain_args(run: Path, steps: int) -> list[str]:
    return ["pretrain", "--device", "cpu", "--num-nodes", "2", "--devices", "1", "--arch", "resnet18",
            "--input-size", "32", "32", "--batch-size", str(BATCH), "--queue-size", str(QUEUE), "--max-steps",
            str(steps), "--num-workers", "0", "--no-progress", "--run-dir", str(run), "--seed", "3",
            "--set", "data.synthetic_images=32", "--set", "model.proj_hidden_dim=32", "--set", "model.proj_out_dim=8",
            "--set", "trainer.checkpoint_every_n_steps=100"]


def _two_nodes(target: list[str], cwd: Path) -> list[subprocess.CompletedProcess]:
    """Start one torchrun agent per node rank and wait for both."""
    port = _free_port()
    procs = []
    for node_rank in (0, 1):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
               "--node-rank", str(node_rank), "--master-addr", "127.0.0.1", "--master-port", str(port), *target]
        procs.append(subprocess.Popen(cmd, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    done = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    return done


def _ok(procs: list[subprocess.CompletedProcess]) -> None:
    for node, p in enumerate(procs):
        assert p.returncode == 0, f"node {node} failed:\n{p.stdout[-3000:]}\n{p.stderr[-6000:]}"


@pytest.fixture(scope="module")
def two_node_run(module_tmp_path):
    tmp = module_tmp_path
    (tmp / "worker.py").write_text(WORKER)
    run = tmp / "run"
    procs = _two_nodes([str(tmp / "worker.py"), str(tmp), *_pretrain_args(run, 2)], tmp)
    _ok(procs)
    return tmp, run, procs, [torch.load(tmp / f"rank{r}.pt", weights_only=True) for r in (0, 1)]


@pytest.mark.slow
def test_two_nodes_train_one_model_with_one_queue(two_node_run):
    _, run, procs, (r0, r1) = two_node_run
    assert [(r["rank"], r["node_rank"], r["world"], r["num_nodes"], r["global_step"]) for r in (r0, r1)] == \
        [(0, 0, 2, 2, 2), (1, 1, 2, 2, 2)]
    # the queue holds the keys of both ranks (2 steps x 2 ranks x 4), identical on both nodes
    assert r0["ptr"] == r1["ptr"] == 2 * 2 * BATCH
    assert torch.equal(r0["queue"], r1["queue"])
    # in the order step 0: node 0, node 1; step 1: node 0, node 1
    expected = torch.nn.functional.normalize(torch.cat([r["keys"][t] for t in range(2) for r in (r0, r1)]), dim=1)
    torch.testing.assert_close(r0["queue"][: 2 * 2 * BATCH], expected, rtol=0, atol=1e-6)
    assert not torch.allclose(r0["keys"][0], r1["keys"][0])  # the nodes read different images
    assert r0["weights"].keys() == r1["weights"].keys()
    for name in r0["weights"]:
        assert torch.equal(r0["weights"][name], r1["weights"][name]), f"{name} differs between the nodes"
    # one run record and one export, written by global rank 0 only
    assert (run / "encoder.safetensors").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert "exported encoder" in procs[0].stdout and "exported encoder" not in procs[1].stdout
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert saved["callbacks"]["RunStateCallback"]["world_size"] == 2 and saved["global_step"] == 2


@pytest.mark.slow
def test_resume_on_the_same_two_nodes_continues_the_run(two_node_run):
    tmp, run, _, (r0, _) = two_node_run
    grmc = Path(sys.executable).with_name("grmc")
    if not grmc.is_file():
        pytest.skip(f"console script {grmc} is not installed")
    before = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    _ok(_two_nodes([str(grmc), *_pretrain_args(run, 4), "--resume"], tmp))
    after = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert after["global_step"] == 4 and after["callbacks"]["RunStateCallback"]["world_size"] == 2
    # the queue went on from where the first leg stopped: its 16 keys are still there, 16 new ones follow
    queue = after["grmc_queue"]
    assert queue["ptr"] == 0  # 4 steps x 8 keys wrapped a 32-long queue exactly
    torch.testing.assert_close(queue["bank"][: 2 * 2 * BATCH], before["grmc_queue"]["bank"][: 2 * 2 * BATCH])
    assert not torch.equal(queue["bank"][2 * 2 * BATCH:], before["grmc_queue"]["bank"][2 * 2 * BATCH:])
    assert (run / "config.resume-1.yaml").is_file()


@pytest.mark.slow
def test_resume_with_another_world_size_is_refused_in_one_line(two_node_run):
    tmp, run, _, _ = two_node_run
    records = {p.name: p.read_bytes() for p in run.glob("config*.yaml")}
    args = _pretrain_args(run, 6)
    args[args.index("--num-nodes") + 1] = "1"
    proc = subprocess.run([sys.executable, "-m", "grmc_plugin.cli", *args, "--resume"], cwd=tmp, env=_env(),
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    err = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert any("last.ckpt" in line and "2 processes" in line and "1" in line for line in err), proc.stderr[-2000:]
    # refused before the run record was touched
    assert {p.name: p.read_bytes() for p in run.glob("config*.yaml")} == records


@pytest.mark.slow
def test_slurm_launch_two_nodes(tmp_path):
    """What ``srun --nodes 2 --ntasks-per-node 1 grmc pretrain --num-nodes 2 ...`` sets up, without srun itself.

    Each process gets the variables srun gives a task (Lightning's
    SLURMEnvironment reads them: rank, node, node list, job id); the port is
    fixed through MASTER_PORT so that parallel test runs do not collide.
    """
    grmc = Path(sys.executable).with_name("grmc")
    if not grmc.is_file():
        pytest.skip(f"console script {grmc} is not installed")
    run, port = tmp_path / "run", _free_port()
    procs = []
    for rank in (0, 1):
        env = dict(_env(), SLURM_JOB_ID="4242", SLURM_JOB_NAME="grmc", SLURM_NTASKS="2", SLURM_NTASKS_PER_NODE="1",
                   SLURM_NNODES="2", SLURM_NODELIST="127.0.0.1", SLURM_PROCID=str(rank), SLURM_LOCALID="0",
                   SLURM_NODEID=str(rank), MASTER_PORT=str(port))
        procs.append(subprocess.Popen([str(grmc), *_pretrain_args(run, 1)], cwd=tmp_path, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=240) for p in procs]
    for rank, (p, (out, err)) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, f"task {rank} failed:\n{out[-3000:]}\n{err[-6000:]}"
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert saved["callbacks"]["RunStateCallback"]["world_size"] == 2 and saved["global_step"] == 1
    assert saved["grmc_queue"]["ptr"] == 2 * BATCH  # one step enqueued the keys of both tasks


LAUNCHER_VARS = ("TORCHELASTIC_RUN_ID", "GROUP_RANK", "WORLD_SIZE", "LOCAL_WORLD_SIZE", "NODE_RANK", "SLURM_NTASKS",
                 "SLURM_NTASKS_PER_NODE", "SLURM_NNODES", "SLURM_JOB_NAME", "SLURM_JOB_ID", "SLURM_PROCID")


@pytest.mark.parametrize("env, nodes, devices, message", [
    ({"TORCHELASTIC_RUN_ID": "x", "GROUP_RANK": "0", "WORLD_SIZE": "4", "LOCAL_WORLD_SIZE": "2"}, 2, 1,
     r"torchrun started 4 processes in all \(2 per node\), but --num-nodes 2 x --devices 1 = 2"),
    # the same total, split differently over the nodes
    ({"TORCHELASTIC_RUN_ID": "x", "GROUP_RANK": "0", "WORLD_SIZE": "4", "LOCAL_WORLD_SIZE": "2"}, 4, 1,
     r"torchrun started 4 processes in all \(2 per node\), but --num-nodes 4 x --devices 1 = 4"),
    # srun with 4 tasks and the default 1 x 1 would be 4 independent runs in one run directory
    ({"SLURM_NTASKS": "4", "SLURM_NTASKS_PER_NODE": "4", "SLURM_NNODES": "1", "SLURM_JOB_NAME": "grmc",
      "SLURM_JOB_ID": "7", "SLURM_PROCID": "0"}, 1, 1,
     r"srun started 4 tasks on 1 node\(s\) \(4 per node\), but --num-nodes 1 x --devices 1 = 1"),
    ({}, 2, 1, r"--num-nodes 2: start the run on every node with torchrun or srun"),
])
def test_launcher_and_flags_that_disagree_are_one_line(tmp_path, monkeypatch, capsys, env, nodes, devices, message):
    from grmc_plugin.cli import main

    for name in LAUNCHER_VARS:
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    argv = _pretrain_args(tmp_path / "run", 1)
    argv[argv.index("--num-nodes") + 1], argv[argv.index("--devices") + 1] = str(nodes), str(devices)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert re.search(message, err) and len(err.splitlines()) == 1, err
    assert not (tmp_path / "run" / "config.yaml").exists()  # refused before anything was written


def test_agreeing_launchers_pass(monkeypatch):
    from grmc_plugin.config import TrainerConfig
    from grmc_plugin.trainer import check_launcher

    for name in LAUNCHER_VARS:
        monkeypatch.delenv(name, raising=False)
    check_launcher(TrainerConfig(num_nodes=1, devices=2))  # Lightning starts the processes itself
    monkeypatch.setenv("NODE_RANK", "1")
    check_launcher(TrainerConfig(num_nodes=2))  # a manual launch (NODE_RANK, MASTER_ADDR on each node)
    monkeypatch.delenv("NODE_RANK")
    for name, value in {"TORCHELASTIC_RUN_ID": "x", "GROUP_RANK": "1", "WORLD_SIZE": "4", "LOCAL_WORLD_SIZE": "2"}.items():
        monkeypatch.setenv(name, value)
    check_launcher(TrainerConfig(num_nodes=2, devices=2))


def test_config_values_for_nodes_and_strategies():
    from grmc_plugin.config import PretrainConfig, TrainerConfig
    from grmc_plugin.errors import ConfigError

    with pytest.raises(ConfigError, match="trainer.strategy fsdp applies to fine-tuning only"):
        PretrainConfig.from_dict({"trainer": {"strategy": "fsdp"}})
    with pytest.raises(ConfigError, match="trainer.strategy must be one of 'auto', 'ddp', 'fsdp', got 'deepspeed'"):
        TrainerConfig(strategy="deepspeed").validate()
    with pytest.raises(ConfigError, match="trainer.num_nodes must be a positive integer"):
        TrainerConfig(num_nodes=0).validate()


def test_fsdp_is_lightnings_fsdp_and_needs_a_gpu(tmp_path):
    from pytorch_lightning.strategies import DDPStrategy, FSDPStrategy

    from grmc_plugin.config import TrainerConfig
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.trainer import build_strategy, build_trainer

    assert isinstance(build_strategy(TrainerConfig(strategy="fsdp")), FSDPStrategy)
    assert isinstance(build_strategy(TrainerConfig(num_nodes=2)), DDPStrategy)
    assert isinstance(build_strategy(TrainerConfig(strategy="ddp")), DDPStrategy)
    assert build_strategy(TrainerConfig()) == "auto"
    with pytest.raises(ConfigError, match=r"^trainer: The strategy `fsdp` requires a GPU accelerator"):
        build_trainer(TrainerConfig(device="cpu", strategy="fsdp", run_dir=str(tmp_path)), tmp_path)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="FSDP needs CUDA")
def test_finetune_with_fsdp_on_one_gpu(tmp_path):
    from grmc_plugin.config import FinetuneConfig
    from grmc_plugin.finetuning import finetune

    cfg = FinetuneConfig.from_dict({
        "model": {"encoder": "random", "arch": "resnet18", "head": "densedepth"},
        "data": {"synthetic_images": 8, "input_size": [32, 32], "batch_size": 4, "num_workers": 0},
        "trainer": {"device": "cuda", "strategy": "fsdp", "max_steps": 2, "run_dir": str(tmp_path / "run"),
                    "progress_bar": False},
    })
    result = finetune(cfg)
    assert result["global_step"] == 2
    saved = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)
    assert any(k.startswith("net.") or k.startswith("encoder") for k in saved["state_dict"])
