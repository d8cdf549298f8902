"""The one training loop of the LM pretraining, the brains (stage 1) and the policy (stage 2).

:class:`TrainLoop` owns what the three have in common: the optimizer step (backward, gradient
all-reduce under torchrun, clipping, AdamW, the LR schedule of :func:`lr_schedule`), the step
counter, periodic logging of window means to a JSON-lines file and a tqdm bar, periodic evaluation,
best-checkpoint selection and resumable checkpoints through :mod:`textdreamer.checkpoint`. An
objective gives it callables: ``step()`` (one optimizer step through :meth:`TrainLoop.optimize`,
returning a float dict), ``evaluate()`` (``{name: scores}``), the weights and meta of a checkpoint,
its own resumable state and how to load weights back.

Run directory (one format for the three)::

    checkpoints.json    {"last": "ckpt/{prefix}_N", "previous": ..., "best": "ckpt/best_N", "best_score",
                        "best_{step_key}", "best_metric"}
    ckpt/{prefix}_N/    resumable checkpoints, the last two (weights, optimizer, scheduler, RNG, trainer
                        state ``{step_key: N, "best": ..., **objective state}``)
    ckpt/best_N/        the weights of the best evaluation (when the objective selects one)

``resume()`` restores the last checkpoint, or the previous one with a one-line warning naming the
damaged file; DataError when every recorded one is damaged.

For the resume tests, ``$TEXTDREAMER_KILL_AFTER_CHECKPOINT`` = ``N`` (or ``N@NAME``: only the run whose
directory is named NAME) makes the process SIGKILL itself right after its Nth checkpoint of this
process is complete (checkpoints.json written): a kill at a known point, not inside a time window.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..checkpoint import (
    Checkpoint,
    first_intact,
    read_pointer,
    restore,
    rng_state,
    seed_everything,
    set_rng_state,
    write_checkpoint,
    write_pointer,
)
from ..errors import ConfigError
from . import distributed

SCHEDULES = ("constant", "cosine")
KILL_ENV = "TEXTDREAMER_KILL_AFTER_CHECKPOINT"


def _kill_after(out: Path) -> int | None:
    """The N of ``$TEXTDREAMER_KILL_AFTER_CHECKPOINT`` for the run in ``out`` (None: not set, or another run's)."""
    spec = os.environ.get(KILL_ENV, "").strip()
    if not spec:
        return None
    n, _, name = spec.partition("@")
    if not n.isdigit() or int(n) < 1:
        raise ConfigError(f"${KILL_ENV}={spec!r}: expected N or N@RUN_DIR_NAME with N >= 1")
    return int(n) if not name or name == out.name else None


def lr_schedule(warmup: int, total: int, schedule: str = "cosine", floor: float = 0.0):
    """Multiplier of the peak lr at step i: linear warmup over ``warmup`` steps, then constant or
    cosine from 1 to ``floor`` at ``total`` (the LM and brains: cosine to 0; the policy: train.schedule, 0.1)."""
    if schedule not in SCHEDULES:
        raise ConfigError(f"train.schedule: expected constant or cosine, got {schedule!r}")

    def f(i: int) -> float:
        if warmup > 0 and i < warmup:
            return (i + 1) / warmup
        if schedule == "constant":
            return 1.0
        frac = min(1.0, (i - warmup) / max(1, total - warmup))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * frac))

    return f


def adamw(groups, lr: float, weight_decay: float = 0.0) -> torch.optim.AdamW:
    """AdamW over a parameter list or param groups (a group's own ``weight_decay`` wins)."""
    return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay)


def decay_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """Two param groups: weight decay on matrices that are not embeddings, none on the rest."""
    named = list(model.named_parameters())
    decay = [p for n, p in named if p.ndim >= 2 and "embed" not in n]
    rest = [p for n, p in named if not (p.ndim >= 2 and "embed" not in n)]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def scale_lr(groups: list[dict], model: torch.nn.Module, prefix: str, lr: float, scale: float) -> list[dict]:
    """``groups`` with the parameters named ``{prefix}*`` moved into copies of their group at ``lr * scale``
    (unchanged, so an optimizer's state keeps its layout, when ``scale`` is 1 or none is so named)."""
    picked = {id(p) for n, p in model.named_parameters() if n.startswith(prefix)}
    if scale == 1.0 or not picked:
        return groups
    out = []
    for g in groups:
        out.append({**g, "params": [p for p in g["params"] if id(p) not in picked]})
        out.append({**g, "params": [p for p in g["params"] if id(p) in picked], "lr": lr * scale})
    return [g for g in out if g["params"]]


def trim_log(path: Path, key: str, step: int) -> None:
    """Drop the JSON lines of ``path`` whose ``key`` is past ``step`` (written after the resumed
    checkpoint) and lines cut by a kill."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get(key, 0) <= step:
            keep.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(x + "\n" for x in keep))
    os.replace(tmp, path)


class TrainLoop:
    """Optimizer stepping, logging, evaluation and checkpoints of one run (see the module doc).

    Args:
        out: run directory; params: the clipped parameters; optimizer, scheduler: AdamW and its LambdaLR.
        total: steps to train to; grad_clip: max gradient norm.
        step_key: "step" or "iteration" (log records, trainer state, checkpoint names ``{prefix}_N``).
        log_file: JSON-lines file under ``out``; log_every: steps per record (window means);
        events: tag records ``{"event": "train"}`` / ``{"event": "val", "split": name}``;
        merge_eval: put the scores of an evaluation into that step's train record instead.
        eval_every: steps between evaluations (0: only at the end); ckpt_every: steps between
        checkpoints (None: only with an evaluation and at the end).
        best_metric: "name key" of the score that selects the best checkpoint (None: no best);
        best_mode: "max" or "min"; best_floor: the score to beat at first (None: any).
        seed: the run's seed (fresh RNG streams of other ranks after a resume with another world size).
    """

    def __init__(
        self,
        out: str | Path,
        params,
        optimizer: torch.optim.Optimizer,
        scheduler,
        total: int,
        grad_clip: float,
        *,
        step_key: str = "step",
        prefix: str = "step",
        log_file: str = "metrics.jsonl",
        log_every: int = 1,
        events: bool = False,
        merge_eval: bool = False,
        eval_every: int = 0,
        ckpt_every: int | None = None,
        best_metric: str | None = None,
        best_mode: str = "max",
        best_floor: float | None = None,
        seed: int = 0,
        desc: str = "train",
        unit: str = "step",
        progress: bool = True,
    ):
        self.out, self.params = Path(out), list(params)
        self.optimizer, self.scheduler, self.total, self.grad_clip = optimizer, scheduler, total, grad_clip
        self.step_key, self.prefix, self.log_path = step_key, prefix, Path(out) / log_file
        self.log_every, self.events, self.merge_eval = log_every, events, merge_eval
        self.eval_every, self.ckpt_every = eval_every, ckpt_every
        self.best_metric, self.best_mode, self.seed = best_metric, best_mode, seed
        self.desc, self.unit = desc, unit
        self.rank, self.world = distributed.rank(), distributed.world_size()
        self.progress = progress and self.rank == 0
        self.step = 0
        self.best = {"score": best_floor, step_key: None}
        self.last: str | None = None  # the last checkpoint written or resumed from (relative to out)
        self.saves = 0  # checkpoints written by this process ($TEXTDREAMER_KILL_AFTER_CHECKPOINT counts them)

    # ---- one optimizer step ------------------------------------------------------------------------
    def optimize(self, losses: Callable[[], dict[str, torch.Tensor]], share: float = 1.0) -> dict[str, float]:
        """zero_grad, ``losses()`` (scalars; ``"total"``, else ``"loss"``, is minimised), backward, gradient sum over
        ranks (each rank's loss weighted by its ``share`` of the batch), clip, AdamW, scheduler.
        Returns the losses as floats (batch means over ranks) with ``grad_norm`` and the step's ``lr``."""
        self.optimizer.zero_grad(set_to_none=True)
        ls = losses()
        loss = ls["total"] if "total" in ls else ls["loss"]
        (loss * share if self.world > 1 else loss).backward()
        distributed.all_reduce_grads(self.params)
        gnorm = torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        stats = {k: float(v.detach()) for k, v in ls.items()}
        if self.world > 1:
            stats = distributed.sum_floats({k: v if k == "decisions" else v * share for k, v in stats.items()})
        return stats | {"grad_norm": float(gnorm), "lr": lr}

    # ---- checkpoints -------------------------------------------------------------------------------
    def resume(self, load_weights: Callable[[Checkpoint], None], fallback=()) -> dict | None:
        """Restore the last intact checkpoint (checkpoints.json, else the ``fallback`` paths of a
        directory written before it): weights through ``load_weights``, optimizer, scheduler, RNG,
        step and best. Returns the trainer state, None when there is no checkpoint (a fresh start)."""
        pointer = read_pointer(self.out)
        cands = [pointer.get("last"), pointer.get("previous")] if pointer.get("last") else list(fallback)
        if not any(cands):
            return None
        ck, damaged = first_intact(self.out, cands)
        self.last = ck.path.relative_to(self.out).as_posix()
        if damaged and self.rank == 0:
            print(f"textdreamer: warning: {damaged[0]}; resuming from {self.last}", file=sys.stderr)
        load_weights(ck)
        st = restore(ck, self.optimizer, self.scheduler)
        self.step = int(st.get(self.step_key, 0))
        self.best = st.get("best", self.best)
        if self.rank > 0:  # every rank loaded rank 0's RNG state: back to this rank's own stream
            saved = st.get("rank_rng") or []
            if len(saved) == self.world - 1:
                set_rng_state(saved[self.rank - 1])
            else:  # another world size: a fresh stream per rank and step
                seed_everything(distributed.rank_seed(self.seed, self.step))
        return st

    def save(self, weights, meta: dict, state: dict, new_best: bool = False, on_saved=None) -> None:
        """Write ``ckpt/{prefix}_N`` (and ``ckpt/best_N`` when ``new_best``), call ``on_saved(pointer)``
        (the objective's own files; it may add to the pointer), then checkpoints.json (which prunes all
        but the last two and the best). Rank 0 writes, with the other ranks' RNG states under torchrun."""
        state = {self.step_key: self.step, **state, "best": self.best}
        if self.world > 1:
            rngs = distributed.gather_objects(rng_state())
            if self.rank > 0:
                distributed.barrier()  # returns once rank 0 has written the checkpoint
                return
            state["rank_rng"] = rngs[1:]
        pointer = read_pointer(self.out)
        name = f"ckpt/{self.prefix}_{self.step:07d}"
        write_checkpoint(self.out / name, weights, meta, self.optimizer, self.scheduler, state)
        if self.last != name:  # keep the one before: resume falls back to it when the last is damaged
            pointer["previous"] = self.last
        pointer["last"] = self.last = name
        if new_best:
            best = f"ckpt/best_{self.step:07d}"
            write_checkpoint(self.out / best, weights, meta)
            pointer |= {"best": best, "best_score": self.best["score"], f"best_{self.step_key}": self.step}
            pointer["best_metric"] = self.best_metric
        if on_saved is not None:
            on_saved(pointer)
        write_pointer(self.out, pointer)  # deletes the periodic checkpoints before "previous"
        distributed.barrier()
        self.saves += 1
        if self.saves == _kill_after(self.out):  # the resume tests' kill at a known point
            sys.stdout.flush()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGKILL)

    def _better(self, scores: dict[str, dict]) -> bool:
        """Record a new best from the evaluation's ``best_metric`` ("name key"); True when it beats the last."""
        if self.best_metric is None:
            return False
        name, key = self.best_metric.split(" ", 1)
        floor = -1.0 if self.best_mode == "max" else math.inf
        s = scores.get(name, {}).get(key, floor)
        old = self.best["score"]
        if old is not None and (s <= old if self.best_mode == "max" else s >= old):
            return False
        self.best = {"score": s, self.step_key: self.step}
        return True

    # ---- the loop ----------------------------------------------------------------------------------
    def _head(self, kind: str, name: str | None = None) -> dict:
        """``{"event": kind, "split": name}`` of a record when the loop tags them, else {}."""
        if not self.events:
            return {}
        return {"event": kind} | ({"split": name} if name else {})

    def _write(self, fh, rec: dict, sinks) -> None:
        if fh is None:
            return
        fh.write(json.dumps(rec) + "\n")
        fh.flush()
        for sink in sinks:
            sink(rec)

    def run(
        self,
        step: Callable[[], dict[str, float]],
        evaluate: Callable[[], dict[str, dict]] | None,
        save: Callable[[bool], None],
        *,
        extra: Callable[[float], dict] | None = None,
        postfix: Callable[[dict], dict] | None = None,
        sinks=(),
        resumed: bool = False,
    ) -> None:
        """Train from ``self.step`` to ``total``: ``step()`` per iteration, a record of the window means
        (and ``extra(elapsed_s)``) every ``log_every``, ``evaluate()`` every ``eval_every`` (the best
        chosen by ``best_metric``), ``save(new_best)`` on evaluations, every ``ckpt_every`` and at the end.
        ``sinks``: callables fed every record (TensorBoard); ``resumed``: keep the log up to the step."""
        main = self.rank == 0
        fh = None
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            if resumed:
                trim_log(self.log_path, self.step_key, self.step)
            elif self.log_path.exists():
                self.log_path.unlink()
            fh = open(self.log_path, "a", encoding="utf-8")
        bar = tqdm(
            total=self.total,
            initial=self.step,
            desc=self.desc,
            unit=self.unit,
            disable=not self.progress,
            dynamic_ncols=True,
        )
        t0, window, train_s = time.perf_counter(), {}, 0.0
        try:
            while self.step < self.total:
                t_step = time.perf_counter()
                stats = step()
                stats["step_s"] = time.perf_counter() - t_step  # the step alone (no evaluation, checkpoints)
                train_s += stats["step_s"]
                self.step += 1
                for k, v in stats.items():
                    window.setdefault(k, []).append(v)
                log_now = self.step % self.log_every == 0 or self.step == self.total
                due = self.eval_every > 0 and self.step % self.eval_every == 0
                eval_now = evaluate is not None and (due or self.step == self.total)
                scores, t_val = {}, time.perf_counter()
                if eval_now and self.merge_eval:
                    scores = evaluate()
                if log_now:
                    elapsed = time.perf_counter() - t0
                    rec = {
                        **self._head("train"),
                        self.step_key: self.step,
                        **{k: float(np.mean(v)) for k, v in window.items()},
                        **(extra(elapsed) if extra else {}),
                        "elapsed_s": elapsed,
                        "train_s": train_s,
                        "time": time.time(),
                    }
                    for s in scores.values():
                        rec |= s
                    window = {}
                    self._write(fh, rec, sinks)
                    bar.set_postfix(postfix(rec) if postfix else {})
                new_best = False
                if eval_now:
                    if not self.merge_eval:
                        t_val = time.perf_counter()
                        scores = evaluate()
                        val_s = time.perf_counter() - t_val  # all evaluations together
                        for name, s in scores.items():
                            rec = {**self._head("val", name), self.step_key: self.step, **s, "val_s": val_s}
                            self._write(fh, rec, sinks)
                    new_best = self._better(scores)
                    bar.set_postfix(postfix({}) if postfix else {})
                ckpt_due = self.ckpt_every is not None and self.step % self.ckpt_every == 0
                if eval_now or ckpt_due or self.step == self.total:
                    save(new_best)
                bar.update(1)
        finally:
            bar.close()
            if fh is not None:
                fh.close()
