"""The frozen brains as a per-step token source for the policy (stage 2).

:class:`BrainSource` is the rollout's ``step_tokens`` callback: for the active observations of a step
it returns :class:`~textdreamer.policy.atd.BrainTokens` (State E_t and/or Imagine E_t). The brains
are loaded from their training directories (``brain train --out``), frozen, in eval mode, and never
receive gradients: their states are served

* ``cache`` (default): from the HDF5 :class:`~textdreamer.brains.cache.EmbeddingCache` (a reader; a
  key missing from the file is encoded once and kept in memory; with ``policy.brain_tokens`` = P the
  entries are stored pooled into P segments, ``policy.cache_pool``), or
* ``recompute``: by running ``brain.encode`` at every step, as NavGPT-2 runs its LLM (for the
  step-cost benchmark), or
* ``oracle``: not at all: :class:`~textdreamer.agents.oracle_source.OracleSource` serves the brains'
  LM encoding of the true label texts instead (the upper bound of what SGCA + MCA can inject).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import torch

from ..brains.backbone import lm_width
from ..brains.cache import EmbeddingCache, Query
from ..brains.inputs import Observer, Sample
from ..brains.trained import STATE, lm_path, load_brain
from ..checkpoint import MODEL_FILE
from ..data.features import FeatureFile
from ..data.jsonio import read_json, write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError
from ..policy.atd import BrainTokens
from ..policy_config import SERVE_MODES
from .oracle_source import OracleSource
from .rollout import TEXT_ID


def brain_dirs(cfg) -> dict[str, str]:
    """{kind: brain directory} of the brains ``policy.brains`` uses (``cfg`` a PolicyConfig)."""
    kinds = {"none": (), "state": ("state",), "imagination": ("imagination",), "both": ("state", "imagination")}
    if cfg.brains not in kinds:
        raise ConfigError(f"config key policy.brains: expected one of {', '.join(kinds)}, got {cfg.brains!r}")
    out = {}
    for kind in kinds[cfg.brains]:
        path = getattr(cfg, f"{kind}_brain")
        if not path:
            raise ConfigError(
                f"config key policy.{kind}_brain: policy.brains={cfg.brains} needs the trained "
                f"{kind} brain's directory (brain train --out)"
            )
        if not (Path(path) / "state.json").is_file():
            raise ConfigError(
                f"config key policy.{kind}_brain: {path} is not a trained brain directory (no state.json)"
            )
        out[kind] = path
    return out


CARRIED = "brains"  # a policy run directory's copies of its brains (written by policy train)


def best_weights(brain_dir: str | Path) -> tuple[dict, Path]:
    """(``state.json`` of a trained brain, its best weights relative to ``brain_dir``: the checkpoint
    directory ``ckpt/best_N`` or, in directories written before, the flat weights file)."""
    st = read_json(Path(brain_dir) / STATE)
    best = Path(st["best"]["file"])
    return st, best.parent if best.name == MODEL_FILE else best


def carry_brains(cfg, run_dir: Path) -> None:
    """Copy the brains ``policy.brains`` uses into ``run_dir/brains/{kind}``: their best weights and
    ``state.json`` with the LM path made absolute (the LM and the cache stay where they are)."""
    for kind, src in brain_dirs(cfg).items():
        dst = Path(run_dir) / CARRIED / kind
        st, best = best_weights(src)
        if (dst / STATE).is_file() and read_json(dst / STATE)["best"]["digest"] == st["best"]["digest"]:
            continue
        stage = dst.with_name(f".{kind}.stage")
        shutil.rmtree(stage, ignore_errors=True)
        (stage / best).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if (Path(src) / best).is_dir() else shutil.copy2)(Path(src) / best, stage / best)
        write_json_atomic(stage / STATE, {**st, "lm": str(lm_path(src, st))}, indent=1)
        shutil.rmtree(dst, ignore_errors=True)
        stage.rename(dst)


def with_carried_brains(cfg, run_dir: Path, missing_only: bool = False):
    """``cfg`` (a PolicyConfig) with each brain directory that no longer holds the run's brain (gone, or
    other best weights; ``missing_only``: gone) replaced by the run's copy in ``run_dir/brains/{kind}``;
    unchanged without copies. Loading a checkpoint trusts its copies over what now lies at the recorded
    paths; a resume names its brains itself, and other brains there are refused by digest."""
    swap = {}
    for kind in ("state", "imagination"):
        copy = Path(run_dir) / CARRIED / kind
        if cfg.brains not in (kind, "both") or not (copy / STATE).is_file():
            continue
        named = Path(getattr(cfg, f"{kind}_brain") or copy)
        digest = read_json(copy / STATE)["best"]["digest"]
        if not (named / STATE).is_file() or (
            not missing_only and read_json(named / STATE).get("best", {}).get("digest") != digest
        ):
            swap[f"{kind}_brain"] = str(copy)
    return dataclasses.replace(cfg, **swap) if swap else cfg


class BrainSource:
    """Brain states for the policy. ``__call__(observations)`` -> (BrainTokens, None).

    Args:
        cfg: PolicyConfig (``brains``, ``state_brain``, ``imagination_brain``, ``brain_cache``, ``brain_serve``).
        root: the dataset root the episodes run on; features: its (preloaded) view features, the
            brains' visual input (their width must be the brains' training width).
    """

    def __init__(self, cfg, root: DatasetRoot, features: FeatureFile):
        if cfg.brain_serve not in SERVE_MODES:
            raise ConfigError(
                f"config key policy.brain_serve: expected one of {', '.join(SERVE_MODES)}, got {cfg.brain_serve!r}"
            )
        self.serve, self.rows = cfg.brain_serve, cfg.brain_rows
        self.brains, self.caches = {}, {}
        self.oracle = None
        if self.serve == "oracle":
            self.observer = Observer(root, features)
            self.oracle = OracleSource(brain_dirs(cfg), root)
            self.dim = self.oracle.dim
            return
        loaded = {kind: load_brain(path) for kind, path in brain_dirs(cfg).items()}
        self.observer = Observer(root, features, view_captions=any(b.cfg.view_captions for b, _ in loaded.values()))
        for kind, path in brain_dirs(cfg).items():
            brain, meta = loaded[kind]
            if int(meta["feature_dim"]) != features.dim:
                raise ConfigError(
                    f"{features.path}: features have dimension {features.dim} but the {kind} brain "
                    f"{path} was trained on dimension {meta['feature_dim']}"
                )
            for p in brain.parameters():
                p.requires_grad_(False)
            self.brains[kind] = brain.eval()
            if self.serve == "cache":
                cache_file = cfg.brain_cache or str(Path(path) / "cache.h5")
                self.caches[kind] = EmbeddingCache(cache_file, brain, self.observer, mode="r", pool=cfg.cache_pool)
        dims = {lm_width(b.lm) for b in self.brains.values()}
        if len(dims) > 1:
            raise ConfigError("policy.state_brain and policy.imagination_brain sit on LMs of different widths")
        self.dim = dims.pop() if dims else 0

    def queries(self, observations) -> list:
        return [
            Query(o.episode.extra.get(TEXT_ID, o.instr_id), o.instruction, o.scan, o.viewpoint, o.heading)
            for o in observations
        ]

    @torch.no_grad()
    def _states(self, kind: str, queries: list) -> tuple[torch.Tensor, torch.Tensor]:
        """E_t of one brain: hidden [B, m, d_lm] float, mask [B, m] bool (``policy.brain_rows=queries``:
        the first num_queries rows, the Q-Former query positions)."""
        if self.serve == "cache":
            hidden, mask = self.caches[kind].get_batch(queries)
        else:
            inp = self.observer.batch([Sample(q.instruction, q.scan, q.viewpoint, q.heading) for q in queries])
            hidden, mask = self.brains[kind].encode(inp)
        if self.rows == "queries":
            n = self.brains[kind].num_queries
            hidden, mask = hidden[:, :n], mask[:, :n]
        return hidden.float(), mask.bool()

    def __call__(self, observations) -> tuple[BrainTokens, None]:
        if self.oracle is not None:
            return self.oracle(observations)
        qs = self.queries(observations)
        out = BrainTokens()
        if "state" in self.brains:
            out.state, out.state_mask = self._states("state", qs)
        if "imagination" in self.brains:
            out.imagine, out.imagine_mask = self._states("imagination", qs)
        return out, None

    def generate(self, observations) -> dict[str, list[str]]:
        """The brains' generated texts for ``observations`` ({kind: B strings}; explain and plots); the
        label texts when served as oracle."""
        if self.oracle is not None:
            return self.oracle.texts(observations)
        inp = self.observer.batch([Sample(o.instruction, o.scan, o.viewpoint, o.heading) for o in observations])
        return {kind: brain.generate(inp) for kind, brain in self.brains.items()}

    def stats(self) -> dict:
        """Cache hits and misses per brain since the start (hit rate in [0, 1])."""
        out = {}
        for kind, c in self.caches.items():
            n = c.hits + c.misses
            out[kind] = {"hits": c.hits, "misses": c.misses, "hit_rate": c.hits / n if n else None}
        return out

    def close(self) -> None:
        for c in self.caches.values():
            c.close()
