"""The training recipe every task shares (pre-training, each fine-tune): :meth:`Recipe.setup` (distributed, the
thread budget, the run folder and its lock, seeding, the task's model and dataset, optimiser, schedule, resume),
:meth:`Recipe.train` (the loop: gradient accumulation, bf16 autocast, gradient clipping, the non-finite watchdog,
preemption, metrics.jsonl, TensorBoard, previews, checkpoints) and :meth:`Recipe.save` (an atomic checkpoint with
everything an exact resume needs). A task (``train.tasks``) supplies the model, the dataset, the losses and a preview.

Elastic resume: the run's global batch (``global_batch``, default ranks x ``batch_size`` at its start) is part of
the checkpoint; a run resumed on another number of ranks keeps it with ``global_batch / (ranks x batch_size)``
accumulation steps, and continues the same epoch from the same global position (``datasets.partition``). Where that
is not a whole number the resume is refused naming the numbers.

Preemption: SIGTERM and SIGUSR1 (SLURM's warning before a time limit) make every rank finish its current step; rank 0
writes ``last.pt`` and the run stops with :class:`Preempted` (the CLI exits with ``EXIT_PREEMPTED``, 75). A second
signal during the save changes nothing (the write is atomic either way). ``resume="auto"`` (``--resume auto``)
continues a folder's last.pt when it has one, else starts; a torchrun restart (``--max-restarts``) resumes that way.

Validation (``eval_every``): every N steps and at the last one, rank 0 writes the model to RUN/validation/model.pt
and scores it with the task's own evaluation (its ``validation_scores``: the code ``visionpad evaluate`` runs) on a fixed set
of key frames (``eval_split``, ``eval_max_samples``); the ``val_*`` values join that step's metrics.jsonl line and
TensorBoard, best.pt is then the best validated step (``Validator.metric`` and its direction) instead of the lowest
smoothed training loss, and ``early_stop_patience`` validations without improvement end the run (last.pt written).
The best value and the count since it are part of the checkpoint, so a resumed run goes on with its history.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import signal
import threading
import time
from contextlib import nullcontext

import torch
import torch.distributed as dist

from visionpad import threads
from visionpad.config import Config, save_config
from visionpad.io_utils import atomic_write_json
from visionpad.shards.splits import HOLDOUT, default_splits

from ..datasets import StreamingLoader
from . import build
from .checkpoint import (ResumeError, check_compatible, check_finite, load_checkpoint, rng_state, save_checkpoint,
                         set_rng_state)
from .optim import make_optimizer, make_scheduler
from .run_folder import RunFolder, RunLocked, own_subfolder
from .tensorboard_log import TensorBoardLog

logger = logging.getLogger(__name__)
BEST_EMA = 0.9  # smoothing of the training loss that decides best.pt


EXIT_PREEMPTED = 75  # sysexits' EX_TEMPFAIL: stopped on a signal after writing last.pt; run again with --resume
PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)
RESUME_MODES = (False, True, "auto")


class NonFiniteError(RuntimeError):
    pass


class Preempted(RuntimeError):
    """The run stopped on a signal after its current step, with last.pt written."""


def to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [to_device(v, device) for v in batch]
    return batch


def _attempt_store(world: int):
    """The rendezvous store of a worker started by torchrun. With torchrun's agent store (its default) the store
    outlives a restart and the default process group's keys are the same in every attempt, so the workers of a
    restart read the dead attempt's addresses and gloo fails to connect (seen with torch 2.13, `--max-restarts`): the
    keys are namespaced by the restart count, as torch's own default does. That count is each agent's own, so a node
    that rejoins an elastic job (``--nnodes MIN:MAX``) with another count would never meet the others: elastic
    membership needs ``TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1`` on every agent (docs/cluster.md), and then rank 0 hosts
    a fresh store on a fresh port for every rendezvous round, which needs no namespace."""
    agent = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"  # the agent hosts it; else rank 0 does
    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), world,
                          is_master=not agent and int(os.environ["RANK"]) == 0,
                          timeout=datetime.timedelta(minutes=10))
    return dist.PrefixStore(f"visionpad/attempt_{os.environ['TORCHELASTIC_RESTART_COUNT']}", store) if agent else store


def setup_distributed():
    """(rank, world_size, device): torchrun env -> process group (nccl on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if "TORCHELASTIC_RESTART_COUNT" in os.environ:
            dist.init_process_group(backend, store=_attempt_store(world), rank=int(os.environ["RANK"]), world_size=world)
        else:
            dist.init_process_group(backend)
    rank = dist.get_rank() if dist.is_initialized() else 0
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def run_training(cfg: Config, task, out, resume=False, on_step=None, overwrite: bool = False) -> dict:
    """Train ``task`` under ``cfg``; returns a summary. ``resume``: False, True or "auto" (continue last.pt when the
    folder has one). ``on_step(step, total, record)`` is called after every optimizer step. ``overwrite`` replaces an
    earlier run in ``out`` (``RunFolder.prepare``)."""
    recipe = Recipe(cfg, task, out, on_step)
    try:
        recipe.setup(resume, overwrite)
        return recipe.train()
    finally:
        recipe.release()


def _agree(flag: bool, world: int, device, any_rank: bool = False) -> bool:
    """``flag`` of every rank combined: all of them (default) or any of them."""
    if world == 1:
        return flag
    f = torch.tensor([float(flag)], device=device)
    dist.all_reduce(f, op=dist.ReduceOp.MAX if any_rank else dist.ReduceOp.MIN)
    return bool(f.item())


class Recipe:
    def __init__(self, cfg: Config, task, out, on_step=None):  # task: a train.tasks.Task
        self.cfg, self.task, self.folder, self.on_step = cfg, task, RunFolder(out), on_step
        self.lock, self.tb, self._signal = None, None, None

    # ----------------------------------------------------------------- setup
    def setup(self, resume=False, overwrite: bool = False) -> None:
        cfg = self.cfg
        if resume not in RESUME_MODES:
            raise ValueError(f"resume must be one of {RESUME_MODES}, got {resume!r}")
        self.rank, self.world, self.device = setup_distributed()
        if self.device.type == "cpu":
            threads.configure(cfg.num_workers, cfg.threads or None)  # ranks x (threads + workers) within the cores
        self._lock_folder()
        last = self.folder.checkpoints / "last.pt"
        restarts = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") or 0)
        if resume is False and restarts > 0 and not overwrite:
            logger.info("torchrun restart %d: continuing %s if it exists", restarts, last)
            resume = "auto"
        if resume == "auto":
            resume = last.exists()
            logger.info("--resume auto: %s", f"continuing {last}" if resume else "no last.pt, starting the run")
        ck = load_checkpoint(last) if resume else None
        if self.rank == 0:
            self.folder.prepare(resume, overwrite)
        torch.manual_seed(cfg.seed)  # the model's initial weights are a function of the seed
        if self.device.type == "cpu":
            torch.use_deterministic_algorithms(True, warn_only=True)
        self.model = self.task.build_model(cfg)
        if cfg.backbone_init and ck is None:  # a fresh run; a resumed one continues its own weights
            self._backbone_init()
        self.model = self.model.to(self.device)
        self.dataset = self._build_dataset(ck)
        self.task.setup(cfg, self.model, self.dataset, self.device)
        self.loader = StreamingLoader(self.dataset, num_workers=cfg.num_workers)
        self.accumulation = self.dataset.accumulation
        per_epoch = len(self.loader) // self.accumulation
        sched_total = cfg.schedule_steps or cfg.epochs * per_epoch
        self.total = min(sched_total, cfg.max_steps) if cfg.max_steps else sched_total
        self._announce(sched_total, per_epoch)
        self.opt = make_optimizer(self.model, cfg)
        self.sched = make_scheduler(self.opt, cfg, sched_total)
        self.step, self.best, self.ema, self.elapsed0, self.resumed_from = 0, math.inf, None, 0.0, None
        self.cpu0 = 0.0
        self.best_val, self.evals_since_best, self.stopped_early = None, 0, False
        if ck is not None:
            self._resume(ck, last)
        self.net = self.model
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids, find_unused_parameters=True)
        self.tb = TensorBoardLog(self.folder.root, cfg.tensorboard and self.rank == 0,
                                 purge_step=self.step + 1 if resume else None)
        if self.rank == 0:
            save_config(cfg, self.folder.config)
            self.dataset.save_scene_list(self.folder.scenes)
            if resume:
                self.folder.truncate_metrics(self.step)
            self.tb.config(cfg.to_dict())

    def _lock_folder(self) -> None:
        """One run per folder: rank 0 holds RUN/.lock for the run's life; every rank stops if it could not."""
        error = None
        if self.rank == 0:
            try:
                self.lock = self.folder.lock()
            except RunLocked as e:
                error = e
        if not _agree(error is None, self.world, self.device):
            raise error or RunLocked(f"{self.folder.root}: rank 0 could not lock the run folder (see its message)")

    def _backbone_init(self) -> None:
        """The backbone's weights from ``backbone_init`` (ImageNet ConvNeXt); what loaded is logged and written to
        RUN/backbone_init.json."""
        from visionpad.model.backbone_weights import load_backbone

        rep = load_backbone(self.model.backbone, self.cfg.backbone_init)
        logger.info("%s", rep.line())
        if self.rank == 0:
            atomic_write_json(self.folder.root / "backbone_init.json", rep.as_dict())

    def _build_dataset(self, ck):
        """The task's dataset with the run's global batch: the checkpoint's when resuming (on any number of ranks),
        else ``global_batch`` or ranks x ``batch_size``."""
        cfg = self.cfg
        saved = None
        if ck is not None:
            data = ck.get("data") or {}
            saved = data.get("global_batch") or int(data.get("world_size", 1)) * int(data.get("batch_size", 1))
        gb = saved or cfg.global_batch or self.world * cfg.batch_size
        if gb % (self.world * cfg.batch_size):
            where = "the checkpoint's" if saved else "global_batch"
            raise ResumeError(f"cannot run on {self.world} rank(s): {where} global batch {gb} is not a multiple of "
                              f"{self.world} rank(s) x batch_size {cfg.batch_size}; use a number of ranks (or a "
                              "batch_size) that divides it")
        return self.task.build_dataset(cfg, self.rank, self.world, gb)

    def _announce(self, sched_total: int, per_epoch: int) -> None:
        """Say how many steps run and why; warn when ``max_steps`` asks for more than the schedule has."""
        cfg, ds = self.cfg, self.dataset
        shape = (f"global batch {ds.global_batch} = {self.world} rank(s) x batch {cfg.batch_size}"
                 + (f" x {self.accumulation} accumulation steps" if self.accumulation > 1 else ""))
        why = (f"schedule_steps={cfg.schedule_steps}" if cfg.schedule_steps else
               f"epochs={cfg.epochs} x {per_epoch} steps per epoch ({ds.num_samples} samples, {shape})")
        if cfg.max_steps and cfg.max_steps < sched_total:
            why = f"max_steps={cfg.max_steps} of a {sched_total}-step schedule ({why})"
        logger.info("%d training steps: %s", self.total, why)
        if cfg.max_steps > sched_total:
            logger.warning("max_steps=%d is more than the schedule's %d steps (%s): %d steps run; set epochs= or "
                           "schedule_steps= for a longer run", cfg.max_steps, sched_total, why, self.total)

    def _resume(self, ck: dict, path) -> None:
        check_compatible(ck["config"], self.cfg.to_dict())
        check_finite(ck["model"], path)
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.loader.load_state_dict(ck["data"])
        set_rng_state(ck["rng"])
        self.step, self.best, self.ema = ck["step"], ck["best"], ck["ema"]
        self.best_val, self.evals_since_best = ck.get("best_val"), int(ck.get("evals_since_best", 0))
        self.elapsed0, self.resumed_from = float(ck["elapsed_s"]), self.step
        self.cpu0 = float(ck.get("cpu_s", math.nan))  # a checkpoint of an earlier toolkit has no CPU clock
        saved_world = (ck.get("data") or {}).get("world_size", self.world)
        logger.info("resumed at step %d (epoch %d, %d samples into it)%s", self.step, self.dataset.epoch,
                    self.dataset.global_consumed(),
                    f" on {self.world} rank(s), saved on {saved_world}" if saved_world != self.world else "")

    def release(self) -> None:
        """Close the event files and give the run folder's lock back (also after an error)."""
        if self.tb is not None:
            self.tb.close()
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    # ----------------------------------------------------------------- save
    def elapsed(self) -> float:
        """Training seconds of the whole run, the earlier parts of a resumed one included."""
        return self.elapsed0 + time.time() - self.t_start

    def cpu_seconds(self) -> float:
        """CPU seconds of this process (every thread) over the whole run: a cost that does not grow when another
        job shares the cores, unlike the wall clock."""
        return self.cpu0 + time.process_time() - self.cpu_start

    def save(self, name: str) -> None:
        """Checkpoint ``name`` (last.pt, best.pt) on rank 0, atomically."""
        if self.rank != 0:
            return
        state = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "scheduler": self.sched.state_dict(), "data": self.loader.state_dict(), "rng": rng_state(),
                 "config": self.cfg.to_dict(), "step": self.step, "best": self.best, "ema": self.ema,
                 "best_val": self.best_val, "evals_since_best": self.evals_since_best, "elapsed_s": self.elapsed(),
                 "cpu_s": self.cpu_seconds()}
        save_checkpoint(self.folder.checkpoints / name, state)

    # ----------------------------------------------------------------- preemption
    def _on_signal(self, signum, _frame) -> None:
        self._signal = signal.Signals(signum).name  # acted on after the current step; a second one changes nothing

    def _catch_signals(self):
        """Install the preemption handlers (main thread only; signals cannot be caught elsewhere)."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {s: signal.signal(s, self._on_signal) for s in PREEMPT_SIGNALS}

    def _stop_if_signalled(self) -> None:
        if not _agree(self._signal is not None, self.world, self.device, any_rank=True):
            return
        self.save("last.pt")
        if self.world > 1:
            dist.barrier()  # every rank leaves after rank 0's checkpoint is whole
        raise Preempted(f"stopped by {self._signal or 'a signal to another rank'} after step {self.step}: "
                        f"{self.folder.checkpoints / 'last.pt'} is written; run the same command with --resume "
                        f"(or --resume auto) to continue")

    # ----------------------------------------------------------------- train
    def _microbatches(self, it):
        """The next optimizer step's ``accumulation`` batches of this rank, or [] at the end of the epoch."""
        out = []
        for _ in range(self.accumulation):
            b = next(it, None)
            if b is None:
                break
            out.append(b)
        return out

    def _step(self, micro, autocast):
        """Forward and backward over the micro-batches (their gradients summed, each loss / accumulation), then clip
        and step; the step is skipped on every rank together when any loss is non-finite or has no graph (e.g. every
        Gaussian filtered out: nothing rendered), or when the gradient norm is non-finite."""
        A = len(micro)
        terms, ok, last = {}, True, None
        self.opt.zero_grad(set_to_none=True)
        for i, batch in enumerate(micro):
            batch = to_device(batch, self.device)
            # DDP syncs gradients on the last micro-batch only (no_sync wraps forward and backward)
            sync = self.net.no_sync() if self.world > 1 and i < A - 1 else nullcontext()
            with sync:
                with autocast:
                    L, o = self.task.losses(self.net, batch)
                loss = L["total"]
                finite = _agree(bool(torch.isfinite(loss)) and loss.requires_grad, self.world, self.device)
                if ok and finite:
                    (loss / A).backward()
            ok = ok and finite
            for k, v in L.items():
                terms[k] = terms.get(k, 0.0) + float(v.detach()) / A
            last = (batch, o)
        gnorm = torch.tensor(float("nan"))
        if ok:
            gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
            ok = bool(torch.isfinite(gnorm))  # the same on every rank: the gradients are all-reduced
        if ok:
            self.opt.step()
        else:
            self.opt.zero_grad(set_to_none=True)
        return ok, gnorm, terms, last

    def train(self) -> dict:
        cfg, folder = self.cfg, self.folder
        self.t_start, self.cpu_start = time.time(), time.process_time()
        use_amp = cfg.amp and (self.device.type == "cuda" or cfg.amp_on_cpu)
        autocast = torch.autocast(self.device.type, dtype=torch.bfloat16) if use_amp else nullcontext()
        self.model.train()
        self.t_last, self.n_last, self.bad_in_row, record = time.time(), 0, 0, {}
        previous = self._catch_signals()
        try:
            with open(folder.metrics, "a") if self.rank == 0 else nullcontext() as mfile, self.tb:
                while self.step < self.total and not self.stopped_early:
                    record = self._epoch(autocast, mfile) or record
                self.save("last.pt")
            if self.rank == 0 and cfg.eval_every:  # the run's curves: its losses and, beside them, its validation
                from .demo_report import plot_losses

                plot_losses(folder.metrics, folder.root / "curves.png", f"{self.task.name}: losses (unweighted terms)",
                            self.task.validator.metric)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        checksum = float(sum(p.detach().double().sum() for p in self.model.parameters()))
        return {"steps": self.step, "final": record, "best_ema": self.best, "best_val": self.best_val,
                "stopped_early": self.stopped_early, "out": str(folder.root),
                "param_checksum": checksum, "elapsed_s": self.elapsed(), "cpu_s": self.cpu_seconds(),
                "threads": torch.get_num_threads(), "resumed_from": self.resumed_from}

    def _epoch(self, autocast, mfile) -> dict | None:
        """Steps over one pass of the loader, up to the run's last step or an early stop; the last step's record
        (None when the pass had no batch)."""
        record, t_data = None, time.time()
        it = iter(self.loader)
        while self.step < self.total:
            micro = self._microbatches(it)
            if not micro:
                break  # the epoch ended
            record = self._train_step(micro, autocast, mfile, t_data)
            if self.stopped_early:
                break
            t_data = time.time()
        return record

    def _train_step(self, micro, autocast, mfile, t_data: float) -> dict:
        """One optimizer step over the micro-batches and its bookkeeping: the record, validation when due, rank 0's
        logs, the step callback, preemption and early stopping."""
        cfg = self.cfg
        t_fwd = time.time()
        finite, gnorm, terms, (batch, o) = self._step(micro, autocast)
        self._count_nonfinite(finite, terms, gnorm)
        self.sched.step()
        self.step += 1
        self.n_last += sum(b["images"].shape[0] for b in micro) * self.world
        if finite:
            total = terms["total"]
            self.ema = total if self.ema is None else BEST_EMA * self.ema + (1 - BEST_EMA) * total
        record = {"step": self.step, "epoch": self.dataset.epoch, "lr": self.opt.param_groups[-1]["lr"],
                  **terms, "grad_norm": float(gnorm), "skipped": not finite,
                  "data_s": t_fwd - t_data, "step_s": time.time() - t_fwd, "elapsed_s": self.elapsed(),
                  "world_size": self.world, "accumulation": self.accumulation}
        due = cfg.eval_every and (self.step % cfg.eval_every == 0 or self.step == self.total)
        if due and self.rank == 0:
            record.update(self._validate())
        if self.rank == 0:
            self._log(record, mfile, batch, o, self.t_last, self.n_last)
            if "samples_per_s" in record:
                self.t_last, self.n_last = time.time(), 0
        if self.on_step:
            self.on_step(self.step, self.total, record)
        self._stop_if_signalled()
        if due and _agree(cfg.early_stop_patience > 0 and self.evals_since_best >= cfg.early_stop_patience,
                          self.world, self.device, any_rank=True):
            logger.info("early stop at step %d: %d validations without a better %s than %.4f", self.step,
                        self.evals_since_best, self.task.validator.metric, self.best_val)
            self.stopped_early = True
        return record

    def _count_nonfinite(self, finite: bool, terms: dict, gnorm) -> None:
        """A skipped step is counted; ``nonfinite_patience`` of them in a row stop the run (last.pt written first)."""
        self.bad_in_row = 0 if finite else self.bad_in_row + 1
        if finite:
            return
        logger.warning("step %d: non-finite loss or gradient, or a loss without gradient (loss %s, grad norm %s): "
                       "step skipped", self.step, terms.get("total"), float(gnorm))
        if self.bad_in_row >= self.cfg.nonfinite_patience:
            self.save("last.pt")
            raise NonFiniteError(f"{self.bad_in_row} non-finite steps in a row at step {self.step}; stopped. "
                                 f"{self.folder.checkpoints / 'last.pt'} holds the last finite parameters")

    def _log(self, record, mfile, batch, o, t_last, n_last) -> None:
        """Rank 0's records of a step: metrics.jsonl, TensorBoard, a preview, last.pt and best.pt when due."""
        cfg, folder = self.cfg, self.folder
        logged = self.step % cfg.log_every == 0 or self.step == self.total
        if logged:
            record["samples_per_s"] = n_last / max(time.time() - t_last, 1e-9)
        mfile.write(json.dumps(record) + "\n")
        mfile.flush()
        self.tb.scalars(record, self.step)
        if logged:
            self.tb.flush()
        if cfg.preview_every and (self.step % cfg.preview_every == 0 or self.step == 1):
            png = folder.previews / f"step{self.step:06d}.png"
            self.task.preview(png, batch, o)
            self.tb.image("preview", png, self.step)
        if cfg.ckpt_every and self.step % cfg.ckpt_every == 0:
            self.save("last.pt")
        if not cfg.eval_every and self.ema is not None and self.ema < self.best and \
                self.step >= min(self.total, cfg.warmup_steps):
            self.best = self.ema
            self.save("best.pt")

    def _validate(self) -> dict:
        """Rank 0: the task's validation metrics of the current model (``val_*``); best.pt when it is the best."""
        cfg, task = self.cfg, self.task
        t0 = time.time()
        vdir = own_subfolder(self.folder.root, "validation")
        model_pt = vdir / "model.pt"  # outside RUN/checkpoints: evaluating it is not an evaluation of the run's files
        save_checkpoint(model_pt, {"model": self.model.state_dict(), "config": cfg.to_dict(), "step": self.step})
        val = task.validator
        split = cfg.eval_split or default_splits(task.shards)[1]
        n = val.default_samples if cfg.eval_max_samples == -1 else cfg.eval_max_samples
        rng = rng_state()  # the evaluation may draw random numbers; training goes on as without it
        try:  # it loads its own model from model_pt: the one being trained is not touched
            with build.holdout_split(cfg, task.shards) if split == HOLDOUT else nullcontext():
                vals = task.validation_scores(model_pt, task.shards, split, n, vdir / "eval")
        finally:
            set_rng_state(rng)
        v = vals[val.metric]
        better = self.best_val is None or (v > self.best_val if val.higher_is_better else v < self.best_val)
        if better:
            self.best_val, self.evals_since_best = v, 0
            self.save("best.pt")
        else:
            self.evals_since_best += 1
        logger.info("step %d: %s %.4f on %s%s (%.1f s)", self.step, val.metric, v, split or "every scene",
                    ", best so far: best.pt" if better else f", best {self.best_val:.4f}", time.time() - t0)
        return {**vals, "val_s": time.time() - t0}
