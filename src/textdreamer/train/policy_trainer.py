"""Stage 2: train the graph policy with L = lambda * BC + PID (ATD Sec. 3.2 "Loss"; DUET ``dagger``).

Each iteration draws B training episodes and runs them twice with the same weights (as one batched
rollout of 2B items):

* a teacher-forced rollout along the ground truth: BC = sum_t CE(pi, a*_t) / B (alone during the
  first ``train.bc_warmup_iters`` iterations: behaviour cloning before on-policy sampling);
* an on-policy rollout sampling from the policy: PID = sum_t CE(pi, a~*_t) / B, the target being the
  pseudo demonstrator's node (``pid_target`` over the agent's unvisited nodes; STOP at the goal).

The total ``bc_weight * BC + pid_weight * PID`` is backpropagated once (both terms summed: NavGPT-2
overwrote the BC term), gradients are clipped and AdamW steps (all in :class:`~textdreamer.train.loop.TrainLoop`,
which also logs, validates and checkpoints). Every ``val_every`` iterations the
policy decodes greedily on the validation splits (``train.val_max_episodes``: a fixed subset, the
first n of each split), the real scorer scores it, and the checkpoint of the best SPL on
``train.best_split`` (val_seen by default: never select on val_unseen; DUET's rule is one override
away) is kept.

Under ``torchrun --nproc_per_node=N`` (:mod:`textdreamer.train.distributed`) every rank draws the same
global batch and runs its ``batch[r::N]``; gradients are summed over ranks (each rank's loss weighted
by its share), validation is sharded the same way and scored once on rank 0, and rank 0 alone writes
the run directory. ``train.device``: CPU, or CUDA with bf16 autocast around the rollouts.

Run directory::

    run.json            configs, dataset, features, widths (what the run was started with)
    metrics.jsonl       one record per event: {"event": "train", iteration, bc, pid, total, lr, step_s (mean
                        seconds of one train_step over the window), train_s (their sum since the process
                        started), elapsed_s (wall time incl. validation), time (Unix seconds), ...}
                        or {"event": "val", iteration, split, TL, NE, SR, OSR, SPL, ..., val_s}
    tb/                 TensorBoard events
    checkpoints.json    {"last": "ckpt/iter_0000200", "previous": "ckpt/iter_0000100", "best": "ckpt/best_0000100",
                        best score, ...}
    ckpt/iter_N/        resumable checkpoints, the last two (weights, optimizer, scheduler, RNG, episode order);
                        ``--resume`` falls back to the previous one when the last is damaged
    ckpt/best_N/        weights of the best validation; predictions/{split}.json: its greedy trajectories
                        on each whole validation split (leaderboard format; the pipeline's evaluate reads them)
    brains/{kind}/      ATD: copies of the frozen brains (best weights, state.json; not the LM or cache),
                        used where the brains the config names are gone (loading: or retrained), so the
                        run evaluates, explains and resumes after its brains folder moved
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..agents.brain_source import carry_brains, with_carried_brains
from ..agents.policy import PolicyAgent, resolve_checkpoint
from ..agents.rollout import rollout, twin_episodes
from ..checkpoint import load_into, read_checkpoint, rng_state, seed_everything, set_rng_state
from ..config import Config
from ..data.features import FeatureFile
from ..data.jsonio import read_json, write_json_atomic
from ..data.root import DatasetRoot
from ..env.graph_env import NavBatchEnv
from ..errors import ConfigError, DataError
from ..eval.leaderboard import write_leaderboard
from ..eval.scorer import score
from ..policy_config import TrainConfig, stored_policy
from . import distributed
from .loop import TrainLoop, adamw, decay_groups, lr_schedule, scale_lr
from .run_log import METRICS_FILE

RUN_FILE = "run.json"
PREDICTIONS = "predictions"  # in ckpt/best_N: that checkpoint's greedy trajectories, {split}.json


class EpisodeSampler:
    """Episodes in a fresh permutation per epoch, ``rng = default_rng([seed, epoch])``; its whole
    state is (epoch, position), so a resumed run draws the same batches."""

    def __init__(self, n: int, seed: int, epoch: int = 0, pos: int = 0):
        self.n, self.seed, self.epoch, self.pos = n, seed, epoch, pos
        self._perm = self._permutation(epoch)

    def _permutation(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch]).permutation(self.n)

    def next(self, b: int) -> list[int]:
        """The next ``min(b, n)`` distinct indices (an index already in the batch is skipped at an
        epoch boundary: the env runs each instr_id once per batch)."""
        out: list[int] = []
        while len(out) < min(b, self.n):
            if self.pos == self.n:
                self.epoch, self.pos = self.epoch + 1, 0
                self._perm = self._permutation(self.epoch)
            i = int(self._perm[self.pos])
            self.pos += 1
            if i not in out:
                out.append(i)
        return out

    def state(self) -> dict:
        return {"epoch": self.epoch, "pos": self.pos}


def run_episodes(root: DatasetRoot, dataset: str, tc: TrainConfig) -> tuple[list, dict[str, list]]:
    """The episodes a run of ``tc`` trains on (the first ``train_max_episodes``, 0: all) and validates
    on ({split: its first ``val_max_episodes``, 0: all})."""
    train = root.episodes(dataset, "train")
    if tc.train_max_episodes > 0:
        train = train[: tc.train_max_episodes]
    val = {}
    for split in tc.val_splits:
        eps = root.episodes(dataset, split)
        val[split] = eps[: tc.val_max_episodes] if tc.val_max_episodes > 0 else eps
    return train, val


def instruction_items(train_eps: list, val_eps: dict[str, list]) -> list[tuple[str, str]]:
    """(instr_id, instruction) of a run's episodes, in the order its instruction cache encodes them."""
    return [(ep.instr_id, ep.instruction) for eps in (train_eps, *val_eps.values()) for ep in eps]


def drawn_episodes(train_eps: list, seed: int, iterations: int, batch_size: int) -> list:
    """The training episodes a fresh run of ``iterations`` x ``batch_size`` draws (:class:`EpisodeSampler`
    of ``seed``), each once, in first-drawn order."""
    sampler = EpisodeSampler(len(train_eps), seed)
    order: dict[int, None] = {}
    for _ in range(iterations):
        order.update(dict.fromkeys(sampler.next(batch_size)))
        if len(order) == len(train_eps):
            break
    return [train_eps[i] for i in order]


def lr_lambda(warmup: int, total: int, schedule: str):
    """Multiplier of the peak lr at iteration i: linear warmup, then constant or cosine to 0.1."""
    return lr_schedule(warmup, total, schedule, floor=0.1)


def open_features(root: DatasetRoot, name: str | None) -> FeatureFile:
    """The feature file (``--features`` name or the root's only one), preloaded."""
    ff = FeatureFile(root.feature_file(name))
    ff.preload()
    return ff


class PolicyTrainer:
    """Stage-2 trainer. ``run()`` trains to ``cfg.train.iterations``, resuming when asked.

    Args:
        cfg: the full config (sections ``policy`` and ``train`` are used).
        root: dataset root; dataset: annotation set (SYN, R2R, ...).
        out: run directory; features: feature file name (None: the root's only one).
        encoder: optional instruction encoder (default: the one ``policy.text_encoder`` names).
        progress: show tqdm bars.
    """

    def __init__(
        self,
        cfg: Config,
        root: DatasetRoot | str | Path,
        dataset: str,
        out: str | Path,
        features: str | None = None,
        encoder=None,
        progress: bool = True,
    ):
        self.cfg, self.pc, self.tc = cfg, cfg.policy, cfg.train
        self.root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
        self.dataset, self.out, self.progress = dataset, Path(out), progress
        self._check_config()
        self.device = distributed.setup(self.tc.device)  # joins the process group under torchrun
        self.rank, self.world = distributed.rank(), distributed.world_size()
        self.progress = self.progress and self.rank == 0
        if self.tc.threads > 0:
            torch.set_num_threads(self.tc.threads)
        self.features = open_features(self.root, features)
        self.train_eps, self.val_eps = run_episodes(self.root, dataset, self.tc)
        if not self.train_eps:
            raise DataError(self.root.path / "annotations", f"{dataset}_train", "no training episodes")
        if any(not ep.has_goal for ep in self.train_eps):
            raise DataError(self.root.path / "annotations", f"{dataset}_train", "training episodes need goals")
        if min(self.tc.batch_size, len(self.train_eps)) < self.world:
            raise ConfigError(
                f"config key train.batch_size: {self.tc.batch_size} episodes per batch "
                f"({len(self.train_eps)} training episodes) cannot be split over {self.world} processes"
            )
        self.pc = with_carried_brains(self.pc, self.out, missing_only=True)  # a resume's copies where its brains went
        self.agent = PolicyAgent.build(self.pc, self.root, self.features, encoder, seed=self.tc.seed)
        self.model, self.texts, self.brains = self.agent.model, self.agent.texts, self.agent.brains
        self.model.to(self.device)
        if self.world > 1:
            distributed.broadcast_module(self.model)  # rank 0's initial weights everywhere
            if self.rank > 0:
                seed_everything(distributed.rank_seed(self.tc.seed))  # own sampling/dropout stream
        groups = decay_groups(self.model, self.tc.weight_decay)
        groups = scale_lr(groups, self.model, "injection.", self.tc.lr, self.tc.injection_lr_scale)
        self.optimizer = adamw(groups, self.tc.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(self.tc.warmup_iters, self.tc.iterations, self.tc.schedule)
        )
        tc = self.tc
        self.loop = TrainLoop(
            self.out,
            self.model.parameters(),
            self.optimizer,
            self.scheduler,
            tc.iterations,
            tc.grad_clip,
            step_key="iteration",
            prefix="iter",
            log_file=METRICS_FILE,
            log_every=tc.log_every,
            events=True,
            eval_every=tc.val_every,
            ckpt_every=tc.ckpt_every,
            best_metric=f"{tc.best_split} SPL",
            best_floor=-1.0,
            seed=tc.seed,
            desc="policy train",
            unit="it",
            progress=self.progress,
        )
        self.env = NavBatchEnv(self.root, self.features, max_steps=None)
        self.sampler = EpisodeSampler(len(self.train_eps), self.tc.seed)
        self.last_val: dict[str, dict] = {}
        self.val_trajectories: dict[str, dict] = {}  # the last validation's, of each whole split

    def _check_config(self) -> None:
        tc, pc = self.tc, self.pc
        for key, v in (
            ("train.iterations", tc.iterations),
            ("train.batch_size", tc.batch_size),
            ("train.eval_batch_size", tc.eval_batch_size),
            ("train.ckpt_every", tc.ckpt_every),
            ("train.log_every", tc.log_every),
            ("policy.max_steps", pc.max_steps),
            ("policy.hidden_size", pc.hidden_size),
        ):
            if v < 1:
                raise ConfigError(f"config key {key}: must be >= 1, got {v}")
        if pc.hidden_size % pc.num_heads:
            raise ConfigError(
                f"config key policy.hidden_size: {pc.hidden_size} is not a multiple of policy.num_heads {pc.num_heads}"
            )
        if tc.bc_weight < 0 or tc.pid_weight < 0 or tc.bc_weight + tc.pid_weight == 0:
            raise ConfigError("config keys train.bc_weight / train.pid_weight: need non-negative weights, not both 0")
        if not tc.val_splits:
            raise ConfigError("config key train.val_splits: at least one split is needed (best checkpoint)")
        tc.validate()

    @property
    def iteration(self) -> int:
        """Optimizer steps taken (the loop's counter)."""
        return self.loop.step

    @iteration.setter
    def iteration(self, value: int) -> None:
        self.loop.step = value

    @property
    def best(self) -> dict:
        """``{"score": best SPL on best_split, "iteration"}`` (score -1 before any validation)."""
        return self.loop.best

    @property
    def best_split(self) -> str:
        """The split whose SPL picks the best checkpoint."""
        return self.tc.best_split

    # ---- metadata --------------------------------------------------------------------------------
    def meta(self) -> dict:
        """What ``load_policy_agent`` needs to rebuild the model."""
        return {
            "policy": dataclasses.asdict(self.pc),
            "feat_dim": self.features.dim,
            "text_dim": self.texts.dim,
            "features": self.features.name,
            "feature_file": self.features.path.name,
            "dataset": self.dataset,
            "brain_dim": self.brains.dim if self.brains else None,
            "iteration": self.iteration,
            "preset": self.cfg.preset,
            "digest": self.cfg.digest("policy", "train"),
        }

    def _run_record(self) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "digest": self.cfg.digest("policy", "train"),
            "dataset": self.dataset,
            "root": str(self.root.path),
            "features": self.features.name,
            "feature_dim": self.features.dim,
            "brains": {k: b.digest for k, b in self.brains.brains.items()} if self.brains is not None else {},
        }

    # ---- one optimisation step -------------------------------------------------------------------
    def train_step(self, episodes) -> dict[str, float]:
        """One iteration. :meth:`TrainLoop.optimize <textdreamer.train.loop.TrainLoop.optimize>` runs, in order:
        ``optimizer.zero_grad()``; :meth:`losses` (the teacher-forced and sampled rollouts, below);
        ``loss.backward()`` on ``"total"``; the gradient sum over ranks (torchrun only);
        ``clip_grad_norm_`` to ``train.grad_clip``; the AdamW step; the lr schedule's step (:func:`lr_lambda`).
        Returns the losses as floats with ``grad_norm`` and ``lr``. Gradients stay in ``.grad``.

        Under torchrun ``episodes`` is the global batch: rank r runs ``episodes[r::N]``, weights its
        loss by its share of the batch and the gradients are summed over ranks before clipping, so
        every rank takes the same step, that of the whole batch's loss (logged losses: batch means).
        """
        local = distributed.shard(episodes)
        return self.loop.optimize(lambda: self.losses(local), share=len(local) / len(episodes))

    def losses(self, episodes) -> dict[str, torch.Tensor]:
        """``{"bc", "pid", "total"}`` on a batch: total = bc_weight * bc + pid_weight * pid; both rollouts
        always run (same RNG use whatever the weights). During the BC warm-up (the first
        ``train.bc_warmup_iters`` iterations) only the teacher-forced rollout runs and total = bc."""
        self.model.train()
        b = len(episodes)
        warmup = self.iteration < self.tc.bc_warmup_iters
        items = twin_episodes(episodes, "#bc") + ([] if warmup else twin_episodes(episodes, "#pid"))
        modes = ["teacher"] * b + ([] if warmup else ["sample"] * b)
        with distributed.autocast(self.device):  # bf16 on CUDA, nothing on CPU
            res = rollout(
                self.model,
                self.env,
                items,
                self.texts,
                modes,
                self.pc.max_steps,
                step_tokens=self.brains,
                device=self.device,
            )
        out = {"bc": res.losses["teacher"] / b, "pid": torch.zeros(()) if warmup else res.losses["sample"] / b}
        out["total"] = out["bc"] if warmup else self.tc.bc_weight * out["bc"] + self.tc.pid_weight * out["pid"]
        out["decisions"] = torch.tensor(float(res.decisions))
        return out

    # ---- validation ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, episodes, desc: str = "val") -> dict[str, list]:
        """Greedy trajectories ``{instr_id: [(vp, heading, elevation), ...]}`` (eval mode)."""
        self.model.eval()
        out = {}
        bs = self.tc.eval_batch_size
        for s in tqdm(range(0, len(episodes), bs), desc=desc, leave=False, disable=not self.progress):
            with distributed.autocast(self.device):
                out.update(self.agent.decode(self.env, episodes[s : s + bs], device=self.device))
        return out

    def validate(self) -> dict[str, dict]:
        """Score every validation split with the real scorer; returns ``{split: summary}``.

        Under torchrun each rank decodes ``episodes[r::N]``; rank 0 gathers the trajectories, puts
        them back in the split's order, scores them once and broadcasts the summary to all ranks."""
        saved = rng_state()  # validation must not change the training RNG stream
        res, self.val_trajectories = {}, {}
        for split, eps in self.val_eps.items():
            if not eps:
                continue
            parts = distributed.gather_objects(self.predict(distributed.shard(eps), desc=f"val {split}"))
            summary = None
            if self.rank == 0:
                trajs = {k: v for part in parts for k, v in part.items()}
                trajs = {ep.instr_id: trajs[ep.instr_id] for ep in eps if ep.instr_id in trajs}
                if len(trajs) == len(self.root.episodes(self.dataset, split)):  # the whole split
                    self.val_trajectories[split] = trajs
                summary, _ = score(
                    self.root,
                    self.dataset,
                    split,
                    {k: [s[0] for s in v] for k, v in trajs.items()},
                    allow_partial=True,
                    source=f"{self.dataset}_{split} predictions",
                )
            res[split] = distributed.broadcast_object(summary)
        set_rng_state(saved)
        return res

    # ---- checkpoints -----------------------------------------------------------------------------
    def _trainer_state(self) -> dict:
        return {"sampler": self.sampler.state(), "last_val": self.last_val}

    def save(self, new_best: bool = False) -> None:
        """The loop's checkpoint ``ckpt/iter_N`` (and ``ckpt/best_N``, with the greedy trajectories of the
        validation that chose it on each whole split: ``best_N/predictions/{split}.json``); rank 0 writes."""

        def predictions(pointer: dict) -> None:
            for split, trajs in self.val_trajectories.items() if new_best else ():
                write_leaderboard(self.out / pointer["best"] / PREDICTIONS / f"{split}.json", trajs)

        self.loop.save(self.model, self.meta(), self._trainer_state(), new_best, on_saved=predictions)

    def _resume(self) -> bool:
        """Restore the last intact checkpoint of ``out`` (:meth:`TrainLoop.resume`); False when the
        run has none yet (fresh start)."""
        st = self.loop.resume(lambda ck: load_into(self.model, ck))
        if st is None:
            return False
        self.sampler = EpisodeSampler(len(self.train_eps), self.tc.seed, **st["sampler"])
        self.last_val = st.get("last_val", {})
        return True

    def init_weights(self, source: str | Path) -> dict[str, list[str]]:
        """Copy into the model every tensor of ``source`` (a policy run: its best checkpoint; or a
        checkpoint directory) whose name and shape match (``train.init_from``: fine-tune ATD from a
        trained baseline). Returns ``{"copied", "new"}`` key lists; ConfigError when a shared name has
        another shape or nothing fits (another model size or feature file)."""
        ck = read_checkpoint(resolve_checkpoint(source))
        own = self.model.state_dict()
        wrong = [k for k, v in ck.weights.items() if k in own and own[k].shape != v.shape]
        if wrong:
            k = wrong[0]
            raise ConfigError(
                f"config key train.init_from: {ck.path}: tensor {k} has shape {tuple(ck.weights[k].shape)}, "
                f"the model's is {tuple(own[k].shape)} (another model size or feature file)"
            )
        copied = [k for k in ck.weights if k in own]
        if not copied:
            raise ConfigError(f"config key train.init_from: {ck.path}: no tensor of it belongs to this model")
        self.model.load_state_dict({k: ck.weights[k] for k in copied}, strict=False)
        new = [k for k in own if k not in ck.weights]
        if self.rank == 0 and self.progress:
            print(
                f"textdreamer: initialised {len(copied)} of {len(own)} tensors from {ck.path} ({len(new)} new)",
                file=sys.stderr,
            )
        return {"copied": copied, "new": new}

    def _prepare_dir(self, resume: bool) -> None:
        run_file = self.out / RUN_FILE
        if run_file.is_file():
            if not resume:
                raise ConfigError(
                    f"{self.out}: run directory already holds a run: pass --resume or choose another --out"
                )
            old, new = read_json(run_file), self._run_record()
            old["config"]["policy"] = stored_policy(old["config"].get("policy", {}))  # keys the run predates
            old["config"]["train"] = {**dataclasses.asdict(TrainConfig()), **old["config"].get("train", {})}
            # a run resumes wherever its inputs now lie: the brains are compared by digest (recorded
            # since this key existed), the cache and the run it started from do not shape the model
            same = ("iterations", "device", "init_from", "brain_cache", *self.pc.inert_keys())
            if old.get("brains") and old["brains"] == new["brains"]:
                same += ("state_brain", "imagination_brain")
            changed = [
                f"{sec}.{k}"
                for sec in ("policy", "train")
                for k in new["config"][sec]
                if k not in same and old["config"].get(sec, {}).get(k) != new["config"][sec][k]
            ]
            changed += [k for k in ("dataset", "feature_dim") if old.get(k) != new[k]]
            if changed:
                raise ConfigError(
                    f"{run_file}: the run was started with other settings ({', '.join(changed)}); "
                    "resume with the same ones (train.iterations and train.device may change; the brains, their cache and "
                    "train.init_from may have moved)"
                )
        distributed.barrier()  # every rank has checked the directory before rank 0 writes to it
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(run_file, self._run_record(), indent=1)
            if self.brains is not None and self.pc.brain_serve != "oracle":
                carry_brains(self.pc, self.out)  # the run directory loads wherever its brains go

    # ---- main loop -------------------------------------------------------------------------------
    def run(self, resume: bool = False) -> dict:
        """Train; returns ``{"iteration", "best", "last_val"}``."""
        from torch.utils.tensorboard import SummaryWriter

        self._prepare_dir(resume)
        resumed = resume and self._resume()
        if not resumed and self.tc.init_from:
            self.init_weights(self.tc.init_from)
        # fixed order: identical tokens on resume (and from the pipeline's encoding ahead)
        self.texts.add(instruction_items(self.train_eps, self.val_eps), progress=self.progress)
        writer = SummaryWriter(str(self.out / "tb"), purge_step=self.iteration + 1) if self.rank == 0 else None
        done_eps = 0

        def step() -> dict[str, float]:
            nonlocal done_eps
            batch = [self.train_eps[i] for i in self.sampler.next(self.tc.batch_size)]
            done_eps += len(batch)
            return self.train_step(batch)

        def extra(elapsed: float) -> dict:
            out = {"episodes_per_s": done_eps / max(elapsed, 1e-9)}
            if self.brains is not None and self.brains.caches:
                out |= {f"cache_hit_rate_{k}": v["hit_rate"] for k, v in self.brains.stats().items()}
            return out

        def evaluate() -> dict[str, dict]:
            self.last_val = self.validate()
            return self.last_val

        try:
            self.loop.run(
                step,
                evaluate,
                lambda new_best: self.save(new_best),
                extra=extra,
                postfix=self._postfix,
                sinks=[lambda rec: self._tb(writer, rec)] if writer else (),
                resumed=resumed,
            )
        finally:
            if writer is not None:
                writer.close()
            if self.brains is not None:
                self.brains.close()
        return {"iteration": self.iteration, "best": self.best, "last_val": self.last_val}

    def _postfix(self, rec: dict) -> dict:
        out = {"loss": f"{rec['total']:.3f}"} if "total" in rec else {}
        v = self.last_val.get(self.best_split)
        if v:
            out |= {"SR": f"{v['SR']:.1f}", "SPL": f"{v['SPL']:.1f}"}
        return out

    @staticmethod
    def _tb(writer, rec: dict) -> None:
        group = "train" if rec["event"] == "train" else f"val_{rec['split']}"
        for k, v in rec.items():
            if k != "iteration" and isinstance(v, (int, float)) and not isinstance(v, bool):
                writer.add_scalar(f"{group}/{k}", v, rec["iteration"])
