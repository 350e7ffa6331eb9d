"""The ``audit`` subcommands, one module each.

Each module defines ``add_arguments(parser)`` and ``run(args) -> int`` and keeps
heavy imports inside ``run`` so that building the parser stays instant.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CommandInfo:
    module: str
    summary: str
    needs_tensorflow: bool = True


COMMANDS: dict[str, CommandInfo] = {
    "train": CommandInfo("audit.commands.train", "Train a classifier with a named recipe."),
    "run": CommandInfo("audit.commands.run", "Audit a classifier and write results.json."),
    "gate": CommandInfo("audit.commands.gate", "Check results.json against threshold rules.",
                        needs_tensorflow=False),
}
