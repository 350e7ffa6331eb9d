"""What a check is, and where checks are registered: the plug-in API.

A module of :mod:`audit.checks` (or a plug-in's) imports this module only: it declares one
:class:`Check` and ends with ``register(Check(...))``. Finding and importing the check
modules is :mod:`audit.core.registry`'s job; this module imports nothing of the tool, so
no check depends on the loader that imports it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol


class Accumulator(Protocol):
    """A streaming check's mergeable counts (``Check.stream(plan)`` returns one)."""

    def add(self, batch: Any) -> None: ...

    def merge(self, other: Any) -> None: ...


# The shapes of a check's callbacks ("Context" is defined below; these are annotations).
StreamFactory = Callable[[Any], Accumulator]  # plan -> accumulator
Compute = Callable[[Any, "Context"], "dict | None"]  # (accumulator or None, ctx) -> section
TableCompute = Callable[[Any, "Context"], "dict | None"]  # (item-table frame, ctx) -> section
Flags = Callable[[dict], list]  # results -> [audit.core.text.flag(...)]
Findings = Callable[[dict, Callable[..., None]], None]  # (results, add(text, section, level))
Summary = Callable[[dict], list]  # results -> [(label, text)] for the terminal
ReportContext = Callable[[dict, Callable[[str], "str | None"]], "dict | None"]
Lead = Callable[[dict], str]  # results -> one sentence
Missing = Callable[[dict, str], "str | None"]  # (metric namespace, path) -> why no value


@dataclass(frozen=True)
class Check:
    """One section of ``results["checks"]``, declared once.

    Attributes
    ----------
    section : str
        Its key in ``results["checks"]`` (and the first segment of its metric paths).
    title : str
        The report's heading and navigation label ("" for a section shown inside
        another one's partial).
    order : int
        Position in results.json, the report and the summary (lower first): display
        order only; what a check computes from is ``needs``.
    needs : tuple of str
        Sections whose results ``compute`` reads from ``ctx.done``: computed first,
        whatever their ``order``.
    labelled : bool
        Needs labelled items: null in a label-free audit.
    absent : str
        Why the section is null when it did not run (what a skipped gate rule says).
    metrics : tuple
        Catalogue entries, :class:`audit.core.metrics.Metric`, for paths in this section.
    stream : callable, optional
        ``stream(plan) -> accumulator``: the mergeable counts of the evaluation stream;
        the accumulator has ``add(batch)``, ``merge(other)`` and, for checks that read
        OOD items too, ``add_ood(batch)``.
    compute : callable, optional
        ``compute(accumulator or None, ctx) -> dict | None``: the section from its
        counts (or, without ``stream``, from ``ctx.done``, the sections computed before).
        Checks without ``compute`` are filled in after the stream by the pipeline.
    table : callable, optional
        ``table(frame, ctx) -> dict | None``: a *whole-table* check, computed after the
        stream from the item table (a pandas frame of every row, the columns named in
        ``table_columns`` with ``id``, ``split``, ``true`` and ``pred``) and ``ctx.done``
        (the sections computed before it). The third kind beside ``stream`` (mergeable
        counts) and a ``compute`` of ``ctx.done`` alone (derived): each is added in its
        own module only.
    table_columns : tuple of str, or callable
        The item-table columns ``table`` reads besides the four always read (``prop.*``:
        every column of that prefix); ``table_columns(ctx)`` when they depend on the audit
        (drift reads the features only against a reference).
    flags, findings, summary : callable, optional
        ``flags(results) -> [flag]``; ``findings(results, add)``; ``summary(results)
        -> [(label, text)]``: what the verdict, the key findings and the terminal say.
    missing : callable, optional
        ``missing(space, path) -> str | None``: why the metric at ``path`` of this
        section has no value in this audit (``space``: the gate's metric namespace), for a
        skipped rule's message; None falls back to "undefined in this audit".
    flag_rank : int
        Where its flags stand in the verdict's list (lower first: what inflates every
        number, leakage, comes before the rest).
    partial : str, optional
        The report template under ``reports/templates/checks/``.
    context : callable, optional
        ``context(results, asset) -> dict``: the partial's data, plain strings and
        data URIs.
    lead : str or callable
        One sentence on what the section means for a sorting line (opens the partial);
        ``lead(results) -> str`` when it quotes the results.
    hidden_when_absent : bool
        No report section at all (nor a navigation entry) when the check did not run.
    schema : dict, optional
        The section's JSON Schema (:func:`audit.core.results.fragment`), composed into
        results.json's schema.
    required : bool
        Present in every results.json since 1.0 (null when it did not run).
    requirements : dict
        The regulatory requirements (``reports.findings.REQUIREMENTS`` keys) this section
        gives evidence for: ``"rules"`` (gate rules on its metrics), ``"flags"`` (its
        verdict flags; the report links its section) or ``"both"``.
    """

    section: str
    title: str
    order: int
    needs: tuple[str, ...] = ()
    labelled: bool = True
    absent: str = ""
    metrics: tuple = ()
    stream: StreamFactory | None = None
    compute: Compute | None = None
    table: TableCompute | None = None
    table_columns: tuple[str, ...] | Callable[[Context], tuple[str, ...]] = ()
    flags: Flags | None = None
    missing: Missing | None = None
    flag_rank: int = 100
    findings: Findings | None = None
    summary: Summary | None = None
    partial: str | None = None
    context: ReportContext | None = None
    lead: str | Lead = ""
    hidden_when_absent: bool = False
    schema: dict | None = None
    required: bool = False
    requirements: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


_REGISTRY: dict[str, Check] = {}
_GENERATION = [0]  # bumped on every registration: what readers cache against


def register(check: Check) -> Check:
    """Add ``check`` (a module of :mod:`audit.checks` calls this once, at import; the
    registry's :func:`audit.core.registry.checks` lists it)."""
    if check.section in _REGISTRY and _REGISTRY[check.section] != check:
        raise ValueError(f"check {check.section!r} is registered twice")
    _REGISTRY[check.section] = check
    _GENERATION[0] += 1
    return check


@dataclass
class Context:
    """What a check's ``compute`` reads besides its own counts."""

    config: Any  # audit.config.Config
    classes: list[str]
    baseline: dict | None = None  # the --baseline audit's checks
    train_counts: dict[str, int] | None = None
    done: dict[str, Any] = field(default_factory=dict)  # sections computed so far
    #: What the pipeline fixed before the stream that a whole-table check reads:
    #: ``reference`` (audit.reference.ReferenceSample of [drift] reference, or None) and
    #: ``ood_rule`` (the OOD review rule, or None).
    inputs: dict[str, Any] = field(default_factory=dict)


def fragment(module_file: str, section: str) -> dict:
    """A check's schema fragment: ``schema/<section>.json`` beside its module."""
    return json.loads((Path(module_file).parent / "schema" / f"{section}.json")
                      .read_text(encoding="utf-8"))
