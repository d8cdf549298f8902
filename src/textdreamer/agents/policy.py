"""The graph policy agent: one object owning the policy, its ATD injection, the frozen brains and the
instruction encoder, built by :meth:`PolicyAgent.build` for training and for loading, and an
:class:`~textdreamer.agents.base.Agent` (``textdreamer eval --agent RUN_DIR``).

``load_policy_agent(path, root)`` accepts a run directory (its best checkpoint, else its last) or a
checkpoint directory. The checkpoint's ``meta.json`` names the policy config, the feature file and
the widths; the features are looked up by name in the evaluation root (``--features`` style).

:meth:`PolicyAgent.save_pretrained` writes a checkpoint directory that also holds what the policy's
config only points to, so that it loads anywhere (``from_pretrained``, ``--agent DIR``)::

    meta.json, model.safetensors     the policy checkpoint; meta "pretrained": {config key: path in DIR}
    brains/{kind}/                   each frozen brain's state.json and best weights (+ cache.h5 with cache=True)
    lm/{fingerprint}/                the LM the brains sit on (also the instruction encoder's for text_encoder=lm)
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import torch

from ..brains.trained import STATE, lm_path
from ..checkpoint import (
    is_checkpoint,
    load_into,
    read_checkpoint,
    read_meta,
    read_pointer,
    seed_everything,
    write_checkpoint,
)
from ..data.annotations import Episode
from ..data.features import FeatureFile
from ..data.jsonio import read_json, write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError, TextdreamerError
from ..policy.atd import make_injection
from ..policy.instruction import InstructionCache, instruction_cache, make_instruction_encoder
from ..policy.model import GraphPolicy
from ..policy_config import PolicyConfig
from .base import Agent, Trajectory
from .brain_source import BrainSource, best_weights, brain_dirs, with_carried_brains
from .rollout import rollout

PRETRAINED = "pretrained"  # meta.json key of a save_pretrained directory: {policy config key: path inside it}


def decode_batch(
    model: GraphPolicy,
    env,
    episodes: Sequence[Episode],
    texts: InstructionCache,
    cfg: PolicyConfig,
    brains=None,
    device: str | torch.device = "cpu",
) -> dict[str, Trajectory]:
    """Greedy (argmax) trajectories of one batch, STOP-at-best as ``cfg.stop_at_best``; ``brains``: the
    :class:`~textdreamer.agents.brain_source.BrainSource` of an ATD policy; ``device``: the model's."""
    with torch.no_grad():
        res = rollout(
            model,
            env,
            list(episodes),
            texts,
            "argmax",
            cfg.max_steps,
            stop_at_best=cfg.stop_at_best,
            step_tokens=brains,
            device=device,
        )
    return res.trajectories


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory from a run directory (best, else last) or a checkpoint directory.

    The checkpoint the pointer names is returned even when it is missing or damaged: loading it then
    fails with a one-line DataError naming the file (evaluating another checkpoint would mislead)."""
    path = Path(path)
    if is_checkpoint(path):
        return path
    pointer = read_pointer(path)
    for key in ("best", "last"):
        if pointer.get(key):
            return path / pointer[key]
    raise ConfigError(f"{path}: not a checkpoint and not a run directory with checkpoints (checkpoints.json)")


def init_source(run: str | Path) -> tuple[str, int | None] | None:
    """(``train.init_from``, the iteration of the checkpoint it names) of a policy run that started from
    another (None when it did not, or has no run.json); the iteration is None when the source moved or
    is damaged."""
    run_file = Path(run) / "run.json"
    src = read_json(run_file).get("config", {}).get("train", {}).get("init_from") if run_file.is_file() else None
    if not src:
        return None
    try:
        return src, int(read_meta(resolve_checkpoint(src))["iteration"])
    except (TextdreamerError, KeyError, TypeError, ValueError):
        return src, None


class PolicyAgent(Agent):
    """A :class:`GraphPolicy` (its ATD injection inside), the frozen brains serving it (``brains``: a
    :class:`~textdreamer.agents.brain_source.BrainSource`, None for the baseline) and the instruction
    cache (``texts``: encoder + store). As an Agent it decodes greedily; the env has no move limit (the
    policy counts decisions itself, ``policy.max_steps``)."""

    max_steps = None

    def __init__(
        self,
        model: GraphPolicy,
        cfg: PolicyConfig,
        features: FeatureFile,
        texts: InstructionCache,
        name: str = "policy",
        brains=None,
    ):
        self.model, self.cfg, self.features, self.texts, self.name = model, cfg, features, texts, name
        self.brains = brains

    @classmethod
    def build(
        cls, cfg: PolicyConfig, root: DatasetRoot, features: FeatureFile, encoder=None, seed: int = 0, name="policy"
    ) -> PolicyAgent:
        """A freshly initialised agent on ``root`` and its (preloaded) ``features``.

        The instruction encoder (``encoder``, default the one ``cfg.text_encoder`` names) caches in
        ``root.work``; the brains of ``cfg.brains`` load frozen; then ``seed_everything(seed)`` and the
        policy's initial weights (after the brains: building them draws from torch's RNG). The injection
        is built on a forked RNG and initialised after the rest (GraphPolicy registers it last), so an
        ATD policy of a seed has the baseline's initial weights of that seed, and, its MCA output being
        zero, the baseline's first decisions: the rows of an ablation differ by the injection alone.
        """
        encoder = encoder or make_instruction_encoder(cfg.text_encoder, cfg.text_max_len, cfg)
        texts = instruction_cache(encoder, root.work)
        brains = BrainSource(cfg, root, features) if cfg.brains != "none" else None
        seed_everything(seed)
        with torch.random.fork_rng(devices=[]):  # the injection's draws leave the policy's stream alone
            injection = make_injection(cfg, brains.dim if brains else None)
        model = GraphPolicy(cfg, features.dim, texts.dim, injection=injection)
        return cls(model, cfg, features, texts, name=name, brains=brains)

    def decode(self, env, episodes: Sequence[Episode], device: str | torch.device = "cpu") -> dict[str, Trajectory]:
        """Greedy trajectories of one batch (:func:`decode_batch`); the model in its current mode."""
        return decode_batch(self.model, env, episodes, self.texts, self.cfg, self.brains, device=device)

    def save_pretrained(self, path: str | Path, cache: bool = False, **meta) -> Path:
        """Write the agent to ``path`` with its brains' weights and LM inside (layout: module docstring).

        ``cache``: copy the brains' embedding caches too (else their states are encoded on demand);
        ``meta``: extra ``meta.json`` entries. The directory is assembled aside and renamed into place.
        """
        path = Path(path)
        stage = path.with_name(f".{path.name}.stage-{uuid.uuid4().hex[:8]}")
        inside = {"state_brain": "", "imagination_brain": "", "brain_cache": "", "lm": ""}
        copies: list[tuple[Path, str]] = []  # (source, destination inside the directory)
        states: dict[str, dict] = {}  # brains/{kind}/state.json, the LM path made relative to it
        for kind, src in brain_dirs(self.cfg).items():
            src, (st, best) = Path(src), best_weights(src)
            lm, inside[f"{kind}_brain"] = f"lm/{st['lm_fingerprint']}", f"brains/{kind}"
            states[inside[f"{kind}_brain"]] = {**st, "lm": os.path.relpath(lm, inside[f"{kind}_brain"])}
            copies += [(lm_path(src, st), lm), (src / best, f"brains/{kind}/{best}")]
            if cache and not self.cfg.brain_cache and (src / "cache.h5").is_file():
                copies.append((src / "cache.h5", f"brains/{kind}/cache.h5"))
        if cache and self.cfg.brain_cache and Path(self.cfg.brain_cache).is_file():
            inside["brain_cache"] = "brains/cache.h5"
            copies.append((Path(self.cfg.brain_cache), inside["brain_cache"]))
        if self.cfg.text_encoder == "lm":
            inside["lm"] = "lm/text" if self.cfg.lm else next(c[1] for c in copies if c[1].startswith("lm/"))
            if self.cfg.lm:
                copies.append((Path(self.cfg.lm), inside["lm"]))
        info = {
            "policy": dataclasses.asdict(self.cfg),
            "feat_dim": self.features.dim,
            "text_dim": self.texts.dim,
            "features": self.features.name,
            "feature_file": self.features.path.name,
            "brain_dim": self.brains.dim if self.brains else None,
            **meta,
            PRETRAINED: inside,
        }
        write_checkpoint(stage, self.model, info)
        try:
            for src, rel in copies:
                dst = stage / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                if src.is_dir():
                    shutil.copytree(src, dst, dirs_exist_ok=True)
                else:
                    shutil.copy2(src, dst)
            for rel, st in states.items():
                write_json_atomic(stage / rel / STATE, st, indent=1)
            if path.exists():
                shutil.rmtree(path)
            os.replace(stage, path)
        finally:
            if stage.exists():
                shutil.rmtree(stage, ignore_errors=True)
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, root: DatasetRoot | str | Path, **kw) -> PolicyAgent:
        """The agent of a :meth:`save_pretrained` directory (or of any run/checkpoint directory) on ``root``."""
        return load_policy_agent(path, root, **kw)

    def check_episodes(self, episodes: Sequence[Episode]) -> None:
        """Encode (or read from the store) every instruction once, before the first batch."""
        self.texts.add([(ep.instr_id, ep.instruction) for ep in episodes])

    def rollout(self, env, episodes: Sequence[Episode]) -> dict[str, Trajectory]:
        self.model.eval()
        return self.decode(env, episodes)


def load_policy_agent(
    path: str | Path, root: DatasetRoot | str | Path, seed: int = 0, features: str | None = None, encoder=None, **_
) -> PolicyAgent:
    """Rebuild the policy of a run/checkpoint directory on ``root``'s features.

    Args:
        features: feature file name or path (default: the one the checkpoint was trained on).
        encoder: an instruction encoder to use instead of the one ``meta.json`` names.
    A missing feature file or one whose width differs from the checkpoint's is a one-line error.
    """
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    ckpt = resolve_checkpoint(path)
    ck = read_checkpoint(ckpt)  # every file checked before the features load
    meta = ck.meta
    for key in ("policy", "feat_dim", "text_dim"):
        if key not in meta:
            raise DataError(ckpt / "meta.json", key, "missing")
        if key != "policy" and (isinstance(meta[key], bool) or not isinstance(meta[key], int)):
            raise DataError(ckpt / "meta.json", key, f"expected an integer, got {meta[key]!r}"[:200])
    try:
        cfg = PolicyConfig.from_stored(meta["policy"])  # a key the run predates keeps the run's old form
    except (TypeError, AttributeError) as e:
        raise DataError(ckpt / "meta.json", "policy", f"does not match this version's PolicyConfig ({e})") from None
    if PRETRAINED in meta:  # a save_pretrained directory: brains, caches and LM inside it
        cfg = dataclasses.replace(cfg, **{k: str(ckpt / v) if v else "" for k, v in meta[PRETRAINED].items()})
    elif ckpt.parent.name == "ckpt":  # a run's checkpoint: the run's copies where its brains moved
        cfg = with_carried_brains(cfg, ckpt.parent.parent)
    ff = FeatureFile(root.feature_file(features or meta.get("features")))
    if ff.dim != int(meta["feat_dim"]):
        raise ConfigError(
            f"{ff.path}: features have dimension {ff.dim} but the checkpoint {ckpt} was trained "
            f"on dimension {meta['feat_dim']} ({meta.get('features')})"
        )
    ff.preload()
    enc = encoder or make_instruction_encoder(cfg.text_encoder, cfg.text_max_len, cfg)
    if enc.dim != int(meta["text_dim"]):
        raise ConfigError(f"{ckpt}: instruction encoder width {enc.dim} != checkpoint text_dim {meta['text_dim']}")
    agent = PolicyAgent.build(cfg, root, ff, enc, seed=seed, name=f"policy {Path(path).name}")
    load_into(agent.model, ck)
    agent.model.eval()
    return agent
