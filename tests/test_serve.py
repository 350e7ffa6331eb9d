"""Issue 45: `audit serve`, the reviewer's workbench, over a real archive of real audits.

The archive: three audits of one manifest with a ``site`` column (the tiny model; a copy
of it with its last layer perturbed, so the third audit's predictions flip against the
first's), one of them with a sharded item table, the first signed off by alice. Every
page is asked for through the ASGI app (Starlette's test client) and, at the end, in
Chromium driven by Playwright."""

from __future__ import annotations

import contextlib
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("starlette")
pytest.importorskip("duckdb")

from audit import status_codes  # noqa: E402
from audit.cli import main  # noqa: E402
from audit.core.itemtable import load_table  # noqa: E402
from audit.core.results import load_results  # noqa: E402
from tests.conftest import FAST, _file_hashes, make_folder, make_key  # noqa: E402

SITES = ("north", "south")


def _perturbed(model_file: Path, out: Path) -> Path:
    """The tiny model with noise on its last layer: another model, on the same items."""
    from model.store import load_classifier, save_classifier

    clf = load_classifier(model_file)
    layer = clf.model.get_layer("predictions")
    weights = layer.get_weights()
    weights[0] = weights[0] + np.random.default_rng(7).normal(0, 2.0, weights[0].shape)
    layer.set_weights(weights)
    meta = {k: v for k, v in clf.meta.items() if k not in ("model_file", "model_sha256")}
    save_classifier(clf.model, meta, out)
    return out


@pytest.fixture(scope="module")
def served(tmp_path_factory, tiny_model_file):
    tmp = tmp_path_factory.mktemp("serve")
    data = make_folder(tmp / "data", per_class=8, seed=5)
    for cls, k in (("glass", 1), ("metal", 2), ("paper", 4)):  # near-duplicate pairs
        shutil.copy(data / cls / f"{cls}_{k}.jpg", data / cls / f"{cls}_copy.jpg")
    rows = sorted(p.relative_to(data).as_posix() for p in data.glob("*/*"))
    manifest = data / "items.csv"
    pd.DataFrame({"path": rows, "label": [r.split("/")[0] for r in rows],
                  "site": [SITES[k % 2] for k in range(len(rows))]}).to_csv(manifest,
                                                                           index=False)
    toml = tmp / "audit.toml"
    toml.write_text('[fairness]\ngroups = ["site"]\n')
    sharded = tmp / "sharded.toml"
    sharded.write_text('[fairness]\ngroups = ["site"]\n[run]\ntable_shard_rows = 7\n')
    other = _perturbed(tiny_model_file, tmp / "other.keras")
    arch = tmp / "arch"
    for k, (model, cfg) in enumerate(((tiny_model_file, toml), (tiny_model_file, sharded),
                                      (other, toml))):
        assert main(["run", "--config", str(cfg), "--model", str(model), "--manifest",
                     str(manifest), "--out", str(tmp / f"o{k}"), "--archive", str(arch),
                     *FAST]) == 0  # no report: the workbench reads the results
    alice, line = make_key(tmp / "keys", "alice")
    signers = tmp / "allowed_signers"
    signers.write_text(f"{line}\n")
    assert main(["archive", "init", str(arch), "--allowed-signers", str(signers)]) == 0
    assert main(["archive", "approve", str(arch), "1", "--key", str(alice),
                 "--note", "reviewed"]) == 0
    return {"tmp": tmp, "arch": arch, "data": data, "hashes": _file_hashes(arch)}


@pytest.fixture(scope="module")
def client(served, tmp_path_factory):
    from starlette.testclient import TestClient

    from reports.serve import create_app

    cache = tmp_path_factory.mktemp("thumbs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WASTE_AUDIT_CACHE", str(cache))
        app = create_app(served["arch"])
        with TestClient(app, base_url="http://127.0.0.1",
                        raise_server_exceptions=False) as c:
            c.names = app.state.bench.names()
            c.cache = cache
            yield c
    # Read-only: nothing under the archive changed, whatever was asked.
    assert _file_hashes(served["arch"]) == served["hashes"]


def _table(served, name: str) -> pd.DataFrame:
    folder = served["arch"] / name
    return load_table(load_results(folder / "results.json"), folder)


def _ids(client, name: str, query: str) -> list[int]:
    out, offset = [], 0
    while True:
        r = client.get(f"/api/audits/{name}/items?{query}&limit=500&offset={offset}")
        assert r.status_code == 200, r.text
        page = r.json()
        out += [row["id"] for row in page["rows"]]
        offset += 500
        if offset >= page["total"]:
            assert len(out) == page["total"]
            return out


def test_the_timeline_shows_each_entry_its_signoff_and_verify(client, served):
    r = client.get("/")
    assert r.status_code == 200
    assert "content-security-policy" in r.headers
    assert "default-src 'self'" in r.headers["content-security-policy"]
    page = r.text
    assert "archive verify: intact" in page
    assert 'id="trend" alt="' in page and "data:image/svg+xml;base64," in page
    assert all(name in page for name in client.names) and len(client.names) == 3
    api = client.get("/api/audits").json()
    first, rest = api["audits"][0], api["audits"][1:]
    signoff = first["approvals"][0]
    assert signoff["by"] == "alice@example.org" and signoff["valid"] and not signoff["revoked"]
    assert signoff["fingerprint"].startswith("SHA256:") and signoff["note"] == "reviewed"
    assert api["approval"]["entry"] == client.names[0]
    assert first["approve_command"] is None
    assert all(e["approve_command"].startswith(f"audit archive approve {served['arch']} ")
               for e in rest)
    assert f"audit archive approve {served['arch']} {client.names[1]}" in page


def test_every_confusion_cell_links_to_exactly_its_items(client, served):
    import html
    import re

    name = client.names[0]
    page = client.get(f"/audits/{name}").text
    links = [html.unescape(h) for h in re.findall(r'class="cell" href="([^"]+)"', page)]
    frame = _table(served, name)
    counts = load_results(served["arch"] / name / "results.json")["checks"]["performance"][
        "confusion_matrix"]
    assert len(links) == len(counts["labels"]) ** 2
    for link in links:
        query = link.split("?", 1)[1]
        true, pred = (dict(p.split("=") for p in query.split("&"))[k] for k in ("true", "pred"))
        expected = frame[(frame.split == "eval") & (frame.true == true) & (frame.pred == pred)]
        got = _ids(client, name, query)
        assert got == sorted(expected["id"].tolist())
        cell = counts["counts"][counts["labels"].index(true)][counts["labels"].index(pred)]
        assert len(got) == cell


@pytest.mark.parametrize("query, keep", [
    ("meta.site=north", lambda f: f["meta.site"] == "north"),
    ("meta.site=north&meta.site=south&split=calibration", lambda f: f.split == "calibration"),
    ("correct=false&split=eval", lambda f: (f.split == "eval") & f.true.notna()
     & (f.true != f.pred)),
    ("min.confidence=0.3&max.confidence=0.6",
     lambda f: (f.confidence >= 0.3) & (f.confidence <= 0.6)),
    ("flipped=occlusion.5", lambda f: f["corrupted.occlusion.5"] != f.pred),
    ("true=glass&pred=metal&pred=paper", lambda f: (f.true == "glass")
     & f.pred.isin(["metal", "paper"])),
])
def test_filters_equal_the_item_table_filtered_the_same_way(client, served, query, keep):
    for name in client.names[:2]:  # one file, and shards of 7 rows
        frame = _table(served, name)
        assert _ids(client, name, query) == sorted(frame[keep(frame)]["id"].tolist())


def test_rows_are_the_tables_values_sorted_and_paged(client, served):
    name = client.names[1]  # the sharded one
    frame = _table(served, name).sort_values(["confidence", "id"], ascending=[False, True])
    r = client.get(f"/api/audits/{name}/items?sort=-confidence&limit=5&offset=3").json()
    assert r["total"] == len(frame) and r["offset"] == 3 and r["limit"] == 5
    assert [row["id"] for row in r["rows"]] == frame["id"].tolist()[3:8]
    row, want = r["rows"][0], frame.iloc[3]
    assert row["confidence"] == want["confidence"] and row["proba"] == list(want["proba"])
    assert row["item_id"] == want["item_id"] and "features" not in row


def test_an_item_page_shows_its_image_scores_and_corruptions(client, served):
    name = client.names[0]
    frame = _table(served, name)
    row = frame[frame.split == "eval"].iloc[0]
    page = client.get(f"/audits/{name}/items/{int(row.id)}").text
    assert row.item_id in page and f"{row.proba[0]:.4f}" in page and "occlusion.5" in page
    thumb = client.get(f"/audits/{name}/thumb/{int(row.id)}")
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/webp"
    assert (client.cache / "thumbs" / f"{row.sha256}-256.webp").is_file()
    cam = load_results(served["arch"] / name / "results.json")["checks"]["saliency"]["items"][0]
    page = client.get(f"/audits/{name}/items/{cam['id']}").text
    src = f"/audits/{name}/files/{cam['file']}"
    assert f'src="{src}"' in page
    image = client.get(src)
    assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"


def test_compare_gives_the_flips_a_recomputation_finds(client, served):
    a, b = client.names[0], client.names[2]
    fa, fb = _table(served, a), _table(served, b)
    both = fa[fa.split == "eval"].merge(fb[fb.split == "eval"], on=["sha256", "item_id", "true"])
    both = both[both.true.notna()]
    changed = both[both.pred_x != both.pred_y]
    expected = {"right_to_wrong": int((changed.pred_x == changed.true).sum()),
                "wrong_to_right": int((changed.pred_y == changed.true).sum())}
    expected["changed_class"] = len(changed) - sum(expected.values())
    assert len(changed), "the perturbed model must change some predictions"
    from reports.workbench import Workbench

    flips = Workbench(served["arch"]).flips(a, b)
    assert flips["counts"] == expected and flips["matched"] == len(both)
    page = client.get(f"/compare/{a}/{b}").text
    assert f"{expected['right_to_wrong']} right → wrong" in page
    from audit.core.itemtable import attach_items
    from reports.compare import compare, shown_rows

    rows, _ = compare(*(attach_items(load_results(served["arch"] / n / "results.json"),
                                     served["arch"] / n) for n in (a, b)))
    shown = page.replace("\u00a0", " ")
    for r in shown_rows(rows):  # audit compare's own numbers, every one
        if r["kind"] != "timing":
            assert f"<td>{r['delta_text']}</td>" in shown, r["metric"]


@pytest.mark.parametrize("path", [
    "/audits/..%2F..%2Fetc/items", "/audits/nope", "/audits/nope/items",
    "/audits/{e}/items?bogus=1", "/audits/{e}/items?limit=501", "/audits/{e}/items?limit=0",
    "/audits/{e}/items?offset=-1", "/audits/{e}/items?offset=1e99",
    "/audits/{e}/items?min.confidence=nan", "/audits/{e}/items?min.true=3",
    "/audits/{e}/items?proba=1", "/audits/{e}/items?sort=features",
    "/audits/{e}/items?sort=drop%20table", "/audits/{e}/items?flipped=fog.9",
    "/audits/{e}/items?correct=maybe", "/audits/{e}/items?true=" + "x" * 300,
    "/api/audits/{e}/items?" + "&".join(f"true=c{k}" for k in range(41)),
    "/audits/{e}/items/99999", "/audits/{e}/thumb/99999", "/audits/{e}/files/results.json%00",
    "/audits/{e}/files/../../chain.jsonl", "/audits/{e}/files/%2e%2e/chain.jsonl",
    "/audits/{e}/files/entry.json.bak", "/compare/{e}/{e}", "/compare/{e}/nope",
    "/static/../serve.py",
])
def test_hostile_requests_are_refused_with_a_4xx_and_one_line(client, path):
    r = client.get(path.format(e=client.names[0]))
    assert 400 <= r.status_code < 500, (path, r.status_code, r.text[:300])
    assert "Traceback" not in r.text and len(r.text.strip().splitlines()) <= 1


def test_only_manifest_files_with_their_sha256_are_served(served, client, tmp_path):
    from starlette.testclient import TestClient

    from reports.serve import create_app

    name = client.names[0]
    r = client.get(f"/audits/{name}/files/results.json")
    assert r.status_code == 200 and "'unsafe-inline'" in r.headers["content-security-policy"]
    copy = tmp_path / "arch"
    shutil.copytree(served["arch"], copy)
    (copy / name / "results.json").write_text((copy / name / "results.json").read_text()
                                              .replace('"seed": ', '"seed":  '))
    with TestClient(create_app(copy), base_url="http://127.0.0.1") as c:
        r = c.get(f"/audits/{name}/files/results.json")
        assert r.status_code == 404 and "sha256" in r.text
        assert "problem" in c.get("/").text  # verify names it on the timeline


def test_a_changed_image_gets_no_thumbnail(served, tmp_path, monkeypatch):
    from starlette.testclient import TestClient

    from reports.serve import create_app

    monkeypatch.setenv("WASTE_AUDIT_CACHE", str(tmp_path / "cache"))
    name = "audit"
    folder = tmp_path / "one"
    shutil.copytree(served["arch"] / sorted(p.name for p in served["arch"].iterdir()
                                            if p.name[0].isdigit())[0], folder)
    frame = load_table(load_results(folder / "results.json"), folder)
    row = frame.iloc[0]
    image = Path(load_results(folder / "results.json")["data"]["eval"]["root"]) / row.path
    saved = image.read_bytes()
    try:
        image.write_bytes(saved + b"\0")
        with TestClient(create_app(folder), base_url="http://127.0.0.1") as c:
            r = c.get(f"/audits/{name}/thumb/{int(row.id)}")
            assert r.status_code == 404 and "sha256 differs" in r.text
    finally:
        image.write_bytes(saved)


def test_a_token_guards_every_request(served):
    from starlette.testclient import TestClient

    from reports.serve import create_app

    app = create_app(served["arch"], token="s3cret", hosts=("*",))
    with TestClient(app, base_url="http://example.org") as c:
        assert c.get("/").status_code == 401
        assert c.get("/api/audits", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/audits", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        r = c.get("/?token=s3cret", follow_redirects=False)
        assert r.status_code == 303 and "token" not in r.headers["location"]
        assert c.get("/").status_code == 200  # the cookie carries it now
    with TestClient(create_app(served["arch"]), base_url="http://attacker.example") as c:
        assert c.get("/").status_code == 400  # a rebinding name: not the audits


def test_a_non_loopback_host_needs_a_token(served, capsys):
    rc = main(["serve", str(served["arch"]), "--host", "0.0.0.0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == status_codes.INPUT_ERROR and len(err) == 1 and "--token" in err[0]
    rc = main(["serve", str(served["tmp"] / "data")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == status_codes.INPUT_ERROR and "neither an archive" in err[0]
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rc = main(["serve", str(served["arch"]), "--port", str(port)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == status_codes.INPUT_ERROR and f"cannot listen on 127.0.0.1:{port}" in err[-1]
    assert len([line for line in err if line.startswith("audit: error")]) == 1


# -- a real browser ------------------------------------------------------------------------
@contextlib.contextmanager
def _server(app):
    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="error"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    for _ in range(200):
        if server.started:
            break
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


def _chromium():
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    return path


def test_a_reviewer_clicks_through_in_chromium(served, tmp_path, monkeypatch):
    playwright = pytest.importorskip("playwright.sync_api")
    from reports.serve import create_app

    monkeypatch.setenv("WASTE_AUDIT_CACHE", str(tmp_path / "cache"))
    shots = tmp_path / "shots"
    names = sorted(p.name for p in served["arch"].iterdir() if p.name[0].isdigit())
    with _server(create_app(served["arch"])) as url, playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=_chromium(),
                                    args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page()
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(url + "/")
        assert "archive verify: intact" in page.inner_text("#verify")
        page.screenshot(path=str(shots / "timeline.png"), full_page=True)
        page.click(f"a[href='/audits/{names[0]}']")
        page.wait_for_selector("#confusion")
        cell = page.locator("#confusion a.cell").nth(1)  # glass predicted as metal
        n = int(cell.inner_text())
        cell.click()
        page.wait_for_selector("#items")
        assert f"{n} items" in page.inner_text("#filter-line")
        page.goto(f"{url}/audits/{names[0]}/items?split=eval")
        page.fill("input[name='meta.site']", "north")
        page.click("#filters button")
        page.wait_for_selector("#items")
        assert "meta.site = north" in page.inner_text("#filter-line")
        sites = page.locator("#items tbody tr").count()
        frame = _table(served, names[0])
        assert sites == int(((frame.split == "eval") & (frame["meta.site"] == "north")).sum())
        page.screenshot(path=str(shots / "items.png"), full_page=True)
        page.locator("#items a.item").first.click()
        page.wait_for_selector("#probabilities")
        assert page.evaluate("document.getElementById('image').naturalWidth") > 0
        page.screenshot(path=str(shots / "item.png"), full_page=True)
        page.goto(f"{url}/compare/{names[0]}/{names[2]}")
        assert "right → wrong" in page.inner_text("#flip-counts")
        page.screenshot(path=str(shots / "compare.png"), full_page=True)
        browser.close()
    assert not errors, errors  # no CSP violation, no failed load


def test_group_class_and_corruption_numbers_link_to_as_many_items(client, served):
    """Each number's link holds exactly the items the number was computed on."""
    import html
    import re

    name = client.names[0]
    checks = load_results(served["arch"] / name / "results.json")["checks"]
    page = client.get(f"/audits/{name}").text

    def count(link: str) -> int:
        return client.get("/api/audits/" + html.unescape(link).removeprefix("/audits/")
                          + "&limit=1").json()["total"]

    for site in SITES:
        link = next(h for h in re.findall(r'href="([^"]+)"', page)
                    if f"meta.site={site}" in html.unescape(h) and "true=" not in h)
        assert count(link) == checks["groups"]["site"][site]["n"]
        for cls, rec in checks["groups"]["site"][site]["per_class"].items():
            assert count(f"/audits/{name}/items?split=eval&meta.site={site}&true={cls}") == \
                rec["n"]
    for cls, rec in checks["per_class"].items():
        assert count(f"/audits/{name}/items?split=eval&true={cls}") == rec["support"]
    n_eval = checks["performance"]["n_items"]
    rob = checks["robustness"]
    for cname in rob["corruption_names"]:
        for sev, rec in rob[cname].items():
            if sev.startswith("severity_"):
                link = items_link_for(name, f"{cname}.{sev.removeprefix('severity_')}")
                assert f'href="{html.escape(link)}"' in page or f'href="{link}"' in page
                assert count(link) == round(rec["flip_rate"] * n_eval)


def items_link_for(name: str, flipped: str) -> str:
    from reports.workbench_views import items_link

    return items_link(name, split="eval", flipped=flipped)


def test_near_duplicates_are_a_filter_and_each_names_its_partner(client, served):
    from reports.workbench import near_pairs

    name = client.names[0]
    frame = _table(served, name)
    pairs = near_pairs(load_results(served["arch"] / name / "results.json"))
    assert pairs, "the fixture's copies make pairs an audit lists"
    listed = {p for pair in pairs for p in (pair["path"], pair["other"])}
    ids = _ids(client, name, "near_duplicate=true")
    assert set(frame[frame.id.isin(ids)]["path"]) == listed
    assert set(_ids(client, name, "near_duplicate=false")) == set(frame.id) - set(ids)
    pair = pairs[0]
    row = frame[frame.path == pair["path"]].iloc[0]
    page = client.get(f"/audits/{name}/items/{int(row.id)}").text
    assert f"{pair['other']}</a> (identical file)" in page


def test_many_requests_at_once_get_the_answers_one_at_a_time_gets(served, client):
    """The server's threads share one DuckDB database (a cursor each)."""
    from concurrent.futures import ThreadPoolExecutor

    import httpx

    from reports.serve import create_app

    queries = [f"/api/audits/{name}/items?{q}&limit=7&offset={k % 3}"
               for k, (name, q) in enumerate((n, q) for n in client.names for q in (
                   "split=eval", "correct=false", "meta.site=north", "sort=-confidence",
                   "flipped=any"))]
    alone = {q: client.get(q).json() for q in queries}
    with _server(create_app(served["arch"])) as url, httpx.Client(base_url=url) as http, \
            ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda q: (q, http.get(q)), queries * 4))
    for q, r in got:
        assert r.status_code == 200 and r.json() == alone[q], q


def test_a_results_file_naming_a_table_elsewhere_is_refused(served, tmp_path):
    import json

    from starlette.testclient import TestClient

    from reports.serve import create_app

    entry = sorted(p for p in served["arch"].iterdir() if p.name[0].isdigit())[0]
    folder = tmp_path / "one"
    shutil.copytree(entry, folder)
    shutil.copy(folder / "items.parquet", tmp_path / "elsewhere.parquet")
    doc = json.loads((folder / "results.json").read_text())
    doc["items_table"]["file"] = "../elsewhere.parquet"
    (folder / "results.json").write_text(json.dumps(doc))
    with TestClient(create_app(folder), base_url="http://127.0.0.1") as c:
        r = c.get("/api/audits/audit/items")
        # The results schema refuses the name already (and the workbench would too).
        assert r.status_code == 404 and "items_table/file" in r.text


def test_audit_serve_serves_from_the_command_line(served):
    import subprocess
    import sys

    import httpx

    proc = subprocess.Popen([sys.executable, "-m", "audit", "serve", str(served["arch"]),
                             "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        said = proc.stderr.readline()  # the port the system gave it
        port = int(said.split("http://127.0.0.1:")[1].split("/")[0])
        for _ in range(300):
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/api/audits", timeout=5)
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.stderr.read()
                time.sleep(0.1)
        assert r.status_code == 200 and len(r.json()["audits"]) == 3
        assert httpx.get(f"http://127.0.0.1:{port}/", headers={"Host": "evil.example"},
                         timeout=5).status_code == 400
    finally:
        proc.terminate()
        proc.wait(10)
    assert said.startswith(f"workbench on http://127.0.0.1:{port}/")
