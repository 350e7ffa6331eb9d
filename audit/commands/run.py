"""``audit run``: audit a classifier and write OUT/results.json."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from audit.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="audit.toml (default: ./audit.toml if present, else the "
                   "embedded default)")
    p.add_argument("--model", dest="model_path", help="model file: .keras, legacy .h5, or a "
                   ".tflite flatbuffer or .onnx graph with its sidecar (from `audit export`, or "
                   "written by hand for ONNX)")
    p.add_argument("--recipe", help="train a model with this recipe on --data first")
    p.add_argument("--deployed", help="the deployed artifact of --model (e.g. an int8 .tflite "
                   "from `audit export`): scored on the same items, agreement and per-class "
                   "recall drop reported")
    p.add_argument("--data", help="evaluation folder, one sub-folder per class")
    p.add_argument("--manifest", help="evaluation items listed in a CSV, JSON Lines or Parquet "
                   "table instead: a path column, optional label and id, any other column is "
                   "item metadata (for [fairness] groups)")
    p.add_argument("--ood", help="folder of materials the model never saw")
    p.add_argument("--baseline", help="results.json to normalise corruption errors (CE)")
    p.add_argument("--reference", help="an earlier audit's results.json (or its folder), or a "
                   "folder of images (e.g. the training folder), to test the audited items for "
                   "drift against (needs no labels)")
    p.add_argument("--out", default="audit-out", help="output folder (default: audit-out)")
    p.add_argument("--seed", type=int, help="seed of the calibration split, corruption noise "
                   "and bootstrap (default: [seed] of the config, 0): same seed, same data, "
                   "same model -> same results")
    p.add_argument("--skip-bad", action="store_true", help="skip and record unreadable images")
    p.add_argument("--unsafe", action="store_true",
                   help="allow model files holding Python code (Lambda layers)")
    p.add_argument("--gate", action="store_true",
                   help="apply the gate rules at the end; exit 1 when a fail rule breaks")
    p.add_argument("--rules", help="gate rules TOML (default: [thresholds].rules_file or the "
                   "shipped rules)")
    p.add_argument("--strict", action="store_true", help="the verdict fails on a broken warn "
                   "rule or a skipped fail rule too (enforced, exit 1, only with --gate)")
    p.add_argument("--junit", help="with --gate: write the gate's JUnit XML here (one test "
                   "case per rule)")
    p.add_argument("--archive", help="archive folder to store this audit in "
                   "(default: [report].archive)")
    p.add_argument("--if-changed", action="store_true",
                   help="skip the audit when the model file and data are those of the latest "
                   "archived audit")
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--no-sim", action="store_true", help="skip the arm replay")
    p.add_argument("--runner", choices=("local", "beam"),
                   help="where the per-item passes run (default: [run].runner, local)")
    p.add_argument("--beam-option", action="append", metavar="KEY=VALUE",
                   help="an Apache Beam pipeline option, e.g. direct_num_workers=2 (repeatable)")
    p.add_argument("--cache", metavar="DIR", help="re-audit cache folder (default: [run].cache): "
                   "a later audit with the same model and settings scores only new or changed "
                   "files")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    p.add_argument("--sign", metavar="KEYFILE", help="sign an in-toto attestation of this "
                   "audit (model and results sha256, verdict) with this OpenSSH ed25519 key: "
                   "OUT/attestation.intoto.json, archived with the entry")
    p.add_argument("--mlflow", nargs="?", const=True, metavar="TRACKING_URI",
                   help="log this audit as an MLflow run (params, every catalogue metric, "
                   "verdict tags, results.json, items.parquet and report.html as artifacts) "
                   "to TRACKING_URI (default: [mlflow] tracking_uri, $MLFLOW_TRACKING_URI); "
                   "with --model models:/NAME/VERSION the verdict is tagged on that version")
    from audit.commands.gate import add_approval_arguments

    add_approval_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars (for CI)")


def resolve_config(args: argparse.Namespace):
    """The effective config and where it came from."""
    from pathlib import Path

    from audit.config import DEFAULT_CONFIG, DEFAULT_MODEL, apply_overrides, load_config

    if args.config:
        source = args.config
    elif Path("audit.toml").is_file():
        source = "audit.toml"
    elif not (args.model_path or args.recipe or args.data or args.manifest):
        source = str(DEFAULT_CONFIG)
    else:
        source = None
    config = load_config(source)
    config = apply_overrides(
        config, model_path=args.model_path, recipe=args.recipe, deployed=args.deployed,
        data=args.data, manifest=args.manifest, ood=args.ood,
        baseline=args.baseline, reference=args.reference, seed=args.seed,
        skip_bad=args.skip_bad, unsafe=args.unsafe, archive=args.archive,
        no_sim=args.no_sim, no_report=args.no_report, runner=args.runner,
        beam_option=args.beam_option, mlflow=args.mlflow, cache=args.cache,
        no_cache=args.no_cache)
    if not (config.model.path or config.model.recipe) and (
            config.data.eval or config.data.manifest):
        # A data folder alone is audited with the shipped model (and says so).
        config = config.replace(model__path=str(DEFAULT_MODEL))
        source = (source or "(defaults and flags)") + (
            f"; no --model given, using the shipped model {DEFAULT_MODEL} (tiny recipe, "
            "MobileNetV2 0.35 at 96 px)")
    return config, source or "(defaults and flags)"


def preflight(config, args: argparse.Namespace) -> None:
    """Every path and value checked before TensorFlow is imported or an image decoded.

    Cheap on purpose: a usage error answers in well under a second, not after
    minutes of work.
    """
    from audit.core.errors import ConfigError, DataError
    from audit.core.files import OutputError, check_output_dir, check_output_file
    from audit.core.outdir import check_replaceable
    from model.data import scan_folder
    from model.store import check_model_file

    out = Path(args.out)
    if out.resolve() == Path.cwd().resolve() or out.resolve() in Path.cwd().resolve().parents:
        raise OutputError(f"--out {out} is the current folder or one above it",
                          "give --out a folder of its own, e.g. --out audit-out")
    check_inputs_outside(out, config, args)
    check_replaceable(out)
    check_output_dir(out.parent if str(out.parent) else Path("."), "--out's parent folder")
    if config.report.archive:
        check_output_dir(config.report.archive, "--archive")
    if args.junit:
        check_output_file(args.junit, "--junit")
    if config.data.manifest:
        from model.items import read_table

        read_table(Path(config.data.manifest))
    elif not config.data.eval:
        raise ConfigError("no evaluation data: pass --data DIR or --manifest FILE, or set "
                          "[data].eval")
    else:
        scan_folder(config.data.eval)
    cal = config.data.calibration
    if cal and cal != "split":
        scan_folder(cal)
    if config.data.ood and not Path(config.data.ood).is_dir():
        raise DataError(f"--ood folder {config.data.ood} does not exist",
                        "pass a folder of images of materials the model never saw")
    for key in ("path", "deployed"):
        if getattr(config.model, key):
            check_model_file(getattr(config.model, key))
    if config.robustness.baseline:
        from audit.core.results import load_results

        load_results(config.robustness.baseline)
    if config.drift.reference:
        from audit.reference import check_reference

        check_reference(config.drift.reference)
    if config.sim.enabled:
        from sim.layouts import LayoutClassesError, layout_from_config

        # Which classes need a bin is known once the model is loaded.
        with contextlib.suppress(LayoutClassesError):
            from audit.config import as_dict

            layout_from_config(as_dict(config.sim), [])


def check_inputs_outside(out: Path, config: Config, args: argparse.Namespace) -> None:
    """Refuse an ``--out`` that is, or holds, one of the audit's inputs: publishing
    replaces ``--out`` whole, and an input inside it would be lost with it."""
    from audit.core.files import OutputError

    inputs = {"--data": config.data.eval, "--manifest": config.data.manifest,
              "--ood": config.data.ood, "--model": config.model.path,
              "--deployed": config.model.deployed,
              "--baseline": config.robustness.baseline,
              "--reference": config.drift.reference, "--config": args.config,
              "--rules": args.rules, "--archive": config.report.archive,
              "--cache": config.run.cache}
    cal = config.data.calibration
    if cal and cal != "split":
        inputs["[data] calibration"] = cal
    target = out.resolve()
    for flag, value in inputs.items():
        if not value:
            continue
        where = Path(value).resolve()
        if where == target or target in where.parents:
            raise OutputError(f"{flag} {value} is inside --out {out}, which the audit replaces "
                              "whole", "give --out a folder of its own, outside the inputs")


def unchanged_since(config: Config, identity: dict) -> str | None:
    """The latest archive entry if it audited this ``identity`` (the same settings and
    the same bytes of every input: :func:`audit.core.identity.audit_identity`) and its
    results.json is the one its manifest lists, else None.

    Cheap on purpose (hashes files, imports no TensorFlow), so a frequent
    re-audit schedule costs little when nothing changed.
    """
    from audit.core.errors import ResultsError
    from audit.core.results import load_results
    from reports.archive import Archive

    archive = Archive(config.report.archive)
    latest = archive.latest()
    if latest is None:
        return None
    files = archive.manifest_files(latest.name.removeprefix(".tmp-"))
    if files is None or files.get("results.json") != _sha_or_none(latest / "results.json"):
        return None  # a damaged entry is not a reason to skip: audit again
    try:
        recorded = load_results(latest / "results.json").get("identity") or {}
    except ResultsError:  # an unreadable entry: audit again, never skip
        return None
    return latest.name if recorded.get("sha256") == identity["sha256"] else None


def identity_of(config: Config, listed) -> dict:
    """This audit's identity, from the fingerprints the listing computed."""
    from audit.core.identity import audit_identity

    known = {}
    if listed is not None:
        known = {"data.eval": listed.data.fingerprint,
                 "data.calibration": getattr(listed.cal_folder, "fingerprint", None),
                 "data.ood": getattr(listed.ood, "fingerprint", None)}
        # A manifest's labels and metadata: its own bytes, the data.manifest input.
        if config.data.calibration in (None, "split"):
            known.pop("data.calibration")
    return audit_identity(config.to_dict(), known)


def _sha_or_none(path: Path) -> str | None:
    from audit.core.provenance import sha256_file

    try:
        return sha256_file(path)
    except OSError:
        return None


def _restate(entry_name: str, config: Config, rules, args: argparse.Namespace) -> int:
    """``--if-changed`` found the latest archived audit of this model and data: say so,
    and with ``--gate`` judge its results.json with the current rules (the JUnit file
    too), so an unchanged failing model still fails the job."""
    from audit import status_codes
    from audit.core.results import load_results
    from reports.archive import Archive

    entry = Archive(config.report.archive).entry(entry_name)
    results = load_results(entry / "results.json")
    archived = (results.get("gate") or {}).get("status") or "not gated"
    print(f"unchanged since archived audit {entry.name} (the same settings and the same bytes "
          "of the model, the data and every other input, wherever they live); skipped, not "
          f"audited again; its archived verdict: {archived}")
    if not args.gate:
        return status_codes.SUCCESS
    from audit.commands.gate import apply_gate, load_baseline, write_junit
    from audit.gate import format_table

    spec = config.robustness.baseline or "approved"
    outcome = apply_gate(results, rules, spec, config.report.archive, args.strict,
                         baseline=load_baseline(spec, config.report.archive,
                                                args.allowed_signers, args.accept_unsigned))
    print(format_table(outcome))
    print(f"gate re-applied to archived audit {entry.name}")
    if args.junit:
        write_junit(outcome, args.junit)
    return status_codes.GATE_FAILED if outcome["status"] == "fail" else status_codes.SUCCESS


def run(args: argparse.Namespace) -> int:
    from audit.core.progress import say
    from audit.gate import load_rules

    if args.junit and not args.gate:
        from audit.core.errors import ConfigError

        raise ConfigError("--junit writes the gate's outcome, and is only used with --gate",
                          "add --gate (exit 1 when a fail rule breaks), or drop --junit")
    config, source = resolve_config(args)
    registry = None
    from model.registry import fetch_registered, is_registry_uri

    if is_registry_uri(config.model.path):  # fetched first: preflight checks the local file
        local, registry = fetch_registered(config.model.path, config.mlflow.tracking_uri)
        config = config.replace(model__path=str(local))
        say(f"model: {registry['uri']} is version {registry['version']} of "
            f"{registry['name']} ({local.name})", args.quiet)
    archive = config.report.archive
    if config.robustness.baseline == "approved":
        config = _approved_baseline(config, args)
    # The rules are read (and every metric checked) before the audit: the verdict is
    # always evaluated, and enforced (exit 1) only with --gate.
    rules = load_rules(args.rules or config.thresholds.rules_file)
    preflight(config, args)
    say(f"config: {source}", args.quiet)
    from audit.config_notes import unused_settings

    for warning in unused_settings(config):
        say(f"warning: {warning}")
    if args.if_changed and not archive:
        from audit.core.errors import ConfigError

        raise ConfigError("--if-changed needs --archive DIR (or [report].archive)")
    listed = None
    if config.model.path:
        from audit.core.heap import bound_arenas
        from audit.pipeline.items import list_items

        # Before the listing's threads start: each thread arena keeps what a stage freed,
        # and a large audit's launcher counted it again at the next stage's peak.
        bound_arenas()

        # Every file listed, header-checked and hashed against the model's classes (from
        # its sidecar) before TensorFlow is imported; the audit reuses the listing.
        listed = list_items(config, quiet=args.quiet)
    identity = identity_of(config, listed)
    if args.if_changed:
        same = unchanged_since(config, identity)
        if same:
            return _restate(same, config, rules, args)
    from audit.commands.gate import load_baseline

    # Before any work: a baseline approval that does not verify refuses the audit now.
    baseline = load_baseline(config.robustness.baseline or ("approved" if archive
                                                                  else None),
                             archive, args.allowed_signers, args.accept_unsigned)
    key = None
    if args.sign:
        from audit.core.signing import load_signing_key

        key = load_signing_key(args.sign)
    from audit.core.outdir import Staging

    out = Path(args.out)
    tracked = _start_tracking(config, registry)
    try:
        with Staging(out, "audit") as staging:
            results = _audit_into(staging.path, config, rules, args, archive, listed, baseline,
                                  {"registry": registry, "mlflow": tracked,
                                  "identity": identity})
            if key is not None:
                from reports.attestation import write_attestation

                write_attestation(staging.path / "results.json", key)
            if archive:  # from the finished staging folder: exactly this audit's files
                from reports.archive import Archive

                entry = Archive(archive).add(staging.path, results)
                say(f"archived as {entry}", args.quiet)
            staging.publish()
    except BaseException as exc:  # the audit did not finish: so says its MLflow run
        if tracked is not None:
            from reports.tracking import end_failed

            end_failed(tracked, f"the audit did not finish ({type(exc).__name__}: "
                       f"{str(exc)[:300]})")
        raise
    code = _report(results, config, args, out)
    return _log_tracking(tracked, registry, out, results, code, args.quiet)


def _approved_baseline(config: Config, args: argparse.Namespace) -> Config:
    """``--baseline approved``: the archive's approved entry (its approval verified), for
    the corruption errors and the change rules alike; none yet: no baseline, said."""
    from audit.core.errors import ConfigError
    from audit.core.progress import say
    from reports.approvals import trusted_baseline
    from reports.archive import Archive

    if not config.report.archive:
        raise ConfigError("--baseline approved needs --archive DIR",
                          "pass the archive whose approved audit is the baseline")
    entry, note = trusted_baseline(Archive(config.report.archive), args.allowed_signers,
                                   args.accept_unsigned)
    if entry is None:
        say("warning: --baseline approved: the archive has no approved audit yet; "
            "change rules are skipped")
        return config.replace(robustness__baseline=None)
    say(f"baseline: archived audit {entry.name} ({note})", args.quiet)
    return config.replace(robustness__baseline=str(entry / "results.json"))


def _start_tracking(config: Config, registry: dict | None) -> dict | None:
    """With ``--mlflow``, the run this audit is logged to, created now: a store that
    cannot be reached, or refuses us, stops the audit before any work (exit 2)."""
    if not config.mlflow.enabled:
        return None
    from reports.tracking import start_run

    settings = config.mlflow
    if registry is not None and not settings.tracking_uri:  # log beside its registry
        settings = dataclasses.replace(settings, tracking_uri=registry["tracking_uri"])
    return start_run(settings, config.model.path or config.model.recipe or "model",
                     config.data.eval or config.data.manifest)


def _log_tracking(tracked: dict | None, registry: dict | None, out: Path, results: dict,
                  code: int, quiet: bool) -> int:
    """Fill the MLflow run from the published audit and tag the registered version with
    its verdict. A failure keeps the audit on disk, is named, and exits
    TRACKING_FAILED (a gate failure's exit 1 wins: a failing model never looks green)."""
    if tracked is None:
        return code
    from audit import status_codes
    from audit.core.mlflow_client import TrackingError
    from audit.core.progress import say
    from reports.tracking import log_audit, tag_model_version

    try:
        logged = log_audit(tracked, out, results)
        if registry is not None:
            tag_model_version(registry, results, tracked["run_id"])
    except TrackingError as exc:
        import sys

        print(f"audit: error: {exc}", file=sys.stderr)
        return code if code != status_codes.SUCCESS else status_codes.TRACKING_FAILED
    say(f"mlflow: run {tracked['run_id']} in experiment {tracked['experiment']!r} at "
        f"{tracked['tracking_uri']} ({logged['n_metrics']} metrics, {logged['n_artifacts']} "
        f"artifacts, {logged['seconds']:.1f} s)"
        + (f"; verdict tagged on {registry['name']} version {registry['version']}"
           if registry else ""), quiet)
    return code


def _report(results: dict, config: Config, args: argparse.Namespace, out: Path) -> int:
    """The terminal summary, the gate table and its JUnit file; the exit code."""
    from audit import status_codes
    from audit.core.progress import say
    from audit.summary import summary_table

    outcome = results["gate"]
    if config.report.enabled:
        say(f"report: {(out / 'report.html').resolve()}", args.quiet)
    print(summary_table(results))
    if args.gate:
        from audit.commands.gate import write_junit
        from audit.core.outdir import adopt
        from audit.gate import format_table

        print(format_table(outcome))
        if args.junit:
            write_junit(outcome, args.junit)
            adopt(args.junit)  # a JUnit file inside --out is the audit's, not a user's
    print(f"results: {(out / 'results.json').resolve()}")
    if args.gate and outcome["status"] == "fail":
        return status_codes.GATE_FAILED
    return status_codes.SUCCESS


def _audit_into(staging, config: Config, rules, args: argparse.Namespace, archive,
                listed=None, baseline=(None, None), origin: dict | None = None) -> dict:
    """The whole audit, written into ``staging``; the results (plain JSON types).
    ``origin``: the registry version the model came from and the MLflow run the audit
    is logged to (either None), recorded in results.json."""
    from audit.commands.gate import apply_gate

    # Plain JSON types from here on: the sim, the gate, the report and the archive all read
    # exactly what results.json will hold.
    from audit.config import as_dict
    from audit.config_notes import unused_settings
    from audit.core.itemtable import attach_items
    from audit.core.progress import say
    from audit.core.results import to_jsonable, write_results
    from audit.pipeline.run import run_audit
    from audit.verdict import verdict_flags

    results = to_jsonable(run_audit(config, staging, quiet=args.quiet, listed=listed))
    results["warnings"] += unused_settings(config)
    origin = origin or {}
    if origin.get("registry"):
        results["model"]["registry"] = origin["registry"]
    if origin.get("mlflow"):
        results["mlflow"] = origin["mlflow"]
    if origin.get("identity"):
        results["identity"] = origin["identity"]
    model_path = results["model"]["path"]
    if model_path.startswith(str(staging)):  # a model trained by --recipe travels with out
        results["model"]["path"] = str(Path(args.out) / Path(model_path).name)
    if config.sim.enabled:
        from sim.layouts import LayoutClassesError
        from sim.section import simulate

        say("replaying the sorting stream on the simulated arm", args.quiet)
        try:
            results["sim"] = to_jsonable(simulate(attach_items(results, staging),
                                                  as_dict(config.sim), config.seed,
                                                  progress=not args.quiet))
        except LayoutClassesError as exc:
            results["warnings"].append(f"arm simulation skipped: {exc}")
            say(f"warning: arm simulation skipped: {exc}", args.quiet)
    spec = config.robustness.baseline or ("approved" if archive else None)
    outcome = to_jsonable(apply_gate(results, rules, spec, archive, args.strict,
                                     baseline=baseline))
    outcome["enforced"] = bool(args.gate)
    results["gate"] = outcome
    results["flags"] = verdict_flags(results)
    write_results(results, staging / "results.json")
    if config.report.enabled:
        from reports.render import write_report

        write_report(results, staging, staging / "report.html")
    return results
