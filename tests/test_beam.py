"""The evaluation stream on Apache Beam gives the local runner's results, to the byte."""

from __future__ import annotations

import json

import pytest

from audit.cli import main
from audit.core.errors import ConfigError
from tests.conftest import make_folder

pytest.importorskip("apache_beam")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_model_file):
    tmp = tmp_path_factory.mktemp("beam")
    data = make_folder(tmp / "data", per_class=10, seed=8)
    rows = sorted(p.relative_to(data).as_posix() for p in data.glob("*/*"))
    manifest = data / "items.csv"
    manifest.write_text("path,label,site\n" + "".join(
        f"{r},{r.split('/')[0]},{('north', 'south')[k % 2]}\n" for k, r in enumerate(rows)))
    cfg = tmp / "c.toml"
    cfg.write_text('batch_size = 8\n[robustness]\ncorruptions = ["gaussian_noise", '
                   '"occlusion"]\nseverities = [1, 4]\n[fairness]\ngroups = ["site"]\n'
                   'min_group_items = 5\nmin_cell_items = 2\n')
    out = {}
    for name, extra in (("local", []), ("beam", ["--runner", "beam"]),
                        ("beam2", ["--runner", "beam", "--beam-option", "direct_num_workers=2",
                                   "--beam-option", "direct_running_mode=multi_processing"])):
        assert main(["run", "--config", str(cfg), "--model", str(tiny_model_file),
                     "--manifest", str(manifest), "--out", str(tmp / name), "--quiet",
                     "--no-sim", "--no-report", *extra]) == 0
        out[name] = json.loads((tmp / name / "results.json").read_text())
    return out


@pytest.mark.parametrize("name", ["beam", "beam2"])
def test_beam_gives_the_local_aggregates_and_item_table(runs, name):
    local, beam = runs["local"], runs[name]
    assert json.dumps(beam["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                     sort_keys=True)
    assert beam["items_table"] == local["items_table"]  # the same rows, the same bytes
    assert beam["assets"] == local["assets"]
    assert beam["config"]["run"]["runner"] == "beam"
    assert beam["checks"]["groups"]["site"]["north"]["accuracy"] is not None


def test_bad_beam_option_is_a_config_error():
    from audit.config import Config, apply_overrides

    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(Config(), runner="beam", beam_option=["not an option"])
