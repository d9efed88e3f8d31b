"""End-to-end training on a tiny configuration: run directory, learning, resume, signals, NaN, bf16."""

from __future__ import annotations

import csv
import json
import signal
from pathlib import Path

import pytest
import torch

from vg3s.engine.app import run_task
from vg3s.engine.checkpoint import load_checkpoint
from vg3s.engine.trainer import Criterion, NonFiniteLossError, Trainer
from vg3s.errors import ConfigError, ContractError
from vg3s.ops import checks


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _curve(run_dir: Path, tag: str) -> list[float]:
    with open(run_dir / "curves.csv") as f:
        return [float(r["value"]) for r in csv.DictReader(f) if r["tag"] == tag]


def test_training_learns_and_fills_the_run_directory(tiny_cfg, tmp_path):
    cfg = tiny_cfg("train.max_steps=30", "data.photometric=false", "train.eval_every=100")
    run_task(cfg)
    run = tmp_path / "run"
    m = _metrics(run)
    assert m["status"] == "ok" and m["error"] is None
    assert m["steps"] == 30 and m["skipped_steps"] == 0
    # the loss falls clearly over a few dozen steps on two scenes
    losses = _curve(run, "train/loss")
    assert len(losses) == 30
    assert sum(losses[-5:]) / 5 < 0.85 * sum(losses[:5]) / 5
    for key in ("sc_iou", "ssc_miou"):
        assert 0.0 <= m[key] <= 1.0
    assert len(m["per_class_iou"]) == 16
    assert set(m["baselines"]) == {"all_empty", "most_frequent"}
    assert m["baselines"]["all_empty"]["sc_iou"] == 0.0
    assert m["params"]["trainable"] > 0 and m["params"]["frozen"] > 0
    assert {"data_s", "build_s", "train_s", "eval_s", "total_s"} <= set(m["timings"])
    assert (run / "config.yaml").read_text().count("num_gaussians: 48") == 1
    assert "step 30/30" in (run / "vg3s.log").read_text()
    assert (run / "table.md").read_text().startswith("| Method | SC IoU | SSC mIoU | barrier |")
    # checkpoint: trainable tensors only (the frozen VFM is not stored), plus resumable state
    ckpt = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ckpt["progress"]["step"] == 30
    assert not any(k.startswith("vfm.") for k in ckpt["model"])
    assert any(k.startswith("adapter.") for k in ckpt["model"]) and any(k.startswith("decoder.") for k in ckpt["model"])
    n_opt = sum(len(g["params"]) for g in ckpt["optimizer"]["param_groups"])
    assert n_opt == len(_trainable_names(cfg)) == sum(1 for k, _ in _trainable_names(cfg) if k in ckpt["model"])


def _trainable_names(cfg):
    from vg3s.engine.build import build_model

    model, _ = build_model(cfg)
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


def _final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run_dir / "checkpoints" / "last.pt")["model"]


def test_resume_continues_exactly_like_an_uninterrupted_run(tiny_cfg, tmp_path):
    # 2 samples per epoch: the interruption falls inside epoch 1 and the rest crosses an epoch boundary,
    # with photometric augmentation, dropout and end-of-epoch evaluations on the way
    common = ("train.max_steps=7", "eval.baselines=false", "train.eval_every=null", "train.ckpt_every=null")
    run_task(tiny_cfg(*common, run="straight"))
    run_task(tiny_cfg(*common, "train.stop_after=3", run="first"))
    first = _metrics(tmp_path / "first")
    assert first["status"] == "interrupted" and first["steps"] == 3
    run_task(tiny_cfg(*common, f"resume={tmp_path / 'first'}", run="second"))
    assert _metrics(tmp_path / "second")["status"] == "ok"
    a, b = _final_weights(tmp_path / "straight"), _final_weights(tmp_path / "second")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-6, msg=lambda s, k=k: f"{k}: {s}")
    # and the resumed half really trained: it differs from the checkpoint it started from
    start = _final_weights(tmp_path / "first")
    assert any(not torch.equal(start[k], b[k]) for k in b if b[k].is_floating_point())


def test_sigterm_saves_a_checkpoint_and_stops(tiny_cfg, tmp_path, monkeypatch):
    step = Trainer.train_step

    def train_step(self, batch):
        out = step(self, batch)
        if self.state.step == 1:  # during the second step
            signal.raise_signal(signal.SIGTERM)
        return out

    monkeypatch.setattr(Trainer, "train_step", train_step)
    before = signal.getsignal(signal.SIGTERM)  # SIG_DFL, or a test runner's own (pytest-xdist's workers)
    run_task(tiny_cfg("train.max_steps=6", "eval.baselines=false", "train.eval_every=100"))
    m = _metrics(tmp_path / "run")
    assert m["status"] == "interrupted" and m["steps"] == 2
    assert load_checkpoint(tmp_path / "run")["progress"]["step"] == 2
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


def _nan_at_step(monkeypatch, bad_step: int) -> list[bool]:
    """The loss of training step ``bad_step`` (1-based) becomes NaN; returns whether the finiteness checks
    (:mod:`vg3s.ops.checks`) were on at each step, as the list fills."""
    forward = Criterion.forward
    checked: list[bool] = []

    def nan_forward(self, out, batch):
        terms = forward(self, out, batch)
        checked.append(checks.enabled())
        if len(checked) == bad_step:
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(Criterion, "forward", nan_forward)
    return checked


def test_nan_loss_stops_with_the_last_good_checkpoint(tiny_cfg, tmp_path, monkeypatch):
    _nan_at_step(monkeypatch, 3)
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss=nan at step 2.*last good checkpoint") as e:
        run_task(tiny_cfg("train.max_steps=6", "eval.baselines=false", "train.ckpt_every=1",
                          "train.eval_every=100"))
    assert "nan_policy=skip" in str(e.value)
    m = _metrics(tmp_path / "run")
    assert m["status"] == "failed" and "NonFiniteLossError" in m["error"]
    ckpt = load_checkpoint(tmp_path / "run")
    assert ckpt["progress"]["step"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_a_nan_read_back_later_stops_with_the_weights_before_it(tiny_cfg, tmp_path, monkeypatch):
    """``train.sync_every=4``: the NaN of step 2 is read back after step 4; no update was applied from step 2 on,
    so the checkpoint holds exactly the weights, moments and schedule of a run stopped after 2 steps."""
    common = ("train.max_steps=6", "eval.baselines=false", "train.eval_every=100", "train.sync_every=4")
    run_task(tiny_cfg(*common, "train.stop_after=2", run="ref"))
    ref = load_checkpoint(tmp_path / "ref")
    _nan_at_step(monkeypatch, 3)
    with pytest.raises(NonFiniteLossError, match=r"loss=nan at step 2 \(read back 2 step\(s\) later"):
        run_task(tiny_cfg(*common))
    got = load_checkpoint(tmp_path / "run")
    assert got["progress"]["step"] == ref["progress"]["step"] == 2
    position = [c["progress"]["epoch"] * 2 + c["progress"]["batch_in_epoch"] for c in (got, ref)]  # 2 batches/epoch
    assert position == [2, 2]
    assert got["model"].keys() == ref["model"].keys()
    assert all(torch.equal(got["model"][k], ref["model"][k]) for k in ref["model"])
    assert got["scheduler"]["last_epoch"] == 2
    moments = [(st["step"], st["exp_avg"]) for st in got["optimizer"]["state"].values()]
    ref_moments = [(st["step"], st["exp_avg"]) for st in ref["optimizer"]["state"].values()]
    assert all(torch.equal(a, c) and torch.equal(b, d) for (a, b), (c, d) in zip(moments, ref_moments, strict=True))
    assert got["optimizer"]["param_groups"][0]["lr"] == pytest.approx(ref["optimizer"]["param_groups"][0]["lr"])
    assert torch.equal(got["rng"]["torch"], ref["rng"]["torch"]) and got["rng"]["python"] == ref["rng"]["python"]


def test_a_training_step_reads_nothing_back_between_checked_steps(tiny_cfg, monkeypatch):
    """No ``.item()`` / ``bool()`` / ``float()`` / ``tolist()`` of a tensor inside an unchecked training step (each
    is a host synchronisation on CUDA), apart from two reads of host tensors by design: dropout's seed and the
    label check of the batch before it is copied to the device. A checked step does read (its finiteness and
    label checks), which shows the probe sees such reads."""
    import traceback
    from collections import Counter

    from vg3s.engine.distributed import DistInfo
    from vg3s.engine.tasks import setup_pipeline

    monkeypatch.delenv("VG3S_DEBUG", raising=False)
    cfg = tiny_cfg("kernels.check_finite_every=2")
    pipe = setup_pipeline(cfg, DistInfo(), torch.device("cpu"))
    trainer = Trainer(cfg, pipe.model, pipe.train_ds, Path(cfg.run_dir), DistInfo(), torch.device("cpu"))
    batch = next(iter(trainer.loader))
    reads: Counter = Counter()
    def counted(method):
        def read(self, *a, **k):
            caller = traceback.extract_stack(limit=2)[0]
            reads[(caller.filename.split("src/")[-1], caller.name)] += 1
            return method(self, *a, **k)
        return read

    for name in ("item", "tolist", "numpy", "__bool__", "__float__", "__int__", "__index__"):
        monkeypatch.setattr(torch.Tensor, name, counted(getattr(torch.Tensor, name)))
    trainer.state.step = 1  # kernels.check_finite_every=2: step 1 is not checked
    row = trainer.train_step(batch)
    host = {("vg3s/ops/dropout.py", "_cpp_forward"), ("vg3s/occupancy/loss.py", "check_labels")}
    assert set(reads) == host
    reads.clear()
    trainer.state.step = 2
    trainer.train_step(batch)
    assert {f for f, _ in set(reads) - host} >= {"vg3s/contracts/checks.py"}
    assert row.shape == (len(trainer.loss_keys) + 2,) and trainer.loss_keys[0] == "loss"
    # the host-side label check still catches a bad label on an unchecked step (a device-side assert on CUDA)
    batch.occupancy[0, 0, 0, 0] = 99
    trainer.state.step = 1
    with pytest.raises(ContractError, match=r"labels must lie in \[0, 18\) or be ignored"):
        trainer.train_step(batch)


def test_nan_loss_skip_policy_counts_skipped_steps(tiny_cfg, tmp_path, monkeypatch):
    """Also: the input checks run every kernels.check_finite_every steps, and the loss check of the NaN policy
    catches a NaN on an unchecked step."""
    monkeypatch.delenv("VG3S_DEBUG", raising=False)
    checked = _nan_at_step(monkeypatch, 2)
    run_task(tiny_cfg("train.max_steps=4", "eval.baselines=false", "train.nan_policy=skip", "train.eval_every=100",
                      "kernels.check_finite_every=2"))
    m = _metrics(tmp_path / "run")
    assert m["status"] == "ok" and m["skipped_steps"] == 1 and m["steps"] == 4
    assert len(_curve(tmp_path / "run", "train/loss")) == 3  # the skipped step has no curve point
    assert checked == [True, False, True, False]


def test_bf16_training_runs(tiny_cfg, tmp_path):
    run_task(tiny_cfg("train.max_steps=3", "eval.baselines=false", "train.precision=bfloat16", "train.eval_every=100"))
    m = _metrics(tmp_path / "run")
    assert m["status"] == "ok"
    assert all(v == v for v in _curve(tmp_path / "run", "train/loss"))  # finite, no NaN


def test_bad_train_settings_are_named(tiny_cfg):
    with pytest.raises(ConfigError) as e:
        tiny_cfg("train.max_steps=1", "train.precision=fp16", "kernels.check_finite_every=-1",
                 "kernels.backend=compiled")
    msg = str(e.value)
    assert "train.precision: must be one of float32, bfloat16, got 'fp16'" in msg
    assert "kernels.check_finite_every: must be >= 0 (0 = never), got -1" in msg
    assert "kernels.backend: must be one of auto, native, torch, got 'compiled'" in msg


def test_train_compile_compiles_the_adapter_and_the_decoder_in_place(tiny_cfg):
    """``train.compile=true``: ``nn.Module.compile`` of the adapter and the decoder (the step itself is traced in
    tests/occupancy/test_decoder_compile.py); the checkpoint keys do not change."""
    from vg3s.engine.distributed import DistInfo
    from vg3s.engine.tasks import setup_pipeline

    cfg = tiny_cfg("train.compile=true")
    pipe = setup_pipeline(cfg, DistInfo(), torch.device("cpu"))
    keys = set(pipe.model.state_dict())
    Trainer(cfg, pipe.model, pipe.train_ds, Path(cfg.run_dir), DistInfo(), torch.device("cpu"))
    assert pipe.model.adapter._compiled_call_impl is not None and pipe.model.decoder._compiled_call_impl is not None
    assert pipe.model.vfm._compiled_call_impl is None  # frozen: not compiled
    assert set(pipe.model.state_dict()) == keys


def test_the_data_wait_share_is_recorded_and_cuda_loaders_pin_memory(tiny_cfg, tmp_path):
    from vg3s.engine.data import eval_loader, train_loader
    from vg3s.engine.distributed import DistInfo

    cfg = tiny_cfg("train.max_steps=3", "train.eval_every=100", "eval.baselines=false")
    run_task(cfg)
    m = _metrics(tmp_path / "run")
    assert m["data_wait_s"] > 0 and 0 < m["data_wait_share"] < 1
    ds = list(range(4))
    assert train_loader(ds, batch_size=1, seed=0, dist=DistInfo(), num_workers=0, pin_memory=True).pin_memory
    assert not eval_loader(ds, batch_size=1, dist=DistInfo(), num_workers=0).pin_memory


@pytest.mark.parametrize("backend, impl", [("torch", "torch"), ("auto", "cpp")])
def test_kernels_backend_reaches_every_op_of_a_run(tiny_cfg, monkeypatch, backend, impl):
    """``kernels.backend`` set in the config decides the implementation of every custom op a training run and its
    evaluation call (splatting, deformable sampling, sparse conv, FPS, TATR's and the decoder's dropout)."""
    from vg3s.ops import deform, dropout, fps, spconv, splat

    seen: set[tuple[str, str]] = set()
    for mod in (deform, dropout, fps, spconv, splat):
        def spy(op, *a, _resolve=mod.resolve, **k):
            seen.add((op, _resolve(op, *a, **k)))
            return _resolve(op, *a, **k)
        monkeypatch.setattr(mod, "resolve", spy)
    run_task(tiny_cfg(f"kernels.backend={backend}", "train.max_steps=1", "eval.baselines=false",
                      "train.eval_every=100"))
    assert {op for op, _ in seen} == {"splat", "deformable sampling", "submconv", "farthest_point_sampling",
                                      "dropout"}
    assert {i for _, i in seen} == {impl}


def test_seconds_per_step_is_the_mean_of_the_windows():
    """On a GPU the steps of a window return once queued and the read-back waits for all of them: the summary's
    ``s_per_step`` is the mean (first step aside), which a median of such times would miss."""
    from types import SimpleNamespace

    from vg3s.engine.tasks import _train_summary

    trainer = SimpleNamespace(step_times=[5.0, 0.1, 0.1, 0.1, 3.7], data_wait_times=[0.0] * 5, total_steps=5,
                              state=SimpleNamespace(step=5, skipped_steps=0, history={}, best_ssc_miou=None,
                                                    best_step=None),
                              last_good_ckpt=None, ckpts=SimpleNamespace(best=Path("/nonexistent")),
                              vfm_in_workers=False)
    assert _train_summary(trainer)["s_per_step"] == pytest.approx(1.0)


def test_a_failing_run_still_records_the_steps_it_queued(tiny_cfg, tmp_path, monkeypatch):
    """An error in step 4 (not a NaN): the curves still hold step 3, queued since the read-back at the end of the
    first epoch (step 2; two samples per epoch), beside steps 1 and 2."""
    forward = Criterion.forward
    calls = []

    def failing(self, out, batch):
        calls.append(1)
        if len(calls) == 4:
            raise RuntimeError("boom")
        return forward(self, out, batch)

    monkeypatch.setattr(Criterion, "forward", failing)
    with pytest.raises(RuntimeError, match="boom"):
        run_task(tiny_cfg("train.max_steps=6", "eval.baselines=false", "train.eval_every=100"))
    assert len(_curve(tmp_path / "run", "train/loss")) == 3


def test_the_trainer_reads_train_as_the_typed_schema(tiny_cfg):
    """``train`` is read as a :class:`TrainConfig` (the schema's values, no second defaults in the trainer), and
    ``Criterion`` keeps its old import path."""
    from vg3s.engine.configs import TrainConfig
    from vg3s.engine.distributed import DistInfo
    from vg3s.engine.tasks import setup_pipeline
    from vg3s.occupancy.loss import Criterion as moved

    cfg = tiny_cfg("train.max_steps=1")
    pipe = setup_pipeline(cfg, DistInfo(), torch.device("cpu"))
    trainer = Trainer(cfg, pipe.model, pipe.train_ds, Path(cfg.run_dir), DistInfo(), torch.device("cpu"))
    assert isinstance(trainer.tcfg, TrainConfig) and trainer.tcfg.vfm_lr_mult == TrainConfig.vfm_lr_mult == 0.1
    assert trainer.total_steps == 1 and trainer.optimizer.param_groups[0]["initial_lr"] == cfg.train.lr
    assert Criterion is moved and isinstance(trainer.criterion, moved)
