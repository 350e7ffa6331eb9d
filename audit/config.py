"""The audit configuration: typed, frozen sections parsed once from TOML and flags.

Every setting is a field of a frozen dataclass below, with its default, its unit or
choices, its bounds and one line saying what it does, beside it: the validator, the
README's configuration table (:func:`settings_table`) and ``audit/default/audit.toml``
all read these declarations. Code reads ``cfg.robustness.severities``, never a dict.

Where it comes from, in order (later wins): the defaults, a TOML file (``--config``, or
``./audit.toml``, or the embedded default), and the ``audit run`` flags
(:data:`FLAGS`: each flag mapped to its setting in one place). Relative paths in a file
are relative to that file's folder; ``{default}/...`` names a file of the embedded
default. Bad values are refused before any work, repeating the value: ``seed must be an
integer. Received `seed='abc'```.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from audit.core.errors import ConfigError
from audit.core.frozen import FrozenLists, plain
from model.engines import ENGINES

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

DEFAULT_DIR = Path(__file__).parent / "default"
DEFAULT_CONFIG = DEFAULT_DIR / "audit.toml"
DEFAULT_MODEL = DEFAULT_DIR / "model" / "tiny.keras"
#: A path setting starting with this names a file shipped in :data:`DEFAULT_DIR`, so a
#: copy of the default audit.toml runs from any folder.
SHIPPED = "{default}"
#: Scores the OOD review rule can use (:mod:`audit.checks.feature_ood`).
OOD_SCORES = ("msp", "energy", "mahalanobis", "knn")
CORRUPTIONS_DEFAULT = ("gaussian_noise", "gaussian_blur", "occlusion", "brightness",
                       "contrast", "jpeg")


def setting(default, doc: str, *, bounds: tuple | None = None, choices: tuple | None = None,
            path: bool = False, number: bool = False):
    """A field with its documentation and checks beside it.

    ``bounds`` is ``(low, high, low is open, high is open)`` (None: unbounded on that
    side); ``choices`` the allowed values; ``path`` a file or folder (relative to the
    TOML file it is written in); ``number`` an optional number (default None).
    """
    meta = {"doc": doc, "bounds": bounds, "choices": choices, "path": path,
            "number": number}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RunSettings(FrozenLists):
    engine: str = setting("auto", "forward engine: auto uses LiteRT when it agrees with "
                          "Keras on the calibration items", choices=ENGINES)
    engine_tolerance: float = setting(1e-3, "largest logit difference that still agrees",
                                      bounds=(0, 1, False, True))
    runner: str = setting("local", "where the per-item passes run (beam: the listing, the "
                          "calibration split and the stream on Apache Beam, "
                          "`pip install waste-audit[beam]`)", choices=("local", "beam"))
    beam_options: list = setting([], "Beam pipeline options, e.g. [\"runner=FlinkRunner\"]; "
                                 "the in-process FnApiRunner when no runner is named")
    cache: str | None = setting(None, "re-audit cache folder: each item's stream outputs and "
                                "each file's sha256 are kept, so a later audit with the same "
                                "model and settings scores only new or changed files", path=True)
    table_shard_rows: int = setting(200_000, "an item table of more rows is written as a folder "
                                    "of Parquet shards of this many rows (items/)",
                                    bounds=(1, None, False, False))


@dataclass(frozen=True)
class ModelSettings(FrozenLists):
    path: str | None = setting(None, "the model file (.keras, .h5, or .tflite / .onnx with "
                               "its sidecar)", path=True)
    recipe: str | None = setting(None, "instead of path: train this recipe on the data first")
    unsafe: bool = setting(False, "allow model files holding Python code (Lambda layers)")
    preprocessing: str | None = setting(None, "override the sidecar's pixel scaling "
                                        "(mobilenet, unit, raw)")
    deployed: str | None = setting(None, "the artifact the robot runs (e.g. an int8 .tflite "
                                   "or an .onnx from `audit export`), scored beside the model",
                                   path=True)


@dataclass(frozen=True)
class DataSettings(FrozenLists):
    eval: str | None = setting(None, "image folder, one sub-folder per class", path=True)
    manifest: str | None = setting(None, "CSV, JSON Lines or Parquet table of items instead: "
                                   "path, optional label and id, other columns metadata",
                                   path=True)
    calibration: str = setting("split", "\"split\" (a share of the items) or a folder with "
                               "the same class sub-folders", path=True)
    calibration_fraction: float = setting(0.3, "share of the labelled items held out to "
                                          "calibrate on", bounds=(0, 1, True, True))
    max_calibration: int = setting(50_000, "at most this many of them (the share is lowered "
                                   "to fit): the launcher holds and cross-scores the split",
                                   bounds=(100, None, False, False))
    ood: str | None = setting(None, "folder of materials the model never saw", path=True)
    skip_bad: bool = setting(False, "skip and record unreadable files instead of refusing")
    leakage: str = setting("exclude", "items identical to a training image of the model: "
                           "left out, flagged, or refused", choices=("exclude", "flag",
                                                                     "error"))
    label_conflicts: str = setting("exclude", "identical images under different labels: "
                                   "left out of every metric, or kept (flagged either way)",
                                   choices=("exclude", "flag"))
    near_leakage: str = setting("exclude", "items within near_leakage_distance pHash bits of a "
                                "training image (re-encoded or resized copies): left out, "
                                "flagged, or refused", choices=("exclude", "flag", "error"))
    near_leakage_distance: int = setting(2, "pHash bits (of 64) within which an item is a near "
                                         "copy of a training image (2: every JPEG re-encode, "
                                         "1 % of distinct TrashNet photos); -1 off",
                                         bounds=(-1, 32, False, False))
    near_duplicate_distance: int = setting(4, "perceptual-hash bits (of 64) at or below "
                                           "which two images are near-duplicates; -1 off",
                                           bounds=(-1, 32, False, False))
    follow_symlinks: bool = setting(False, "follow symbolic links leaving the data folder "
                                    "(recorded) instead of treating them as bad files")
    max_image_pixels: int = setting(89_478_485, "larger images are bad files "
                                    "(decompression bombs; Pillow's limit)",
                                    bounds=(1, None, False, False))


@dataclass(frozen=True)
class RobustnessSettings(FrozenLists):
    corruptions: list = setting(list(CORRUPTIONS_DEFAULT), "corruptions scored on every "
                                "labelled item")
    severities: list = setting([1, 2, 3, 4, 5], "severities of each corruption (increasing, "
                               "1-5)")
    baseline: str | None = setting(None, "an earlier results.json: corruption error (CE) "
                                   "relative to it; the gate's change rules too", path=True)


@dataclass(frozen=True)
class CalibrationSettings(FrozenLists):
    bins: int = setting(15, "equal-width confidence bins (ECE, MCE, reliability)",
                        bounds=(2, 1000, False, False))
    target_accuracy: float = setting(0.95, "accuracy wanted on items not sent to manual "
                                     "review (sets the review threshold)",
                                     bounds=(0, 1, True, False))
    min_items: int = setting(50, "a smaller calibration split is flagged as uncertain",
                             bounds=(0, None, False, False))


@dataclass(frozen=True)
class OODSettings(FrozenLists):
    score: str = setting("mahalanobis", "score of the OOD review rule (feature scores need "
                         "a Dense head; else msp, with a warning)", choices=OOD_SCORES)
    k: int = setting(10, "neighbour rank of the kNN score", bounds=(1, 1000, False, False))
    max_bank: int = setting(5000, "calibration items the kNN score compares with (a seeded "
                            "sample of a larger split: each item costs one pass over them)",
                            bounds=(2, 1_000_000, False, False))
    coverage: float = setting(0.95, "share of calibration items the review rule keeps",
                              bounds=(0, 1, True, False))


@dataclass(frozen=True)
class DriftSettings(FrozenLists):
    reference: str | None = setting(None, "an earlier audit (results.json or its folder) or "
                                    "a folder of images to test for drift against", path=True)
    permutations: int = setting(500, "permutations of the MMD test",
                                bounds=(0, 100_000, False, False))
    max_items: int = setting(1000, "items per side for MMD and the domain classifier",
                             bounds=(10, 100_000, False, False))
    alpha: float = setting(0.05, "significance level of the drift tests",
                           bounds=(0, 1, True, True))
    # A test flags drift only when it is significant *and* its effect reaches these:
    # at production size a p-value alone rejects shifts too small to matter.
    min_ks: float = setting(0.1, "smallest KS statistic of an image property that counts "
                            "as drift", bounds=(0, 1, True, True))
    min_domain_auroc: float = setting(0.6, "smallest domain-classifier AUROC that counts as "
                                      "embedding drift", bounds=(0.5, 1, True, True))
    min_class_mix_shift: float = setting(0.1, "smallest change of the predicted class mix "
                                         "(total variation distance) that counts as drift",
                                         bounds=(0, 1, True, True))
    min_unfamiliar_excess: float = setting(0.05, "smallest excess of the unfamiliar share "
                                           "over its expected share that counts as drift",
                                           bounds=(0, 1, True, True))


@dataclass(frozen=True)
class FairnessSettings(FrozenLists):
    slice_bins: int = setting(4, "quantile bins of each image property (weak slices)",
                              bounds=(1, 50, False, False))
    alpha: float = setting(0.05, "significance level of the weak-slice tests",
                           bounds=(0, 1, True, True))
    bootstrap: int = setting(1000, "Poisson-bootstrap resamples of every interval",
                             bounds=(0, 100_000, False, False))
    groups: list = setting([], "metadata columns to compare groups of, and intersections "
                           "of them, e.g. [\"site\", [\"site\", \"camera\"]] (manifests only)")
    min_group_items: int = setting(30, "smaller groups are reported as too small",
                                   bounds=(1, None, False, False))
    min_cell_items: int = setting(10, "smaller class x group cells are too small",
                                  bounds=(1, None, False, False))


@dataclass(frozen=True)
class ThresholdSettings(FrozenLists):
    rules_file: str | None = setting(None, "gate rules TOML (default: the shipped rules)",
                                     path=True)


@dataclass(frozen=True)
class SimSettings(FrozenLists):
    enabled: bool = setting(True, "replay the sorting stream on the simulated arm")
    layout: str = setting("seed", "\"seed\" (the paper's bins) or \"custom\" ([sim.custom])")
    shuffle: bool = setting(False, "replay in a seeded random order")
    speed_factor: float = setting(0.5, "share of the joint velocity limits",
                                  bounds=(0, 1, True, False))
    tcp_speed_limit: float | None = setting(None, "TCP speed limit, m/s (none by default)",
                                            bounds=(1e-6, None, False, False), number=True)
    reach_tolerance: float = setting(0.02, "distance to a target that counts as reached, m",
                                     bounds=(1e-6, 1.0, False, False))
    max_steps_per_move: int = setting(1200, "simulation steps a move may take",
                                      bounds=(1, 100_000, False, False))
    optimise_layout: bool = setting(True, "recommend an energy-optimised bin layout (only "
                                    "one whose own replay breaks no limit)")
    custom: dict = setting({}, "[sim.custom]: pick, bins, unit_m of your own cell")
    mode: str = setting("auto", "full: every cycle in turn; distinct: each distinct cycle "
                        "once; auto: distinct above 300 items", choices=("auto", "full",
                                                                          "distinct"))
    variation: bool = setting(True, "seeded item masses and pick points, with intervals")
    workers: int = setting(2, "processes measuring distinct cycles",
                           bounds=(1, 64, False, False))


@dataclass(frozen=True)
class ReportSettings(FrozenLists):
    enabled: bool = setting(True, "write report.html")
    archive: str | None = setting(None, "archive folder every audit is stored in", path=True)


@dataclass(frozen=True)
class MlflowSettings(FrozenLists):
    enabled: bool = setting(False, "log each audit as an MLflow run (`--mlflow [URI]`; "
                            "`pip install waste-audit[mlflow]`)")
    tracking_uri: str | None = setting(None, "MLflow tracking URI (sqlite:///mlflow.db, "
                                       "http://host:5000, ...); default: $MLFLOW_TRACKING_URI, "
                                       "else MLflow's own (sqlite:///mlflow.db in the current "
                                       "folder)")
    experiment: str = setting("waste-audit", "the MLflow experiment audits are logged to")
    run_name: str | None = setting(None, "the run's name (default: <model file> on <data "
                                   "folder> <UTC time>)")


@dataclass(frozen=True)
class Config:
    """The whole configuration (see each section)."""

    seed: int = setting(0, "seed of the calibration split, corruption noise and bootstrap",
                        bounds=(0, 2**32 - 1, False, False))
    batch_size: int = setting(64, "images per forward batch (results do not depend on it)",
                              bounds=(1, 4096, False, False))
    run: RunSettings = field(default_factory=RunSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    data: DataSettings = field(default_factory=DataSettings)
    robustness: RobustnessSettings = field(default_factory=RobustnessSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    ood: OODSettings = field(default_factory=OODSettings)
    drift: DriftSettings = field(default_factory=DriftSettings)
    fairness: FairnessSettings = field(default_factory=FairnessSettings)
    thresholds: ThresholdSettings = field(default_factory=ThresholdSettings)
    sim: SimSettings = field(default_factory=SimSettings)
    report: ReportSettings = field(default_factory=ReportSettings)
    mlflow: MlflowSettings = field(default_factory=MlflowSettings)

    def __post_init__(self) -> None:
        # Every construction passes the one validator: from a file, from flags, by
        # replace(), or by hand (``Config(seed="abc")`` is refused, not built).
        for name, cls in _sections().items():
            if cls is not None and not isinstance(getattr(self, name), cls):
                raise ConfigError(f"config section {name} must be a {cls.__name__}, not "
                                  f"{type(getattr(self, name)).__name__}",
                                  "build a Config from nested dicts with from_dict()")
        doc = self.to_dict()
        _check_values(doc)
        _check_together(doc)

    def to_dict(self) -> dict:
        """Plain nested dicts (what results.json records as ``config``)."""
        return plain(dataclasses.asdict(self))

    def replace(self, **changes) -> Config:
        """A copy with ``changes`` applied: ``section__key=value`` or ``key=value``; the
        result is validated like a file."""
        doc = self.to_dict()
        for name, value in changes.items():
            section, _, key = name.partition("__")
            if key:
                doc[section][key] = value
            else:
                doc[section] = value
        return from_dict(doc)


def _sections() -> dict[str, type | None]:
    """Section name -> its dataclass (None for a top-level scalar setting)."""
    return {f.name: (f.default_factory if dataclasses.is_dataclass(f.default_factory)
                     else None) if f.default is dataclasses.MISSING else None
            for f in dataclasses.fields(Config)}


def _field_specs():
    """(path, field, default) of every setting, in declaration order."""
    for f in dataclasses.fields(Config):
        cls = f.default_factory if f.default is dataclasses.MISSING else None
        if cls is not None and dataclasses.is_dataclass(cls):
            for g in dataclasses.fields(cls):
                default = g.default if g.default is not dataclasses.MISSING \
                    else g.default_factory()
                yield (f.name, g.name), g, default
        else:
            yield (f.name,), f, f.default


#: Every setting's default, as nested dicts (built from the fields: a Config() would
#: validate itself with functions defined below).
DEFAULTS: dict = {f.name: (plain(dataclasses.asdict(f.default_factory())) if f.default is
                           dataclasses.MISSING else f.default) for f in dataclasses.fields(Config)}


def read_toml(path: Path, what: str, flag: str) -> dict:
    """Parse a TOML file; ConfigError naming it (``what``) and the flag that sets it."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist",
                          f"pass {flag} with an existing TOML file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})", "fix the file") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to be a settings file",
                          "fix the file") from None


def _merge(base: dict, extra: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if key not in base:
            raise ConfigError(f"{where}: unknown setting {key!r}; expected one of {sorted(base)}")
        if isinstance(base[key], dict) and base[key] and not isinstance(value, dict):
            raise ConfigError(f"{where}: {key!r} must be a table")
        if isinstance(base[key], dict) and base[key]:
            out[key] = _merge(base[key], value, f"{where}.{key}")
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None) -> Config:
    """The defaults, updated by the TOML file at ``path`` (if any), validated.

    Raises
    ------
    ConfigError
        A missing or unparsable file, an unknown setting (named) or a bad value.
    """
    doc = copy.deepcopy(DEFAULTS)
    if path is None:
        return from_dict(doc)
    path = Path(path)
    doc = _merge(doc, read_toml(path, "config file", "--config"), str(path))
    for keys, spec, _ in _field_specs():
        if not spec.metadata.get("path") or len(keys) != 2:
            continue
        value = doc[keys[0]].get(keys[1])
        if isinstance(value, str) and value.startswith(SHIPPED):  # the package's own files
            doc[keys[0]][keys[1]] = str(DEFAULT_DIR / value[len(SHIPPED):].lstrip("/"))
        elif isinstance(value, str) and value != "split" and "://" not in value \
                and not value.startswith("models:") and not Path(value).is_absolute():
            doc[keys[0]][keys[1]] = str((path.parent / value).resolve())
    return from_dict(doc)


#: ``audit run`` flags -> the setting each one sets (the one place they are mapped).
#: A value of None or False leaves the setting alone; ``append`` adds to a list.
FLAGS: dict[str, tuple[str, str | None, str]] = {
    "model_path": ("model", "path", "set"), "recipe": ("model", "recipe", "set"),
    "deployed": ("model", "deployed", "set"), "unsafe": ("model", "unsafe", "set"),
    "data": ("data", "eval", "set"), "manifest": ("data", "manifest", "set"),
    "ood": ("data", "ood", "set"), "skip_bad": ("data", "skip_bad", "set"),
    "baseline": ("robustness", "baseline", "set"), "reference": ("drift", "reference", "set"),
    "seed": ("seed", None, "set"), "archive": ("report", "archive", "set"),
    "runner": ("run", "runner", "set"), "beam_option": ("run", "beam_options", "append"),
    "no_sim": ("sim", "enabled", "clear"), "no_report": ("report", "enabled", "clear"),
    "mlflow": ("mlflow", "enabled", "mlflow"),
    "cache": ("run", "cache", "set"), "no_cache": ("run", "cache", "unset"),
}


def apply_overrides(config: Config, **flags) -> Config:
    """Command-line flags win over the file (see :data:`FLAGS`)."""
    doc = config.to_dict()
    for flag, value in flags.items():
        if value is None or value is False:
            continue
        section, key, how = FLAGS[flag]
        if key is None:
            doc[section] = value
        elif how == "append":
            doc[section][key] = [*doc[section][key], *value]
        elif how == "clear":
            doc[section][key] = False
        elif how == "unset":
            doc[section][key] = None
        elif how == "mlflow":  # --mlflow [URI]: on, and the URI when one is given
            doc[section][key] = True
            if value is not True:
                doc[section]["tracking_uri"] = value
        else:
            doc[section][key] = value
    if flags.get("manifest") and flags.get("data"):
        raise ConfigError("both --data and --manifest were given",
                          "audit one of them: a folder of class folders or a manifest")
    if flags.get("manifest"):  # a flag names the items: it replaces the file's folder
        doc["data"]["eval"] = None
    elif flags.get("data"):
        doc["data"]["manifest"] = None
    if doc["model"]["path"] and doc["model"]["recipe"] and flags.get("model_path"):
        doc["model"]["recipe"] = None  # an explicit --model wins over a file's recipe
    return from_dict(doc)


def _out_of_bounds(value, lo, hi, lo_open: bool, hi_open: bool) -> bool:
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and (value >= hi if hi_open else value > hi)
    return below or above


def _check_type(value, default, where: str, number: bool) -> None:
    """Each setting has its default's type (int for float allowed; bool never a number)."""
    from audit.core.metrics import finite_number

    if number:
        ok, kind = value is None or finite_number(value), "a finite number"
    elif isinstance(default, dict):
        ok, kind = isinstance(value, dict), "a table"
    elif default is None:
        ok, kind = value is None or isinstance(value, str), "a string (a path or a name)"
    elif isinstance(default, bool):
        ok, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, kind = finite_number(value), "a finite number"
    elif isinstance(default, list) and where == "fairness.groups":
        # a column name, or a list of them (an intersection); group_name checks each
        ok = isinstance(value, list) and all(isinstance(v, (str, list)) for v in value)
        kind = "a list of column names or lists of column names"
    elif isinstance(default, list):
        item = type(default[0]) if default else str
        ok = isinstance(value, list) and all(
            isinstance(v, item) and not isinstance(v, bool) for v in value)
        kind = f"a list of {item.__name__}"
    else:
        ok, kind = isinstance(value, type(default)), type(default).__name__
    if not ok:
        raise ConfigError(f"{where} must be {kind}. Received `{where}={value!r}`"[:300])


def _check_values(doc: dict) -> None:
    """Types, bounds and choices of every setting, as each field declares them."""
    for keys, spec, default in _field_specs():
        node = doc
        for k in keys:
            node = node.get(k, default) if isinstance(node, dict) else default
        name = ".".join(keys)
        _check_type(node, default, name, spec.metadata.get("number", False))
        bounds, choices = spec.metadata.get("bounds"), spec.metadata.get("choices")
        if bounds and node is not None and _out_of_bounds(node, *bounds):
            lo, hi, lo_open, hi_open = bounds
            span = (f"{'(' if lo_open else '['}{lo}, {'inf' if hi is None else hi}"
                    f"{')' if hi_open or hi is None else ']'}")
            raise ConfigError(f"{name} must be in {span}. Received `{name}={node!r}`")
        if choices and node not in choices:
            raise ConfigError(f"{name} must be one of {list(choices)}. "
                              f"Received `{name}={node!r}`")



#: Joins the columns of an intersection group (``["site", "camera"]`` -> "site+camera")
#: and the values of its groups ("north|cam1").
GROUP_JOIN, VALUE_JOIN = "+", "|"


def group_name(spec) -> str:
    """The name of one ``[fairness] groups`` entry: a metadata column ("site"), or an
    intersection of two or more (``["site", "camera"]`` -> "site+camera"), as results.json
    and gate paths name it; ConfigError for anything else."""
    parts = [spec] if isinstance(spec, str) else spec
    ok = isinstance(parts, (list, tuple)) and (len(parts) == 1 if isinstance(spec, str) else
                                      len(parts) >= 2) and all(
        isinstance(c, str) and c and not set(c) & {".", GROUP_JOIN, "*"} for c in parts) \
        and len(set(parts)) == len(parts)
    if not ok:
        raise ConfigError(f"fairness.groups entries must be metadata column names (no dots, "
                          f"'+' or '*') or lists of two or more distinct ones, e.g. "
                          f"[\"site\", [\"site\", \"camera\"]]. Received `{spec!r}`")
    return GROUP_JOIN.join(parts)


def group_parts(name: str) -> list[str]:
    """The metadata columns of group name ``name`` (one, or an intersection's)."""
    return name.split(GROUP_JOIN)


def _check_together(doc: dict) -> None:
    """What no single field can say: settings that must agree with each other."""
    from audit.core.corruptions import check_corruptions

    check_corruptions(doc["robustness"]["corruptions"])
    sev = doc["robustness"]["severities"]
    if not sev or any(s not in (1, 2, 3, 4, 5) for s in sev) or sorted(set(sev)) != list(sev):
        raise ConfigError(f"robustness.severities must be increasing values in 1-5. "
                          f"Received `severities={sev}`")
    groups = doc["fairness"]["groups"]
    names = [group_name(g) for g in groups]  # ConfigError for a malformed entry
    if len(set(names)) != len(names):
        raise ConfigError(f"fairness.groups must be distinct. Received `groups={groups}`")
    if doc["run"]["runner"] == "beam":
        import importlib.util

        if importlib.util.find_spec("apache_beam") is None:
            raise ConfigError("[run] runner = \"beam\" needs Apache Beam, which is not "
                              "installed", "pip install 'waste-audit[beam]'")
        bad = [o for o in doc["run"]["beam_options"] if "=" not in o.lstrip("-")
               and not o.lstrip("-").isidentifier()]
        if bad:
            raise ConfigError(f"run.beam_options must be KEY=VALUE (or a flag name). "
                              f"Received `{bad[0]}`")
    if groups and doc["data"]["eval"] and not doc["data"]["manifest"]:
        raise ConfigError(f"fairness.groups = {groups} needs item metadata, and a class "
                          "folder has none", "list the items in a --manifest with these "
                          "columns, or drop [fairness] groups")
    if doc["data"]["eval"] and doc["data"]["manifest"]:
        raise ConfigError("both a data folder ([data].eval / --data) and a manifest "
                          "([data].manifest / --manifest) are set",
                          "audit one of them: a folder of class folders or a manifest")
    if doc["model"]["recipe"] is not None:
        from model.recipes import get_recipe

        get_recipe(doc["model"]["recipe"])
    if doc["model"]["preprocessing"] is not None:
        from model.preprocess import check_mode

        check_mode(doc["model"]["preprocessing"])


def from_dict(doc: dict) -> Config:
    """A validated :class:`Config` from nested dicts (defaults filled in; validated once,
    as every Config is, when it is built)."""
    doc = _merge(DEFAULTS, doc, "config")  # unknown keys and non-table sections refused
    built = {}
    for name, cls in _sections().items():
        built[name] = cls(**doc[name]) if cls is not None else doc[name]
    return Config(**built)


def validate_config(config: Config | dict) -> Config:
    """A Config (already validated when it was built), or one built from nested dicts
    and validated (the Python API): every value's type and range checked before any
    work, so nothing fails deep inside."""
    return config if isinstance(config, Config) else from_dict(config)


def sim_settings(recorded: dict | None = None, where: str = "[sim]", **changes) -> dict:
    """The ``[sim]`` settings the arm replay reads, complete and validated: ``recorded``
    (e.g. a results.json's ``config.sim``) with ``changes`` over it, every missing key
    its default. A bad value is a ConfigError naming ``where``."""
    if recorded is not None and not isinstance(recorded, dict):
        raise ConfigError(f"{where} must be a table, not {type(recorded).__name__}")
    doc = {**(recorded or {}), **changes}
    try:
        return as_dict(from_dict({"sim": doc}).sim)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc.message}", exc.hint) from None


def as_dict(config: Any) -> dict:
    """A section (or the whole config) as plain dicts, for code that takes a mapping
    (the arm replay reads ``[sim]`` from results.json too)."""
    return plain(dataclasses.asdict(config))
