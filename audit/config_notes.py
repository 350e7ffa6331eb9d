"""What the configuration says about itself: settings changed but never read by this
audit (a typo or a forgotten switch), and README's table of every setting, both from the
declarations in :mod:`audit.config`."""

from __future__ import annotations

from audit.config import DEFAULTS, Config, _field_specs

#: Settings that only act when another one is on: (what turns them on, test, keys).
_DEPENDENT = (
    ("[sim] layout = \"custom\"", lambda c: c.sim.layout == "custom", ("sim", "custom")),
    ("[run] runner = \"beam\"", lambda c: c.run.runner == "beam", ("run", "beam_options")),
    ("[drift] reference (--reference)", lambda c: bool(c.drift.reference),
     ("drift", "permutations"), ("drift", "max_items"), ("drift", "alpha")),
    ("[fairness] groups", lambda c: bool(c.fairness.groups),
     ("fairness", "min_group_items"), ("fairness", "min_cell_items")),
    ("[mlflow] enabled (--mlflow)", lambda c: c.mlflow.enabled,
     ("mlflow", "experiment"), ("mlflow", "run_name")),
)


def unused_settings(config: Config) -> list[str]:
    """Warnings for settings changed from their defaults that this audit never reads
    (e.g. ``[sim.custom]`` with the seed layout): a typo or a forgotten switch."""
    doc = config.to_dict()
    out = []
    for what, active, *keys in _DEPENDENT:
        if active(config):
            continue
        changed = [".".join(k) for k in keys if doc[k[0]][k[1]] != DEFAULTS[k[0]][k[1]]]
        if changed:
            out.append(f"{', '.join(changed)} {'is' if len(changed) == 1 else 'are'} set but "
                       f"not used: only read with {what}")
    return out


def settings_table() -> str:
    """The README's table of every setting, from the declarations of :mod:`audit.config`."""
    rows = ["| setting | default | what it does |", "|---|---|---|"]
    for keys, spec, default in _field_specs():
        name = ".".join(keys) if len(keys) == 1 else f"[{keys[0]}] {keys[1]}"
        shown = "none" if default is None else repr(default).replace("'", '"') \
            if not isinstance(default, bool) else str(default).lower()
        extra = []
        if spec.metadata.get("choices"):
            extra.append("one of " + ", ".join(spec.metadata["choices"]))
        bounds = spec.metadata.get("bounds")
        if bounds:
            lo, hi, lo_open, hi_open = bounds
            extra.append(f"in {'(' if lo_open else '['}{lo}, {'∞' if hi is None else hi}"
                         f"{')' if hi_open or hi is None else ']'}")
        doc = spec.metadata.get("doc", "") + (f" ({'; '.join(extra)})" if extra else "")
        rows.append(f"| `{name}` | `{shown}` | {doc} |")
    return "\n".join(rows)
