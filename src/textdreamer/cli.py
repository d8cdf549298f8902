"""The ``textdreamer`` entry point. Each area registers its subcommands from its module in ``commands``.

Errors derived from TextdreamerError print one line to stderr and exit with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .errors import TextdreamerError

# Modules that define ``register(subparsers)``; each owns its subcommands.
COMMAND_MODULES = (
    "textdreamer.commands.data",  # data check, data featurize
    "textdreamer.commands.eval",  # score
    "textdreamer.commands.agents",  # eval (reference agents and trained policies)
    "textdreamer.commands.world",  # world generate
    "textdreamer.commands.viz",  # plot house, plot episode
    "textdreamer.commands.policy",  # policy train
    "textdreamer.commands.explain",  # explain
    "textdreamer.commands.view",  # view (HTML episode viewer)
    "textdreamer.commands.brains",  # lm pretrain, labels collect, brain train, brain explain
    "textdreamer.pipeline",  # run
    "textdreamer.ablate",  # ablate
)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own convention too)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="textdreamer", description="Adaptive Text Dreamer for VLN: data, env, brains, policy, evaluation."
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    args = build_parser().parse_args(argv)
    try:
        rc = args.func(args)
    except TextdreamerError as e:
        print(f"textdreamer: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("textdreamer: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
