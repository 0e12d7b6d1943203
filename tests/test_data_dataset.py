"""SceneDataset over real shards (the project's ShardWriter) and FlowsDataModule loaders / resume."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from data_scene_factory import random_scene, write_split

from data_prep.shards import ShardError
from flows.data.datamodule import FlowsDataModule
from flows.data.dataset import SceneDataset
from flows.data.features import scene_to_sample


def _scenes(n: int, offset: int = 0) -> list[dict]:
    return [
        random_scene(num_agents=6 + i % 4, num_targets=1 + i % 3, num_map=10 + i % 5, seed=offset + i,
                     scenario_id=f"s{offset + i:03d}")
        for i in range(n)
    ]


def test_dataset_reads_shards_and_pickles(tmp_path: Path) -> None:
    scenes = _scenes(7)
    write_split(tmp_path / "train", scenes, per_shard=3)
    ds = SceneDataset(tmp_path / "train", max_agents=8, max_map=12)
    assert len(ds) == 7
    for i in (0, 4, 6):
        got, want = ds[i], scene_to_sample(scenes[i], 8, 12)
        assert got["scenario_id"] == scenes[i]["scenario_id"]
        for key in ("agent_features", "map_features", "target_future", "target_index"):
            np.testing.assert_array_equal(got[key], want[key])
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._reader is None  # the map is reopened lazily in the worker
    np.testing.assert_array_equal(clone[5]["agent_features"], ds[5]["agent_features"])
    assert len(pickle.dumps(ds)) < 20_000


def test_sha256_mismatch_is_a_clear_error(tmp_path: Path) -> None:
    split = write_split(tmp_path / "val", _scenes(4), split="val", per_shard=2)
    shard = split / "val-00001.shard"
    data = bytearray(shard.read_bytes())
    data[200] ^= 0xFF  # flip a byte inside the first scene's arrays
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=r"val-00001\.shard.*sha256"):
        SceneDataset(split, max_agents=8, max_map=8)
    SceneDataset(split, max_agents=8, max_map=8, verify=False)  # opt-out still opens


def _module(tmp_path: Path, **kw) -> FlowsDataModule:
    write_split(tmp_path / "train", _scenes(11), per_shard=4)
    write_split(tmp_path / "val", _scenes(5, offset=100), split="val", per_shard=2)
    return FlowsDataModule(str(tmp_path), batch_size=2, eval_batch_size=3, num_workers=0, max_agents=8,
                           max_map=12, seed=5, **kw)


def test_datamodule_loaders_and_normalization(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dm = _module(tmp_path)
    dm.setup("fit")
    assert dm.normalization["types"] == ["VEHICLE", "PEDESTRIAN", "CYCLIST"]
    batches = list(dm.train_dataloader())
    assert len(batches) == 6 and batches[0]["agent_features"].dtype == torch.float32
    seen = [sid for b in batches for sid in b["scenario_id"]]
    assert sorted(seen) == [f"s{i:03d}" for i in range(11)]
    val = [sid for b in dm.val_dataloader() for sid in b["scenario_id"]]
    assert val == [f"s{100 + i:03d}" for i in range(5)]
    # two simulated ranks: disjoint train parts of equal length, val exactly once overall
    parts, vparts = [], []
    for rank in range(2):
        monkeypatch.setattr(dm, "_world", lambda rank=rank: (rank, 2))
        parts.append([sid for b in dm.train_dataloader() for sid in b["scenario_id"]])
        vparts.append([sid for b in dm.val_dataloader() for sid in b["scenario_id"]])
    assert len(parts[0]) == len(parts[1]) == 6
    assert set(parts[0]) | set(parts[1]) == {f"s{i:03d}" for i in range(11)}
    assert sorted(vparts[0] + vparts[1]) == val


def test_datamodule_resume_continues_at_the_same_batch(tmp_path: Path) -> None:
    dm = _module(tmp_path)
    sampler = dm.train_sampler()
    sampler.set_epoch(3)
    full = [b["scenario_id"] for b in dm._loader(dm.dataset("train"), sampler, 2, False)]
    # a checkpoint after 2 batches of epoch 3
    state = {"epoch": 3, "batches": 2, "batch_size": 2, "world_size": 1, "seed": 5}
    fresh = FlowsDataModule(str(tmp_path), batch_size=2, num_workers=0, max_agents=8, max_map=12, seed=5)
    fresh.load_state_dict(state)
    rest = [b["scenario_id"] for b in fresh.train_dataloader()]
    assert rest == full[2:]
    assert len(fresh.train_dataloader()) == len(full)  # next loader: the full next epoch, no offset
    with pytest.warns(UserWarning, match="restarts from its first batch"):
        fresh.load_state_dict({**state, "world_size": 4})
        assert [b["scenario_id"] for b in fresh.train_dataloader()] == full
    with pytest.raises(KeyError, match="lacks"):
        fresh.load_state_dict({"epoch": 1})


class _Recorder:
    """A minimal LightningModule that records which scenes each training step saw."""

    @staticmethod
    def make():
        import lightning.pytorch as pl

        class Recorder(pl.LightningModule):
            def __init__(self) -> None:
                super().__init__()
                self.w = torch.nn.Parameter(torch.zeros(1))
                self.seen: list[tuple[int, tuple[str, ...]]] = []

            def training_step(self, batch, batch_idx):
                self.seen.append((self.current_epoch, tuple(batch["scenario_id"])))
                return (self.w * batch["agent_features"].mean()).sum() + self.w.square().sum()

            def configure_optimizers(self):
                return torch.optim.SGD(self.parameters(), lr=0.01)

        return Recorder()


def _trainer(tmp_path: Path, callbacks: list):
    import lightning.pytorch as pl

    return pl.Trainer(
        max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
        use_distributed_sampler=False, callbacks=callbacks, default_root_dir=str(tmp_path),
    )


@pytest.mark.parametrize("step,workers", [(3, 0), (6, 0), (8, 0), (8, 1)])
def test_lightning_mid_epoch_resume_continues_the_epoch(tmp_path: Path, step: int, workers: int) -> None:
    """A real Trainer resumed from a mid-epoch checkpoint trains on exactly the batches left."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    _module(tmp_path)  # writes the splits
    make_dm = lambda: FlowsDataModule(str(tmp_path), batch_size=2, num_workers=workers,  # noqa: E731
                                      max_map=12, max_agents=8, seed=5)
    ckpt_dir = tmp_path / "ckpt"
    model = _Recorder.make()
    _trainer(tmp_path, [ModelCheckpoint(dirpath=ckpt_dir, every_n_train_steps=1, save_top_k=-1)]).fit(
        model, datamodule=make_dm())
    full = model.seen
    assert len(full) == 12 and [e for e, _ in full] == [0] * 6 + [1] * 6
    assert full[:6] != full[6:]  # a fresh shuffle per epoch
    # resume from the checkpoint written after `step` optimizer steps (mid epoch 0 or 1)
    ckpt = next(ckpt_dir.glob(f"epoch={(step - 1) // 6}-step={step}*.ckpt"))
    resumed = _Recorder.make()
    _trainer(tmp_path, []).fit(resumed, datamodule=make_dm(), ckpt_path=str(ckpt))
    assert resumed.seen == full[step:]


def test_lightning_resume_after_a_finished_fit_starts_the_next_epoch(tmp_path: Path) -> None:
    """A checkpoint saved after fit (epoch used up) resumes with the next epoch, from its first batch."""
    _module(tmp_path)
    make_dm = lambda: FlowsDataModule(str(tmp_path), batch_size=2, num_workers=0, max_agents=8,  # noqa: E731
                                      max_map=12, seed=5)
    model = _Recorder.make()
    _trainer(tmp_path, []).fit(model, datamodule=make_dm())
    full = model.seen
    first = _Recorder.make()
    trainer = _trainer(tmp_path, [])
    trainer.fit_loop.max_epochs = 1
    trainer.fit(first, datamodule=make_dm())
    trainer.save_checkpoint(str(tmp_path / "after_fit.ckpt"))
    assert first.seen == full[:6]
    resumed = _Recorder.make()
    _trainer(tmp_path, []).fit(resumed, datamodule=make_dm(), ckpt_path=str(tmp_path / "after_fit.ckpt"))
    assert resumed.seen == full[6:]
