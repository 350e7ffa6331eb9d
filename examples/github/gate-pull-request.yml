# Gate pull requests on the trust audit: copy to .github/workflows/ in the model's repository.
# Fails the check when a `fail` rule of audit-rules.toml breaks; JUnit results show per rule.
name: trust-audit-gate
on:
  pull_request:
    paths: ["models/**", "audit.toml", "audit-rules.toml"]
jobs:
  gate:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - name: Check out waste-audit, pinned to the release you vetted
        uses: actions/checkout@v4
        with:
          repository: your-org/waste-audit
          ref: v0.1.0        # a release tag or a commit sha, never a branch: the gate's
          path: .waste-audit # numbers change only when you move this line
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install waste-audit from its repository
        run: pip install ./.waste-audit
      - name: Audit and gate
        run: >
          audit run --config audit.toml --out audit-out --quiet
          --gate --rules audit-rules.toml --junit audit-out/gate.xml
      - name: Publish the gate's JUnit file (one test case per rule, on the checks page)
        if: always()
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: audit-out/gate.xml
      - name: Upload the audit (report.html, results.json, items.parquet)
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: trust-audit
          path: audit-out/
