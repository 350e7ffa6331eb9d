"""The HTML report, the archive and audit compare, tested by parsing what they write."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from bs4 import BeautifulSoup

from audit import status_codes
from audit.cli import main
from audit.core.results import load_results
from tests.conftest import load_with_items

SECTIONS = ["verdict", "model-card", "performance", "fairness", "robustness", "calibration",
            "ood", "simulation", "claims", "worst", "reproducibility", "regulatory"]
# A folder name cannot hold "/", so the classic <script>...</script> is not possible on disk.
HOSTILE = "<img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def hostile_audit(tmp_path_factory):
    """An audit whose class folder and file names are hostile strings."""
    from model.training import train_and_save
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
    from tests.conftest import make_key

    key, line = make_key(tmp_path / "keys", "rev")
    (tmp_path / "signers").write_text(line + "\n")
    assert main(["archive", "init", str(arch), "--allowed-signers",
                 str(tmp_path / "signers")]) == 0
    assert main(["archive", "approve", str(arch), "latest", "--key", str(key)]) == 0
    approval = json.loads((arch / "chain.jsonl").read_text().splitlines()[-1])
    assert approval["kind"] == "approval" and approval["signer"]["identity"] == \
        "rev@example.org"
    rules = tmp_path / "r.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 0.0\n')
    capsys.readouterr()
    assert main(["gate", str(out), "--rules", str(rules), "--baseline", "approved",
                 "--archive", str(arch)]) == 0
    assert "PASS" in capsys.readouterr().out


def test_if_changed_skips_then_runs(hostile_audit, tmp_path, capsys, monkeypatch):
    import model.store as store

    _, _, model, data = hostile_audit
    arch = tmp_path / "arch"
    args = ["run", "--model", str(model), "--data", str(data), "--out", str(tmp_path / "o"),
            "--quiet", "--no-sim", "--archive", str(arch), "--if-changed"]
    assert main(args) == 0
    assert len(list(arch.glob("0*"))) == 1
    capsys.readouterr()
    with monkeypatch.context() as m:  # a skip loads no model (its time: bench_fail_fast.py)
        m.setattr(store, "load_classifier", lambda *a, **k: pytest.fail("model loaded"))
        assert main(args) == 0
        assert "skipped" in capsys.readouterr().out
        # By content, not by spelling: a respelled --data, an added --cache and a copied
        # archive are the same audit.
        copied = tmp_path / "copied"
        shutil.copytree(arch, copied)
        m.chdir(data.parent)
        assert main(["run", "--model", str(model), "--data", f"./{data.name}/", "--out",
                     str(tmp_path / "o2"), "--quiet", "--no-sim", "--archive", str(copied),
                     "--if-changed", "--cache", str(tmp_path / "cache")]) == 0
        assert "skipped" in capsys.readouterr().out
    assert len(list(arch.glob("0*"))) == 1
    from tests.conftest import COLOURS, write_image

    # New photos (not copies of training images, which the audit would leave out).
    new = [write_image(data / cls / f"new_{i}.jpg", list(COLOURS.values())[k], seed=500 + i)
           for k, cls in enumerate(sorted(p.name for p in data.iterdir())) for i in range(4)]
    try:
        assert main(args) == 0
        assert len(list(arch.glob("0*"))) == 2
    finally:
        for p in new:
            p.unlink()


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



#: Probe run in the page: elements wider than the viewport, and (with #print in the URL) the
#: print stylesheet applied as if on screen at an A4 page's printable width.
LAYOUT_PROBE = """<script>
window.addEventListener('load', () => {
  if (location.hash === '#print') {
    for (const sheet of document.styleSheets) {
      for (const rule of [...sheet.cssRules]) {
        if (rule.media && rule.media.mediaText.includes('print')) {
          for (const inner of rule.cssRules) sheet.insertRule(inner.cssText, sheet.cssRules.length);
        }
      }
    }
  }
  const width = document.documentElement.clientWidth;
  const wide = [...document.body.querySelectorAll('*')].filter(e => {
    const r = e.getBoundingClientRect();
    return r.width > 0 && r.right > width + 1;
  }).map(e => e.tagName + (e.id ? '#' + e.id : '') + ' '
             + Math.round(e.getBoundingClientRect().right));
  const out = document.createElement('pre');
  out.id = 'probe-result';
  out.textContent = JSON.stringify({width: width, scroll: document.documentElement.scrollWidth,
                                    wide: wide.slice(0, 10)});
  document.body.appendChild(out);
});
</script>"""


def _probe_layout(report: str, tmp_path, width: int, hash_: str = "") -> dict:
    probe = tmp_path / f"layout{width}.html"
    probe.write_text(report.replace("<head>", "<head>" + LAYOUT_PROBE, 1), encoding="utf-8")
    dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                          "--hide-scrollbars", f"--window-size={width},2000",
                          "--virtual-time-budget=5000", "--dump-dom",
                          probe.as_uri() + hash_], capture_output=True, text=True, timeout=120,
                         check=False).stdout
    node = BeautifulSoup(dom, "html.parser").find("pre", id="probe-result")
    assert node is not None, dom[-500:]
    return json.loads(node.get_text())


def _long_numbers(text: str) -> list[str]:
    """Numbers with more than 4 significant digits, outside hashes, dates, times and
    version strings."""
    import re

    text = re.sub(r"\b[0-9a-f]{8,}\b|\d{4}-\d{2}-\d{2}(T[\d:.]+)?|\b\d+(\.\d+){2,}\b|"
                  r"\d{2}:\d{2}(:\d{2}(\.\d+)?)?|\b(ISO|TR|TS)\b[ /]?\d+(-\d+)?", " ", text)
    bad = []
    for m in re.finditer(r"(?<![\w.])\d+(\.\d+)?(?![\w.]*\w)", text):
        digits = m.group(0).replace(".", "").lstrip("0")
        if "." not in m.group(0):
            digits = digits.rstrip("0")  # 1200 items: two significant digits, exact count
        if len(digits) > 4:
            bad.append(m.group(0))
    return bad


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian package "
                    "chromium; .ci/run installs it)")
def test_report_layout_charts_and_numbers_in_a_real_browser(hostile_audit, tmp_path):
    """At 1280 px and with the print stylesheet at A4 width nothing overflows sideways;
    every chart is SVG with its text as text and an alt text naming both axes; no visible
    number carries more than 4 significant digits."""
    import base64

    _, out, _, _ = hostile_audit
    report = (out / "report.html").read_text(encoding="utf-8")
    screen = _probe_layout(report, tmp_path, 1280)
    assert screen["scroll"] <= screen["width"] and not screen["wide"], screen
    printed = _probe_layout(report, tmp_path, 690, "#print")  # 210 mm - 2 x 14 mm at 96 dpi
    assert printed["scroll"] <= printed["width"] and not printed["wide"], printed
    soup = BeautifulSoup(report, "html.parser")
    charts = soup.find_all("img", class_="chart")
    assert len(charts) >= 8
    for img in charts:
        assert img["src"].startswith("data:image/svg+xml;base64,"), img["src"][:40]
        svg = base64.b64decode(img["src"].split(",", 1)[1]).decode("utf-8")
        assert "<text" in svg and "<script" not in svg.lower()
        assert "x axis: " in img["alt"] and "y axis: " in img["alt"], img["alt"]
    for tag in soup(["pre", "code", "script", "style"]):
        tag.decompose()
    assert _long_numbers(soup.get_text(" ")) == []


def test_long_numbers_are_found_and_hashes_are_not():
    assert _long_numbers("energy 41028.69 J, 0.12345 s, 12345 items") == [
        "41028.69", "0.12345", "12345"]
    assert _long_numbers("sha 8538e30b0f014a13 at 2026-12-14T12:40:03, numpy 2.3.5, "
                         "glass286.jpg, 1200 items, 81.57 J, 99.5 %, ISO/TS 15066") == []


def test_pdf_without_chromium_is_a_clear_error(hostile_audit, tmp_path, monkeypatch, capsys):
    _, out, _, _ = hostile_audit
    monkeypatch.setenv("PATH", str(tmp_path))  # no browser on it
    code = main(["report", str(out / "results.json"), "--out", str(tmp_path / "r.html"),
                 "--pdf", str(tmp_path / "r.pdf")])
    assert code == status_codes.INPUT_ERROR
    err = capsys.readouterr().err
    assert "--pdf needs headless Chromium" in err and "apt-get install chromium" in err
    assert not (tmp_path / "r.pdf").exists() and not (tmp_path / "r.html").exists()


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed")
def test_report_prints_to_pdf(hostile_audit, tmp_path):
    _, out, _, _ = hostile_audit
    assert main(["report", str(out / "results.json"), "--out", str(tmp_path / "r.html"),
                 "--pdf", str(tmp_path / "r.pdf")]) == 0
    pdf = (tmp_path / "r.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and pdf.count(b"/Type /Page") >= 8  # a page per section


def test_findings_and_regulatory_status_come_from_the_results(hostile_audit):
    """Key findings link to sections of the report and quote results.json's numbers; each
    requirement's status follows the gate rules on its checks."""
    from audit.core.metrics import format_value
    from reports.findings import key_findings, regulatory_status

    _, out, _, _ = hostile_audit
    results = load_with_items(out)
    soup = BeautifulSoup((out / "report.html").read_text(encoding="utf-8"), "html.parser")
    found = key_findings(results)
    assert found and all(soup.find("section", id=f["section"]) for f in found)
    worst = results["checks"]["fairness"]["worst_class"]
    recall = results["checks"]["per_class"][worst]["recall"]
    assert any(f"recall {format_value(recall, 'fraction')}" in f["text"] for f in found)
    listed = soup.find("ul", class_="findings")
    assert listed is not None and len(listed.find_all("li")) == len(found)
    status = {r["requirement"].split(" (")[0]: r for r in regulatory_status(results)}
    # The only rule is performance.accuracy >= 0 (passed): Art. 13 and 15 rest on it.
    assert status["EU AI Act Art. 15"]["status"] == "met"
    assert status["ISO/IEC TR 24027"]["status"] == "not assessed"
    assert "accuracy: " in status["EU AI Act Art. 15"]["evidence"][0]
    rows = soup.find("section", id="regulatory").find_all("tr")[1:]
    assert [r.find_all("td")[1].get_text() for r in rows] == [
        r["status"] for r in regulatory_status(results)]


def test_regulatory_status_not_met_when_a_rule_breaks():
    from reports.findings import regulatory_status

    results = {"gate": {"rules": [
        {"metric": "per_class.glass.recall", "status": "fail", "value": 0.5, "limit": 0.85,
         "unit": "fraction", "op": ">="},
        {"metric": "sim.violations", "status": "skipped", "message": "the arm simulation "
         "was not run", "value": None, "limit": 0, "unit": "count", "op": "=="}]},
        "flags": [], "checks": {"groups": None}}
    status = {r["requirement"].split(" (")[0]: r for r in regulatory_status(results)}
    assert status["ISO/IEC TR 24027"]["status"] == "not met"
    assert "recall of glass: 50.0 % (fail, limit >= 85.0 %)" in \
        status["ISO/IEC TR 24027"]["evidence"]
    assert status["ISO 10218 / ISO/TS 15066"]["status"] == "not assessed"
    assert "the arm simulation was not run" in status["ISO 10218 / ISO/TS 15066"]["evidence"][0]
