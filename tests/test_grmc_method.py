import copy

import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from grmc_plugin import GradMoCo
from grmc_plugin.errors import CheckpointError, ConfigError
from helpers import cpu_trainer, loader_for, params, small_images, tiny_model


class KeyRecorder:
    """Wraps encode_key to keep every key batch the model enqueues."""

    def __init__(self, model):
        self.keys = []
        original = model.encode_key

        def wrapped(key):
            out = original(key)
            self.keys.append(out.detach().clone())
            return out

        model.encode_key = wrapped


def test_paper_defaults():
    model = GradMoCo(arch="resnet18")
    hp = model.hparams
    assert (hp.queue_size, hp.temperature, hp.key_momentum) == (16384, 0.07, 0.999)
    assert (hp.lr, hp.momentum, hp.weight_decay, hp.batch_size) == (0.015, 0.9, 1e-4, 64)
    assert tuple(hp.input_size) == (480, 640) and (hp.low, hp.high) == (50, 200)
    assert (hp.proj_hidden_dim, hp.proj_out_dim) == (2048, 128)
    assert model.queue.shape == (16384, 128)
    assert not any(p.requires_grad for p in model.backbone_momentum.parameters())


def test_one_training_step(photos):
    pl.seed_everything(0)
    model = tiny_model()
    q_old, k_old = params(model.backbone), params(model.backbone_momentum)
    hq_old, hk_old = params(model.projection_head), params(model.projection_head_momentum)
    queue_old = model.queue.clone()
    recorder = KeyRecorder(model)
    trainer = cpu_trainer(max_steps=1)
    trainer.fit(model, loader_for(model, small_images(photos)))
    m = model.hparams.key_momentum
    # The query encoder learned something.
    assert any(not torch.equal(a, b) for a, b in zip(q_old, params(model.backbone)))
    # The key encoder is exactly the momentum average of the old key and query weights.
    for old_k, old_q, new_k in zip(k_old + hk_old, q_old + hq_old, params(model.backbone_momentum) + params(model.projection_head_momentum)):
        expected = old_k.mul(m).add(old_q, alpha=1 - m)
        assert torch.equal(new_k, expected)
    # The queue holds the new (normalized) keys at the front, the rest is untouched.
    assert len(recorder.keys) == 1
    torch.testing.assert_close(model.queue[:4], F.normalize(recorder.keys[0], dim=1), rtol=0, atol=1e-6)
    assert torch.equal(model.queue[4:], queue_old[4:])
    assert model.queue_ptr == 4 and int(model.queue_filled) == 4
    metrics = trainer.callback_metrics
    assert torch.isfinite(metrics["train/loss"])
    for name in ("train/lr", "train/momentum", "train/pos_sim", "train/neg_sim"):
        assert name in metrics
    assert float(metrics["train/momentum"]) == pytest.approx(0.999)


def test_queue_fills_with_real_keys_after_k_over_batch_steps(photos):
    pl.seed_everything(0)
    model = tiny_model()
    initial = model.queue.clone()
    recorder = KeyRecorder(model)
    steps = model.queue_size // model.batch_size
    cpu_trainer(max_steps=steps).fit(model, loader_for(model, small_images(photos, n=16), shuffle=True))
    assert int(model.queue_filled) == model.queue_size and model.queue_ptr == 0
    keys = F.normalize(torch.cat(recorder.keys), dim=1)
    torch.testing.assert_close(model.queue, keys, rtol=0, atol=1e-6)  # FIFO order, every slot a real key
    dist_to_init = torch.cdist(model.queue, initial).min(dim=1).values
    assert float(dist_to_init.min()) > 1e-3


@pytest.mark.slow
def test_checkpoint_restores_queue_optimizer_and_step(photos, tmp_path):
    pl.seed_everything(0)
    model = tiny_model()
    images = small_images(photos, n=16)
    trainer = cpu_trainer(max_steps=3)
    trainer.fit(model, loader_for(model, images))
    path = tmp_path / "step3.ckpt"
    trainer.save_checkpoint(path)
    saved_queue, saved_ptr = model.queue.clone(), model.queue_ptr
    saved_opt = copy.deepcopy(trainer.optimizers[0].state_dict())

    seen = {}

    class Probe(pl.Callback):
        def on_train_start(self, trainer, pl_module):
            seen["queue"] = pl_module.queue.clone()
            seen["ptr"] = pl_module.queue_ptr
            seen["step"] = trainer.global_step
            seen["opt"] = copy.deepcopy(trainer.optimizers[0].state_dict())  # SGD updates buffers in place
            seen["weights"] = params(pl_module.backbone)

    restored = tiny_model()
    assert not torch.equal(restored.queue, saved_queue)
    cpu_trainer(max_steps=4, callbacks=[Probe()]).fit(restored, loader_for(restored, images), ckpt_path=path)
    assert torch.equal(seen["queue"], saved_queue) and seen["ptr"] == saved_ptr == 12
    assert seen["step"] == 3
    for a, b in zip(seen["weights"], params(model.backbone)):
        assert torch.equal(a, b)
    for key, state in saved_opt["state"].items():
        assert torch.equal(seen["opt"]["state"][key]["momentum_buffer"], state["momentum_buffer"])
    # torch.load(weights_only=True) reads our checkpoints: nothing in them needs unpickling of objects.
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["grmc"]["method"] == "grmc" and "grmc_queue" in ckpt


def test_loading_a_checkpoint_with_another_queue_size_is_clear(photos, tmp_path):
    model = tiny_model()
    trainer = cpu_trainer(max_steps=1)
    trainer.fit(model, loader_for(model, small_images(photos)))
    trainer.save_checkpoint(tmp_path / "a.ckpt")
    other = tiny_model(queue_size=32)
    ckpt = torch.load(tmp_path / "a.ckpt", weights_only=True)
    with pytest.raises(CheckpointError, match="queue"):
        other.on_load_checkpoint(ckpt)


@pytest.mark.slow
def test_cosine_momentum_schedule_rises_from_key_momentum_to_one_over_the_run(photos):
    # the momentum each step *used* (training_step logs the m it passes to update_momentum), not the
    # schedule's value after the run, which is 1 whatever the steps did
    used = []

    class Used(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            used.append(float(trainer.callback_metrics["train/momentum"]))

    model = tiny_model(momentum_schedule="cosine", key_momentum=0.9)
    cpu_trainer(max_steps=4, callbacks=[Used()]).fit(model, loader_for(model, small_images(photos, n=16)))
    # lightly's cosine_schedule over the 4 steps: 0.9 at the first, 1 at the last
    assert used == pytest.approx([0.9, 0.925, 0.975, 1.0])
    model = tiny_model(key_momentum=0.9)
    cpu_trainer(max_steps=2, callbacks=[Used()]).fit(model, loader_for(model, small_images(photos, n=16)))
    assert used[4:] == pytest.approx([0.9, 0.9])  # the constant schedule keeps it


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(queue_size=18), "multiple of batch_size"),
        (dict(batch_size=-4), "batch_size"),
        (dict(temperature=0.0), "temperature"),
        (dict(arch="not_a_model"), "timm model"),
        (dict(key_field="gpu"), "key_field"),
        (dict(lr_schedule="linear"), "lr_schedule"),
        (dict(input_size=(8, 8)), "input_size"),
    ],
)
def test_impossible_arguments(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        tiny_model(**kwargs)


@pytest.mark.parametrize("arch", ["efficientnet_b0", "convnext_atto", "mobilenetv3_small_100"])
def test_other_timm_families_train(arch, photos):
    model = tiny_model(arch=arch)
    cpu_trainer(max_steps=1).fit(model, loader_for(model, small_images(photos, n=4)))
    assert model.queue_ptr == 4


def test_bn_splits_give_each_group_its_own_batch_statistics():
    torch.manual_seed(0)
    model = tiny_model(batch_size=8, bn_splits=2).train()
    x = torch.randn(8, 3, 32, 32)
    grouped = model._grouped(model.backbone, x)
    halves = torch.cat([model.backbone(x[:4]), model.backbone(x[4:])])
    torch.testing.assert_close(grouped, halves)
    assert not torch.allclose(grouped, model.backbone(x), atol=1e-4)  # whole-batch statistics differ
    # keys: shuffled before the split and unshuffled after, so row i is still image i's key
    torch.manual_seed(1)
    perm = model._key_permutation(8, x.device)
    assert not torch.equal(perm, torch.arange(8))
    k = model.encode_key(x)
    shuffled = x[perm]
    key_encoder = model.projection_head_momentum, model.backbone_momentum
    expected = torch.cat([key_encoder[0](key_encoder[1](half)) for half in (shuffled[:4], shuffled[4:])])
    torch.testing.assert_close(k, expected[torch.argsort(perm)])
    # the permutation has its own generator, seeded by the run's seed and the step: draws from the
    # global one (which depend on whether the augmentations ran in DataLoader workers) change nothing
    torch.rand(5)
    torch.testing.assert_close(model.encode_key(x), k, rtol=0, atol=0)


def test_bn_splits_must_divide_the_batch():
    with pytest.raises(ConfigError, match="bn_splits"):
        tiny_model(batch_size=6, queue_size=12, bn_splits=4)  # the queue fits the batch: only bn_splits is wrong
    with pytest.raises(ConfigError, match="bn_splits"):
        tiny_model(bn_splits=0)


@pytest.mark.slow
def test_projection_head_batch_norm_centres_the_batch_of_query_embeddings(photos):
    pl.seed_everything(0)
    plain, with_bn = tiny_model(batch_size=8, proj_batch_norm=False), tiny_model(batch_size=8, bn_splits=2)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in plain.projection_head.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm1d) for m in with_bn.projection_head.modules()) == 2
    x = torch.randn(8, 3, 32, 32)

    def batch_sim(model):
        q = F.normalize(model.train().encode_query(x), dim=1)
        return float(((q @ q.T).sum() - 8) / 56)

    # pooled ReLU features of a random network are alike: without BN the queries nearly coincide
    assert batch_sim(plain) > 0.25 > 0.2 > abs(batch_sim(with_bn))
    # and training uses the head's BatchNorm: its statistics follow the two training batches
    norms = [m for m in with_bn.projection_head.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    before = [(int(bn.num_batches_tracked), bn.running_mean.clone()) for bn in norms]
    trainer = cpu_trainer(max_steps=2)
    trainer.fit(with_bn, loader_for(with_bn, small_images(photos, n=16)))
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
    for bn, (tracked, mean) in zip(norms, before):
        assert int(bn.num_batches_tracked) == tracked + 2 * 2  # 2 steps x 2 bn_splits groups
        assert not torch.equal(bn.running_mean, mean)
    with pytest.raises(ConfigError, match="proj_batch_norm"):
        tiny_model(proj_batch_norm="yes")
    with pytest.raises(ConfigError, match="at least 2 images per BatchNorm group, got batch_size 4 in 4"):
        tiny_model(batch_size=4, bn_splits=4)
    tiny_model(batch_size=4, bn_splits=4, proj_batch_norm=False)  # without BN in the head a group of 1 is fine


def test_forward_is_the_query_embedding():
    model = tiny_model().eval()
    x = torch.randn(4, 3, 32, 32)
    out = model(x)
    assert out.shape == (4, 16)  # proj_out_dim
    torch.testing.assert_close(out, model.projection_head(model.backbone(x)), rtol=0, atol=0)


@pytest.mark.parametrize("views", [tuple, list])
@pytest.mark.slow
def test_lightly_batch_layout_gives_the_native_loss(views):
    # lightly's LightlyDataset + two-view transform yield ((query, key), targets, filenames)
    torch.manual_seed(3)
    query, key = torch.randn(4, 3, 32, 32), torch.rand(4, 3, 32, 32)
    lightly_batch = (views([query, key]), torch.zeros(4, dtype=torch.long), [f"{i}.png" for i in range(4)])
    losses, queues = [], []
    for batch in ((query, key), lightly_batch):
        torch.manual_seed(0)
        model = tiny_model()
        torch.manual_seed(1)  # shuffle-BN's permutation
        losses.append(model.training_step(batch, 0))
        queues.append(model.queue.clone())
    assert torch.isfinite(losses[0]) and torch.equal(losses[0], losses[1])
    assert torch.equal(queues[0], queues[1])


def test_a_batch_of_three_views_is_refused():
    x = torch.randn(4, 3, 32, 32)
    with pytest.raises(ValueError, match="exactly two views"):
        tiny_model().training_step(([x, x, x], torch.zeros(4), ["a"] * 4), 0)


@pytest.mark.slow
@pytest.mark.parametrize("bn_splits, warns", [(1, True), (2, False)])
def test_shuffle_bn_on_one_device_without_groups_warns_that_it_does_nothing(photos, bn_splits, warns):
    import warnings

    model = tiny_model(batch_size=4, bn_splits=bn_splits)
    assert model.hparams.shuffle_bn
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cpu_trainer(max_steps=1).fit(model, loader_for(model, small_images(photos)))
    said = [str(w.message) for w in caught if "shuffle_bn" in str(w.message)]
    assert (said == ["shuffle_bn on one device with bn_splits 1 does nothing: set model.bn_splits (e.g. 8 for "
                     "groups of 8) to emulate it, or train on several devices"]) if warns else not said


def test_shipped_nyu_configs_emulate_shuffle_bn_on_one_device():
    from grmc_plugin.config import PretrainConfig

    for name in ("grmc_resnet50_nyu", "grmc_densenet161_nyu", "grmc_resnet50_nyu_paper"):
        model = PretrainConfig.from_yaml(name).model
        assert model["shuffle_bn"] and model["batch_size"] % model["bn_splits"] == 0 and model["bn_splits"] > 1
