"""The graph policy agent: one object owning the policy, its ATD injection, the frozen brains and the
instruction encoder, built by :meth:`PolicyAgent.build` for training and for loading, and an
:class:`~textdreamer.agents.base.Agent` (``textdreamer eval --agent RUN_DIR``).

``load_policy_agent(path, root)`` accepts a run directory (its best checkpoint, else its last) or a
checkpoint directory. The checkpoint's ``meta.json`` names the policy config, the feature file and
the widths; the features are looked up by name in the evaluation root (``--features`` style).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from ..checkpoint import is_checkpoint, load_weights, read_meta, read_pointer, seed_everything
from ..data.annotations import Episode
from ..data.features import FeatureFile
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError
from ..policy.atd import make_injection
from ..policy.instruction import InstructionCache, instruction_cache, make_instruction_encoder
from ..policy.model import GraphPolicy
from ..policy_config import PolicyConfig
from .base import Agent, Trajectory
from .brain_source import BrainSource
from .rollout import rollout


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
    """A checkpoint directory from a run directory (best, else last) or a checkpoint directory."""
    path = Path(path)
    if is_checkpoint(path):
        return path
    pointer = read_pointer(path)
    for key in ("best", "last"):
        rel = pointer.get(key)
        if rel and is_checkpoint(path / rel):
            return path / rel
    raise ConfigError(f"{path}: not a checkpoint and not a run directory with checkpoints (checkpoints.json)")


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
        policy's initial weights (after the brains: building them draws from torch's RNG).
        """
        encoder = encoder or make_instruction_encoder(cfg.text_encoder, cfg.text_max_len, cfg)
        texts = instruction_cache(encoder, root.work)
        brains = BrainSource(cfg, root, features) if cfg.brains != "none" else None
        seed_everything(seed)
        model = GraphPolicy(cfg, features.dim, texts.dim, injection=make_injection(cfg, brains.dim if brains else None))
        return cls(model, cfg, features, texts, name=name, brains=brains)

    def decode(self, env, episodes: Sequence[Episode], device: str | torch.device = "cpu") -> dict[str, Trajectory]:
        """Greedy trajectories of one batch (:func:`decode_batch`); the model in its current mode."""
        return decode_batch(self.model, env, episodes, self.texts, self.cfg, self.brains, device=device)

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
    meta = read_meta(ckpt)
    try:
        cfg = PolicyConfig(**meta["policy"])
    except TypeError as e:
        raise DataError(ckpt / "meta.json", "policy", f"does not match this version's PolicyConfig ({e})") from None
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
    load_weights(ckpt, agent.model)
    agent.model.eval()
    return agent
