"""The audit configuration: TOML file, embedded defaults, command-line overrides.

Sections (all optional; see ``audit/default/audit.toml`` for a full example):

- ``[model]``: ``path`` (a .keras/.h5/.tflite file) or ``recipe`` (train one first),
  ``unsafe``, ``preprocessing``, ``deployed`` (the artifact a robot runs, e.g. an int8
  .tflite from ``audit export``, scored beside the source model).
- ``[data]``: ``eval`` (image folder, one sub-folder per class), ``manifest`` (a CSV,
  JSON Lines or Parquet table of items instead: ``path``, optional ``label`` and ``id``,
  any other column is item metadata), ``calibration`` ("split" or a folder),
  ``calibration_fraction``, ``ood`` (folder of materials the model never saw),
  ``skip_bad``, ``leakage`` ("exclude" | "flag" | "error": what to do with items
  whose content equals a training image of the model), ``near_duplicate_distance``
  (perceptual-hash bits, of 64, at or below which two images are near-duplicates;
  -1 turns the near-duplicate search off), ``follow_symlinks`` (symbolic links
  leaving the data folder are bad files unless true; then they are recorded),
  ``max_image_pixels`` (larger images are bad files: decompression bombs;
  default Pillow's limit).
- ``[robustness]``: ``corruptions``, ``severities``, ``baseline`` (results.json).
- ``[calibration]``: ``bins``, ``target_accuracy``, ``min_items``.
- ``[drift]``: ``reference`` (a results.json, or its folder, of an earlier audit whose
  item table the audited items are compared with; ``audit run --reference``),
  ``permutations`` (of the MMD test), ``max_items`` (per side, for MMD and the domain
  classifier), ``alpha``.
- ``[ood]``: the out-of-distribution review rule: ``score`` ("msp" | "energy" |
  "mahalanobis" | "knn": feature-space scores need a model with a Dense head; the
  rule falls back to "msp" with a warning otherwise), ``k`` (the kNN score's
  neighbour), ``coverage`` (share of calibration items the rule keeps; below the
  threshold an item goes to review).
- ``[fairness]``: ``slice_bins``, ``alpha``, ``bootstrap`` (Poisson-bootstrap
  resamples), ``groups`` (metadata columns to compare groups of, e.g. ["site",
  "camera"]), ``min_group_items`` and ``min_cell_items`` (smaller groups and class x
  group cells are reported as too small).
- ``[thresholds]``: ``rules_file`` for ``audit run --gate`` (default: the shipped rules).
- ``[sim]``: the arm replay: ``enabled``, ``layout`` ("seed" or "custom" with
  ``[sim.custom]`` pick/bins/unit_m), ``shuffle``, ``speed_factor`` (share of joint
  velocity limits), ``tcp_speed_limit`` (m/s, none by default), ``reach_tolerance`` (m),
  ``max_steps_per_move``, ``optimise_layout``, ``mode`` ("full": every item's cycle in
  turn; "distinct": each distinct cycle (start bin, routed bin, mass bucket) measured once
  and counted; "auto": distinct above 300 items), ``variation`` (seeded item masses and
  pick points, with intervals), ``workers`` (processes measuring distinct cycles).
- ``[report]``: ``enabled``, ``archive`` (folder).
- ``[run]``: ``engine`` ("auto" | "keras" | "litert": the forward engine; auto uses
  LiteRT when it agrees with Keras on the calibration items), ``engine_tolerance``
  (largest logit difference that still agrees), ``runner`` ("local", or "beam": the
  evaluation stream on Apache Beam, ``pip install waste-audit[beam]``) and
  ``beam_options`` (``["runner=FlinkRunner", ...]``, passed to Beam's PipelineOptions;
  the in-process ``FnApiRunner`` when no runner is named).

Relative paths in a file are relative to that file's folder.
"""

from __future__ import annotations

import copy
from pathlib import Path

from audit.errors import ConfigError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

DEFAULT_DIR = Path(__file__).parent / "default"
DEFAULT_CONFIG = DEFAULT_DIR / "audit.toml"
DEFAULT_MODEL = DEFAULT_DIR / "model" / "tiny.keras"

DEFAULTS: dict = {
    "seed": 0,
    "batch_size": 64,
    "run": {"engine": "auto", "engine_tolerance": 1e-3, "runner": "local",
            "beam_options": []},
    "model": {"path": None, "recipe": None, "unsafe": False, "preprocessing": None,
              "deployed": None},
    "data": {"eval": None, "manifest": None, "calibration": "split",
             "calibration_fraction": 0.3, "ood": None,
             "skip_bad": False, "leakage": "exclude", "near_duplicate_distance": 4,
             "follow_symlinks": False, "max_image_pixels": 89_478_485},
    "robustness": {
        "corruptions": ["gaussian_noise", "gaussian_blur", "occlusion", "brightness",
                        "contrast", "jpeg"],
        "severities": [1, 2, 3, 4, 5],
        "baseline": None,
    },
    "calibration": {"bins": 15, "target_accuracy": 0.95, "min_items": 50},
    "ood": {"score": "mahalanobis", "k": 10, "coverage": 0.95},
    "drift": {"reference": None, "permutations": 500, "max_items": 1000, "alpha": 0.05},
    "fairness": {"slice_bins": 4, "alpha": 0.05, "bootstrap": 1000, "groups": [],
                 "min_group_items": 30, "min_cell_items": 10},
    "thresholds": {"rules_file": None},
    "sim": {"enabled": True, "layout": "seed", "shuffle": False, "speed_factor": 0.5,
            "tcp_speed_limit": None, "reach_tolerance": 0.02, "max_steps_per_move": 1200,
            "optimise_layout": True, "custom": {}, "mode": "auto", "variation": True,
            "workers": 2},
    "report": {"enabled": True, "archive": None},
}

_PATH_KEYS = {("model", "path"), ("model", "deployed"), ("data", "eval"), ("data", "ood"),
              ("data", "manifest"), ("drift", "reference"),
              ("data", "calibration"), ("robustness", "baseline"), ("thresholds", "rules_file"),
              ("report", "archive")}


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


def read_toml(path: Path, what: str, flag: str) -> dict:
    """Parse a TOML file; ConfigError naming it (``what``) and the flag that sets it."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist",
                          f"pass {flag} with an existing TOML file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})", "fix the file") from None


def load_config(path: str | Path | None) -> dict:
    """The defaults, updated by the TOML file at ``path`` (if any).

    Raises
    ------
    ConfigError
        A missing or unparsable file, or an unknown setting (named).
    """
    config = copy.deepcopy(DEFAULTS)
    if path is None:
        return config
    path = Path(path)
    config = _merge(config, read_toml(path, "config file", "--config"), str(path))
    for section, key in _PATH_KEYS:
        value = config[section].get(key)
        if isinstance(value, str) and value != "split" and "://" not in value \
                and not Path(value).is_absolute():
            config[section][key] = str((path.parent / value).resolve())
    return config


def apply_overrides(config: dict, **flags) -> dict:
    """Command-line flags win over the file: ``model_path=...`` sets [model].path."""
    config = copy.deepcopy(config)
    mapping = {
        "model_path": ("model", "path"), "recipe": ("model", "recipe"),
        "deployed": ("model", "deployed"),
        "unsafe": ("model", "unsafe"), "data": ("data", "eval"), "ood": ("data", "ood"),
        "manifest": ("data", "manifest"),
        "skip_bad": ("data", "skip_bad"), "baseline": ("robustness", "baseline"),
        "reference": ("drift", "reference"),
    }
    for flag, value in flags.items():
        if value is None or value is False:
            continue
        if flag == "seed":
            config["seed"] = int(value)
        elif flag == "no_sim":
            config["sim"]["enabled"] = False
        elif flag == "archive":
            config["report"]["archive"] = value
        elif flag == "runner":
            config["run"]["runner"] = value
        elif flag == "beam_option":
            config["run"]["beam_options"] = [*config["run"]["beam_options"], *value]
        else:
            section, key = mapping[flag]
            config[section][key] = value
    if flags.get("manifest") and flags.get("data"):
        raise ConfigError("both --data and --manifest were given",
                          "audit one of them: a folder of class folders or a manifest")
    if flags.get("manifest"):  # a flag names the items: it replaces the file's folder
        config["data"]["eval"] = None
    elif flags.get("data"):
        config["data"]["manifest"] = None
    if config["model"]["path"] and config["model"]["recipe"] and flags.get("model_path"):
        config["model"]["recipe"] = None  # an explicit --model wins over a file's recipe
    return validate_config(config)


#: Scores the OOD review rule can use (:mod:`audit.checks.feature_ood`).
OOD_SCORES = ("msp", "energy", "mahalanobis", "knn")
#: Settings whose default is None and which take a number (else a path or a name: a string).
_OPTIONAL_NUMBERS = {("sim", "tcp_speed_limit")}
#: Numeric ranges: (low, high, low is open, high is open); None is unbounded on that side.
_BOUNDS = {
    ("seed",): (0, 2**32 - 1, False, False), ("batch_size",): (1, 4096, False, False),
    ("data", "near_duplicate_distance"): (-1, 32, False, False),
    ("data", "max_image_pixels"): (1, None, False, False),
    ("data", "calibration_fraction"): (0, 1, True, True),
    ("calibration", "bins"): (2, 1000, False, False),
    ("calibration", "min_items"): (0, None, False, False),
    ("calibration", "target_accuracy"): (0, 1, True, False),
    ("ood", "k"): (1, 1000, False, False),
    ("drift", "permutations"): (0, 100_000, False, False),
    ("drift", "max_items"): (10, 100_000, False, False),
    ("drift", "alpha"): (0, 1, True, True),
    ("ood", "coverage"): (0, 1, True, False),
    ("fairness", "slice_bins"): (1, 50, False, False),
    ("fairness", "bootstrap"): (0, 100_000, False, False),
    ("fairness", "alpha"): (0, 1, True, True),
    ("fairness", "min_group_items"): (1, None, False, False),
    ("fairness", "min_cell_items"): (1, None, False, False),
    ("run", "engine_tolerance"): (0, 1, False, True),
    ("sim", "max_steps_per_move"): (1, 100_000, False, False),
    ("sim", "reach_tolerance"): (1e-6, 1.0, False, False),
    ("sim", "tcp_speed_limit"): (1e-6, None, False, False),
    ("sim", "speed_factor"): (0, 1, True, False),
    ("sim", "workers"): (1, 64, False, False),
}


def _choices() -> dict[tuple[str, ...], tuple[str, ...]]:
    from model.engines import ENGINES

    return {("data", "leakage"): ("exclude", "flag", "error"), ("run", "engine"): ENGINES,
            ("ood", "score"): OOD_SCORES,
            ("run", "runner"): ("local", "beam"), ("sim", "mode"): ("auto", "full", "distinct")}


def _at(config: dict, path: tuple[str, ...]):
    node = config
    for k in path:
        node = node.get(k) if isinstance(node, dict) else None
    return node


def _out_of_bounds(value, lo, hi, lo_open: bool, hi_open: bool) -> bool:
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and (value >= hi if hi_open else value > hi)
    return below or above


def _check_types(value, default, where: str) -> None:
    """Each setting has its default's type (int for float allowed; bool never a number)."""
    from audit.metrics import finite_number

    if isinstance(default, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table. Received `{where}={value!r}`")
        if default:
            for k, v in value.items():
                _check_types(v, default[k], f"{where}.{k}")
        return
    if default is None:
        ok = value is None or isinstance(value, str)
        kind = "a string (a path or a name)"
    elif isinstance(default, bool):
        ok, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok = finite_number(value)
        kind = "a finite number"
    elif isinstance(default, list):
        item = type(default[0]) if default else str
        ok = isinstance(value, list) and all(
            isinstance(v, item) and not isinstance(v, bool) for v in value)
        kind = f"a list of {item.__name__}"
    else:
        ok, kind = isinstance(value, type(default)), type(default).__name__
    if not ok:
        raise ConfigError(f"{where} must be {kind}. Received `{where}={value!r}`"[:300])


def validate_config(config: dict) -> dict:
    """Check every value's type and range before any work (nothing fails deep inside)."""
    from audit.corruptions import check_corruptions

    for key, default in DEFAULTS.items():
        if key in config:
            if (key,) in _OPTIONAL_NUMBERS or not isinstance(default, dict):
                _check_types(config[key], default, key)
            else:
                for sub, d in default.items():
                    value = config[key].get(sub, d)
                    if (key, sub) in _OPTIONAL_NUMBERS:
                        d = 1.0 if value is not None else None
                    _check_types(value, d, f"{key}.{sub}")
    for path, (lo, hi, lo_open, hi_open) in _BOUNDS.items():
        value = _at(config, path)
        if value is not None and _out_of_bounds(value, lo, hi, lo_open, hi_open):
            name = ".".join(path)
            span = (f"{'(' if lo_open else '['}{lo}, {'inf' if hi is None else hi}"
                    f"{')' if hi_open or hi is None else ']'}")
            raise ConfigError(f"{name} must be in {span}. Received `{name}={value!r}`")
    check_corruptions(config["robustness"]["corruptions"])
    sev = config["robustness"]["severities"]
    if not sev or any(s not in (1, 2, 3, 4, 5) for s in sev) or sorted(set(sev)) != list(sev):
        raise ConfigError(f"robustness.severities must be increasing values in 1-5. "
                          f"Received `severities={sev}`")
    for path, options in _choices().items():
        value = _at(config, path)
        if value not in options:
            name = ".".join(path)
            raise ConfigError(f"{name} must be one of {list(options)}. "
                              f"Received `{name}={value!r}`")
    groups = config["fairness"]["groups"]
    if len(set(groups)) != len(groups) or any(not g or "." in g for g in groups):
        raise ConfigError(f"fairness.groups must be distinct metadata column names without "
                          f"dots. Received `groups={groups}`")
    if config["run"]["runner"] == "beam":
        import importlib.util

        if importlib.util.find_spec("apache_beam") is None:
            raise ConfigError("[run] runner = \"beam\" needs Apache Beam, which is not "
                              "installed", "pip install 'waste-audit[beam]'")
        bad = [o for o in config["run"]["beam_options"] if "=" not in o.lstrip("-")
               and not o.lstrip("-").isidentifier()]
        if bad:
            raise ConfigError(f"run.beam_options must be KEY=VALUE (or a flag name). "
                              f"Received `{bad[0]}`")
    if groups and config["data"]["eval"] and not config["data"]["manifest"]:
        raise ConfigError(f"fairness.groups = {groups} needs item metadata, and a class "
                          "folder has none", "list the items in a --manifest with these "
                          "columns, or drop [fairness] groups")
    if config["data"]["eval"] and config["data"]["manifest"]:
        raise ConfigError("both a data folder ([data].eval / --data) and a manifest "
                          "([data].manifest / --manifest) are set",
                          "audit one of them: a folder of class folders or a manifest")
    if config["model"]["recipe"] is not None:
        from model.recipes import get_recipe

        get_recipe(config["model"]["recipe"])
    if config["model"]["preprocessing"] is not None:
        from model.preprocess import check_mode

        check_mode(config["model"]["preprocessing"])
    return config


#: Settings that only act when another one is on: (what turns them on, test, keys).
_DEPENDENT = (
    ("[sim] layout = \"custom\"", lambda c: c["sim"]["layout"] == "custom", ("sim", "custom")),
    ("[run] runner = \"beam\"", lambda c: c["run"]["runner"] == "beam",
     ("run", "beam_options")),
    ("[drift] reference (--reference)", lambda c: bool(c["drift"]["reference"]),
     ("drift", "permutations"), ("drift", "max_items"), ("drift", "alpha")),
    ("[fairness] groups", lambda c: bool(c["fairness"]["groups"]),
     ("fairness", "min_group_items"), ("fairness", "min_cell_items")),
)


def unused_settings(config: dict) -> list[str]:
    """Warnings for settings changed from their defaults that this audit never reads
    (e.g. ``[sim.custom]`` with the seed layout): a typo or a forgotten switch."""
    out = []
    for what, active, *keys in _DEPENDENT:
        if active(config):
            continue
        changed = [".".join(k) for k in keys if _at(config, k) != _at(DEFAULTS, k)]
        if changed:
            out.append(f"{', '.join(changed)} {'is' if len(changed) == 1 else 'are'} set but "
                       f"not used: only read with {what}")
    return out
