"""The training-loop skeleton every recipe shares (pre-training, fine-tuning): setup, resume, step,
log/save. A recipe supplies a :class:`Task` (model, dataset, loss function, optional preview); the loop
owns seeding, DDP (torchrun; nccl on CUDA, gloo on CPU), bf16 autocast, AdamW + schedule, gradient
clipping, the non-finite watchdog, metrics.jsonl, previews and atomic checkpoints with exact resume.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist

from visionpad import threads
from visionpad.config import Config, save_config
from visionpad.datasets import StreamingLoader
from visionpad.io_utils import remove_stale_tmp
from visionpad.train.checkpoint import (ResumeError, check_compatible, check_finite, load_checkpoint, rng_state,
                                        save_checkpoint, set_rng_state)
from visionpad.train.optim import make_optimizer, make_scheduler

logger = logging.getLogger(__name__)
BEST_EMA = 0.9  # smoothing of the training loss that decides best.pt


class NonFiniteError(RuntimeError):
    pass


@dataclass
class Task:
    model: torch.nn.Module                  # what is optimised and checkpointed
    dataset: object                         # an AdjacentFrameDataset (state_dict / epoch / len)
    losses: Callable                        # (net, batch) -> (losses dict with "total", outputs dict)
    preview: Callable | None = None         # (path, batch, outputs) -> None, on rank 0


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


def prepare_run_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """A new run starts in an empty run folder: one that holds an earlier run's records (metrics.jsonl or a
    checkpoint) is refused unless ``resume`` (continue it) or ``overwrite`` (remove those records first).
    Temp files of a checkpoint write that was killed are removed either way."""
    ck_dir = out / "checkpoints"
    records = [p for p in (out / "metrics.jsonl", ck_dir / "last.pt", ck_dir / "best.pt") if p.exists()]
    if records and not resume:
        if not overwrite:
            raise ResumeError(f"{out} holds an earlier run ({', '.join(p.name for p in records)}): pass --resume to "
                              f"continue it, --overwrite to start again, or choose another --out")
        for p in records:
            p.unlink()
        for p in (out / "previews").glob("*.png"):
            p.unlink()
    (out / "previews").mkdir(parents=True, exist_ok=True)
    ck_dir.mkdir(parents=True, exist_ok=True)
    if remove_stale_tmp(ck_dir):
        logger.info("removed temp files of an interrupted checkpoint write in %s", ck_dir)


def run_training(cfg: Config, build_task: Callable, out, resume: bool = False, on_step=None,
                 overwrite: bool = False) -> dict:
    """Train ``build_task(cfg, rank, world, device) -> Task`` (called after seeding, so the model's initial
    weights are a function of ``cfg.seed``); returns a summary. ``on_step(step, total, record)`` is called
    after every optimizer step. ``overwrite`` replaces an earlier run in ``out`` (see prepare_run_folder)."""
    rank, world, device = setup_distributed()
    if device.type == "cpu":
        threads.configure(cfg.num_workers)  # ranks x (threads + workers) within the machine's cores
    out = Path(out)
    ck_dir = out / "checkpoints"
    if rank == 0:
        prepare_run_folder(out, resume, overwrite)
    torch.manual_seed(cfg.seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    task = build_task(cfg, rank, world, device)
    model, ds = task.model.to(device), task.dataset
    loader = StreamingLoader(ds, num_workers=cfg.num_workers)
    steps_per_epoch = len(loader)
    sched_total = cfg.schedule_steps or cfg.epochs * steps_per_epoch
    run_total = min(sched_total, cfg.max_steps) if cfg.max_steps else sched_total
    opt = make_optimizer(model, cfg)
    sched = make_scheduler(opt, cfg, sched_total)
    step, best, ema, bad_in_row = 0, math.inf, None, 0
    elapsed0, resumed_from = 0.0, None   # training seconds of the earlier parts of a resumed run
    if resume:
        ck = load_checkpoint(ck_dir / "last.pt")
        check_compatible(ck["config"], cfg.to_dict())
        check_finite(ck["model"], ck_dir / "last.pt")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        loader.load_state_dict(ck["data"])
        set_rng_state(ck["rng"])
        step, best, ema = ck["step"], ck["best"], ck["ema"]
        elapsed0, resumed_from = float(ck.get("elapsed_s", 0.0)), step
        logger.info("resumed at step %d (epoch %d, %d samples into it)", step, ds.epoch, ds.consumed)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                                        find_unused_parameters=True)
    if rank == 0:
        save_config(cfg, out / "config.json")
        ds.save_scene_list(out / "scenes.json")
        metrics_path = out / "metrics.jsonl"
        if resume and metrics_path.exists():  # drop lines written after the checkpoint
            keep = [l for l in metrics_path.read_text().splitlines() if l and json.loads(l)["step"] <= step]
            metrics_path.write_text("".join(l + "\n" for l in keep))
        mfile = open(metrics_path, "a")
    t_start = time.time()
    elapsed = lambda: elapsed0 + time.time() - t_start
    use_amp = cfg.amp and (device.type == "cuda" or cfg.amp_on_cpu)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if use_amp else nullcontext()

    def checkpoint(name):
        if rank != 0:
            return
        state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                 "data": loader.state_dict(), "rng": rng_state(), "config": cfg.to_dict(), "step": step,
                 "best": best, "ema": ema, "elapsed_s": elapsed()}
        save_checkpoint(ck_dir / name, state)

    model.train()
    t_last, n_last = time.time(), 0
    record = {}
    while step < run_total:
        t_data = time.time()
        for batch in loader:
            batch = to_device(batch, device)
            t_fwd = time.time()
            with autocast:
                L, o = task.losses(net, batch)
            loss = L["total"]
            # a loss without a graph (e.g. every Gaussian filtered out: nothing rendered) cannot step either
            finite = bool(torch.isfinite(loss)) and loss.requires_grad
            gnorm = torch.tensor(float("nan"))
            if finite:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                finite = bool(torch.isfinite(gnorm))
            if world > 1:  # every rank skips together, so DDP stays in step
                f = torch.tensor([float(finite)], device=device)
                dist.all_reduce(f, op=dist.ReduceOp.MIN)
                finite = bool(f.item())
            if finite:
                opt.step()
                bad_in_row = 0
            else:
                opt.zero_grad(set_to_none=True)
                bad_in_row += 1
                logger.warning("step %d: non-finite loss or gradient, or a loss without gradient (loss %s, grad "
                               "norm %s): step skipped", step, float(loss.detach()), float(gnorm))
                if bad_in_row >= cfg.nonfinite_patience:
                    checkpoint("last.pt")
                    raise NonFiniteError(f"{bad_in_row} non-finite steps in a row at step {step}; stopped. "
                                         f"{ck_dir / 'last.pt'} holds the last finite parameters")
            sched.step()
            step += 1
            n_last += batch["images"].shape[0] * world
            lval = float(loss.detach())
            if finite:
                ema = lval if ema is None else BEST_EMA * ema + (1 - BEST_EMA) * lval
            record = {"step": step, "epoch": ds.epoch, "lr": opt.param_groups[-1]["lr"],
                      **{k: float(v.detach()) for k, v in L.items()}, "grad_norm": float(gnorm),
                      "skipped": not finite, "data_s": t_fwd - t_data, "step_s": time.time() - t_fwd,
                      "elapsed_s": elapsed()}
            if rank == 0:
                if step % cfg.log_every == 0 or step == run_total:
                    record["samples_per_s"] = n_last / max(time.time() - t_last, 1e-9)
                    t_last, n_last = time.time(), 0
                mfile.write(json.dumps(record) + "\n")
                mfile.flush()
                if task.preview and cfg.preview_every and (step % cfg.preview_every == 0 or step == 1):
                    task.preview(out / "previews" / f"step{step:06d}.png", batch, o)
                if cfg.ckpt_every and step % cfg.ckpt_every == 0:
                    checkpoint("last.pt")
                if ema is not None and ema < best and step >= min(run_total, cfg.warmup_steps):
                    best = ema
                    checkpoint("best.pt")
            if on_step:
                on_step(step, run_total, record)
            t_data = time.time()
            if step >= run_total:
                break
    checkpoint("last.pt")
    if rank == 0:
        mfile.close()
    checksum = float(sum(p.detach().double().sum() for p in model.parameters()))
    return {"steps": step, "final": record, "best_ema": best, "out": str(out), "param_checksum": checksum,
            "elapsed_s": elapsed(), "resumed_from": resumed_from}
