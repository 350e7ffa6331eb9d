"""The audit configuration: TOML file, embedded defaults, command-line overrides.

Sections (all optional; see ``audit/default/audit.toml`` for a full example):

- ``[model]``: ``path`` (a .keras/.h5 file) or ``recipe`` (train one first),
  ``unsafe``, ``preprocessing``.
- ``[data]``: ``eval`` (image folder), ``calibration`` ("split" or a folder),
  ``calibration_fraction``, ``ood`` (folder of materials the model never saw),
  ``skip_bad``, ``leakage`` ("exclude" | "flag" | "error": what to do with items
  whose content equals a training image of the model), ``near_duplicate_distance``
  (perceptual-hash bits, of 64, at or below which two images are near-duplicates;
  -1 turns the near-duplicate search off).
- ``[robustness]``: ``corruptions``, ``severities``, ``baseline`` (results.json).
- ``[calibration]``: ``bins``, ``target_accuracy``, ``min_items``.
- ``[fairness]``: ``slice_bins``, ``alpha``, ``bootstrap``.
- ``[thresholds]``: ``rules_file`` for ``audit run --gate`` (default: the shipped rules).
- ``[sim]``: the arm replay: ``enabled``, ``layout`` ("seed" or "custom" with
  ``[sim.custom]`` pick/bins/unit_m), ``shuffle``, ``speed_factor`` (share of joint
  velocity limits), ``tcp_speed_limit`` (m/s, none by default), ``reach_tolerance`` (m),
  ``max_steps_per_move``, ``optimise_layout``.
- ``[report]``: ``enabled``, ``archive`` (folder).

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

DEFAULTS: dict = {
    "seed": 0,
    "batch_size": 64,
    "model": {"path": None, "recipe": None, "unsafe": False, "preprocessing": None},
    "data": {"eval": None, "calibration": "split", "calibration_fraction": 0.3, "ood": None,
             "skip_bad": False, "leakage": "exclude", "near_duplicate_distance": 4},
    "robustness": {
        "corruptions": ["gaussian_noise", "gaussian_blur", "occlusion", "brightness",
                        "contrast", "jpeg"],
        "severities": [1, 2, 3, 4, 5],
        "baseline": None,
    },
    "calibration": {"bins": 15, "target_accuracy": 0.95, "min_items": 50},
    "fairness": {"slice_bins": 4, "alpha": 0.05, "bootstrap": 1000},
    "thresholds": {"rules_file": None},
    "sim": {"enabled": True, "layout": "seed", "shuffle": False, "speed_factor": 0.5,
            "tcp_speed_limit": None, "reach_tolerance": 0.02, "max_steps_per_move": 1200,
            "optimise_layout": True, "custom": {}},
    "report": {"enabled": True, "archive": None},
}

_PATH_KEYS = {("model", "path"), ("data", "eval"), ("data", "ood"), ("data", "calibration"),
              ("robustness", "baseline"), ("thresholds", "rules_file"), ("report", "archive")}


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
        if isinstance(value, str) and value != "split" and not Path(value).is_absolute():
            config[section][key] = str((path.parent / value).resolve())
    return config


def apply_overrides(config: dict, **flags) -> dict:
    """Command-line flags win over the file: ``model_path=...`` sets [model].path."""
    config = copy.deepcopy(config)
    mapping = {
        "model_path": ("model", "path"), "recipe": ("model", "recipe"),
        "unsafe": ("model", "unsafe"), "data": ("data", "eval"), "ood": ("data", "ood"),
        "skip_bad": ("data", "skip_bad"), "baseline": ("robustness", "baseline"),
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
        else:
            section, key = mapping[flag]
            config[section][key] = value
    if config["model"]["path"] and config["model"]["recipe"] and flags.get("model_path"):
        config["model"]["recipe"] = None  # an explicit --model wins over a file's recipe
    return validate_config(config)


def validate_config(config: dict) -> dict:
    """Check values that would otherwise fail deep inside the audit."""
    from audit.corruptions import check_corruptions

    check_corruptions(config["robustness"]["corruptions"])
    sev = config["robustness"]["severities"]
    if not sev or any(s not in (1, 2, 3, 4, 5) for s in sev) or sorted(set(sev)) != list(sev):
        raise ConfigError(f"robustness.severities must be increasing values in 1-5. "
                          f"Received `severities={sev}`")
    leak = config["data"]["leakage"]
    if leak not in ("exclude", "flag", "error"):
        raise ConfigError(f'data.leakage must be "exclude", "flag" or "error". '
                          f"Received `leakage={leak!r}`")
    near = config["data"]["near_duplicate_distance"]
    if isinstance(near, bool) or not isinstance(near, int) or not -1 <= near <= 32:
        raise ConfigError(f"data.near_duplicate_distance must be an integer in -1..32 (bits of "
                          f"64). Received `near_duplicate_distance={near!r}`")
    frac = config["data"]["calibration_fraction"]
    if not 0 < frac < 1:
        raise ConfigError(f"data.calibration_fraction must be in (0, 1). Received `{frac=}`")
    target = config["calibration"]["target_accuracy"]
    if not 0 < target <= 1:
        raise ConfigError(f"calibration.target_accuracy must be in (0, 1]. Received `{target=}`")
    if int(config["batch_size"]) < 1:
        raise ConfigError(f"batch_size must be >= 1. Received `{config['batch_size']=}`")
    return config
