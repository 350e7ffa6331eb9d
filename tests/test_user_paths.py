"""Every check that has something to say, followed the whole way a user goes (issue 41):
``audit run`` gated, with the report rendered, then ``audit report``, ``audit compare`` and
the archive. One audit holds something for each check (a leak, a label conflict, drift, an
OOD set, groups, a failing gate); it is built once and read by every test here."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest
from PIL import Image, ImageEnhance

from audit import status_codes
from audit.cli import main
from tests.conftest import WITH_REPORT, follow_user_paths, make_folder


@pytest.fixture(scope="module")
def telling(tmp_path_factory, tiny_model_file, shared_audit):
    """(output folder, its archive) of the audit with something for every check."""
    tmp = tmp_path_factory.mktemp("user-paths")
    data = make_folder(tmp / "data", per_class=8, seed=31)
    for img in sorted(data.rglob("*.*")):  # brighter than the reference: drift
        ImageEnhance.Brightness(Image.open(img).convert("RGB")).enhance(1.6).save(img)
    meta = json.loads(tiny_model_file.with_name("tiny.keras.json").read_text())
    first = meta["data"]["split"]["paths"]["train"][0]
    shutil.copy(tiny_model_file.parent / "data" / first,
                data / first.split("/")[0] / "leaked.png")  # a copy of a training image
    second = meta["data"]["split"]["paths"]["train"][1]  # re-encoded: a near copy
    Image.open(tiny_model_file.parent / "data" / second).convert("RGB").save(
        data / second.split("/")[0] / "near_copy.jpg", quality=80)
    shutil.copy(sorted((data / "glass").iterdir())[0], data / "metal" / "copy_of_glass.png")
    rows = sorted(p.relative_to(data).as_posix() for p in data.rglob("*.*"))
    manifest = tmp / "items.csv"
    pd.DataFrame({"path": [str(data / r) for r in rows], "label": [r.split("/")[0] for r in rows],
                  "site": [("north", "south")[k % 2] for k in range(len(rows))]}
                 ).to_csv(manifest, index=False)
    ood = make_folder(tmp / "ood", classes=("plastic", "trash"), per_class=4, seed=32)
    cfg = tmp / "audit.toml"
    cfg.write_text('[fairness]\ngroups = ["site"]\nmin_group_items = 4\nmin_cell_items = 2\n')
    rules = tmp / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0.99\n')
    out, archive = tmp / "out", tmp / "archive"
    rc = main(["run", "--config", str(cfg), "--model", str(tiny_model_file), "--manifest",
               str(manifest), "--ood", str(ood), "--reference", str(shared_audit()), "--out",
               str(out), "--archive", str(archive), "--gate", "--rules", str(rules), "--junit",
               str(out / "gate.xml"), *WITH_REPORT])
    assert rc == status_codes.GATE_FAILED  # the gate fails, and the audit is whole
    return out, archive


def test_the_audit_has_something_to_say_for_every_check(telling):
    out, _ = telling
    res = json.loads((out / "results.json").read_text())
    checks = res["checks"]
    assert checks["labels"]["conflicts"]["n_groups"] == 1
    assert checks["leakage"]["counts"]["exact_train"] >= 1
    assert checks["leakage"]["counts"]["near_excluded"] >= 1
    assert "near_copy.jpg" not in {p.rsplit("/", 1)[-1] for p in pd.read_parquet(
        out / "items.parquet")["path"]}
    assert checks["ood"]["n_ood"] == 8
    assert {"north", "south"} <= set(checks["groups"]["site"])
    assert checks["drift"]["drifted"]["properties"]
    assert res["gate"]["status"] == "fail" and (out / "gate.xml").is_file()


@pytest.mark.parametrize("section, needle", [
    ("labels", "copy_of_glass.png"),
    ("leakage", "leaked.png"),
    ("drift", "brightness"),
    ("ood", "max softmax probability"),
    ("groups", "north"),
    ("verdict", "gate: FAIL (0 passed, 1 failed"),
])
def test_each_check_the_whole_way(telling, tmp_path, section, needle):
    out, archive = telling
    follow_user_paths(out, section, needle, tmp_path, archive)


def test_compare_says_what_differs_and_compares_only_what_is_comparable(shared_audit, capsys,
                                                                        tmp_path):
    """Issue 43: another corruption grid, other data and another seed were compared as if
    alike ("1 significant regression(s), 16 improvement(s)"). The grid's rows are now not
    comparable (never a regression); the rest is said above the table."""
    from tests.conftest import FAST, AuditSpec

    a = shared_audit()
    b = shared_audit(AuditSpec(per_class=5, seed=8, flags=(*FAST, "--seed", "4"),
                               toml='[robustness]\ncorruptions = ["occlusion"]\n'
                                    'severities = [1]\n'))
    capsys.readouterr()
    rc = main(["compare", str(a), str(b), "--html", str(tmp_path / "c.html")])
    out = capsys.readouterr().out
    assert "differs: corruption grid: A gaussian_noise, gaussian_blur" in out
    assert "B occlusion at severities 1; those rows are not comparable" in out
    assert "differs: evaluation data (fingerprint)" in out and "differs: seed: A 0; B 4" in out
    rows = [line for line in out.splitlines() if line.startswith("robustness.")]
    assert rows and all(line.rstrip().endswith("not comparable") for line in rows)
    assert not any("REGRESSION" in line for line in rows)
    html = (tmp_path / "c.html").read_text()
    assert "differs: corruption grid" in html and "not comparable" in html
    assert rc in (status_codes.SUCCESS, status_codes.GATE_FAILED)
    # Changes first, then the catalogue's order (the report's), never alphabetical.
    names = [line.split()[0] for line in out.splitlines() if line[:1].islower()
             and "." in line.split()[0] and not line.startswith("differs")]
    flagged = [n for n in names if n.split(".")[0] not in ("robustness",)]
    quiet = names[sum(1 for line in out.splitlines() if line.rstrip().endswith(
        ("REGRESSION", "better", "(no interval)"))):]
    assert quiet.index("performance.accuracy") < quiet.index(next(
        n for n in quiet if n.startswith("calibration."))) and flagged


def test_two_sorting_cells_do_not_compare():
    from reports.compare import differences

    def audit(layout: str) -> dict:
        return {"sim": {"layout": {"name": layout, "bins": {"glass": [1, 2]}},
                        "limits": {"speed_factor": 0.5}, "robot": "Franka Panda"}}

    assert differences(audit("seed"), audit("seed")) == []
    (diff,) = differences(audit("seed"), audit("custom"))
    assert diff["what"].startswith("sorting cell") and diff["prefixes"] == ("sim.",)
    assert diff["a"].startswith("seed layout") and diff["b"].startswith("custom layout")


def test_the_model_card_carries_the_flags(telling):
    from bs4 import BeautifulSoup

    out, _ = telling
    res = json.loads((out / "results.json").read_text())
    soup = BeautifulSoup((out / "report.html").read_text(), "html.parser")
    row = next(th.parent for th in soup.find_all("th") if th.text == "Caveats and warnings")
    # (a number and its unit are joined by a no-break space on the page)
    caveats = [li.get_text(" ", strip=True).replace("\xa0", " ") for li in row.find_all("li")]
    assert {"leakage_excluded", "leakage_near_excluded"} <= {f["code"] for f in res["flags"]}
    for f in res["flags"]:
        assert " ".join(f["message"].split()) in caveats

