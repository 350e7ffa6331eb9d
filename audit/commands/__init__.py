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


COMMANDS: dict[str, CommandInfo] = {
    "train": CommandInfo("audit.commands.train", "Train a classifier with a named recipe."),
    "run": CommandInfo("audit.commands.run", "Audit a classifier and write results.json."),
    "sim": CommandInfo("audit.commands.sim", "Replay an audit on the simulated arm."),
    "report": CommandInfo("audit.commands.report", "Render results.json as an HTML report."),
    "gate": CommandInfo("audit.commands.gate", "Check results.json against threshold rules."),
    "compare": CommandInfo("audit.commands.compare", "Compare two audits, flag regressions."),
    "shift": CommandInfo("audit.commands.shift", "Write the synthetic background-shift test "
                         "set of a model's held-out items."),
    "export": CommandInfo("audit.commands.export", "Export a model as a TFLite/LiteRT "
                          "flatbuffer (float32 or int8) or an ONNX graph."),
    "log": CommandInfo("audit.commands.log", "Log a finished audit to MLflow (again)."),
    "archive": CommandInfo("audit.commands.archive", "List, show, verify, approve or revoke "
                           "archived audits."),
    "serve": CommandInfo("audit.commands.serve", "Browse an archive (or one audit) in the "
                         "reviewer's workbench: every number opens onto its items."),
    "attest": CommandInfo("audit.commands.attest", "Sign an audit's attestation, or verify "
                          "that a model file was audited (and passed)."),
}
