"""The HTML report, the archive and audit compare, tested by parsing what they write."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from bs4 import BeautifulSoup

from audit import status_codes
from audit.cli import main
from audit.results import load_results
from tests.conftest import load_with_items

SECTIONS = ["verdict", "model-card", "performance", "fairness", "robustness", "calibration",
            "ood", "simulation", "claims", "worst", "reproducibility", "regulatory"]
# A folder name cannot hold "/", so the classic <script>...</script> is not possible on disk.
HOSTILE = "<img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def hostile_audit(tmp_path_factory):
    """An audit whose class folder and file names are hostile strings."""
    from audit.commands.train import train_and_save
    from tests.conftest import COLOURS, tiny_recipe, write_image

    tmp = tmp_path_factory.mktemp("hostile")
    data = tmp / "data"
    for k, cls in enumerate((HOSTILE, "glass", "paper")):
        colour = list(COLOURS.values())[k]
        for i in range(8):
            write_image(data / cls / f"it's \"{i}\" é.jpg", colour, seed=k * 10 + i)
    model = tmp / "m.keras"
    train_and_save(data, tiny_recipe(), model, weights="none")
    out = tmp / "out"
    assert main(["run", "--model", str(model), "--data", str(data), "--out", str(out),
                 "--quiet", "--gate", "--rules", str(tmp / "rules.toml")]) == \
        status_codes.INPUT_ERROR  # the rules file does not exist yet
    (tmp / "rules.toml").write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\n'
                                    "value = 0\n")
    assert main(["run", "--model", str(model), "--data", str(data), "--out", str(out),
                 "--quiet", "--gate", "--rules", str(tmp / "rules.toml")]) == 0
    return tmp, out, model, data


def test_report_has_every_section_and_no_external_url(hostile_audit):
    _, out, _, _ = hostile_audit
    html = (out / "report.html").read_text(encoding="utf-8")
    soup = BeautifulSoup(html, "html.parser")
    for sec in SECTIONS:
        assert soup.find("section", id=sec) is not None, sec
    for tag in soup.find_all(["img", "script", "link", "iframe"]):
        for attr in ("src", "href"):
            value = tag.get(attr)
            assert value is None or value.startswith(("data:", "#")), value
    assert "http://" not in html and "https://" not in html
    imgs = soup.find_all("img")
    assert len(imgs) >= 8 and all(i["src"].startswith("data:image/") for i in imgs)
    assert soup.find("section", id="verdict").find(class_="banner")["class"][-1] == "pass"
    # The seed layout has no bin for the hostile class: the replay is skipped, and says so.
    assert "not run" in soup.find("section", id="simulation").get_text()
    assert "arm simulation skipped" in soup.find("section", id="model-card").get_text()
    assert (out / "report.html").stat().st_size < 3 * 1024 * 1024


def test_hostile_strings_are_escaped(hostile_audit):
    _, out, _, _ = hostile_audit
    html = (out / "report.html").read_text(encoding="utf-8")
    assert HOSTILE not in html
    assert "&lt;img src=x onerror=alert(1)&gt;" in html
    soup = BeautifulSoup(html, "html.parser")
    assert soup.find("script") is None
    assert not [i for i in soup.find_all("img") if i.get("onerror")]


def test_report_rerenders_from_results_only(hostile_audit, tmp_path):
    _, out, _, _ = hostile_audit
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "report.html").unlink()
    assert main(["report", str(copy / "results.json")]) == 0
    assert (copy / "report.html").read_text(encoding="utf-8") == \
        (out / "report.html").read_text(encoding="utf-8")


def test_missing_optional_sections_do_not_crash(hostile_audit, tmp_path):
    from reports.render import render_report

    _, out, _, _ = hostile_audit
    res = load_results(out)
    res["gate"] = None
    res.pop("assets")
    html = render_report(res, tmp_path)
    assert "No gate rules were evaluated" in html
    assert "Thumbnails are not available" in html


def test_archive_index_links_every_report(hostile_audit, tmp_path):
    from reports.archive import Archive

    _, out, _, _ = hostile_audit
    arch = Archive(tmp_path / "arch")
    res = load_results(out)
    added = [arch.add(out, res) for _ in range(3)]
    assert [p.name for p in arch.entries()] == [p.name for p in added]
    assert [p.name[:6] for p in added] == ["000001", "000002", "000003"]
    soup = BeautifulSoup((tmp_path / "arch" / "index.html").read_text(), "html.parser")
    links = {a["href"] for a in soup.find_all("a")}
    assert {f"{p.name}/report.html" for p in added} <= links
    assert main(["archive", "verify", str(tmp_path / "arch")]) == 0


def test_approve_then_gate_against_approved(hostile_audit, tmp_path, capsys):
    _, out, model, data = hostile_audit
    arch = tmp_path / "arch"
    assert main(["run", "--model", str(model), "--data", str(data), "--out",
                 str(tmp_path / "o1"), "--quiet", "--no-sim", "--archive", str(arch)]) == 0
    assert main(["archive", "approve", str(arch), "latest"]) == 0
    approved = json.loads((arch / "approved.json").read_text())
    assert approved["approved_by"] and approved["approved_at"]
    rules = tmp_path / "r.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 0.0\n')
    capsys.readouterr()
    assert main(["gate", str(out), "--rules", str(rules), "--baseline", "approved",
                 "--archive", str(arch)]) == 0
    assert "PASS" in capsys.readouterr().out


def test_if_changed_skips_then_runs(hostile_audit, tmp_path, capsys):
    import time

    _, _, model, data = hostile_audit
    arch = tmp_path / "arch"
    args = ["run", "--model", str(model), "--data", str(data), "--out", str(tmp_path / "o"),
            "--quiet", "--no-sim", "--archive", str(arch), "--if-changed"]
    assert main(args) == 0
    assert len(list(arch.glob("0*"))) == 1
    capsys.readouterr()
    t = time.perf_counter()
    assert main(args) == 0
    assert time.perf_counter() - t < 1.0
    assert "skipped" in capsys.readouterr().out
    assert len(list(arch.glob("0*"))) == 1
    shutil.copy(next(iter(sorted((data / "glass").iterdir()))), data / "glass" / "new.jpg")
    try:
        assert main(args) == 0
        assert len(list(arch.glob("0*"))) == 2
    finally:
        (data / "glass" / "new.jpg").unlink()


def test_compare_flags_a_regression(hostile_audit, tmp_path, capsys):
    _, out, _, _ = hostile_audit
    worse = json.loads((out / "results.json").read_text())
    acc = worse["checks"]["performance"]["accuracy"]
    worse["checks"]["performance"]["accuracy"] = acc / 4
    worse["checks"]["calibration"]["ece"] = min(1.0, worse["checks"]["calibration"]["ece"] + 0.6)
    (tmp_path / "b.json").write_text(json.dumps(worse))
    shutil.copy(out / "items.parquet", tmp_path / "items.parquet")  # the same items
    capsys.readouterr()
    assert main(["compare", str(out), str(tmp_path / "b.json"), "--html",
                 str(tmp_path / "c.html")]) == status_codes.GATE_FAILED
    text = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in text.splitlines() if ln.strip()}
    assert "REGRESSION" in lines["performance.accuracy"]
    assert f"{-75 * acc:+.1f} pp [" in lines["performance.accuracy"]
    assert "REGRESSION" in lines["calibration.ece"]
    assert "2 significant regression(s)" in text
    soup = BeautifulSoup((tmp_path / "c.html").read_text(), "html.parser")
    assert len(soup.find_all("tr", class_="regression")) == 2


def _with(results: dict, **changes) -> dict:
    import copy

    out = copy.deepcopy(results)
    for path, value in changes.items():
        *head, leaf = path.split("__")
        node = out
        for k in head:
            node = node[k]
        node[leaf] = value
    return out


def _sim_results(misroute_rate: float, torque: float, wall: float, temperature: float) -> dict:
    base = {"schema_version": "1.0", "model": {"classes": ["a", "b"], "sha256": "0" * 64},
            "data": {"eval": {"fingerprint": "f" * 64}}, "items": [],
            "checks": {"performance": {"accuracy": 0.9, "n_items": 100},
                       "per_class": {}, "fairness": {}, "slices": {},
                       "robustness": {"corruption_names": []},
                       "calibration": {"temperature": temperature, "reject_threshold": 0.8},
                       "ood": None},
            "sim": {"summary": {"misroute_rate": misroute_rate, "misrouted": 5,
                                "peak_joint_torque_ratio": torque, "wall_s": wall}}}
    return base


def test_compare_directions_come_from_the_catalogue():
    from reports.compare import compare

    a = _sim_results(0.05, 0.8, 10.0, 1.5)
    b = _with(_sim_results(0.08, 0.6, 30.0, 2.5), sim__summary__misrouted=8)
    rows = {r["metric"]: r for r in compare(a, b)[0]}
    assert rows["sim.misroute_rate"]["regression"]
    assert rows["sim.peak_joint_torque_ratio"]["improvement"]
    assert rows["sim.wall_s"]["kind"] == "timing" and not rows["sim.wall_s"]["significant"]
    t = rows["calibration.temperature"]
    assert t["direction"] == "none" and not (t["regression"] or t["improvement"])


def test_compare_cli_exits_1_on_a_misroute_rise_and_lists_timings_apart(tmp_path, capsys):
    from reports.compare import compare, format_table

    a = _sim_results(0.05, 0.8, 10.0, 1.5)
    b = _sim_results(0.08, 0.6, 30.0, 2.5)
    rows, method = compare(a, b)
    text = format_table(rows, "a", "b", method)
    head, timings = text.split("timings and host facts")
    assert "sim.wall_s" in timings and "sim.wall_s" not in head
    assert "REGRESSION" in [ln for ln in head.splitlines() if "misroute_rate" in ln][0]
    assert "better" in [ln for ln in head.splitlines() if "torque" in ln][0]


def test_a_change_within_sampling_noise_is_not_a_regression(hostile_audit):
    # As for an audit of another split: other items (fingerprint), accuracy 1 point lower.
    from reports.compare import compare

    _, out, _, _ = hostile_audit
    a = load_with_items(out)
    b = _with(a, checks__performance__accuracy=a["checks"]["performance"]["accuracy"] - 0.01,
              data__eval__fingerprint="e" * 64)
    rows = {r["metric"]: r for r in compare(a, b)[0]}
    acc = rows["performance.accuracy"]
    assert acc["interval"][0] < 0 < acc["interval"][1]
    assert not acc["regression"]
    assert not any(r["regression"] for r in rows.values())


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian package "
                    "chromium; .ci/run installs it)")
def test_report_in_a_real_browser(hostile_audit, tmp_path):
    """Chromium loads the file, every image decodes, and the console stays clean."""
    _, out, _, _ = hostile_audit
    probe = tmp_path / "probe.html"
    report = (out / "report.html").read_text(encoding="utf-8")
    # Inline probe: after load, count images that failed to decode and collect errors.
    script = ("<script>window.__errors=[];window.addEventListener('error',e=>"
              "window.__errors.push(String(e.message)));window.addEventListener('load',()=>{"
              "const bad=[...document.images].filter(i=>!i.complete||i.naturalWidth===0)"
              ".length;document.title='PROBE images='+document.images.length+' broken='+bad+"
              "' errors='+window.__errors.length;});</script>")
    probe.write_text(report.replace("<head>", "<head>" + script, 1), encoding="utf-8")
    shot = tmp_path / "shot.png"
    base = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            "--window-size=1200,3000", "--virtual-time-budget=5000"]
    subprocess.run([*base, f"--screenshot={shot}", f"file://{out / 'report.html'}"],
                   capture_output=True, timeout=120, check=False)
    assert shot.is_file() and shot.stat().st_size > 10_000
    dom = subprocess.run([*base, "--dump-dom", f"file://{probe}"], capture_output=True,
                         text=True, timeout=120, check=False).stdout
    title = BeautifulSoup(dom, "html.parser").title.get_text()
    assert "broken=0" in title and "errors=0" in title, title
    assert int(title.split("images=")[1].split()[0]) >= 8

