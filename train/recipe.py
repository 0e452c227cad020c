"""The training recipe every task shares (pre-training, each fine-tune): :meth:`Recipe.setup` (distributed, the
thread budget, the run folder, seeding, the task's model and dataset, optimiser, schedule, resume), :meth:`Recipe.train`
(the loop: bf16 autocast, gradient clipping, the non-finite watchdog, metrics.jsonl, previews, checkpoints) and
:meth:`Recipe.save` (an atomic checkpoint with everything an exact resume needs). A task (``train.tasks``) supplies
the model, the dataset, the losses and a preview.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from contextlib import nullcontext

import torch
import torch.distributed as dist

from visionpad import threads
from visionpad.config import Config, save_config

from ..datasets import StreamingLoader
from .checkpoint import check_compatible, check_finite, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .optim import make_optimizer, make_scheduler
from .run_folder import RunFolder
from .tensorboard_log import TensorBoardLog

logger = logging.getLogger(__name__)
BEST_EMA = 0.9  # smoothing of the training loss that decides best.pt


class NonFiniteError(RuntimeError):
    pass


def to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [to_device(v, device) for v in batch]
    return batch


def setup_distributed():
    """(rank, world_size, device): torchrun env -> process group (nccl on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    rank = dist.get_rank() if dist.is_initialized() else 0
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def run_training(cfg: Config, task, out, resume: bool = False, on_step=None, overwrite: bool = False) -> dict:
    """Train ``task`` under ``cfg``; returns a summary. ``on_step(step, total, record)`` is called after every
    optimizer step. ``overwrite`` replaces an earlier run in ``out`` (``RunFolder.prepare``)."""
    recipe = Recipe(cfg, task, out, on_step)
    recipe.setup(resume, overwrite)
    return recipe.train()


class Recipe:
    def __init__(self, cfg: Config, task, out, on_step=None):  # task: a train.tasks.Task
        self.cfg, self.task, self.folder, self.on_step = cfg, task, RunFolder(out), on_step

    # ----------------------------------------------------------------- setup
    def setup(self, resume: bool = False, overwrite: bool = False) -> None:
        cfg = self.cfg
        self.rank, self.world, self.device = setup_distributed()
        if self.device.type == "cpu":
            threads.configure(cfg.num_workers, cfg.threads or None)  # ranks x (threads + workers) within the cores
        if self.rank == 0:
            self.folder.prepare(resume, overwrite)
        torch.manual_seed(cfg.seed)  # the model's initial weights are a function of the seed
        if self.device.type == "cpu":
            torch.use_deterministic_algorithms(True, warn_only=True)
        self.model = self.task.build_model(cfg).to(self.device)
        self.dataset = self.task.build_dataset(cfg, self.rank, self.world)
        self.task.setup(cfg, self.model, self.dataset, self.device)
        self.loader = StreamingLoader(self.dataset, num_workers=cfg.num_workers)
        per_epoch = len(self.loader)
        sched_total = cfg.schedule_steps or cfg.epochs * per_epoch
        self.total = min(sched_total, cfg.max_steps) if cfg.max_steps else sched_total
        self._announce(sched_total, per_epoch)
        self.opt = make_optimizer(self.model, cfg)
        self.sched = make_scheduler(self.opt, cfg, sched_total)
        self.step, self.best, self.ema, self.elapsed0, self.resumed_from = 0, math.inf, None, 0.0, None
        if resume:
            self._resume()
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

    def _announce(self, sched_total: int, per_epoch: int) -> None:
        """Say how many steps run and why; warn when ``max_steps`` asks for more than the schedule has."""
        cfg = self.cfg
        why = (f"schedule_steps={cfg.schedule_steps}" if cfg.schedule_steps else
               f"epochs={cfg.epochs} x {per_epoch} steps per epoch ({self.dataset.num_samples} samples, batch "
               f"{cfg.batch_size} x {self.world} rank(s))")
        if cfg.max_steps and cfg.max_steps < sched_total:
            why = f"max_steps={cfg.max_steps} of a {sched_total}-step schedule ({why})"
        logger.info("%d training steps: %s", self.total, why)
        if cfg.max_steps > sched_total:
            logger.warning("max_steps=%d is more than the schedule's %d steps (%s): %d steps run; set epochs= or "
                           "schedule_steps= for a longer run", cfg.max_steps, sched_total, why, self.total)

    def _resume(self) -> None:
        path = self.folder.checkpoints / "last.pt"
        ck = load_checkpoint(path)
        check_compatible(ck["config"], self.cfg.to_dict())
        check_finite(ck["model"], path)
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.loader.load_state_dict(ck["data"])
        set_rng_state(ck["rng"])
        self.step, self.best, self.ema = ck["step"], ck["best"], ck["ema"]
        self.elapsed0, self.resumed_from = float(ck["elapsed_s"]), self.step
        logger.info("resumed at step %d (epoch %d, %d samples into it)", self.step, self.dataset.epoch,
                    self.dataset.consumed)

    # ----------------------------------------------------------------- save
    def elapsed(self) -> float:
        """Training seconds of the whole run, the earlier parts of a resumed one included."""
        return self.elapsed0 + time.time() - self.t_start

    def save(self, name: str) -> None:
        """Checkpoint ``name`` (last.pt, best.pt) on rank 0, atomically."""
        if self.rank != 0:
            return
        state = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "scheduler": self.sched.state_dict(), "data": self.loader.state_dict(), "rng": rng_state(),
                 "config": self.cfg.to_dict(), "step": self.step, "best": self.best, "ema": self.ema,
                 "elapsed_s": self.elapsed()}
        save_checkpoint(self.folder.checkpoints / name, state)

    # ----------------------------------------------------------------- train
    def _optimizer_step(self, loss) -> tuple[bool, torch.Tensor]:
        """Backward, clip and step, or skip the step (every rank together) when the loss or the gradient is not
        finite, or the loss has no graph (e.g. every Gaussian filtered out: nothing rendered)."""
        finite = bool(torch.isfinite(loss)) and loss.requires_grad
        gnorm = torch.tensor(float("nan"))
        if finite:
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
            finite = bool(torch.isfinite(gnorm))
        if self.world > 1:  # every rank skips together, so DDP stays in step
            f = torch.tensor([float(finite)], device=self.device)
            dist.all_reduce(f, op=dist.ReduceOp.MIN)
            finite = bool(f.item())
        if finite:
            self.opt.step()
        else:
            self.opt.zero_grad(set_to_none=True)
        return finite, gnorm

    def train(self) -> dict:
        cfg, folder = self.cfg, self.folder
        self.t_start = time.time()
        use_amp = cfg.amp and (self.device.type == "cuda" or cfg.amp_on_cpu)
        autocast = torch.autocast(self.device.type, dtype=torch.bfloat16) if use_amp else nullcontext()
        self.model.train()
        t_last, n_last, bad_in_row, record = time.time(), 0, 0, {}
        with open(folder.metrics, "a") if self.rank == 0 else nullcontext() as mfile, self.tb:
            while self.step < self.total:
                t_data = time.time()
                for batch in self.loader:
                    batch = to_device(batch, self.device)
                    t_fwd = time.time()
                    with autocast:
                        L, o = self.task.losses(self.net, batch)
                    loss = L["total"]
                    finite, gnorm = self._optimizer_step(loss)
                    bad_in_row = 0 if finite else bad_in_row + 1
                    if not finite:
                        logger.warning("step %d: non-finite loss or gradient, or a loss without gradient (loss %s, "
                                       "grad norm %s): step skipped", self.step, float(loss.detach()), float(gnorm))
                        if bad_in_row >= cfg.nonfinite_patience:
                            self.save("last.pt")
                            raise NonFiniteError(f"{bad_in_row} non-finite steps in a row at step {self.step}; "
                                                 f"stopped. {folder.checkpoints / 'last.pt'} holds the last finite "
                                                 "parameters")
                    self.sched.step()
                    self.step += 1
                    n_last += batch["images"].shape[0] * self.world
                    lval = float(loss.detach())
                    if finite:
                        self.ema = lval if self.ema is None else BEST_EMA * self.ema + (1 - BEST_EMA) * lval
                    record = {"step": self.step, "epoch": self.dataset.epoch, "lr": self.opt.param_groups[-1]["lr"],
                              **{k: float(v.detach()) for k, v in L.items()}, "grad_norm": float(gnorm),
                              "skipped": not finite, "data_s": t_fwd - t_data, "step_s": time.time() - t_fwd,
                              "elapsed_s": self.elapsed()}
                    if self.rank == 0:
                        logged = self.step % cfg.log_every == 0 or self.step == self.total
                        if logged:
                            record["samples_per_s"] = n_last / max(time.time() - t_last, 1e-9)
                            t_last, n_last = time.time(), 0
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
                        if self.ema is not None and self.ema < self.best and self.step >= min(self.total,
                                                                                              cfg.warmup_steps):
                            self.best = self.ema
                            self.save("best.pt")
                    if self.on_step:
                        self.on_step(self.step, self.total, record)
                    t_data = time.time()
                    if self.step >= self.total:
                        break
            self.save("last.pt")
        checksum = float(sum(p.detach().double().sum() for p in self.model.parameters()))
        return {"steps": self.step, "final": record, "best_ema": self.best, "out": str(folder.root),
                "param_checksum": checksum, "elapsed_s": self.elapsed(), "resumed_from": self.resumed_from}
